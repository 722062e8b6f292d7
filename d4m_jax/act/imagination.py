"""The world model imagining a task ("Dream"), and the per-episode cache of its imagined videos.

``Imaginer``: first frame [B, H, W, 3] uint8 + instruction embedding [B, L, E] + key ->
K imagined keyframes [B, K, Hi, Wi, 3] uint8. The frame is resized to the world model's
resolution, encoded by the video tokenizer (a single frame is one causal latent frame), placed
as the Video2World condition frame of an otherwise empty latent clip, sampled with the distilled
student (few steps) or the teacher (AB2), decoded, and cut to K frames at ``imagined_size``. The
world model was trained on keyframe-compressed clips (``experiments.pretokenize``), so its
decoded frames already are keyframes of the whole task; when their number differs from K they
are resampled uniformly (first and last kept) and the constructor logs that. Everything after
the constructor is one jittable function (``Imaginer.apply``) that the closed-loop policy can
call under its own jit, batched over environments.

``ImaginationCache``: one HDF5 file per episode file, ``/imagined`` [num_demos, K, Hi, Wi, 3]
uint8, with attributes recording the source file, its demos and their lengths, K, the size, the
camera and what produced the videos (``producer``: world-model directory, steps, seed, ...).
Opening checks all of it against the episodes. ``build_imagination_cache`` fills a directory,
one atomically written file per episode file, skipping files already complete (resumable).
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from d4m_jax import diffusion
from d4m_jax.act import dataset as act_data
from d4m_jax.act.config import ActConfig
from d4m_jax.data import atomic
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.data import keyframes
from d4m_jax.distill import sampling
from d4m_jax.tokenizer import vae

CACHE_FORMAT = "d4m_jax.act.imagination_cache/1"
CACHE_SUFFIX = "_imagined.hdf5"

# first frames [B, H, W, 3] uint8, text [B, L, E] float32, key -> [B, K, Hi, Wi, 3] uint8
ImagineFn = Callable[[Any, Any, jax.Array], Any]


@dataclasses.dataclass(frozen=True)
class ImaginerConfig:
  """How the world model imagines.

  Attributes:
    num_frames: pixel frames of the world model's clips (its training keyframes, 1 + 4k; the
      paper's 93, ``experiments.pretokenize --num_keyframes``).
    resolution: (H, W) of the frames the tokenizer encodes (the world model's frame size).
    num_imagined: K frames returned.
    imagined_size: side of the returned frames.
    sampler: "student" (the distilled few-step generator) or "teacher" (AB2).
    num_steps: network evaluations of the student, solver steps of the teacher.
    schedule: the student's distilled levels.
    deterministic: student re-noising with the predicted eps (else fresh noise).
    guidance: teacher classifier-free guidance (zero-text unconditional pass).
    decode_window: tokenizer decode window (``"config"``: chunked as configured, None: whole).
  """

  num_frames: int = 93
  resolution: tuple[int, int] = (128, 128)
  num_imagined: int = 93
  imagined_size: int = 128
  sampler: str = "student"
  num_steps: int = 4
  schedule: diffusion.FewStepSchedule = diffusion.FewStepSchedule()
  deterministic: bool = True
  guidance: float = 0.0
  decode_window: int | str | None = "config"

  @classmethod
  def for_act(cls, act_cfg: ActConfig, **kwargs) -> "ImaginerConfig":
    """K and the output size from the action model's config."""
    return cls(num_imagined=act_cfg.num_imagined, imagined_size=act_cfg.imagined_size, **kwargs)


def _resize(x: jax.Array, h: int, w: int) -> jax.Array:
  """[..., H, W, 3] float -> [..., h, w, 3]; antialiased linear, close to area when shrinking."""
  if x.shape[-3:-1] == (h, w):
    return x
  return jax.image.resize(x, x.shape[:-3] + (h, w, x.shape[-1]), "linear", antialias=True)


class Imaginer:
  """The tokenizer + DiT pipeline from a first frame to K imagined keyframes."""

  def __init__(self, tokenizer, dit, cfg: ImaginerConfig):
    """Args:
      tokenizer: ``(graphdef, params, TokenizerConfig)`` of the video VAE.
      dit: ``(graphdef, params)`` of the DiT (the student's or the teacher's weights).
      cfg: sampler and sizes.

    Raises:
      ValueError: a frame count that is not 1 + 4k, a resolution the tokenizer cannot encode,
        or an unknown sampler.
    """
    self.tok_graphdef, tok_params, self.tok_cfg = tokenizer
    self.dit_graphdef, dit_params = dit
    self.cfg = cfg
    tc, sc = self.tok_cfg.temporal_compression, self.tok_cfg.spatial_compression
    if cfg.num_frames < 1 or (cfg.num_frames - 1) % tc:
      raise ValueError(f"ImaginerConfig.num_frames {cfg.num_frames} must be 1 + {tc} k (the "
                       "world model's keyframe count, e.g. 93)")
    h, w = cfg.resolution
    if h % sc or w % sc or min(h, w) < sc:
      raise ValueError(f"ImaginerConfig.resolution {cfg.resolution} must be positive multiples "
                       f"of the tokenizer's {sc}")
    if cfg.sampler not in ("student", "teacher"):
      raise ValueError(f"ImaginerConfig.sampler must be 'student' or 'teacher', got "
                       f"{cfg.sampler!r}")
    self.latent_shape = (self.tok_cfg.latent_frames(cfg.num_frames), h // sc, w // sc,
                         self.tok_cfg.z_dim)
    # Static: which decoded frames become the K keyframes.
    self.frame_steps = keyframes.keyframe_indices(cfg.num_frames, cfg.num_imagined, endpoint=True)
    if cfg.num_frames != cfg.num_imagined:
      logging.warning("Imaginer: the world model decodes %d frames, the action model takes %d; "
                      "resampling uniformly (first and last frame kept)", cfg.num_frames,
                      cfg.num_imagined)
    self.params = {"tokenizer": tok_params, "dit": dit_params}
    self._jitted = jax.jit(self.apply)

  def apply(self, params, first_frames: jax.Array, text: jax.Array, rng: jax.Array) -> jax.Array:
    """Pure imagination over ``params`` (``self.params``'s structure); jit / vmap freely.

    Args:
      params: ``{"tokenizer": ..., "dit": ...}``.
      first_frames: [B, H0, W0, 3] uint8 current (first) frames, any size.
      text: [B, L, E] float32 instruction embeddings of the DiT's text encoder.
      rng: key of the initial noise and (stochastic student) the re-noising.

    Returns:
      [B, K, Hi, Wi, 3] uint8 imagined keyframes, oldest first; frame 0 decodes the condition
      latent, so it is the tokenizer's reconstruction of ``first_frames``.
    """
    cfg = self.cfg
    if first_frames.ndim != 4 or first_frames.shape[-1] != 3:
      raise ValueError(f"Imaginer: first_frames has shape {first_frames.shape}, expected "
                       "[B, H, W, 3]")
    b = first_frames.shape[0]
    x = vae.pixels_to_unit(first_frames)
    x = _resize(x, *cfg.resolution)
    z0 = vae.encode(self.tok_graphdef, params["tokenizer"], x[:, None])  # [B, 1, h, w, C]
    gt = jnp.zeros((b,) + self.latent_shape, jnp.float32).at[:, :1].set(z0)
    k_noise, k_renoise = jax.random.split(rng)
    noise = diffusion.standard_normal(k_noise, gt.shape)
    text = jnp.asarray(text, jnp.float32)
    if cfg.sampler == "student":
      latent = sampling.student_sample(
        self.dit_graphdef, params["dit"], noise, text, gt, k_renoise, num_steps=cfg.num_steps,
        schedule=cfg.schedule, deterministic=cfg.deterministic, num_condition_frames=1)
    else:
      latent = sampling.teacher_sample(
        self.dit_graphdef, params["dit"], noise, text, gt, num_steps=cfg.num_steps,
        num_condition_frames=1, guidance=cfg.guidance)
    video = vae.decode(self.tok_graphdef, params["tokenizer"], latent, cfg.decode_window)
    video = _resize(video[:, self.frame_steps], cfg.imagined_size, cfg.imagined_size)
    return vae.unit_to_uint8(video)

  def __call__(self, first_frames, text, rng: jax.Array) -> jax.Array:
    """``apply`` with the held parameters, compiled once per input shape."""
    return self._jitted(self.params, first_frames, text, rng)

  @classmethod
  def from_dirs(cls, tokenizer_dir: str, dit_dir: str, cfg: ImaginerConfig, *,
                weights: str | None = None, preset: str | None = None) -> "Imaginer":
    """Loads a saved tokenizer (``train_tokenizer`` workdir) and a DiT training checkpoint.

    Args:
      tokenizer_dir: a ``d4m_jax.tokenizer.saved`` directory.
      dit_dir: a ``TrainState`` checkpoint (``experiments.adapt`` workdir or its ``ckpt/``, or
        an ``experiments.import_weights`` output), read by ``export.checkpoints.read_weights``.
      cfg: sampler and sizes.
      weights: ``"ema"`` / ``"params"`` (default: EMA when present).
      preset: overrides the DiT preset recorded in the checkpoint.
    """
    # Imported here: the export package pulls in every model family's name mapping.
    from d4m_jax.export import checkpoints, families  # pylint: disable=import-outside-toplevel
    from d4m_jax.models import dit as dit_lib  # pylint: disable=import-outside-toplevel
    from d4m_jax.tokenizer import saved  # pylint: disable=import-outside-toplevel

    tokenizer = saved.load_tokenizer(tokenizer_dir)
    params, dit_cfg, info = checkpoints.read_weights(dit_dir, families.get_family("dit"),
                                                     weights=weights, preset=preset)
    logging.info("Imaginer: DiT %s", info)
    graphdef, _ = dit_lib.init_abstract(dit_cfg)
    return cls(tokenizer, (graphdef, jax.tree.map(jnp.asarray, params)), cfg)


# --- The cache ---------------------------------------------------------------------------------


def cache_path(out_dir: str, episode_file: str) -> str:
  """The cache file of one episode file (``<task>_demo.hdf5`` -> ``<task>_demo_imagined.hdf5``)."""
  stem = os.path.splitext(os.path.basename(episode_file))[0]
  return os.path.join(out_dir, stem + CACHE_SUFFIX)


def _expected(episodes: episodes_lib.EpisodeDataset, cfg: ActConfig) -> dict[str, dict]:
  """Per episode file, the attributes its cache file must have."""
  out: dict[str, dict] = {}
  for path in episodes.files:
    infos = [i for i in episodes.infos if i.file == path]
    out[path] = {"demos": [i.demo for i in infos], "num_steps": [i.num_steps for i in infos],
                 "num_imagined": cfg.num_imagined, "imagined_size": cfg.imagined_size,
                 "camera": act_data.camera_key(cfg.imagined_camera)}
  names = [cache_path("", p) for p in episodes.files]
  if len(set(names)) != len(names):
    dup = next(n for n in names if names.count(n) > 1)
    raise ValueError(f"imagination cache: two episode files map to cache file {dup!r}; cache "
                     "each directory of same-named files separately")
  return out


def _read_attrs(path: str) -> dict[str, Any]:
  import h5py  # pylint: disable=import-outside-toplevel

  with h5py.File(path, "r") as f:
    a = f.attrs
    if episodes_lib.attr_str(a, "format") != CACHE_FORMAT or "imagined" not in f:
      raise ValueError(f"{path}: not an imagination cache (format {a.get('format')!r}, expected "
                       f"{CACHE_FORMAT!r} with an /imagined dataset)")
    attrs = {k: json.loads(episodes_lib.attr_str(a, k)) for k in ("demos", "num_steps",
                                                                  "producer")}
    attrs.update(num_imagined=int(a["num_imagined"]), imagined_size=int(a["imagined_size"]),
                 camera=episodes_lib.attr_str(a, "camera"),
                 source_file=episodes_lib.attr_str(a, "source_file"),
                 shape=tuple(f["imagined"].shape))
  return attrs


def _check(path: str, attrs: dict, want: dict, producer: Mapping[str, Any] | None) -> None:
  problems = [f"{k} is {attrs[k]!r}, expected {v!r}" for k, v in want.items() if attrs[k] != v]
  shape = (len(want["demos"]), want["num_imagined"], want["imagined_size"],
           want["imagined_size"], 3)
  if attrs["shape"] != shape:
    problems.append(f"/imagined has shape {attrs['shape']}, expected {shape}")
  if producer is not None and attrs["producer"] != json.loads(json.dumps(dict(producer))):
    problems.append(f"producer is {attrs['producer']}, expected {dict(producer)}")
  if problems:
    raise ValueError(f"{path} does not match the episodes of {attrs['source_file']}: "
                     + "; ".join(problems))


class ImaginationCache:
  """Cached imagined keyframes of every episode (an ``act.dataset.ImaginedSource``)."""

  def __init__(self, cache_dir: str, episodes: episodes_lib.EpisodeDataset, cfg: ActConfig,
               cache_episodes: int = 64):
    """Opens and checks the cache files of every episode file.

    Args:
      cache_dir: where ``build_imagination_cache`` wrote.
      episodes: the demos the cache must describe.
      cfg: K, size and camera.
      cache_episodes: videos kept in memory (every sample of an episode shares one).

    Raises:
      FileNotFoundError: an episode file has no cache file (names both).
      ValueError: a cache file made for other demos, lengths, K, size or camera.
    """
    self.cache_dir, self.episodes = os.fspath(cache_dir), episodes
    self._paths, self.producers = {}, {}
    for source, want in _expected(episodes, cfg).items():
      path = cache_path(self.cache_dir, source)
      if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no imagination cache for {source} (build it with "
                                "build_imagination_cache)")
      attrs = _read_attrs(path)
      _check(path, attrs, want, None)
      self._paths[source], self.producers[source] = path, attrs["producer"]
    self._rows, seen = [], {}
    for info in episodes.infos:  # (file, row in that file's /imagined) per episode
      self._rows.append((info.file, seen.get(info.file, 0)))
      seen[info.file] = self._rows[-1][1] + 1
    self._handles: dict[str, Any] = {}
    self._lock = threading.Lock()
    self._lru = act_data.EpisodeLRU(cache_episodes)

  def imagined(self, episode: int) -> np.ndarray:
    """[K, Hi, Wi, 3] uint8 of episode ``episode``."""
    return self._lru.get(int(episode), lambda: self._read(int(episode)))

  def _read(self, episode: int) -> np.ndarray:
    import h5py  # pylint: disable=import-outside-toplevel

    source, row = self._rows[episode]
    with self._lock:
      if source not in self._handles:
        self._handles[source] = h5py.File(self._paths[source], "r")
      video = self._handles[source]["imagined"][row]
    video.setflags(write=False)  # shared through the LRU
    return video

  def close(self) -> None:
    with self._lock:
      for f in self._handles.values():
        f.close()
      self._handles = {}


def build_imagination_cache(
  episodes: episodes_lib.EpisodeDataset,
  imagine_fn: ImagineFn,
  text_embeddings,
  out_dir: str,
  batch_size: int,
  cfg: ActConfig,
  *,
  producer: Mapping[str, Any],
  seed: int = 0,
  progress: bool = True,
  log: Callable[[str], None] = logging.info,
) -> list[str]:
  """Imagines every episode from its first frame and instruction, one cache file per file.

  Args:
    episodes: the demos.
    imagine_fn: ``(first frames [B, H, W, 3] uint8, text [B, L, E], key) -> [B, K, Hi, Wi, 3]
      uint8`` (an ``Imaginer``).
    text_embeddings: instruction -> [L, E] of the world model's text encoder, or that encoder.
    out_dir: the cache directory.
    batch_size: demos per ``imagine_fn`` call; the last call of a file is padded (one shape).
    cfg: the action model's config (K, size, camera).
    producer: JSON-serialisable record of what imagines (world-model dir, sampler, steps, ...);
      ``seed`` is added. A complete file with another producer is refused, not overwritten.
    seed: the key of demo batch j of file k is ``fold_in(fold_in(key(seed), k), j)``.
    progress: show a tqdm bar over demos.
    log: a line per file.

  Returns:
    The cache file paths, in episode-file order.

  Raises:
    ValueError: a wrong ``imagine_fn`` output, or an existing file that does not match.
  """
  import h5py  # pylint: disable=import-outside-toplevel
  import tqdm  # pylint: disable=import-outside-toplevel

  if batch_size < 1:
    raise ValueError(f"build_imagination_cache: batch_size must be >= 1, got {batch_size}")
  producer = json.loads(json.dumps({**dict(producer), "seed": int(seed)}))
  camera = act_data.camera_key(cfg.imagined_camera)
  act_data.check_cameras(episodes, [camera], range(len(episodes)))
  text = act_data.text_table(episodes, text_embeddings, range(len(episodes)))
  k, size = cfg.num_imagined, cfg.imagined_size
  paths = []
  bar = tqdm.tqdm(total=len(episodes), desc="imagine", disable=not progress, dynamic_ncols=True)
  for file_index, (source, want) in enumerate(_expected(episodes, cfg).items()):
    path = cache_path(out_dir, source)
    paths.append(path)
    ids = [i for i, info in enumerate(episodes.infos) if info.file == source]
    if os.path.isfile(path):
      _check(path, _read_attrs(path), want, producer)
      log(f"[imagine] {os.path.basename(path)}: complete, skipped")
      bar.update(len(ids))
      continue
    key = jax.random.fold_in(jax.random.key(seed), file_index)
    with atomic.atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
      out = f.create_dataset("imagined", (len(ids), k, size, size, 3), np.uint8,
                             chunks=(1, k, size, size, 3))
      for j, start in enumerate(range(0, len(ids), batch_size)):
        batch = ids[start:start + batch_size]
        frames = np.stack([episodes.frames(i, camera, [0])[0] for i in batch])
        emb = np.stack([text[episodes.infos[i].language] for i in batch])
        pad = batch_size - len(batch)
        frames = np.concatenate([frames, np.repeat(frames[-1:], pad, 0)])
        emb = np.concatenate([emb, np.repeat(emb[-1:], pad, 0)])
        video = np.asarray(imagine_fn(frames, emb, jax.random.fold_in(key, j)))
        if video.shape != (batch_size, k, size, size, 3) or video.dtype != np.uint8:
          raise ValueError(f"imagine_fn returned {video.shape} {video.dtype}, expected "
                           f"{(batch_size, k, size, size, 3)} uint8")
        out[start:start + len(batch)] = video[:len(batch)]
        bar.update(len(batch))
      f.attrs["format"] = CACHE_FORMAT
      f.attrs["source_file"] = os.path.abspath(source)
      for name in ("demos", "num_steps"):
        f.attrs[name] = json.dumps(want[name])
      f.attrs["producer"] = json.dumps(producer)
      f.attrs["num_imagined"], f.attrs["imagined_size"] = k, size
      f.attrs["camera"] = camera
    log(f"[imagine] {os.path.basename(path)}: {len(ids)} demos")
  bar.close()
  return paths
