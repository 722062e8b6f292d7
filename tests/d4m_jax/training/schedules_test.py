"""Lambda-linear schedule: paper recipe, multi-cycle boundaries, traced == host values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.training import schedules

BASE = 2.0**-14.5
PAPER = schedules.LambdaLinear(
  warm_up_steps=(0,), cycle_lengths=(1000,), f_max=(0.6,), f_min=(0.0,)
)

# Two cycles with warm-up. Expected factors worked out by hand from the formula
# in cosmos_dit.md section 11.2 (cum = [0, 10, 16]):
MULTI = schedules.LambdaLinear(
  warm_up_steps=(2, 3),
  cycle_lengths=(10, 6),
  f_start=(0.0, 0.1),
  f_max=(1.0, 0.8),
  f_min=(0.5, 0.2),
)
MULTI_EXPECTED = {
  0: 0.0,  # cycle 0 warm-up start
  1: 0.5,  # 0 + (1 - 0) * 1/2
  2: 1.0,  # decay starts at f_max: 0.5 + 0.5 * 8/8
  6: 0.75,  # 0.5 + 0.5 * 4/8
  10: 0.5,  # boundary step stays in cycle 0 (n_c = 10 -> f_min), not cycle 1's start 0.1
  11: 0.1 + 0.7 / 3,  # cycle 1, n_c = 1 in warm-up
  13: 0.8,  # n_c = 3 = W: decay from f_max
  15: 0.4,  # 0.2 + 0.6 * 1/3
  16: 0.2,  # last defined step
}


def test_paper_recipe_values():
  sched = schedules.lambda_linear_schedule(BASE, PAPER)
  # Host path is float64 arithmetic: exact up to double rounding.
  for step, f in [(0, 0.6), (500, 0.3), (999, 0.0006), (1000, 0.0)]:
    assert sched(step) == pytest.approx(f * BASE, rel=1e-12, abs=1e-20)
  traced = jax.jit(sched)(jnp.array([0, 500, 999, 1000], jnp.int32))
  # float32 arithmetic: 1e-6 relative (a few ulps), exact zero at the end.
  expected = np.array([0.6, 0.3, 0.0006, 0.0]) * BASE
  np.testing.assert_allclose(np.asarray(traced), expected, rtol=1e-6, atol=0)


def test_past_the_end_raises_for_host_and_holds_for_traced():
  sched = schedules.lambda_linear_schedule(BASE, PAPER)
  with pytest.raises(ValueError, match=r"step 1001 is past the last step 1000"):
    sched(1001)
  with pytest.raises(ValueError, match="negative"):
    sched(-1)
  held = jax.jit(sched)(jnp.array([1001, 5000, 2**31 - 1], jnp.int32))
  np.testing.assert_array_equal(np.asarray(held), np.zeros(3, np.float32))
  held_multi = jax.jit(MULTI.factor)(jnp.array([17, 100], jnp.int32))
  np.testing.assert_allclose(np.asarray(held_multi), [0.2, 0.2], rtol=1e-6)


def test_multi_cycle_boundaries_and_warmup():
  for step, f in MULTI_EXPECTED.items():
    assert MULTI.factor(step) == pytest.approx(f, rel=1e-12, abs=1e-15), step
  with pytest.raises(ValueError, match="past the last step 16"):
    MULTI.factor(17)


def test_traced_equals_host_for_every_step():
  for sched in (MULTI, PAPER, schedules.COSMOS_SCHEDULER_DEFAULT):
    steps = np.arange(0, min(sched.last_step, 1200) + 1)
    host = np.array([sched.factor(int(n)) for n in steps])
    traced = np.asarray(jax.jit(sched.factor)(jnp.asarray(steps, jnp.int32)))
    # float32 vs float64 evaluation of the same formula.
    np.testing.assert_allclose(traced, host, rtol=2e-6, atol=1e-7)


def test_cosmos_default_warms_up_then_is_constant():
  s = schedules.COSMOS_SCHEDULER_DEFAULT
  assert s.factor(0) == pytest.approx(1e-6)
  assert s.factor(500) == pytest.approx(1e-6 + (1 - 1e-6) * 0.5)
  assert s.factor(1000) == 1.0
  assert s.factor(10**9) == 1.0
  # The 1e13-step cycle exceeds int32; traced int32 steps must still work.
  np.testing.assert_allclose(np.asarray(jax.jit(s.factor)(jnp.int32(2**31 - 1))), 1.0)


def test_works_as_optax_schedule_on_count():
  import optax

  tx = optax.scale_by_schedule(schedules.lambda_linear_schedule(1.0, MULTI))
  state = tx.init(jnp.zeros(()))
  seen = []
  for _ in range(17):
    u, state = tx.update(jnp.ones(()), state)
    seen.append(float(u))
  # optax evaluates the schedule at the pre-increment count: update k uses f(k).
  np.testing.assert_allclose(seen, [MULTI.factor(k) for k in range(17)], rtol=2e-6, atol=1e-7)


def test_bad_configs_raise():
  with pytest.raises(ValueError, match="same non-zero length"):
    schedules.LambdaLinear(
      warm_up_steps=(0, 0), cycle_lengths=(10,), f_start=(0,), f_max=(1,), f_min=(0,)
    )
  with pytest.raises(ValueError, match="cycle 0"):
    schedules.LambdaLinear(warm_up_steps=(10,), cycle_lengths=(10,))
  with pytest.raises(TypeError, match="integer"):
    PAPER.factor(jnp.float32(3.0))
  # Lists (as from a ConfigDict) are normalised to hashable tuples.
  s = schedules.LambdaLinear(
    warm_up_steps=[0], cycle_lengths=[1000], f_start=[0.0], f_max=[0.6], f_min=[0.0]
  )
  assert s.cycle_lengths == (1000,) and s.f_max == (0.6,)
  hash(s)  # Raises TypeError if a list survived.
