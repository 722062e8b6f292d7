"""Temporal ensembling against a direct NumPy transcription of ACT's formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.act import ensembling

# float32 weighted means of O(1) values over <= C terms: a few ulps of relative error.
TOL = 1e-5


def act_reference(chunks: np.ndarray, coeff: float) -> np.ndarray:
  """ACT's ``temporal_agg`` (imitate_episodes.py), batched: [T, B, C, A] chunks -> [T, B, A].

  At step t every chunk predicted at s in [t - C + 1, t] contributes its entry t - s, oldest
  first with weight exp(-k i), normalised.
  """
  steps, batch, chunk, dim = chunks.shape
  out = np.zeros((steps, batch, dim))
  for t in range(steps):
    preds = [chunks[s, :, t - s] for s in range(max(0, t - chunk + 1), t + 1)]  # oldest first
    w = np.exp(-coeff * np.arange(len(preds)))
    w = w / w.sum()
    out[t] = np.einsum("i,iba->ba", w, np.stack(preds).astype(np.float64))
  return out


def run_jitted(state, chunks):
  def body(state, pred):
    return ensembling.update(state, pred)

  return jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, jnp.asarray(chunks))


@pytest.mark.parametrize("coeff", [0.01, 0.5, 0.0, -0.2])
def test_matches_act_formula(coeff):
  rng = np.random.default_rng(0)
  steps, batch, chunk, dim = 23, 3, 6, 7  # T > C, so the window fills and slides
  chunks = rng.normal(size=(steps, batch, chunk, dim)).astype(np.float32)
  _, actions = run_jitted(ensembling.init(batch, chunk, dim, coeff=coeff), chunks)
  np.testing.assert_allclose(np.asarray(actions), act_reference(chunks, coeff), rtol=TOL, atol=TOL)


def test_act_coefficient_weights_oldest_most():
  # Two predictions for step 1: the one from step 0 (oldest) must weigh exp(0.5) more.
  state = ensembling.init(1, 2, 1, coeff=0.5)
  state, _ = ensembling.update(state, jnp.array([[[0.0], [1.0]]]))
  _, action = ensembling.update(state, jnp.array([[[0.0], [0.0]]]))
  w_old, w_new = 1.0, np.exp(-0.5)
  np.testing.assert_allclose(float(action[0, 0]), w_old / (w_old + w_new), rtol=TOL)


def test_chunk_one_is_identity():
  rng = np.random.default_rng(1)
  chunks = rng.normal(size=(9, 4, 1, 3)).astype(np.float32)
  _, actions = run_jitted(ensembling.init(4, 1, 3), chunks)
  np.testing.assert_array_equal(np.asarray(actions), chunks[:, :, 0])


def test_reset_where_restarts_only_masked_envs():
  rng = np.random.default_rng(2)
  batch, chunk, dim, first, second = 3, 5, 2, 7, 8
  chunks = rng.normal(size=(first + second, batch, chunk, dim)).astype(np.float32)
  state, a1 = run_jitted(ensembling.init(batch, chunk, dim), chunks[:first])
  state = ensembling.reset_where(state, jnp.array([False, True, False]))
  _, a2 = run_jitted(state, chunks[first:])
  got = np.concatenate([np.asarray(a1), np.asarray(a2)])
  whole = act_reference(chunks, ensembling.ACT_COEFF)
  restarted = act_reference(chunks[first:], ensembling.ACT_COEFF)
  np.testing.assert_allclose(got[:, [0, 2]], whole[:, [0, 2]], rtol=TOL, atol=TOL)
  np.testing.assert_allclose(got[first:, 1], restarted[:, 1], rtol=TOL, atol=TOL)
  # The restarted env really forgot: its first action after reset is the new chunk's first.
  np.testing.assert_allclose(got[first, 1], chunks[first, 1, 0], rtol=TOL)


def test_open_loop_executes_n_steps_then_requeries():
  rng = np.random.default_rng(3)
  batch, chunk, dim, n_steps, steps = 2, 6, 3, 4, 11
  chunks = rng.normal(size=(steps, batch, chunk, dim)).astype(np.float32)
  state = ensembling.init_open_loop(batch, chunk, dim, n_steps)
  queried, actions = [], []
  for t in range(steps):
    queried.append(np.asarray(ensembling.needs_query(state)))
    state, a = ensembling.update(state, jnp.asarray(chunks[t]))
    actions.append(np.asarray(a))
  # Queries at t = 0, 4, 8; in between the chunk of the last query runs open loop.
  np.testing.assert_array_equal([q.all() for q in queried],
                                [t % n_steps == 0 for t in range(steps)])
  for t in range(steps):
    q = t - t % n_steps
    np.testing.assert_array_equal(actions[t], chunks[q, :, t - q])


def test_open_loop_reset_where_forces_query_for_masked_env():
  state = ensembling.init_open_loop(2, 4, 1, 4)
  state, _ = ensembling.update(state, jnp.zeros((2, 4, 1)))
  state = ensembling.reset_where(state, jnp.array([True, False]))
  np.testing.assert_array_equal(np.asarray(ensembling.needs_query(state)), [True, False])
  new = jnp.full((2, 4, 1), 5.0)
  _, action = ensembling.update(state, new)
  np.testing.assert_array_equal(np.asarray(action[:, 0]), [5.0, 0.0])


def test_bad_shapes_raise():
  state = ensembling.init(2, 4, 3)
  with pytest.raises(ValueError, match=r"expected \(2, 4, 3\)"):
    ensembling.update(state, jnp.zeros((2, 3, 3)))
  with pytest.raises(ValueError, match="mask has shape"):
    ensembling.reset_where(state, jnp.zeros((3,), bool))
  with pytest.raises(ValueError, match="n_action_steps"):
    ensembling.init_open_loop(2, 4, 3, 5)
  with pytest.raises(ValueError, match="chunk must be >= 1"):
    ensembling.init(2, 0, 3)
