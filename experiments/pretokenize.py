"""Caches tokenized keyframe videos and instruction embeddings as latent shards.

  python -m experiments.pretokenize --episodes data/mjx_libero --out data/libero_latents \
      [--tokenizer tiny --tokenizer_weights runs/tokenizer/<run>] [--num_keyframes 93] \
      [--text hash | --text precomputed --text_path t5.safetensors] [--size 128,128]

Every episode (``d4m_jax.data.episodes``) is compressed to ``num_keyframes`` frames
(``d4m_jax.data.keyframes``; 1 + 4k frames, 93 by default), optionally resized, encoded by the
video tokenizer to 1 + k latent frames, and stored with its instruction's embedding in
``shard-<i>.npz`` files that ``d4m_jax.data.latent_shards.LatentShardDataset`` reads (and so
``python -m experiments.adapt --config.data.kind=shards --config.data.path=<out>``). Each shard
also holds ``task``, ``language``, ``source_file``, ``source_demo``, ``source_steps`` and
``num_steps`` per clip; ``summary.json`` describes the run. Shards are written atomically.

``--tokenizer_weights``: empty for a random initialisation (tests, plumbing), a ``.safetensors`` /
``.npz`` upstream Wan2.1 state dict, or a saved tokenizer directory (``d4m_jax.tokenizer.saved``,
which ``experiments.train_tokenizer`` writes into its workdir, latent statistics included).
"""

from __future__ import annotations

import functools
import glob
import json
import os
import time

import jax
import numpy as np
from absl import app, flags

from d4m_jax import text as text_lib
from d4m_jax import video_files
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.data import frames as frames_lib
from d4m_jax.data import keyframes
from d4m_jax.data import latent_shards
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import saved, upstream_names, vae
from experiments import runtime

_SHARD = "shard-{:05d}.npz"


def _check_settings(cfg, num_keyframes: int, size, frame_shape) -> tuple[int, int]:
  tc, sc = cfg.temporal_compression, cfg.spatial_compression
  if num_keyframes < 1 or (num_keyframes - 1) % tc:
    raise ValueError(f"pretokenize: num_keyframes {num_keyframes} must be 1 + {tc} k for the "
                     f"tokenizer (e.g. 93 = 1 + 4 * 23)")
  hw = tuple(size) if size is not None else tuple(frame_shape)
  if hw[0] % sc or hw[1] % sc or min(hw) < sc:
    raise ValueError(f"pretokenize: frame size {hw} must be positive multiples of {sc}; pass "
                     "size=(H, W)")
  return hw


def run(
  episodes: episodes_lib.EpisodeDataset | str,
  tokenizer: tuple,
  text_encoder: text_lib.TextEncoder,
  out_dir: str,
  num_keyframes: int = keyframes.DEFAULT_NUM_KEYFRAMES,
  camera: str = "agentview_rgb",
  size: tuple[int, int] | None = None,
  *,
  shard_size: int = 64,
  batch_size: int = 4,
  window: int | str | None = None,
  endpoint: bool = False,
  latent_dtype: str = "float16",
  overwrite: bool = False,
  progress: bool = True,
) -> dict:
  """Tokenizes every episode's keyframes into latent shards.

  Args:
    episodes: an ``EpisodeDataset`` or a path for ``open_episodes``.
    tokenizer: ``(graphdef, params, TokenizerConfig)`` of the video VAE.
    text_encoder: instruction -> [L, E] embedding (``d4m_jax.text``).
    out_dir: shard directory (created).
    num_keyframes: n, 1 + 4k frames per clip.
    camera: the ``obs/`` camera to encode.
    size: (H, W) to resize frames to (multiples of 8), or None to keep the stored size.
    shard_size: clips per shard.
    batch_size: clips per tokenizer call (the last call is padded to keep one compiled shape).
    window: the tokenizer's encode window (None: whole clip; ``"config"``: chunked).
    endpoint: keyframes include the last step (``keyframes.keyframe_indices``).
    latent_dtype: storage dtype of latents and text (float16 halves the size).
    overwrite: replace existing shards in ``out_dir`` instead of refusing.
    progress: show a tqdm progress bar.

  Returns:
    The summary written to ``<out_dir>/summary.json``.

  Raises:
    ValueError: bad settings, a missing camera, or existing shards without ``overwrite``.
  """
  import tqdm  # pylint: disable=import-outside-toplevel

  if not isinstance(episodes, episodes_lib.EpisodeDataset):
    with episodes_lib.open_episodes(episodes) as ds:
      return run(ds, tokenizer, text_encoder, out_dir, num_keyframes, camera, size,
                 shard_size=shard_size, batch_size=batch_size, window=window, endpoint=endpoint,
                 latent_dtype=latent_dtype, overwrite=overwrite, progress=progress)
  ds = episodes
  graphdef, params, cfg = tokenizer
  if not len(ds):
    raise ValueError("pretokenize: no episodes")
  missing = [f"{i.file}:{i.demo}" for i in ds.infos if camera not in i.cameras]
  if missing:
    raise ValueError(f"pretokenize: camera {camera!r} missing in {len(missing)} episodes, e.g. "
                     f"{missing[0]} (has {list(ds.infos[0].cameras)})")
  hw = _check_settings(cfg, num_keyframes, size, ds.infos[0].frame_shape)
  os.makedirs(out_dir, exist_ok=True)
  old = sorted(glob.glob(os.path.join(out_dir, "*.npz")))
  if old and not overwrite:
    raise ValueError(f"pretokenize: {out_dir} already has {len(old)} shards; pass overwrite=True "
                     "or use another directory")
  for f in old:
    os.remove(f)
  t0 = time.perf_counter()
  embeddings = {}
  for lang in sorted({i.language for i in ds.infos}):
    embeddings[lang] = text_encoder.encode([lang])[0]
  encode = jax.jit(functools.partial(vae.encode, graphdef, window=window))
  dtype = np.dtype(latent_dtype)
  shards, buf = [], {"latent": [], "meta": []}

  def flush():
    if not buf["latent"]:
      return
    meta = buf["meta"]
    text = np.stack([embeddings[m["language"]] for m in meta])
    tokens = max([text_lib.prompt_length(t) for t in text] + [1])
    path = os.path.join(out_dir, _SHARD.format(len(shards)))
    latent_shards.write_shard(
      path, np.stack(buf["latent"]).astype(dtype), text[:, :tokens].astype(dtype),
      task=np.array([m["task"] for m in meta]), language=np.array([m["language"] for m in meta]),
      source_file=np.array([m["file"] for m in meta]),
      source_demo=np.array([m["demo"] for m in meta]),
      source_steps=np.stack([m["steps"] for m in meta]).astype(np.int32),
      num_steps=np.array([m["num_steps"] for m in meta], np.int32),
    )
    shards.append(path)
    buf["latent"], buf["meta"] = [], []

  pending: list[tuple[np.ndarray, dict]] = []

  def encode_pending():
    videos = [v for v, _ in pending]
    videos += [videos[-1]] * (batch_size - len(videos))  # pad: one compiled shape
    z = np.asarray(encode(params, np.stack(videos)))
    for (_, meta), latent in zip(pending, z):
      buf["latent"].append(latent)
      buf["meta"].append(meta)
      if len(buf["latent"]) == shard_size:
        flush()
    pending.clear()

  for i in tqdm.trange(len(ds), desc="pretokenize", disable=not progress):
    info = ds.infos[i]
    steps = keyframes.keyframe_indices(info.num_steps, num_keyframes, endpoint)
    video = frames_lib.resize_area(ds.frames(i, camera, steps), hw)
    pending.append((video, {"task": info.task, "language": info.language, "file": info.file,
                            "demo": info.demo, "steps": steps, "num_steps": info.num_steps}))
    if len(pending) == batch_size:
      encode_pending()
  if pending:
    encode_pending()
  flush()
  latent_shape = list(latent_shards.LatentShardDataset(out_dir, 1, text_encoder.length).clip_shape)
  summary = {
    "clips": len(ds), "shards": [os.path.basename(s) for s in shards], "latent_shape": latent_shape,
    "latent_dtype": latent_dtype, "text_length": text_encoder.length, "text_dim": text_encoder.dim,
    "text_encoder": type(text_encoder).__name__, "prompts": len(embeddings),
    "num_keyframes": num_keyframes, "endpoint": endpoint, "camera": camera, "frame_size": list(hw),
    "tokenizer": {"z_dim": cfg.z_dim, "base_dim": cfg.base_dim,
                  "latent_mean": list(cfg.latent_mean), "latent_std": list(cfg.latent_std)},
    "episodes": sorted({i.file for i in ds.infos}), "seconds": round(time.perf_counter() - t0, 2),
  }
  video_files.write_json(os.path.join(out_dir, "summary.json"), summary)
  return summary


def load_tokenizer(preset: str, weights: str = "", seed: int = 0, latent_stats: str = ""):
  """``(graphdef, params, cfg)`` of the video tokenizer.

  Args:
    preset: ``d4m_jax.tokenizer.config`` preset (used unless ``weights`` is a saved tokenizer).
    weights: ``""`` (random init with ``seed``), a saved tokenizer directory
      (``d4m_jax.tokenizer.saved``, e.g. a ``train_tokenizer`` workdir; its own config and
      latent statistics), or a ``.safetensors`` / ``.npz`` upstream state dict for ``preset``.
    seed: random-init seed.
    latent_stats: a ``latent_stats.json`` (``{"latent_mean", "latent_std"}``) overriding the
      normalisation.

  Raises:
    FileNotFoundError: ``weights`` names nothing usable.
  """
  stats = {}
  if latent_stats:
    with open(latent_stats) as f:
      s = json.load(f)
    stats = {"latent_mean": s["latent_mean"], "latent_std": s["latent_std"]}
  if weights and os.path.isdir(weights):
    if not saved.is_saved(weights):
      raise FileNotFoundError(f"--tokenizer_weights {weights}: no {saved.CONFIG_FILE} + "
                              f"{saved.WEIGHTS_FILE} (a saved tokenizer) in it")
    graphdef, params, cfg = saved.load_tokenizer(weights)
    if stats:
      cfg = cfg.replace(**stats)
      graphdef, _ = vae.init_abstract(cfg)
    return graphdef, params, cfg
  cfg = tok_config.get_preset(preset, **stats)
  if not weights:
    graphdef, params = vae.init_params(cfg, jax.random.key(seed))
  elif os.path.isfile(weights):
    graphdef, _ = vae.init_abstract(cfg)
    params = upstream_names.from_torch_state_dict(upstream_names.load_state_dict(weights), cfg)
  else:
    raise FileNotFoundError(f"--tokenizer_weights {weights!r}: no such file or directory")
  return graphdef, params, cfg


def define_flags() -> None:
  """Registers the CLI flags (only when run as a program: importing this module, as tests and
  other entry points do, must not claim flag names such as --out)."""
  flags.DEFINE_string("episodes", None, "Episode file or directory (*_demo.hdf5).")
  flags.DEFINE_string("out", None, "Output shard directory.")
  flags.DEFINE_string("tokenizer", "tiny", "Tokenizer preset (tiny, wan2.1).")
  flags.DEFINE_string("tokenizer_weights", "", "'' (random), state dict, or workdir.")
  flags.DEFINE_integer("tokenizer_seed", 0, "Seed of a random tokenizer init.")
  flags.DEFINE_string("latent_stats", "", "latent_stats.json (train_tokenizer output).")
  flags.DEFINE_string("window", "none", "Encode window: none, config, or frames.")
  flags.DEFINE_enum("text", "hash", ["hash", "precomputed"], "Text encoder.")
  flags.DEFINE_string("text_path", "", "Precomputed embeddings (file or directory).")
  flags.DEFINE_integer("text_length", text_lib.COSMOS_TEXT_LENGTH, "L tokens.")
  flags.DEFINE_integer("text_dim", text_lib.COSMOS_TEXT_DIM, "E width.")
  flags.DEFINE_integer("num_keyframes", keyframes.DEFAULT_NUM_KEYFRAMES, "n = 1 + 4k.")
  flags.DEFINE_bool("endpoint", False, "Keyframes include the last step.")
  flags.DEFINE_string("camera", "agentview_rgb", "Camera under obs/.")
  flags.DEFINE_string("size", "", "H,W to resize to (default: stored size).")
  flags.DEFINE_integer("shard_size", 64, "Clips per shard.")
  flags.DEFINE_integer("batch_size", 4, "Clips per tokenizer call.")
  flags.DEFINE_bool("overwrite", False, "Replace existing shards.")


def main(argv):
  del argv
  runtime.setup()
  f = flags.FLAGS
  if not f.episodes or not f.out:
    raise app.UsageError("--episodes and --out are required")
  tokenizer = load_tokenizer(f.tokenizer, f.tokenizer_weights, f.tokenizer_seed, f.latent_stats)
  kw = {"length": f.text_length, "dim": f.text_dim}
  if f.text == "precomputed":
    kw["path"] = f.text_path
  text_encoder = text_lib.make_text_encoder(f.text, **kw)
  size = tuple(int(s) for s in f.size.split(",")) if f.size else None
  window = {"none": None, "config": "config"}.get(f.window, f.window)
  window = int(window) if isinstance(window, str) and window != "config" else window
  with episodes_lib.open_episodes(f.episodes) as ds:
    summary = run(ds, tokenizer, text_encoder, f.out, f.num_keyframes, f.camera, size,
                  shard_size=f.shard_size, batch_size=f.batch_size, window=window,
                  endpoint=f.endpoint, overwrite=f.overwrite)
  print(json.dumps({k: v for k, v in summary.items() if k not in ("episodes", "tokenizer")}),
        flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
