"""Act: the in-context conditioned action model (ACT-style) and the Say-Dream-Act policy.

Modules:
  config         ``ActConfig`` and its presets (tiny / small / act_base).
  history        which past frames the model sees (8 uniformly spaced + the current one).
  normalization  z-scoring of proprio and actions with dataset statistics (saved with the model).
  vision         the convolutional encoders (one for imagined keyframes, one for real frames).
  model          ``ActionModel``: tokens -> transformer encoder -> learned queries -> action chunk.
  losses         masked L1 + the optional CVAE KL term.
  train          loss function, state init and the sharded jitted train step.
  dataset        demo episodes -> training samples (history, proprio, chunks, imagined video).
  imagination    the world model imagining a task from a first frame and instruction; its cache.
  ensembling     ACT's temporal ensembling of overlapping chunks, batched and jittable.
  policy         the closed-loop batched policy (imagine at reset, act on real observations).

The model's input contract (every producer and consumer uses these names and shapes):

  ``images``   [B, S, N, H, W, 3] uint8: S = num_history + 1 real frames (oldest first, the
               current frame last) of the N = len(cameras) cameras, H = W = image_size.
  ``imagined`` [B, K, Hi, Wi, 3] uint8: K = num_imagined keyframes of the imagined video of the
               ``imagined_camera``, Hi = Wi = imagined_size; absent when use_imagination is False.
  ``proprio``  [B, P] float32, normalised (``normalization.Normalizer``).
  ``text``     [B, L, Dt] float32 instruction embedding (zero rows are padding).
  ``actions``  [B, C, A] float32 normalised chunk (training only), C = chunk_size.
  ``is_pad``   [B, C] bool, True past the episode end (training only).
"""
