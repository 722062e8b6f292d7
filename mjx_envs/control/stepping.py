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


def solve(m: mjx.Model, d: mjx.Data, polish_iterations: int = 0) -> mjx.Data:
  """Constraint forces and `qacc`: MJX's solver, then up to `polish_iterations` CG iterations.

  Why the polish. MJX-JAX's Newton line search evaluates the cost along the search direction
  from incrementally updated quadratics; in float32 it can find no decrease although the
  gradient is far from zero, and Newton then stops ("improvement below tolerance") at a point
  whose contact forces are wrong. Measured on LIBERO-10 task 0 (nine groceries and a basket, 34
  contacts, the soup being pinched), one substep from a saved state: float32 Newton stalled after
  one iteration at any cap (8 or 100), the soup's angular velocity 2.2 rad/s off C MuJoCo's,
  where float64 MJX and C MuJoCo converge in 4-5 iterations; a second Newton solve from the
  stalled point fixed one such state but not another. The kicks pile up into whole-scene
  blow-ups (every grocery at 10-65 rad/s, then NaN). Conjugate gradient (Polak-Ribiere,
  preconditioned by M^-1, no Hessian factorisation) does not stall there: warm-started at
  Newton's answer, 32 iterations came within 0.08-0.12 rad/s of C MuJoCo on that state (8: 0.16,
  64: 0.02). The cost is not only paid where Newton stalled: the polish re-evaluates the
  constraints, runs at least one CG iteration unless the gradient is already below tolerance,
  and under `vmap` its while loop runs as long as any world still improves (CPU, 8 worlds,
  random actions: 33-40% fewer control steps/s).

  Args:
    m: MJX model; its `opt` (solver, iterations, tolerance) drives the first solve.
    d: data after `fwd_acceleration`.
    polish_iterations: cap of the CG polish; 0 skips it (MJX's own solve only).

  Returns:
    `d` with `qacc`, `qfrc_constraint` and the constraint forces set.
  """
  d = mjx.solve(m, d)
  if polish_iterations > 0:
    polish = m.replace(opt=m.opt.replace(
      solver=mjx.SolverType.CG, iterations=int(polish_iterations)
    ))
    # mjx.solve starts from qacc_warmstart when that costs less than the unconstrained qacc.
    d = mjx.solve(polish, d.replace(qacc_warmstart=d.qacc))
  return d


def step(m: mjx.Model, d: mjx.Data, ctrl_fn: Callable[[mjx.Data], jax.Array],
         polish_iterations: int = 0) -> mjx.Data:
  """Advances one timestep with `ctrl = ctrl_fn(d)` applied during it.

  Args:
    m: MJX model.
    d: MJX data whose position/velocity stages match its qpos/qvel.
    ctrl_fn: maps that data to the full [nu] control vector.
    polish_iterations: CG iterations after the Newton solve (`solve`); 0 = MJX's solve only.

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
    d = solve(m, d, polish_iterations)
  d = mjx.sensor_acc(m, d)
  d = _integrate(m, d)
  return position_velocity(m, d)
