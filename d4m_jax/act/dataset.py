"""Demo episodes -> action-model training samples (the contract of ``d4m_jax.act``).

The index space is every (episode, step t) pair of the selected episodes, episode-major. Sample
``(e, t)`` holds what the policy sees at step t of demo e and the chunk it should then predict:

* ``images``: the real frames at ``history.history_indices(t, num_history)`` of every camera;
* ``proprio``: the ``PROPRIO_KEYS`` observations at step t, z-scored;
* ``text``: the instruction's embedding;
* ``actions`` / ``is_pad``: actions t .. t + C - 1, z-scored; steps past the episode end repeat
  the last action and are flagged in ``is_pad`` (the loss masks them, as ACT does);
* ``imagined``: the K keyframes of the task's imagined video (an ``ImaginedSource``: the world
  model's cache, ``imagination.ImaginationCache``, or the demo's own keyframes,
  ``OracleKeyframes``).

Proprio and actions of every selected episode are read once at construction (a few KB per demo);
frames are read on demand, only the S rows a sample needs, with an optional bounded LRU of whole
decoded episodes for loaders that revisit episodes.
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from d4m_jax.act import history
from d4m_jax.act import normalization
from d4m_jax.act.config import PROPRIO_KEYS, ActConfig
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.data import frames as frames_lib
from d4m_jax.data import keyframes

TextSource = Mapping[str, np.ndarray]  # or a ``d4m_jax.text.TextEncoder``


class ImaginedSource(Protocol):
  """The imagined keyframes of each episode of an ``EpisodeDataset``."""

  def imagined(self, episode: int) -> np.ndarray:
    """[K, Hi, Wi, 3] uint8 keyframes for episode ``episode`` (an index of the dataset)."""
    ...


class EpisodeLRU:
  """A bounded, thread-safe least-recently-used cache of per-episode values (size 0: none).

  The loader's prefetch thread and the training thread may both ask; a value made twice by a
  race is merely made twice.
  """

  def __init__(self, size: int):
    if size < 0:
      raise ValueError(f"EpisodeLRU: size must be >= 0, got {size}")
    self.size = int(size)
    self._items: collections.OrderedDict = collections.OrderedDict()
    self._lock = threading.Lock()

  def __len__(self) -> int:
    return len(self._items)

  def get(self, episode: int, make: Callable[[], Any]) -> Any:
    """The cached value of ``episode``, else ``make()`` (cached when size > 0)."""
    if not self.size:
      return make()
    with self._lock:
      if episode in self._items:
        self._items.move_to_end(episode)
        return self._items[episode]
    value = make()
    with self._lock:
      self._items[episode] = value
      while len(self._items) > self.size:
        self._items.popitem(last=False)
    return value


def camera_key(camera: str) -> str:
  """The ``obs/`` dataset name of a camera (``agentview`` -> ``agentview_rgb``)."""
  return camera if camera.endswith("_rgb") else f"{camera}_rgb"


def check_cameras(episodes: episodes_lib.EpisodeDataset, cameras: Sequence[str],
                  ids: Sequence[int]) -> None:
  """Raises ``ValueError`` naming the first episode (file, demo) lacking one of ``cameras``."""
  for i in ids:
    info = episodes.infos[i]
    for cam in cameras:
      if camera_key(cam) not in info.cameras:
        raise ValueError(f"{info.file}: /data/{info.demo}/obs has no camera {camera_key(cam)!r} "
                         f"(cameras: {list(info.cameras)})")


def read_small_arrays(episodes: episodes_lib.EpisodeDataset, ids: Sequence[int] | None = None):
  """Proprio and actions of episodes ``ids`` (default all), without touching the frames.

  Returns:
    ``(proprio, actions)``: lists of [T_i, P] and [T_i, A] float32, P = sum of the
    ``PROPRIO_KEYS`` widths.

  Raises:
    ValueError: a demo lacks a proprio key or has one of the wrong length (names file, demo, key).
  """
  import h5py  # pylint: disable=import-outside-toplevel

  ids = range(len(episodes)) if ids is None else ids
  proprio, actions = [], []
  by_file: dict[str, list[int]] = collections.defaultdict(list)
  for i in ids:
    by_file[episodes.infos[i].file].append(i)
  out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
  for path, members in by_file.items():
    # A handle of our own: EpisodeDataset exposes frames and whole episodes, and reading whole
    # episodes here would decode every image only to keep a few floats.
    with h5py.File(path, "r") as f:
      for i in members:
        info = episodes.infos[i]
        demo = f["data"][info.demo]
        obs = demo["obs"] if "obs" in demo else {}
        parts = []
        for key in PROPRIO_KEYS:
          if key not in obs:
            raise ValueError(f"{path}: /data/{info.demo}/obs has no proprio key {key!r} (the "
                             f"action model reads {list(PROPRIO_KEYS)}; has {sorted(obs)})")
          # EpisodeDataset checked the leading T of every obs array when it indexed the file.
          parts.append(np.asarray(obs[key], np.float32).reshape(info.num_steps, -1))
        out[i] = (np.concatenate(parts, axis=1), np.asarray(demo["actions"], np.float32))
  for i in ids:
    proprio.append(out[i][0])
    actions.append(out[i][1])
  return proprio, actions


def fit_normalizer(episodes: episodes_lib.EpisodeDataset,
                   ids: Sequence[int] | None = None) -> normalization.Normalizer:
  """Proprio / action statistics over every step of episodes ``ids`` (default all)."""
  proprio, actions = read_small_arrays(episodes, ids)
  return normalization.fit(proprio, actions)


def split_episodes(episodes: episodes_lib.EpisodeDataset, val_fraction: float = 0.1,
                   seed: int = 0) -> tuple[list[int], list[int]]:
  """Demo-level train / validation split, per file (task) so every task is in both.

  Each file's demos are permuted by ``(seed, file position)`` and the first
  ``round(val_fraction * n)`` (at least 1 when the file has >= 2 demos and val_fraction > 0)
  go to validation. The split depends only on the file list, demo counts and seed.

  Returns:
    ``(train_ids, val_ids)``, sorted episode indices.
  """
  if not 0.0 <= val_fraction < 1.0:
    raise ValueError(f"split_episodes: val_fraction must be in [0, 1), got {val_fraction}")
  by_file: dict[str, list[int]] = collections.defaultdict(list)
  for i, info in enumerate(episodes.infos):
    by_file[info.file].append(i)
  train, val = [], []
  for k, path in enumerate(episodes.files):
    members = by_file.get(path, [])
    n = len(members)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
      n_val = min(max(n_val, 1), n - 1)
    order = np.random.default_rng([seed, k]).permutation(n)
    val += [members[j] for j in order[:n_val]]
    train += [members[j] for j in order[n_val:]]
  return sorted(train), sorted(val)


def text_table(episodes: episodes_lib.EpisodeDataset, text, ids: Sequence[int],
               dim: int | None = None) -> dict[str, np.ndarray]:
  """Instruction -> [L, Dt] float32 for every instruction of episodes ``ids``.

  Args:
    episodes: the dataset.
    text: a dict instruction -> [L, Dt] embedding, or a text encoder (``encode(prompts)``).
    ids: the episodes whose instructions are needed.
    dim: the expected Dt (None: any, but one for all).

  Raises:
    KeyError: an instruction missing from the dict (named).
    ValueError: embeddings of different shapes or of the wrong width.
  """
  languages = sorted({episodes.infos[i].language for i in ids})
  if hasattr(text, "encode"):
    table = dict(zip(languages, np.asarray(text.encode(languages), np.float32)))
  else:
    missing = [l for l in languages if l not in text]
    if missing:
      raise KeyError(f"text embeddings lack instruction {missing[0]!r} ({len(missing)} missing; "
                     f"have {len(text)})")
    table = {l: np.asarray(text[l], np.float32) for l in languages}
  shapes = {v.shape for v in table.values()}
  if len(shapes) > 1 or any(len(s) != 2 or (dim is not None and s[1] != dim) for s in shapes):
    want = f"[L, {dim}]" if dim is not None else "one [L, Dt] shape"
    raise ValueError(f"text embeddings have shapes {sorted(shapes)}, expected {want}")
  return table


class OracleKeyframes:
  """The demo's own keyframes as the "imagined" video (the no-world-model upper bound).

  The K frames at ``keyframes.keyframe_indices(T, K)`` of ``cfg.imagined_camera`` (the rule the
  world model's training clips were cut with), resized to ``cfg.imagined_size``.
  """

  def __init__(self, episodes: episodes_lib.EpisodeDataset, cfg: ActConfig,
               cache_episodes: int = 64):
    """Args:
      episodes: the demos.
      cfg: K, size and camera.
      cache_episodes: keyframe stacks kept in memory (K Hi Wi 3 bytes each, 4.6 MB at the
        paper's 93 x 128^2): every sample of an episode shares one video.
    """
    self.episodes, self.cfg = episodes, cfg
    self.camera = camera_key(cfg.imagined_camera)
    check_cameras(episodes, [self.camera], range(len(episodes)))
    self._lru = EpisodeLRU(cache_episodes)

  def _read(self, episode: int) -> np.ndarray:
    info = self.episodes.infos[episode]
    steps = keyframes.keyframe_indices(info.num_steps, self.cfg.num_imagined)
    video = frames_lib.resize_area(self.episodes.frames(episode, self.camera, steps),
                                   (self.cfg.imagined_size,) * 2)
    video.setflags(write=False)  # shared by every sample of the episode through the LRU
    return video

  def imagined(self, episode: int) -> np.ndarray:
    """[K, Hi, Wi, 3] uint8."""
    return self._lru.get(int(episode), lambda: self._read(int(episode)))


class ActionDataset:
  """Every (episode, step) of the chosen demos as a contract sample (an ``ExampleSource``)."""

  def __init__(
    self,
    episodes: episodes_lib.EpisodeDataset,
    cfg: ActConfig,
    normalizer: normalization.Normalizer,
    imagined: ImaginedSource | None,
    text,
    *,
    episode_ids: Sequence[int] | None = None,
    cache_episodes: int = 0,
  ):
    """Reads the proprio and actions of the chosen demos and checks them against ``cfg``.

    Args:
      episodes: the demo files.
      cfg: the action model's config (cameras, sizes, history, chunk, imagination).
      normalizer: statistics (``fit_normalizer`` on the training split).
      imagined: the imagined-keyframe source; required when ``cfg.use_imagination``.
      text: instruction -> [L, Dt] embeddings, or a text encoder; Dt = ``cfg.text_dim``.
      episode_ids: the demos to use (e.g. one side of ``split_episodes``); default all.
      cache_episodes: keep this many whole decoded episodes (all cameras, resized) in an LRU;
        0 reads only each sample's S frames.

    Raises:
      ValueError: a missing camera or proprio key, or dimensions that disagree with ``cfg`` /
        ``normalizer`` (each names what it expected).
    """
    self.episodes, self.cfg, self.normalizer = episodes, cfg, normalizer
    self.ids = list(range(len(episodes)) if episode_ids is None else episode_ids)
    if not self.ids:
      raise ValueError("ActionDataset: no episodes selected")
    if cfg.use_imagination and imagined is None:
      raise ValueError("ActionDataset: cfg.use_imagination is True but no imagined source was "
                       "given (ImaginationCache or OracleKeyframes)")
    self.imagined = imagined if cfg.use_imagination else None
    self.cameras = [camera_key(c) for c in cfg.cameras]
    check_cameras(episodes, self.cameras, self.ids)
    self.proprio, self.actions = read_small_arrays(episodes, self.ids)
    for j, i in enumerate(self.ids):
      info = episodes.infos[i]
      for name, x, want in (("proprio " + "+".join(PROPRIO_KEYS), self.proprio[j],
                             cfg.proprio_dim), ("actions", self.actions[j], cfg.action_dim)):
        if x.shape[1] != want:
          raise ValueError(f"{info.file}: /data/{info.demo} {name} is [T, {x.shape[1]}], "
                           f"ActConfig expects [T, {want}]")
    for name, got, want in (("proprio", normalizer.proprio_dim, cfg.proprio_dim),
                            ("action", normalizer.action_dim, cfg.action_dim)):
      if got != want:
        raise ValueError(f"ActionDataset: the normalizer's {name} width is {got}, ActConfig "
                         f"expects {want}")
    self.text = text_table(episodes, text, self.ids, cfg.text_dim)
    lengths = np.array([episodes.infos[i].num_steps for i in self.ids], np.int64)
    self._starts = np.concatenate([[0], np.cumsum(lengths)])
    self._cache = EpisodeLRU(cache_episodes)

  def __len__(self) -> int:
    return int(self._starts[-1])

  def _locate(self, index: int) -> tuple[int, int]:
    """(position in ``ids``, step t) of sample ``index``."""
    if not 0 <= index < len(self):
      raise IndexError(f"ActionDataset: sample {index} out of range [0, {len(self)})")
    j = int(np.searchsorted(self._starts, index, side="right")) - 1
    return j, int(index - self._starts[j])

  def locate(self, index: int) -> tuple[int, int]:
    """(episode index in the dataset, step t) of sample ``index``."""
    j, t = self._locate(int(index))
    return self.ids[j], t

  def _frames(self, e: int, steps: np.ndarray) -> np.ndarray:
    """[S, N, H, W, 3] uint8 of every camera at ``steps``."""
    size = (self.cfg.image_size,) * 2
    if not self._cache.size:
      return np.stack([frames_lib.resize_area(self.episodes.frames(e, cam, steps), size)
                       for cam in self.cameras], axis=1)
    everything = np.arange(self.episodes.infos[e].num_steps)
    stacks = self._cache.get(e, lambda: [
      frames_lib.resize_area(self.episodes.frames(e, cam, everything), size)
      for cam in self.cameras])
    return np.stack([s[steps] for s in stacks], axis=1)

  def example(self, index: int) -> dict[str, np.ndarray]:
    """Sample ``index`` with the contract's keys (without the batch axis).

    Returns:
      ``images`` [S, N, H, W, 3] uint8, ``proprio`` [P] float32, ``text`` [L, Dt] float32,
      ``actions`` [C, A] float32, ``is_pad`` [C] bool and, with imagination, ``imagined``
      [K, Hi, Wi, 3] uint8.

    Raises:
      ValueError: the imagined source returned another shape or dtype.
    """
    j, t = self._locate(int(index))
    e = self.ids[j]
    cfg, info = self.cfg, self.episodes.infos[e]
    steps = history.history_indices(t, cfg.num_history)
    rows = np.arange(t, t + cfg.chunk_size)
    is_pad = rows >= info.num_steps
    chunk = self.actions[j][np.minimum(rows, info.num_steps - 1)]
    out = {
      "images": self._frames(e, steps),
      "proprio": np.asarray(self.normalizer.normalize_proprio(self.proprio[j][t]), np.float32),
      "text": self.text[info.language],
      "actions": np.asarray(self.normalizer.normalize_actions(chunk), np.float32),
      "is_pad": is_pad,
    }
    if self.imagined is not None:
      video = np.asarray(self.imagined.imagined(e))
      want = (cfg.num_imagined, cfg.imagined_size, cfg.imagined_size, 3)
      if video.shape != want or video.dtype != np.uint8:
        raise ValueError(f"imagined source {type(self.imagined).__name__} gave {video.shape} "
                         f"{video.dtype} for {info.file}:{info.demo}, expected {want} uint8")
      out["imagined"] = video
    return out
