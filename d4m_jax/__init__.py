"""d4m-jax: Say, Dream, and Act (Dream4manip) in JAX/Flax.

Subpackages:
  layers/     NNX building blocks (attention, norms, embeddings, patchify).
  models/     the Cosmos-Predict2 DiT and its presets.
  diffusion/  rectified-flow preconditioning, training noise, losses, samplers.
  training/   optimizer + schedule, power EMA, sharded train step, checkpoints.
  data/       dataset formats and loaders.
  export/     parameter-name mapping to upstream PyTorch checkpoints.
"""

__version__ = "0.1.0"
