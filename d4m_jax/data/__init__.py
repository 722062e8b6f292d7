"""Datasets: episode files, importers, keyframes, latent shards and the sharded loader.

  episodes        reader of collect-layout / LIBERO HDF5 episode files (``open_episodes``)
  episode_writer  writes episodes in that layout (used by the importers), atomically
  libero_import   LIBERO original HDF5 -> collect layout
  lerobot_import  LeRobot v2 (parquet + mp4) -> collect layout
  keyframes       the paper's length-agnostic keyframe compression S(tau)
  latent_shards   ``.npz`` shards of pre-tokenized latents + text embeddings
  loader          epoch-shuffled, resumable, prefetched global batches over the mesh
  synthetic       synthetic latent videos for CPU runs
  atomic          temp-file + ``os.replace`` writes
"""
