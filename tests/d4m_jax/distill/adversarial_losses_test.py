"""Hinge losses, their gradients and the discriminator accuracy on hand-computed inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.distill import adversarial_losses as adv


def _grid(values):
  # [B=1, T=1, H=1, W=n] logits from a list.
  return jnp.asarray(values, jnp.float32).reshape(1, 1, 1, -1)


def test_hinge_values_on_known_logits():
  real, fake = _grid([2.0, 0.5, -1.0]), _grid([-2.0, 0.0, 1.5])
  loss, parts = adv.hinge_discriminator_loss([real], [fake])
  # real: relu(1 - [2, .5, -1]) = [0, .5, 2] -> mean 5/6; fake: relu(1 + [-2, 0, 1.5]) = [0, 1, 2.5]
  # -> mean 7/6. Exact in float32 to rounding.
  assert float(parts["real"]) == pytest.approx(5 / 6, rel=1e-6)
  assert float(parts["fake"]) == pytest.approx(7 / 6, rel=1e-6)
  assert float(loss) == pytest.approx(2.0, rel=1e-6)
  assert float(adv.hinge_generator_loss([fake])) == pytest.approx(-(-2.0 + 0.0 + 1.5) / 3, rel=1e-6)
  # Heads add up (ADD's sum over heads).
  loss2, _ = adv.hinge_discriminator_loss([real, real], [fake, fake])
  assert float(loss2) == pytest.approx(4.0, rel=1e-6)


def test_hinge_gradients_on_known_logits():
  real, fake = _grid([2.0, 0.5, -1.0]), _grid([-2.0, 0.0, 1.5])
  g_real, g_fake = jax.grad(lambda r, f: adv.hinge_discriminator_loss([r], [f])[0],
                            argnums=(0, 1))(real, fake)
  # d/dr mean relu(1 - r) = -1/n where r < 1, else 0; d/df mean relu(1 + f) = 1/n where f > -1.
  np.testing.assert_allclose(np.ravel(g_real), [0.0, -1 / 3, -1 / 3], rtol=1e-6)
  np.testing.assert_allclose(np.ravel(g_fake), [0.0, 1 / 3, 1 / 3], rtol=1e-6)
  g_gen = jax.grad(lambda f: adv.hinge_generator_loss([f]))(fake)
  np.testing.assert_allclose(np.ravel(g_gen), [-1 / 3] * 3, rtol=1e-6)  # never saturates


def test_frame_weights_drop_conditioning_frames():
  # Frame 0 (a conditioning frame) has logits that would dominate; weight 0 removes it exactly.
  real = jnp.stack([jnp.full((1, 2, 2), -9.0), jnp.full((1, 2, 2), 0.0)], axis=1)  # [1, 2, 2, 2]
  fake = jnp.zeros_like(real)
  w = jnp.asarray([[0.0, 1.0]])
  loss, parts = adv.hinge_discriminator_loss([real], [fake], w)
  assert float(parts["real"]) == pytest.approx(1.0) and float(loss) == pytest.approx(2.0)
  with pytest.raises(ValueError, match="frame_weights shape"):
    adv.hinge_discriminator_loss([real], [fake], jnp.ones((1, 3)))


def test_accuracy_counts_sign_agreement():
  real, fake = _grid([2.0, 0.5, -1.0, 3.0]), _grid([-2.0, 0.1, 1.5, -0.2])
  acc = adv.discriminator_accuracy([real], [fake])
  assert float(acc["acc_real"]) == pytest.approx(0.75)
  assert float(acc["acc_fake"]) == pytest.approx(0.5)
  assert float(acc["acc"]) == pytest.approx(0.625)
  assert float(acc["logit_real"]) == pytest.approx(1.125)


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="at least one head"):
    adv.hinge_generator_loss([])
  with pytest.raises(ValueError, match=r"\[B, T', H', W'\]"):
    adv.hinge_generator_loss([jnp.zeros((2, 3))])
  with pytest.raises(ValueError, match="real vs"):
    adv.hinge_discriminator_loss([_grid([1.0])], [_grid([1.0])] * 2)
