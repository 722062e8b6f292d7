"""Tests of the Karras + Adams-Bashforth teacher sampler (cosmos_dit.md section 7)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import ab2_sampler as ab
from d4m_jax.diffusion import conditioning as cl
from d4m_jax.diffusion import preconditioning as pc


def test_karras_sigmas_match_spec():
  s = ab.karras_sigmas(35)
  assert s.dtype == np.float64 and s.shape == (36,)
  # The values printed in the spec, to their printed precision.
  np.testing.assert_array_equal(np.round(s[:4], 3), [80.0, 68.325, 58.142, 49.289])
  assert round(s[34], 5) == 0.00393 and s[35] == 0.002
  t = s / (1 + s)
  assert round(t[0], 5) == 0.98765 and round(t[35], 6) == 0.001996
  assert np.all(np.diff(s) < 0)
  np.testing.assert_array_equal(ab.KarrasSchedule().sigmas(), s)


def test_coefficients_reproduce_constant_x0_and_euler_start():
  s = ab.karras_sigmas(35)
  c = ab.ab2_coefficients(s)
  # A denoiser that always returns the same x0 is a fixed point of every step:
  # decay + w_cur + w_prev = 1 (the phi1/phi2 weights integrate a constant exactly).
  np.testing.assert_allclose(c.decay + c.w_cur + c.w_prev, 1.0, atol=1e-12)
  np.testing.assert_allclose(c.decay, s[1:] / s[:-1], rtol=1e-14)
  assert c.w_prev[0] == 0.0 and np.all(c.w_prev[1:] != 0.0)
  with pytest.raises(ValueError, match="strictly decreasing"):
    ab.ab2_coefficients(np.array([1.0, 2.0]))


# Toy analytic denoisers, written once for jnp and once for float64 numpy.
def _x0_cond(x, sigma, xp):
  s = sigma.reshape((-1,) + (1,) * (x.ndim - 1))
  return 0.9 * xp.tanh(x / (1 + s)) + 0.05 * s / (1 + s)


def _x0_uncond(x, sigma, xp):
  s = sigma.reshape((-1,) + (1,) * (x.ndim - 1))
  return 0.5 * x / xp.sqrt(1 + s**2)


def _reference_ab2(noise, guidance, n_steps=35, s_min=0.002, s_max=80.0, rho=7.0):
  """The section 7 recursion in float64, step by step, straight from the formulas."""
  i = np.arange(n_steps + 1)
  sig = (s_max ** (1 / rho) + i / n_steps * (s_min ** (1 / rho) - s_max ** (1 / rho))) ** rho
  lam = -np.log(sig)
  phi1 = lambda z: (np.exp(z) - 1) / z
  phi2 = lambda z: (phi1(z) - 1) / z
  b = noise.shape[0]

  def x0_fn(x, s):
    sv = np.full(b, s)
    c, u = _x0_cond(x, sv, np), _x0_uncond(x, sv, np)
    return c + guidance * (c - u)

  x, prev, xs, x0s = s_max * noise, None, [], []
  for k in range(n_steps):
    d = x0_fn(x, sig[k])
    if k == 0:
      r = sig[1] / sig[0]
      x = r * x + (1 - r) * d
    else:
      h = lam[k + 1] - lam[k]
      c2 = (lam[k - 1] - lam[k]) / h
      b1 = phi1(-h) - phi2(-h) / c2
      b2 = phi2(-h) / c2
      x = np.exp(-h) * x + h * (b1 * d + b2 * prev)
    prev = d
    xs.append(x)
    x0s.append(d)
  return x0_fn(x, sig[-1]), np.stack(xs), np.stack(x0s)


def test_matches_float64_reference_step_by_step():
  noise = np.asarray(pc.standard_normal(jax.random.key(0), (2, 3, 4, 4, 2)))
  g = 7.0
  run = jax.jit(
    lambda n: ab.sample_ab2(
      lambda x, s: _x0_cond(x, s, jnp), lambda x, s: _x0_uncond(x, s, jnp), n,
      guidance=g, return_trajectory=True,
    )
  )
  sample, traj = run(jnp.asarray(noise))
  ref_sample, ref_xs, ref_x0s = _reference_ab2(noise.astype(np.float64), g)
  assert traj.x.shape == (35,) + noise.shape and sample.dtype == jnp.float32
  # float32 state vs float64: a few ulp of |x| <= ~300 (80 * noise) per step, 35 steps.
  np.testing.assert_allclose(traj.x, ref_xs, rtol=1e-5, atol=2e-5)
  np.testing.assert_allclose(traj.x0, ref_x0s, rtol=1e-5, atol=2e-5)
  np.testing.assert_allclose(sample, ref_sample, rtol=1e-5, atol=2e-5)


def test_gaussian_posterior_mean_recovers_mean_and_std():
  mu = jnp.array([-1.0, 0.5])
  s = jnp.array([0.3, 1.5])

  def x0_fn(x, sigma):  # E[x0 | x_sigma] for x0 ~ N(mu, s^2) per channel
    sg = sigma[:, None, None, None, None]
    return mu + s**2 / (s**2 + sg**2) * (x - mu)

  noise = pc.standard_normal(jax.random.key(1), (64, 4, 16, 16, 2))
  out = np.asarray(jax.jit(lambda n: ab.sample_ab2(x0_fn, None, n, guidance=0.0))(noise))
  flat = out.reshape(-1, 2).astype(np.float64)
  n = flat.shape[0]
  s_np, mu_np = np.asarray(s, np.float64), np.asarray(mu, np.float64)
  # The start 80 * N(0, 1) lacks the data mean; the exact ODE carries that offset down to
  # mu * s / 80 (<= 0.0063). Plus 5 standard errors of the sample mean.
  mean_tol = np.abs(mu_np) * s_np / 80 + 5 * s_np / np.sqrt(n)
  assert np.all(np.abs(flat.mean(0) - mu_np) < mean_tol), (flat.mean(0), mu_np)
  # 35-step AB2 overshoots a Gaussian's std by 1.4-2.3 % (float64 recursion on the linear
  # ODE: s = 1.5 -> 1.0137, s = 0.3 -> 1.0228), allow 2.5 %, plus 5 standard errors.
  std_tol = 0.025 + 5 / np.sqrt(2 * n)
  assert np.all(np.abs(flat.std(0) / s_np - 1) < std_tol), (flat.std(0), s_np)


def test_scan_traces_network_once_and_zero_guidance_skips_uncond():
  calls = {"cond": 0, "uncond": 0}

  def cond_fn(x, s):
    calls["cond"] += 1
    return 0.5 * x

  def uncond_fn(x, s):
    calls["uncond"] += 1
    return 0.25 * x

  noise = pc.standard_normal(jax.random.key(2), (1, 2, 2, 2, 4))
  jax.jit(lambda n: ab.sample_ab2(cond_fn, uncond_fn, n, guidance=7.0))(noise)
  # One trace in the scan body + one for the final clean evaluation, not 36 unrolled copies.
  assert calls == {"cond": 2, "uncond": 2}
  calls.update(cond=0, uncond=0)
  jax.jit(lambda n: ab.sample_ab2(cond_fn, uncond_fn, n, guidance=0.0))(noise)
  assert calls == {"cond": 2, "uncond": 0}


def test_condition_frames_stay_clean_and_do_not_change_other_frames():
  gt = pc.standard_normal(jax.random.key(3), (3, 4, 2, 2, 4))
  cond = cl.make_condition(gt, jnp.array([1, 2, 1]))
  net = lambda a, t, m: jnp.tanh(a) * (1 + t[:, :, None, None, None]) + 0.1
  unc_net = lambda a, t, m: 0.5 * jnp.tanh(a)
  x0_c, x0_u = cl.make_x0_fn(net, cond), cl.make_x0_fn(unc_net, cond)
  noise = pc.standard_normal(jax.random.key(4), gt.shape)
  sched = ab.KarrasSchedule(num_steps=10)
  run = lambda c: ab.sample_ab2(
    x0_c, x0_u, noise, guidance=7.0, schedule=sched, condition=c, return_trajectory=True
  )
  sample, traj = jax.jit(lambda: run(cond))()
  m = np.asarray(cond.mask)[:, :, None, None, None] > 0
  np.testing.assert_array_equal(np.where(m, sample, 0), np.where(m, gt, 0))
  for xi in np.asarray(traj.x):
    np.testing.assert_array_equal(np.where(m, xi, 0), np.where(m, gt, 0))
  # Pinning the state is invisible to the free frames: denoise never reads the state there.
  free_sample, _ = jax.jit(lambda: run(None))()
  np.testing.assert_allclose(np.where(m, 0, sample), np.where(m, 0, free_sample), atol=1e-6)


def test_errors():
  with pytest.raises(ValueError, match="unconditional"):
    ab.sample_ab2(lambda x, s: x, None, jnp.zeros((1, 1, 1, 1, 1)), guidance=7.0)
  with pytest.raises(ValueError, match="sigma_min < sigma_max"):
    ab.KarrasSchedule(sigma_min=100.0)
