"""Arenas: LIBERO's table, robot placement, agentview camera and the physics options."""

import math

import mujoco
import numpy as np
import pytest

from mjx_envs import arena, collision


@pytest.mark.parametrize("kind", arena.KINDS)
def test_physics_options(kind):
  m = arena.make_arena(kind).compile()
  assert m.opt.timestep == pytest.approx(0.002)
  assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
  assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP  # implicit damping on
  assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == pytest.approx(20)
  assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and m.opt.iterations == 8
  assert m.opt.density == 0 and m.opt.viscosity == 0
  # Exactly one light, directional, pointing down.
  assert m.nlight == 1 and m.light_type[0] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
  assert m.light_dir[0][2] < -0.9
  collision.check_categories(m)


def test_tabletop_table_matches_libero():
  m = arena.make_arena("tabletop").compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  top = m.geom(arena.TABLE_GEOM).id
  np.testing.assert_allclose(2 * m.geom_size[top], [1.0, 1.2, 0.05])
  # Top surface at z = 0.90, body origin at the box centre (LIBERO's region sites sit 0.02 above).
  assert d.geom_xpos[top][2] + m.geom_size[top][2] == pytest.approx(0.90)
  assert d.xpos[m.body(arena.TABLE_BODY).id][2] == pytest.approx(0.875)
  assert arena.table_top_z("tabletop") == 0.90 and arena.table_top_z("floor") == 0.0
  floor = arena.make_arena("floor").compile()
  assert mujoco.mj_name2id(floor, mujoco.mjtObj.mjOBJ_GEOM, arena.TABLE_GEOM) < 0


def test_robot_base_poses():
  assert arena.robot_base_pose("tabletop") == ((-0.66, 0.0, 0.912), (1.0, 0.0, 0.0, 0.0), True)
  assert arena.robot_base_pose("floor") == ((-0.6, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), False)


@pytest.mark.parametrize("kind, pos, pitch", [
  ("tabletop", (0.6586, 0.0, 1.6104), 38.9),
  ("floor", (0.8966, 0.0, 0.65), 31.9),
])
def test_agentview_pose_and_pitch(kind, pos, pitch):
  m = arena.make_arena(kind).compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  cam = m.camera(arena.AGENTVIEW).id
  np.testing.assert_allclose(d.cam_xpos[cam], pos, atol=1e-9)
  assert m.cam_fovy[cam] == pytest.approx(45.0)
  forward = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
  # libero.md: looks back toward -x at the robot, pitched 38.9 deg (tabletop) / 31.9 deg (floor)
  # below horizontal. The quaternions are given to 3 digits, hence 0.2 deg.
  assert forward[0] < -0.7 and abs(forward[1]) < 1e-6
  assert math.degrees(math.asin(-forward[2])) == pytest.approx(pitch, abs=0.2)
  assert arena.agentview_pitch_deg(kind) == pytest.approx(pitch, abs=0.2)
  # Image up has a +z component (the camera is not rolled or upside down).
  assert d.cam_xmat[cam].reshape(3, 3)[2, 1] > 0


def test_unknown_kind_is_an_error():
  with pytest.raises(ValueError, match="unknown arena kind 'kitchen'.*tabletop"):
    arena.make_arena("kitchen")
  with pytest.raises(ValueError, match="unknown arena kind"):
    arena.robot_base_pose("coffee_table")
