"""The closed-loop policy under jit + lax.scan with fake model / world-model callables.

Frames encode (env, step) in their pixel values, so the frames the fake act_fn saw identify the
history steps the policy gathered; the fake imagine_fn encodes the frame it was given the same
way. Both record their inputs through ordered ``jax.debug.callback``s, which run only when the
traced code actually executes (so skipped ``lax.cond`` branches are not counted).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.act import config, ensembling
from d4m_jax.act.history import history_indices
from d4m_jax.act.normalization import Normalizer
from d4m_jax.act.policy import (
  D4mPolicy, ObsMap, make_policy_factory, quat_to_axis_angle, resize_frames,
)
from d4m_jax.text import HashTextEncoder

CFG = config.get_config("tiny")  # 32^2 frames, 8 history, 8 keyframes, chunk 8, text 16
B, STEPS = 3, 12
# Raw obs sizes differ from CFG.image_size (32): an integer (box) and a non-integer down-scale.
AGENT_SIZE, WRIST_SIZE = 64, 48
# Sums of float32 terms of size O(1): a few ulps.
TOL = 1e-5


def robosuite_quat2axisangle(quat):
  """robosuite.utils.transform_utils.quat2axisangle, transcribed (float64, one quaternion)."""
  quat = np.array(quat, np.float64)
  quat[3] = min(max(quat[3], -1.0), 1.0)
  den = np.sqrt(1.0 - quat[3] * quat[3])
  if math.isclose(den, 0.0):
    return np.zeros(3)
  return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def pixel(env, step, camera):
  """The value every pixel of a frame has: unique per (env, step, camera) for 16 steps."""
  return 16 * env + step + 128 * camera


def make_obs(steps=STEPS, batch=B, seed=0):
  """[steps] of obs dicts ([batch, ...] leaves) stacked on a leading axis, plus raw quats."""
  rng = np.random.default_rng(seed)
  env = np.arange(batch)[None, :, None, None, None]
  t = np.arange(steps)[:, None, None, None, None]
  quat = rng.normal(size=(steps, batch, 4))
  quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
  return {
    "agentview_image": np.broadcast_to(pixel(env, t, 0), (steps, batch, AGENT_SIZE, AGENT_SIZE, 3)
                                       ).astype(np.uint8),
    "wrist_image": np.broadcast_to(pixel(env, t, 1), (steps, batch, WRIST_SIZE, WRIST_SIZE, 3)
                                   ).astype(np.uint8),
    "eef_pos": rng.normal(size=(steps, batch, 3)).astype(np.float32),
    "eef_quat": quat.astype(np.float32),
    "gripper_qpos": rng.uniform(0, 0.04, size=(steps, batch, 2)).astype(np.float32),
  }


def normalizer(seed=1):
  rng = np.random.default_rng(seed)
  return Normalizer(rng.normal(size=8).astype(np.float32),
                    rng.uniform(0.5, 2, 8).astype(np.float32),
                    rng.normal(scale=0.2, size=7).astype(np.float32),
                    rng.uniform(0.3, 1.5, 7).astype(np.float32))


def fake_chunk(batch, xp):
  """A [B, C, A] chunk that depends on every input of its own row only (numpy or jnp)."""
  img = batch["images"].astype(xp.float32).mean(axis=(1, 2, 3, 4, 5)) / 255.0
  prop = batch["proprio"].sum(-1)
  imag = batch["imagined"].astype(xp.float32).mean(axis=(1, 2, 3, 4)) / 255.0
  txt = batch["text"].mean(axis=(1, 2))
  j = xp.arange(CFG.chunk_size, dtype=xp.float32)[None, :, None]
  a = xp.arange(CFG.action_dim, dtype=xp.float32)[None, None, :]
  base = (4 * img - 1.5 + 0.3 * prop + imag + 5 * txt)[:, None, None]
  return base + 0.1 * j - 0.2 * a


class Recorder:
  """Fake act_fn / imagine_fn that log what they were called with."""

  def __init__(self):
    self.act_inputs, self.imagine_inputs = [], []

  def act_fn(self, batch):
    jax.debug.callback(lambda b: self.act_inputs.append(jax.tree.map(np.asarray, b)), batch,
                       ordered=True)
    return fake_chunk(batch, jnp)

  def imagine_fn(self, frames, text, rng):
    del rng
    jax.debug.callback(lambda f, t: self.imagine_inputs.append((np.asarray(f), np.asarray(t))),
                       frames, text, ordered=True)
    # Keyframe k of env b = the given frame's value + k: shows which frame was imagined from.
    value = frames.astype(jnp.int32).mean(axis=(1, 2, 3)).astype(jnp.int32)
    k = jnp.arange(CFG.num_imagined)[None, :, None, None, None]
    return jnp.broadcast_to(value[:, None, None, None, None] + k,
                            (frames.shape[0], CFG.num_imagined, CFG.imagined_size,
                             CFG.imagined_size, 3)).astype(jnp.uint8)


def text_embedding(batch=None, seed=2):
  rng = np.random.default_rng(seed)
  shape = (4, CFG.text_dim) if batch is None else (batch, 4, CFG.text_dim)
  return rng.normal(scale=0.1, size=shape).astype(np.float32)


def rollout(policy, obs, seed=0):
  """Runs init + STEPS policy calls under one jit with lax.scan; returns [T, B, A] actions."""

  def run(obs, key):
    first = jax.tree.map(lambda x: x[0], obs)
    k_init, k_steps = jax.random.split(key)
    carry = policy.init(first, k_init)

    def body(carry, xs):
      o, k = xs
      carry, action = policy(carry, o, k)
      return carry, action

    keys = jax.random.split(k_steps, jax.tree.leaves(obs)[0].shape[0])
    return jax.lax.scan(body, carry, (obs, keys))[1]

  actions = jax.jit(run)(jax.tree.map(jnp.asarray, obs), jax.random.key(seed))
  jax.effects_barrier()
  return np.asarray(actions)


def expected_images(t, batch=B):
  steps = history_indices(t, CFG.num_history)  # [S]
  env = np.arange(batch)[:, None]
  return np.stack([pixel(env, steps[None], c) for c in range(2)], axis=2)  # [B, S, N]


def test_quat_to_axis_angle_matches_robosuite():
  rng = np.random.default_rng(0)
  q = rng.normal(size=(200, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  axis = np.array([0.6, 0.0, 0.8])
  special = [[0, 0, 0, 1], [0, 0, 0, -1]]  # identity, and -identity (robosuite: zeros)
  for angle in (1e-5, 1e-3, 1.0, 2 * math.pi - 1e-3):  # near w = 1 ... near w = -1
    special.append([*(axis * math.sin(angle / 2)), math.cos(angle / 2)])
  q = np.concatenate([q, np.array(special)])
  got = np.asarray(quat_to_axis_angle(jnp.asarray(q, jnp.float32)))
  want = np.stack([robosuite_quat2axisangle(x) for x in q])
  # float32 inputs of angles up to 2 pi: ~1e-6 absolute.
  np.testing.assert_allclose(got, want, atol=5e-6, rtol=1e-5)
  np.testing.assert_array_equal(got[-6:-4], 0.0)


def test_resize_frames_box_average_and_identity():
  rng = np.random.default_rng(0)
  x = rng.integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
  got = np.asarray(resize_frames(jnp.asarray(x), 32))
  want = np.round(x.astype(np.float64).reshape(2, 32, 2, 32, 2, 3).mean(axis=(2, 4)))
  np.testing.assert_array_equal(got, want.astype(np.uint8))
  np.testing.assert_array_equal(np.asarray(resize_frames(jnp.asarray(x), 64)), x)


def test_policy_sees_history_imagines_once_and_ensembles():
  rec, norm, text = Recorder(), normalizer(), text_embedding()
  policy = D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text, max_steps=STEPS)
  obs = make_obs()
  actions = rollout(policy, obs)

  assert len(rec.imagine_inputs) == 1
  first, imagine_text = rec.imagine_inputs[0]
  np.testing.assert_array_equal(first, obs["agentview_image"][0])  # raw size, step 0
  np.testing.assert_array_equal(imagine_text, np.broadcast_to(text, (B, *text.shape)))
  assert len(rec.act_inputs) == STEPS
  for t, batch in enumerate(rec.act_inputs):
    assert batch["images"].shape == (B, CFG.num_frames, 2, 32, 32, 3)
    # Constant frames survive both resizes exactly; compare the per-frame value.
    np.testing.assert_array_equal(batch["images"], np.broadcast_to(
      expected_images(t)[..., None, None, None], batch["images"].shape))
    k = np.arange(CFG.num_imagined)
    np.testing.assert_array_equal(batch["imagined"][:, :, 0, 0, 0],
                                  pixel(np.arange(B), 0, 0)[:, None] + k)
    raw = np.concatenate([obs["eef_pos"][t],
                          np.stack([robosuite_quat2axisangle(x) for x in obs["eef_quat"][t]]),
                          obs["gripper_qpos"][t]], axis=-1)
    np.testing.assert_allclose(batch["proprio"], norm.normalize_proprio(raw), atol=TOL, rtol=TOL)

  # The executed actions: ACT ensembling of the un-normalised chunks, clipped.
  chunks = np.stack([norm.unnormalize_actions(fake_chunk(b, np)) for b in rec.act_inputs])
  state, want = ensembling.init(B, CFG.chunk_size, CFG.action_dim), []
  for c in chunks:
    state, a = ensembling.update(state, jnp.asarray(c))
    want.append(np.asarray(a))
  want = np.stack(want)
  np.testing.assert_allclose(actions, np.clip(want, -1, 1), atol=TOL, rtol=TOL)
  assert np.all(np.abs(actions) <= 1.0)
  assert np.any(np.abs(want) > 1.0), "the fake chunks should exercise the clip"


def test_reimagine_every_k_steps_from_current_frame():
  rec = Recorder()
  policy = D4mPolicy(CFG, normalizer(), rec.act_fn, rec.imagine_fn, text_embedding(),
                     max_steps=STEPS, reimagine_every=5)
  obs = make_obs()
  rollout(policy, obs)
  # At reset, then at steps 5 and 10 of 12.
  assert len(rec.imagine_inputs) == 3
  for (frames, _), step in zip(rec.imagine_inputs, (0, 5, 10)):
    np.testing.assert_array_equal(frames, obs["agentview_image"][step])
  for t, batch in enumerate(rec.act_inputs):
    source = 5 * (t // 5)
    np.testing.assert_array_equal(batch["imagined"][:, 0, 0, 0, 0], pixel(np.arange(B), source, 0))


def test_envs_are_independent():
  per_env_text = text_embedding(batch=B)
  obs = make_obs()
  together = rollout(D4mPolicy(CFG, normalizer(), Recorder().act_fn, Recorder().imagine_fn,
                               per_env_text, max_steps=STEPS), obs)
  assert not np.allclose(together[:, 0], together[:, 1], atol=1e-3)  # envs really differ
  for b in range(B):
    alone_obs = jax.tree.map(lambda x: x[:, b:b + 1], obs)
    alone = rollout(D4mPolicy(CFG, normalizer(), Recorder().act_fn, Recorder().imagine_fn,
                              per_env_text[b], max_steps=STEPS), alone_obs)
    # Env b alone (its own obs and text) must act exactly as it does next to the others.
    np.testing.assert_allclose(alone[:, 0], together[:, b], atol=TOL, rtol=TOL)


def test_open_loop_queries_every_n_action_steps():
  rec = Recorder()
  policy = D4mPolicy(CFG, normalizer(), rec.act_fn, rec.imagine_fn, text_embedding(),
                     max_steps=STEPS, ensemble=False, n_action_steps=4)
  actions = rollout(policy, make_obs())
  assert len(rec.act_inputs) == 3  # steps 0, 4, 8: the model is skipped in between
  norm = normalizer()
  for t in range(STEPS):
    chunk = norm.unnormalize_actions(fake_chunk(rec.act_inputs[t // 4], np))
    np.testing.assert_allclose(actions[t], np.clip(chunk[:, t % 4], -1, 1), atol=TOL, rtol=TOL)


def test_without_imagination():
  rec = Recorder()
  cfg = dataclasses.replace(CFG, use_imagination=False)
  keys = []

  def act_fn(batch):
    keys.append(sorted(batch))  # at trace time
    return rec.act_fn({**batch, "imagined": jnp.zeros((B, 1, 1, 1, 3), jnp.uint8)})

  policy = D4mPolicy(cfg, normalizer(), act_fn, None, text_embedding(), max_steps=STEPS)
  actions = rollout(policy, make_obs())
  assert keys[0] == ["images", "proprio", "text"]
  assert not rec.imagine_inputs and len(rec.act_inputs) == STEPS
  assert np.all(np.abs(actions) <= 1.0)


def test_flip_vertical_restores_upright_frames():
  rows = np.broadcast_to(np.arange(32, dtype=np.uint8)[None, :, None, None], (1, 32, 32, 3))
  obs = {"agentview_image": jnp.asarray(rows[:, ::-1])}
  got = ObsMap(flip_vertical=True).frame(obs, "agentview")
  np.testing.assert_array_equal(np.asarray(got), rows)


def test_bad_inputs_raise_clear_errors():
  rec, norm = Recorder(), normalizer()
  first = jax.tree.map(lambda x: jnp.asarray(x[0]), make_obs())
  with pytest.raises(ValueError, match="imagine_fn is None"):
    D4mPolicy(CFG, norm, rec.act_fn, None, text_embedding(), max_steps=4)
  with pytest.raises(ValueError, match=r"text_embedding must be \[L, 16\]"):
    D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, np.zeros((4, 9)), max_steps=4)
  with pytest.raises(ValueError, match="n_action_steps must be 1 or None"):
    D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text_embedding(), max_steps=4,
              n_action_steps=4)
  with pytest.raises(ValueError, match=r"n_action_steps must be in \[1, chunk_size=8\]"):
    D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text_embedding(), max_steps=4,
              ensemble=False, n_action_steps=9)
  with pytest.raises(KeyError, match="obs_map.cameras lacks"):
    D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text_embedding(), max_steps=4,
              obs_map=ObsMap(cameras={"agentview": "agentview_image"}))
  policy = D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text_embedding(), max_steps=4,
                     obs_map=ObsMap(gripper="fingers"))
  carry = policy.init(first, jax.random.key(0))
  with pytest.raises(KeyError, match="'fingers'"):
    policy(carry, first, jax.random.key(1))
  wrong = D4mPolicy(CFG, norm, rec.act_fn, lambda f, t, k: jnp.zeros((B, 2, 32, 32, 3), jnp.uint8),
                    text_embedding(), max_steps=4)
  with pytest.raises(ValueError, match="imagine_fn returned"):
    wrong.init(first, jax.random.key(0))
  three = D4mPolicy(CFG, norm, rec.act_fn, rec.imagine_fn, text_embedding(batch=2), max_steps=4)
  with pytest.raises(ValueError, match="2 rows for a batch of 3"):
    three.init(first, jax.random.key(0))


def test_factory_encodes_the_instruction():
  encoder = HashTextEncoder(length=6, dim=CFG.text_dim)
  rec = Recorder()
  factory = make_policy_factory(CFG, normalizer(), rec.act_fn, rec.imagine_fn, text_encoder=encoder,
                                instruction_fn=lambda env: env["language"], max_steps=STEPS,
                                reimagine_every=3)
  policy = factory({"language": "put the bowl on the plate"})
  np.testing.assert_array_equal(policy.text, encoder.encode(["put the bowl on the plate"])[0])
  assert policy.reimagine_every == 3 and factory.task_agnostic is False
  with pytest.raises(ValueError, match="instruction_fn returned"):
    factory({"language": ""})


def test_reset_where_restarts_one_env():
  rec, restart = Recorder(), 6
  policy = D4mPolicy(CFG, normalizer(), rec.act_fn, rec.imagine_fn, text_embedding(),
                     max_steps=STEPS)
  obs = jax.tree.map(jnp.asarray, make_obs())
  mask = jnp.array([False, True, False])

  def run(obs, key):
    carry = policy.init(jax.tree.map(lambda x: x[0], obs), key)
    step = lambda c, o: policy(c, o, key)  # noqa: E731
    carry, _ = jax.lax.scan(step, carry, jax.tree.map(lambda x: x[:restart], obs))
    carry = policy.reset_where(carry, mask, jax.tree.map(lambda x: x[restart], obs), key)
    return jax.lax.scan(step, carry, jax.tree.map(lambda x: x[restart:], obs))[1]

  after = np.asarray(jax.jit(run)(obs, jax.random.key(0)))
  jax.effects_barrier()
  assert len(rec.imagine_inputs) == 2
  np.testing.assert_array_equal(rec.imagine_inputs[1][0][1],
                                np.asarray(obs["agentview_image"][restart, 1]))
  # Env 1's ensembler forgot its old chunks: its actions are a fresh ensemble of the new ones.
  norm, state, want = normalizer(), ensembling.init(1, CFG.chunk_size, CFG.action_dim), []
  for batch in rec.act_inputs[restart:]:
    chunk = norm.unnormalize_actions(fake_chunk(batch, np))[1:2]
    state, a = ensembling.update(state, jnp.asarray(chunk))
    want.append(np.asarray(a)[0])
  np.testing.assert_allclose(after[:, 1], np.clip(want, -1, 1), atol=TOL, rtol=TOL)
  for t, batch in enumerate(rec.act_inputs):
    seen = batch["images"][:, :, :, 0, 0, 0]  # [B, S, N] frame values
    want = expected_images(t)
    if t >= restart:  # env 1's episode restarted at step 6: its history counts from there
      want[1] = expected_images(t - restart)[1] + restart
    np.testing.assert_array_equal(seen, want)
    imagined_from = np.array([0, restart if t >= restart else 0, 0])
    np.testing.assert_array_equal(batch["imagined"][:, 0, 0, 0, 0],
                                  pixel(np.arange(B), imagined_from, 0))
