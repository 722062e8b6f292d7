"""Tests of the few-step schedule (paper eq. gen-sigma), generator sigma draws and sampler."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import ab2_sampler as ab
from d4m_jax.diffusion import conditioning as cl
from d4m_jax.diffusion import few_step as fs
from d4m_jax.diffusion import preconditioning as pc


def test_schedule_values_and_endpoints():
  s = fs.FewStepSchedule().sigmas()
  assert s.shape == (8,) and s.dtype == np.float64
  assert s[-1] == 80.0  # t = T_g is sigma_max
  # t = 1 by hand: (0.002^(1/7) + (80^(1/7) - 0.002^(1/7)) / 8)^7 = 0.0260550 (float64 via logs).
  lo, hi = math.exp(math.log(0.002) / 7), math.exp(math.log(80.0) / 7)
  assert math.isclose(s[0], math.exp(7 * math.log(lo + (hi - lo) / 8)), rel_tol=1e-12)
  assert math.isclose(s[0], 0.026055, rel_tol=1e-4)
  assert s[0] > 0.002 and np.all(np.diff(s) > 0)  # ascending, sigma_min itself excluded
  # p = 1 is linear spacing between sigma_min and sigma_max.
  lin = fs.few_step_sigmas(4, 1.0, 9.0, p=1.0)
  np.testing.assert_allclose(lin, [3.0, 5.0, 7.0, 9.0], rtol=1e-14)
  # With p = rho and T_g = N, level t is Karras sigma s_{N - t}: the top N Karras sigmas.
  np.testing.assert_allclose(s, ab.karras_sigmas(8)[:-1][::-1], rtol=1e-12)


def test_levels_pick_highest_first_and_enforce_bounds():
  assert fs.few_step_levels(1, 8) == (8,)
  assert fs.few_step_levels(4, 8) == (8, 6, 3, 1)
  assert fs.few_step_levels(8, 8) == tuple(range(8, 0, -1))
  for t_g in (1, 2, 5, 8, 13):
    for n in range(1, t_g + 1):
      lv = fs.few_step_levels(n, t_g)
      assert len(lv) == n and lv[0] == t_g and all(a > b for a, b in zip(lv, lv[1:]))
      assert n == 1 or lv[-1] == 1
  with pytest.raises(ValueError, match=r"num_steps=9 must be in \[1, T_g=8\]"):
    fs.few_step_levels(9, 8)
  with pytest.raises(ValueError, match=r"num_steps=9 must be in \[1, T_g=8\]"):
    fs.sample_few_step(lambda x, s: x, jnp.zeros((1, 1, 1, 1, 1)), num_steps=9)
  with pytest.raises(ValueError, match="strictly decreasing"):
    fs.sample_few_step(lambda x, s: x, jnp.zeros((1, 1, 1, 1, 1)), levels=(3, 5))


def _x0_fn(x, sigma):  # smooth, invertible in x for fixed sigma
  return x / (1 + sigma[:, None, None, None, None])


def test_one_step_returns_first_x0():
  noise = pc.standard_normal(jax.random.key(0), (2, 3, 2, 2, 4))
  out = jax.jit(lambda n: fs.sample_few_step(_x0_fn, n, num_steps=1))(noise)
  np.testing.assert_allclose(out, 80.0 * noise / 81.0, rtol=1e-6)
  assert out.dtype == jnp.float32


def test_deterministic_variant_is_euler_in_x0_form():
  noise = pc.standard_normal(jax.random.key(1), (2, 3, 2, 2, 4))
  net = lambda x, s: jnp.tanh(x) * 0.7 + 0.1 / (1 + s[:, None, None, None, None])
  out, x0s = jax.jit(
    lambda n: fs.sample_few_step(net, n, num_steps=4, deterministic=True, return_trajectory=True)
  )(noise)
  sig = fs.FewStepSchedule().sigmas()[[7, 5, 2, 0]]  # levels (8, 6, 3, 1)
  x = 80.0 * np.asarray(noise, np.float64)
  for k, s in enumerate(sig):
    d = 0.7 * np.tanh(x) + 0.1 / (1 + s)
    np.testing.assert_allclose(x0s[k], d, rtol=1e-5, atol=1e-5)  # float32 vs float64
    nxt = sig[k + 1] if k + 1 < len(sig) else 0.0
    x = d + nxt * (x - d) / s  # DDIM: re-noise with the predicted eps
  np.testing.assert_allclose(out, x, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(out, x0s[-1])  # sigma_n = 0: the sample is the last x0


def test_stochastic_renoising_uses_fresh_standard_noise():
  shape = (16, 4, 8, 8, 4)  # 8192 values per step
  noise = pc.standard_normal(jax.random.key(2), shape)
  run = jax.jit(lambda n, k: fs.sample_few_step(_x0_fn, n, k, num_steps=8, return_trajectory=True))
  out, x0s = run(noise, jax.random.key(3))
  np.testing.assert_array_equal(out, x0s[-1])
  sig = fs.FewStepSchedule().sigmas()[::-1]
  # x0_{k+1} = x_{k+1} / (1 + s_{k+1}) recovers the re-noised state, so
  # eps_k = (x_{k+1} - x0_k) / s_{k+1} is the noise the sampler drew at step k.
  x0s = np.asarray(x0s, np.float64)
  eps = [(x0s[k + 1] * (1 + sig[k + 1]) - x0s[k]) / sig[k + 1] for k in range(7)]
  n = eps[0].size
  for e in eps:  # N(0, 1): 5 standard errors of the mean and of the std
    assert abs(e.mean()) < 5 / math.sqrt(n) and abs(e.std() - 1) < 5 / math.sqrt(2 * n) + 1e-3
  # Fresh per step, and not the initial noise: correlations ~ N(0, 1/n).
  pairs = [(eps[0], eps[1]), (eps[3], eps[6]), (eps[0], np.asarray(noise))]
  for a, b in pairs:
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 5 / math.sqrt(n)
  same, _ = run(noise, jax.random.key(3))
  other, _ = run(noise, jax.random.key(4))
  np.testing.assert_array_equal(same, out)
  assert not np.allclose(other, out)
  with pytest.raises(ValueError, match="needs an rng"):
    fs.sample_few_step(_x0_fn, noise, num_steps=2)


def test_condition_frames_stay_clean():
  gt = pc.standard_normal(jax.random.key(5), (2, 3, 2, 2, 4))
  cond = cl.make_condition(gt, jnp.array([1, 2]))
  x0_fn = cl.make_x0_fn(lambda a, t, m: jnp.tanh(a), cond)
  noise = pc.standard_normal(jax.random.key(6), gt.shape)
  out, x0s = fs.sample_few_step(
    x0_fn, noise, jax.random.key(7), num_steps=3, condition=cond, return_trajectory=True
  )
  m = np.asarray(cond.mask)[:, :, None, None, None] > 0
  for a in [out, *np.asarray(x0s)]:
    np.testing.assert_array_equal(np.where(m, a, 0), np.where(m, gt, 0))


def test_generator_sigma_draws():
  sched = fs.FewStepSchedule()
  n = 40_000
  draw = jax.jit(fs.draw_generator_sigma, static_argnums=(1, 2))
  sigma, level = draw(jax.random.key(8), n, sched)
  assert sigma.dtype == jnp.float32 and level.dtype == jnp.int32
  np.testing.assert_array_equal(sigma, sched.sigmas().astype(np.float32)[np.asarray(level) - 1])
  counts = np.bincount(np.asarray(level), minlength=9)[1:]
  # Uniform over 8 levels: Binomial(40000, 1/8) sd ~ 66; 5 sd.
  assert np.all(np.abs(counts / n - 1 / 8) < 5 * math.sqrt((1 / 8) * (7 / 8) / n))
  probs = [0.0] * 6 + [0.25, 0.75]
  sigma, level = fs.draw_generator_sigma(jax.random.key(9), n, sched, probs)
  lv = np.asarray(level)
  assert set(np.unique(lv)) == {7, 8}
  assert abs((lv == 8).mean() - 0.75) < 5 * math.sqrt(0.75 * 0.25 / n)
  with pytest.raises(ValueError, match="summing to 1"):
    fs.draw_generator_sigma(jax.random.key(0), 4, sched, [0.5] * 8)
  with pytest.raises(ValueError, match="T_g=8"):
    fs.draw_generator_sigma(jax.random.key(0), 4, sched, [0.5, 0.5])
