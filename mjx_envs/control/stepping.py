"""One physics substep with a state-feedback controller in the loop.

`mjx.step` is `forward` (position, velocity, actuation, acceleration, constraint solve) followed by
integration. A torque controller needs the position- and velocity-stage quantities of the *current*
state (site poses, Jacobians, mass matrix, `qfrc_bias`) before the actuation stage, which `mjx.step`
does not expose. `step` therefore runs the same stages in a rotated order:

    ctrl = controller(d)  ->  actuation, acceleration, solve, integrate  ->  position, velocity

so every data it returns has its position and velocity stages computed for its own qpos/qvel. Each
substep costs the same stages as one `mjx.step`, and the observations, contacts and predicates read
after a control step describe the state they are read from (not the one a substep earlier). Start
from `mjx.forward(m, d)` (as `ManipulationEnv.reset_to` does) to establish the invariant.
"""

from __future__ import annotations

from typing import Callable

import jax
from mujoco import mjx


def _integrate(m: mjx.Model, d: mjx.Data) -> mjx.Data:
  if m.opt.integrator == mjx.IntegratorType.EULER:
    return mjx.euler(m, d)
  if m.opt.integrator == mjx.IntegratorType.IMPLICITFAST:
    return mjx.implicit(m, d)
  raise NotImplementedError(
    f"control.stepping supports Euler and implicitfast integrators, got {m.opt.integrator!r}"
  )


def position_velocity(m: mjx.Model, d: mjx.Data) -> mjx.Data:
  """Position- and velocity-dependent stages (kinematics, collision, constraints, bias forces)."""
  d = mjx.fwd_position(m, d)
  d = mjx.sensor_pos(m, d)
  d = mjx.fwd_velocity(m, d)
  return mjx.sensor_vel(m, d)


def step(m: mjx.Model, d: mjx.Data, ctrl_fn: Callable[[mjx.Data], jax.Array]) -> mjx.Data:
  """Advances one timestep with `ctrl = ctrl_fn(d)` applied during it.

  Args:
    m: MJX model.
    d: MJX data whose position/velocity stages match its qpos/qvel.
    ctrl_fn: maps that data to the full [nu] control vector.

  Returns:
    The data one timestep later, again with position/velocity stages computed.
  """
  d = d.replace(ctrl=ctrl_fn(d))
  d = mjx.fwd_actuation(m, d)
  d = mjx.fwd_acceleration(m, d)
  # Same test as mjx.forward: a model without constraint rows skips the solver. The row count is a
  # static shape, so this branch is resolved at trace time.
  if d._impl.efc_J.size == 0:  # pylint: disable=protected-access
    d = d.replace(qacc=d.qacc_smooth)
  else:
    d = mjx.solve(m, d)
  d = mjx.sensor_acc(m, d)
  d = _integrate(m, d)
  return position_velocity(m, d)
