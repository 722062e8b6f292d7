"""The closed-loop Say-Dream-Act policy, batched over environments.

At episode start the distilled world model imagines the whole task from the first observation of
the ``imagined_camera`` and the instruction; the action model then runs at every step on the real
observations (the current frame plus ``num_history`` frames sampled uniformly from the episode so
far, ``history.history_indices_jnp``), the imagined keyframes, the normalised proprio and the
instruction; its chunks are un-normalised and temporally ensembled (or executed open loop).
Optionally the world model re-imagines from the current frame every ``reimagine_every`` steps.

``D4mPolicy`` implements the rollout policy protocol of ``mjx_envs.rollout`` structurally
(``init(obs, key) -> carry``, ``__call__(carry, obs, key) -> (carry, action [B, A] in [-1, 1])``,
both traced inside ``jit`` / ``lax.while_loop``) without importing it: d4m_jax never imports
mjx_envs. ``ObsMap`` says which observation keys hold what, so another env can plug in.

Memory of the frame history. "Uniform over the whole history" needs every past frame (at step t
the samples floor(i t / n) move with t, so any frame may be needed later), so the carry holds
all of them at the model's resolution: B * (max_steps + 1) * N * image_size^2 * 3 bytes of uint8,
e.g. 50 envs x 521 steps x 2 cameras x 128^2 = 2.6 GB, 128 x 301 x 2 x 128^2 = 3.8 GB. No stride
option is offered: keeping every s-th frame would make the samples inexact.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from d4m_jax.act import ensembling
from d4m_jax.act.config import ActConfig
from d4m_jax.act.history import history_indices_jnp
from d4m_jax.act.normalization import Normalizer

ActFn = Callable[[dict[str, jax.Array]], jax.Array]
ImagineFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

DEFAULT_CAMERAS = {"agentview": "agentview_image", "eye_in_hand": "wrist_image"}

# Below this norm of the vector part the rotation is treated as none (robosuite returns zeros
# when sqrt(1 - w^2) is 0; the project's NumPy writer, which produced the training proprio, uses
# this threshold).
_ZERO_ROTATION = 1e-8


def quat_to_axis_angle(quat_xyzw: jax.Array) -> jax.Array:
  """robosuite's ``quat2axisangle`` in jnp: [..., 4] (x, y, z, w) -> [..., 3] axis * angle.

  robosuite computes xyz * 2 acos(w) / sqrt(1 - w^2); for a unit quaternion this equals
  xyz * 2 atan2(|xyz|, w) / |xyz|, which is used here because acos and 1 - w^2 lose most of their
  digits near w = +-1 in float32. Like robosuite it does not canonicalise the sign: w near -1
  gives an angle near 2 pi. An (almost) zero vector part gives zeros (w = +-1, no rotation).
  """
  q = jnp.asarray(quat_xyzw, jnp.float32)
  v, w = q[..., :3], q[..., 3]
  s = jnp.linalg.norm(v, axis=-1)
  rotated = s > _ZERO_ROTATION
  scale = 2.0 * jnp.arctan2(s, w) / jnp.where(rotated, s, 1.0)
  return jnp.where(rotated[..., None], v * scale[..., None], 0.0)


@dataclasses.dataclass(frozen=True)
class ObsMap:
  """Where the model's inputs live in an env's observation dict (values [B, ...]).

  Attributes:
    cameras: dataset camera name (``ActConfig.cameras``) -> obs key of its [B, H, W, 3] uint8
      frame.
    eef_pos: obs key of the [B, 3] grip-site position.
    eef_quat: obs key of the [B, 4] orientation quaternion, xyzw (robosuite order).
    gripper: obs key of the [B, 2] finger joint positions.
    flip_vertical: the env's frames are bottom row first (``libero_image_convention``); training
      data are upright, so they are flipped back.
  """

  cameras: Mapping[str, str] = dataclasses.field(default_factory=lambda: dict(DEFAULT_CAMERAS))
  eef_pos: str = "eef_pos"
  eef_quat: str = "eef_quat"
  gripper: str = "gripper_qpos"
  flip_vertical: bool = False

  def _get(self, obs: Mapping[str, jax.Array], key: str, what: str) -> jax.Array:
    if key not in obs:
      raise KeyError(f"ObsMap: the observation has no {key!r} ({what}); keys: {sorted(obs)}")
    return obs[key]

  def frame(self, obs: Mapping[str, jax.Array], camera: str) -> jax.Array:
    """[B, H, W, 3] uint8 upright frame of the dataset camera ``camera``."""
    if camera not in self.cameras:
      raise KeyError(f"ObsMap: camera {camera!r} has no obs key; mapped: {dict(self.cameras)}")
    image = self._get(obs, self.cameras[camera], f"camera {camera}")
    if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != jnp.uint8:
      raise ValueError(f"ObsMap: obs[{self.cameras[camera]!r}] must be [B, H, W, 3] uint8, got "
                       f"{image.shape} {image.dtype}")
    return image[:, ::-1] if self.flip_vertical else image

  def proprio(self, obs: Mapping[str, jax.Array]) -> jax.Array:
    """[B, 8] raw proprio ``[ee_pos, axis-angle(eef_quat), gripper]`` (config.PROPRIO_KEYS)."""
    parts = []
    for key, width, what in ((self.eef_pos, 3, "ee_pos"), (self.eef_quat, 4, "eef quaternion"),
                             (self.gripper, 2, "gripper_states")):
      x = jnp.asarray(self._get(obs, key, what), jnp.float32)
      if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"ObsMap: obs[{key!r}] ({what}) must be [B, {width}], got {x.shape}")
      parts.append(quat_to_axis_angle(x) if width == 4 else x)
    return jnp.concatenate(parts, axis=-1)


def resize_frames(frames: jax.Array, size: int) -> jax.Array:
  """[..., H, W, 3] uint8 -> [..., size, size, 3] uint8.

  An integer down-scale is a box average, what ``cv2.INTER_AREA`` (the training pipeline's
  resize) computes for integer factors; other sizes use antialiased linear interpolation.
  """
  h, w = frames.shape[-3:-1]
  if (h, w) == (size, size):
    return frames
  x = frames.astype(jnp.float32)
  if h % size == 0 and w % size == 0:
    fh, fw = h // size, w // size
    x = x.reshape(*x.shape[:-3], size, fh, size, fw, 3).mean(axis=(-4, -2))
  else:
    x = jax.image.resize(x, (*x.shape[:-3], size, size, 3), "linear", antialias=True)
  return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


@struct.dataclass
class PolicyCarry:
  """What ``D4mPolicy`` keeps between steps.

  Attributes:
    frames: [B, max_steps + 1, N, H, W, 3] uint8, the real frames of steps 0 .. t - 1.
    imagined: [B, K, Hi, Wi, 3] uint8 keyframes, or None without imagination.
    actions: the ensembler (``ensembling.EnsembleState`` / ``OpenLoopState``).
    t: [B] int32 step of each env.
  """

  frames: jax.Array
  imagined: jax.Array | None
  actions: Any
  t: jax.Array


class D4mPolicy:
  """Imagine at reset, act on real observations (mjx_envs' Policy protocol, structurally).

  Args:
    cfg: the action model's config (cameras, sizes, history, chunk, imagination on/off).
    normalizer: the statistics the model was trained with.
    act_fn: ``batch -> [B, C, A]`` normalised chunk; batch is the contract of ``d4m_jax.act``
      without ``actions`` / ``is_pad`` (e.g. ``lambda b: model.apply(graphdef, params,
      b).actions``).
    imagine_fn: ``(first_frames [B, H, W, 3] uint8, text [B, L, Dt'] f32, rng) ->
      [B, K, Hi, Wi, 3] uint8``; None only when ``cfg.use_imagination`` is False.
    text_embedding: [L, Dt] (one instruction for every env) or [B, L, Dt] float32.
    obs_map: where the inputs live in the observation.
    max_steps: policy steps per episode; sizes the frame history (see the module docstring).
    reimagine_every: K > 0 re-imagines from the current frame at steps K, 2K, ...; 0 never.
    ensemble: temporal ensembling with ``cfg.temporal_ensemble_coeff`` (ACT ``temporal_agg``);
      False executes ``n_action_steps`` of each chunk open loop.
    n_action_steps: actions per query when ``ensemble`` is False (default: the whole chunk).
    imagine_text_embedding: the world model's instruction embedding if it differs from the
      action model's (e.g. 1024-d T5 rows vs a smaller ``text_dim``); default ``text_embedding``.

  Steps past ``max_steps`` keep writing the last history slot (no error can be raised inside a
  traced loop), so size ``max_steps`` to the rollout's.
  """

  def __init__(self, cfg: ActConfig, normalizer: Normalizer, act_fn: ActFn,
               imagine_fn: ImagineFn | None, text_embedding, *, obs_map: ObsMap | None = None,
               max_steps: int, reimagine_every: int = 0, ensemble: bool = True,
               n_action_steps: int | None = None, imagine_text_embedding=None):
    if normalizer.proprio_dim != cfg.proprio_dim or normalizer.action_dim != cfg.action_dim:
      raise ValueError(f"D4mPolicy: normalizer is for proprio {normalizer.proprio_dim} / action "
                       f"{normalizer.action_dim}, the config for {cfg.proprio_dim} / "
                       f"{cfg.action_dim}")
    if cfg.proprio_dim != 8:
      raise ValueError(f"D4mPolicy: ObsMap builds the 8-d LIBERO proprio, cfg.proprio_dim is "
                       f"{cfg.proprio_dim}")
    if cfg.use_imagination and imagine_fn is None:
      raise ValueError("D4mPolicy: cfg.use_imagination is True but imagine_fn is None")
    if max_steps < 1:
      raise ValueError(f"D4mPolicy: max_steps must be >= 1, got {max_steps}")
    if reimagine_every < 0:
      raise ValueError(f"D4mPolicy: reimagine_every must be >= 0, got {reimagine_every}")
    if ensemble and cfg.temporal_ensemble_coeff is None:
      raise ValueError("D4mPolicy: ensemble=True needs cfg.temporal_ensemble_coeff (ACT 0.01), "
                       "got None")
    self.cfg, self.normalizer, self.act_fn, self.imagine_fn = cfg, normalizer, act_fn, imagine_fn
    self.obs_map = obs_map if obs_map is not None else ObsMap()
    missing = [c for c in cfg.cameras if c not in self.obs_map.cameras]
    if cfg.use_imagination and cfg.imagined_camera not in self.obs_map.cameras:
      missing.append(cfg.imagined_camera)
    if missing:
      raise KeyError(f"D4mPolicy: obs_map.cameras lacks {missing} "
                     f"(has {dict(self.obs_map.cameras)})")
    self.text = self._check_text(text_embedding, cfg.text_dim, "text_embedding")
    self.imagine_text = (self.text if imagine_text_embedding is None else
                         self._check_text(imagine_text_embedding, None, "imagine_text_embedding"))
    if ensemble and n_action_steps not in (None, 1):
      raise ValueError(f"D4mPolicy: temporal ensembling queries every step; n_action_steps must "
                       f"be 1 or None with ensemble=True, got {n_action_steps}")
    if n_action_steps is not None and not 1 <= n_action_steps <= cfg.chunk_size:
      raise ValueError(f"D4mPolicy: n_action_steps must be in [1, chunk_size={cfg.chunk_size}], "
                       f"got {n_action_steps}")
    self.max_steps, self.reimagine_every, self.ensemble = max_steps, reimagine_every, ensemble
    self.n_action_steps = cfg.chunk_size if n_action_steps is None else n_action_steps

  @staticmethod
  def _check_text(text, dim: int | None, name: str) -> np.ndarray:
    text = np.asarray(text, np.float32)
    if text.ndim not in (2, 3) or (dim is not None and text.shape[-1] != dim):
      raise ValueError(f"D4mPolicy: {name} must be [L, {dim or 'Dt'}] or [B, L, "
                       f"{dim or 'Dt'}], got {text.shape}")
    return text

  @staticmethod
  def _batched_text(text: np.ndarray, batch: int, name: str) -> jax.Array:
    if text.ndim == 3 and text.shape[0] != batch:
      raise ValueError(f"D4mPolicy: {name} has {text.shape[0]} rows for a batch of {batch} envs")
    return jnp.broadcast_to(jnp.asarray(text), (batch, *text.shape[-2:]))

  def _imagine(self, obs, key: jax.Array, batch: int) -> jax.Array:
    frame = self.obs_map.frame(obs, self.cfg.imagined_camera)
    video = self.imagine_fn(frame, self._batched_text(self.imagine_text, batch,
                                                      "imagine_text_embedding"), key)
    c = self.cfg
    expected = (batch, c.num_imagined, c.imagined_size, c.imagined_size, 3)
    if video.shape != expected or video.dtype != jnp.uint8:
      raise ValueError(f"D4mPolicy: imagine_fn returned {video.shape} {video.dtype}, expected "
                       f"{expected} uint8 (cfg num_imagined / imagined_size)")
    return video

  def _reimagine_where(self, imagined: jax.Array, mask: jax.Array, obs, key) -> jax.Array:
    """``imagined`` with the rows where ``mask`` [B] is True imagined anew from ``obs``; the
    world model runs (for the whole batch) only if some row is due."""
    return jax.lax.cond(
      jnp.any(mask),
      lambda: jnp.where(mask[:, None, None, None, None],
                        self._imagine(obs, key, mask.shape[0]), imagined),
      lambda: imagined)

  def init(self, obs: Mapping[str, jax.Array], key: jax.Array) -> PolicyCarry:
    """A fresh carry for B episodes whose first observation is ``obs``.

    Imagines the task from ``obs`` (unless ``cfg.use_imagination`` is False); the frame is
    recorded by the first ``__call__``, which sees the same observation.
    """
    c = self.cfg
    batch = self.obs_map.frame(obs, c.cameras[0]).shape[0]
    imagined = self._imagine(obs, key, batch) if c.use_imagination else None
    frames = jnp.zeros((batch, self.max_steps + 1, len(c.cameras), c.image_size, c.image_size, 3),
                       jnp.uint8)
    if self.ensemble:
      actions = ensembling.init(batch, c.chunk_size, c.action_dim,
                                coeff=c.temporal_ensemble_coeff)
    else:
      actions = ensembling.init_open_loop(batch, c.chunk_size, c.action_dim, self.n_action_steps)
    return PolicyCarry(frames=frames, imagined=imagined, actions=actions,
                       t=jnp.zeros((batch,), jnp.int32))

  def reset_where(self, carry: PolicyCarry, mask: jax.Array, obs: Mapping[str, jax.Array],
                  key: jax.Array) -> PolicyCarry:
    """Restarts the episodes where ``mask`` [B] is True, with ``obs`` as their first observation.

    Their step goes back to 0, their pending actions are dropped and they are re-imagined from
    ``obs`` (one ``imagine_fn`` call for the batch, skipped when no env restarts). Old frames
    need no clearing: the history at step t only reads slots 0 .. t, rewritten since the restart.
    """
    mask = jnp.asarray(mask, bool)
    if mask.shape != carry.t.shape:
      raise ValueError(f"D4mPolicy.reset_where: mask has shape {mask.shape}, expected "
                       f"{carry.t.shape}")
    imagined = carry.imagined
    if self.cfg.use_imagination:
      imagined = self._reimagine_where(imagined, mask, obs, key)
    return carry.replace(imagined=imagined, actions=ensembling.reset_where(carry.actions, mask),
                         t=jnp.where(mask, 0, carry.t))

  def model_inputs(self, carry: PolicyCarry, obs: Mapping[str, jax.Array],
                   key: jax.Array) -> tuple[PolicyCarry, dict[str, jax.Array]]:
    """Records this step's frames (and re-imagines if due); returns the model's batch.

    Returns:
      (carry with the frames and imagination of step t, the contract batch: ``images``
      [B, S, N, H, W, 3] uint8, ``proprio`` [B, P] normalised, ``text`` [B, L, Dt] and, with
      imagination, ``imagined`` [B, K, Hi, Wi, 3] uint8).
    """
    c = self.cfg
    current = jnp.stack([resize_frames(self.obs_map.frame(obs, cam), c.image_size)
                         for cam in c.cameras], axis=1)  # [B, N, H, W, 3]
    batch = current.shape[0]
    if carry.frames.shape[0] != batch:
      raise ValueError(f"D4mPolicy: carry is for {carry.frames.shape[0]} envs, obs for {batch}")
    rows = jnp.arange(batch)
    t = jnp.minimum(carry.t, self.max_steps)
    frames = carry.frames.at[rows, t].set(current)
    steps = history_indices_jnp(t, c.num_history)  # [B, S]
    batch_in = {"images": frames[rows[:, None], steps],
                "proprio": self.normalizer.normalize_proprio(self.obs_map.proprio(obs)),
                "text": self._batched_text(self.text, batch, "text_embedding")}
    imagined = carry.imagined
    if c.use_imagination:
      if self.reimagine_every:
        due = (carry.t > 0) & (carry.t % self.reimagine_every == 0)
        imagined = self._reimagine_where(imagined, due, obs, key)
      batch_in["imagined"] = imagined
    return carry.replace(frames=frames, imagined=imagined), batch_in

  def __call__(self, carry: PolicyCarry, obs: Mapping[str, jax.Array],
               key: jax.Array) -> tuple[PolicyCarry, jax.Array]:
    """One closed-loop step: ``(carry, obs, key) -> (carry, [B, A] float32 action in [-1, 1])``."""
    c = self.cfg
    carry, batch_in = self.model_inputs(carry, obs, key)
    shape = (carry.t.shape[0], c.chunk_size, c.action_dim)

    def query():
      chunk = self.act_fn(batch_in)
      if chunk.shape != shape:
        raise ValueError(f"D4mPolicy: act_fn returned {chunk.shape}, expected {shape} [B, C, A]")
      return self.normalizer.unnormalize_actions(jnp.asarray(chunk, jnp.float32))

    if self.ensemble:
      chunk = query()
    else:  # skip the model on steps where every env still has actions left
      state = carry.actions
      chunk = jax.lax.cond(jnp.any(ensembling.needs_query(state)), query, lambda: state.chunk)
    actions, action = ensembling.update(carry.actions, chunk)
    return carry.replace(actions=actions, t=carry.t + 1), jnp.clip(action, -1.0, 1.0)


def make_policy_factory(cfg: ActConfig, normalizer: Normalizer, act_fn: ActFn,
                        imagine_fn: ImagineFn | None, *, text_encoder,
                        instruction_fn: Callable[[Any], str], max_steps: int,
                        obs_map: ObsMap | None = None, imagine_text_encoder=None,
                        **policy_kwargs) -> Callable[[Any], D4mPolicy]:
  """``factory(env_like) -> D4mPolicy`` for ``experiments.evaluate``.

  Args:
    cfg, normalizer, act_fn, imagine_fn, obs_map, max_steps: as ``D4mPolicy``.
    text_encoder: a ``d4m_jax.text.TextEncoder`` (``encode([prompt]) -> [1, L, Dt]``) for the
      action model's instruction embedding.
    instruction_fn: ``env_like -> str``, the task instruction (e.g. the env's BDDL language).
    imagine_text_encoder: the world model's encoder if it differs from ``text_encoder``.
    **policy_kwargs: ``reimagine_every``, ``ensemble``, ``n_action_steps``.

  The factory is not task-agnostic: the instruction is baked into each policy, so every task
  gets its own compiled rollout.
  """

  def factory(env_like) -> D4mPolicy:
    instruction = instruction_fn(env_like)
    if not isinstance(instruction, str) or not instruction:
      raise ValueError(f"make_policy_factory: instruction_fn returned {instruction!r}, expected "
                       "a non-empty instruction string")
    text = np.asarray(text_encoder.encode([instruction]))[0]
    imagine_text = (None if imagine_text_encoder is None
                    else np.asarray(imagine_text_encoder.encode([instruction]))[0])
    return D4mPolicy(cfg, normalizer, act_fn, imagine_fn, text, obs_map=obs_map,
                     max_steps=max_steps, imagine_text_embedding=imagine_text, **policy_kwargs)

  factory.task_agnostic = False
  return factory
