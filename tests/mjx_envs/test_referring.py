"""The colour-referring suite: layout, colours (model and rendered), init states, the `In` goal
under jitted MJX steps, the metric spec, and the scripted expert.

Compile budget (2-core CPU): the two tasks of SCENE1 share one model and the three of SCENE2
another, so one jitted reset + scan of steps per scene covers every task (the other tasks' goals
are evaluated on the same worlds); one agentview render; the expert rollout is `slow`.
"""

import colorsys
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjx_envs
from mjx_envs.objects import blocks
from mjx_envs.tasks import SUITES, init_states, predicates, referring, suites
from mjx_envs.tasks.libero_env import LiberoTaskEnv

SUITE = referring.SUITE
TASKS = SUITES[SUITE].tasks
SCENE1, SCENE2 = TASKS[:2], TASKS[2:]
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32)  # LIBERO's settle action


def _hsv(rgb):
  """(hue [deg], saturation, value) of rgb in [0, 1]."""
  h, s, v = colorsys.rgb_to_hsv(*[float(c) for c in rgb[:3]])
  return 360.0 * h, s, v


def _hue_gap(a, b):
  d = abs(a - b) % 360.0
  return min(d, 360.0 - d)


def _states(task):
  scene = suites.scene(SUITE, task)
  return scene, init_states.load(init_states.path_for(SUITE, task), scene.state_size)


def test_suite_layout_and_languages():
  assert mjx_envs.list_tasks(SUITE) == [f"{SUITE}/{t}" for t in TASKS] and len(TASKS) == 5
  assert SUITES[SUITE].max_episode_steps == 220
  env = mjx_envs.load(f"{SUITE}/{SCENE2[2]}", render_cameras=())
  assert env.language == "pick the yellow block and place it in the wooden box"
  assert env.bddl_language == "Pick the yellow block and place it in the wooden box"
  assert env.config.episode_length == 220
  # Tasks of one scene differ only in their goal: one compiled model per scene.
  m1 = {id(suites.scene(SUITE, t).mj_model) for t in SCENE1}
  m2 = {id(suites.scene(SUITE, t).mj_model) for t in SCENE2}
  assert len(m1) == 1 and len(m2) == 1 and m1 != m2
  # Panda (9) + one free joint (7) per block; the box is a mocap fixture (7 more per state row).
  assert suites.scene(SUITE, SCENE1[0]).mj_model.nq == 9 + 2 * 7
  assert suites.scene(SUITE, SCENE2[0]).state_size == 9 + 3 * 7 + 7


def test_spec_is_json_and_matches_the_compiled_model():
  for task in TASKS:
    spec = referring.referring_spec(f"{SUITE}/{task}")
    assert json.loads(json.dumps(spec)) == spec
    m = suites.scene(SUITE, task).mj_model
    colour = task.split("_pick_the_")[1].split("_block")[0]
    assert spec["target"]["colour"] == colour and spec["target"]["object"] == f"{colour}_block_1"
    assert spec["n_blocks"] == (2 if task in SCENE1 else 3)
    assert spec["out_of_distribution"] == (task in SCENE2)
    assert spec["language"] == f"pick the {colour} block and place it in the wooden box"
    for block in [spec["target"]] + spec["distractors"]:
      for g in block["geoms"]:
        # Exact: the model stores the float32 of the constant.
        np.testing.assert_allclose(m.geom(g).rgba[:3], block["rgb"], atol=1e-6)
        assert m.body(m.geom(g).bodyid[0]).name == block["body"]
      np.testing.assert_allclose(block["rgb"], blocks.BLOCK_RGBA[block["colour"]][:3], atol=1e-6)
      assert block["rgb8"] == [round(255 * c) for c in block["rgb"]]
    scene_colours = {"red", "blue"} if task in SCENE1 else {"red", "blue", "yellow"}
    assert {b["colour"] for b in spec["distractors"]} == scene_colours - {colour}
    for g in spec["box"]["geoms"]:
      np.testing.assert_allclose(m.geom(g).rgba[:3], spec["box"]["rgb"], atol=1e-6)
    assert spec["box"]["region"] == referring.BOX_REGION
    # The gripper is drawn in the robot's white and dark grey; every robot colour is listed.
    assert spec["gripper_rgb"] and all(c in spec["robot_rgb"] for c in spec["gripper_rgb"])
    hand = m.body("robot0_right_hand").id
    drawn = [g for g in range(m.ngeom) if m.geom_bodyid[g] == hand and m.geom_group[g] == 1]
    assert drawn and all(list(np.round(m.geom_rgba[g][:3].astype(float), 6)) in spec["gripper_rgb"]
                         for g in drawn)


def test_block_colours_appear_nowhere_else():
  """Each block's hue is >= 25 degrees from every saturated colour the renderer draws, and its rgb
  >= 0.4 from every colour; greys (robot, floor) have saturation < 0.3 against the blocks' >= 0.85.
  25 degrees is the closest pair's margin (yellow 57 vs the table's 30 degrees) minus slack, not
  a perceptual threshold; the rendered test below checks that it suffices for segmentation."""
  spec = referring.referring_spec(SCENE2[0])
  ours = [spec["target"]] + spec["distractors"]
  for block in ours:
    hue, sat, val = _hsv(block["rgb"])
    assert sat >= 0.85 and val >= 0.85, block
    for other in spec["background_rgb"] + [b["rgb"] for b in ours if b is not block]:
      assert np.linalg.norm(np.subtract(block["rgb"], other)) >= 0.4, (block["colour"], other)
      h, s, _ = _hsv(other)
      assert s < 0.3 or _hue_gap(hue, h) >= 25.0, (block["colour"], other)


def test_rendered_blocks_segment_by_colour():
  """Agentview of a three-block state: a hue/saturation rule finds each block and nothing else.

  The rule (hue within 15 degrees of the block's, saturation >= 0.6, value >= 0.15) is the kind a
  video metric would use. Measured on this frame: precision and recall 1.0 for all three blocks;
  the bounds (>= 98% of the selected pixels are the block's geom, >= 90% of its visible pixels
  are selected) leave room for other renderer settings (shadows, light) without hiding a
  colour clash, which would select whole table or box regions.
  """
  from mjx_envs.render.renderer import Renderer  # pylint: disable=import-outside-toplevel

  task = SCENE2[0]
  scene, states = _states(task)
  d = mujoco.MjData(scene.mj_model)
  init_states.apply_row(scene, states[0], d)
  out = Renderer(scene.mj_model, ["agentview"], 96, 96).render_data(d)
  rgb = np.asarray(out["rgb"][0], np.float32) / 255.0
  seg = np.asarray(out["segmentation"][0])
  hsv = np.apply_along_axis(lambda p: _hsv(p), -1, rgb)
  spec = referring.referring_spec(task)
  for block in [spec["target"]] + spec["distractors"]:
    hue = _hsv(block["rgb"])[0]
    ids = [scene.mj_model.geom(g).id for g in block["geoms"]]
    truth = np.isin(seg, ids)
    gap = np.minimum(np.abs(hsv[..., 0] - hue) % 360, 360 - np.abs(hsv[..., 0] - hue) % 360)
    found = (gap < 15) & (hsv[..., 1] >= 0.6) & (hsv[..., 2] >= 0.15)
    assert truth.sum() >= 20, (block["colour"], truth.sum())  # visible at 96 x 96
    assert (found & truth).sum() >= 0.98 * found.sum(), block["colour"]
    assert (found & truth).sum() >= 0.9 * truth.sum(), block["colour"]


def test_init_states_are_clear_of_each_other_and_the_box_and_sides_vary():
  """All 50 rows of every task: blocks rest on the table inside the block row, outside the box's
  footprint, apart from each other, nothing penetrates; the target is the left-most block in
  some rows and not in others (its side is not fixed)."""
  for task in TASKS:
    scene, states = _states(task)
    assert states.shape == (init_states.N_STATES, scene.state_size)
    m, nq = scene.mj_model, scene.mj_model.nq
    d = mujoco.MjData(m)
    names = scene.object_names
    target = suites.problem(SUITE, task).goal[0].args[0]
    box_xy = states[:, nq:nq + 2]  # the only fixture's mocap position
    outer = blocks.BOX_INNER_HALF + blocks.BOX_WALL
    leftmost = []
    for i, row in enumerate(states):
      xyz = np.array([row[scene.entities[o].qpos_adr:][:3] for o in names])
      # The BDDL block_region, (0, -0.22) to (0.08, 0.22); 1 cm for the settling drift.
      assert np.all((xyz[:, 0] > -0.01) & (xyz[:, 0] < 0.09) & (np.abs(xyz[:, 1]) < 0.23)), i
      # Resting on the 0.90 m table top: centre at the half-size, within the 0.3 mm contact sink.
      np.testing.assert_allclose(xyz[:, 2], 0.90 + blocks.BLOCK_HALF, atol=1e-3)
      assert np.all(np.abs(xyz[:, 0] - box_xy[i, 0]) > outer + blocks.BLOCK_HALF), (task, i)
      for a in range(len(names)):
        for b in range(a + 1, len(names)):
          assert np.abs(xyz[a, :2] - xyz[b, :2]).max() >= 2 * blocks.BLOCK_HALF, (task, i)
      init_states.apply_row(scene, row, d)
      deepest = min((d.contact[k].dist for k in range(d.ncon)), default=0.0)
      assert deepest > -1e-3, (task, i, deepest)
      leftmost.append(names[int(np.argmax(xyz[:, 1]))] == target)
    assert 5 <= sum(leftmost) <= 45, (task, sum(leftmost))


def _inside_box_row(scene, row, block):
  """`row` with `block` dropped 2 mm above the box's floor, at the box centre."""
  row = row.copy()
  nq = scene.mj_model.nq
  adr = scene.entities[block].qpos_adr
  row[adr:adr + 3] = row[nq:nq + 3] + (0.0, 0.0, blocks.BOX_BOTTOM + blocks.BLOCK_HALF + 0.002)
  row[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)
  return row


# The SCENE1 compile is `slow` (~40 s of CPU each); SCENE2 covers three of the five goals.
@pytest.mark.parametrize("scene_tasks", [pytest.param(SCENE1, marks=pytest.mark.slow), SCENE2],
                         ids=["scene1", "scene2"])
def test_tasks_step_under_jit_and_success_needs_the_target_in_the_box(scene_tasks):
  """One jitted reset + 15 control steps per scene, worlds: two init states under random actions,
  then one world per block with that block dropped into the box (noop actions). Every task's
  goal is evaluated on every world: false at init, and after settling true exactly for the task
  whose target is the block in the box (a distractor in the box is no success)."""
  envs = [LiberoTaskEnv(SUITE, t, render_cameras=()) for t in scene_tasks]
  env = envs[0]
  scene = env.scene
  rows = env.init_states
  names = scene.object_names
  worlds = [rows[0], rows[1]] + [_inside_box_row(scene, rows[2], o) for o in names]
  worlds = jnp.asarray(np.stack(worlds), jnp.float32)
  steps = 15
  rng = np.random.default_rng(0)
  actions = np.broadcast_to(NOOP, (steps, len(worlds), 7)).copy()
  actions[:, :2] = rng.uniform(-1, 1, (steps, 2, 7))

  def run(worlds, actions):
    keys = jax.random.split(jax.random.PRNGKey(0), worlds.shape[0])
    state = jax.vmap(env.reset_to_state)(worlds, keys)
    goals = lambda s: jax.vmap(lambda d: jnp.stack([e._success(d) for e in envs]))(s.data)
    at_init = goals(state)
    state, _ = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), state, actions)
    return at_init, goals(state), state.data.qpos, state.reward

  at_init, final, qpos, reward = jax.jit(run)(worlds, jnp.asarray(actions))
  at_init, final = np.asarray(at_init), np.asarray(final)
  assert np.all(np.isfinite(np.asarray(qpos)))
  assert not at_init[:2].any()
  assert not final[:2].any()  # random flailing does not put a block in the box
  targets = [suites.problem(SUITE, t).goal[0].args[0] for t in scene_tasks]
  for k, block in enumerate(names):
    expected = np.array([tgt == block for tgt in targets])
    np.testing.assert_array_equal(final[2 + k], expected, err_msg=block)
  # The env's own reward is its task's goal (task 0's target is world 2 + its index).
  np.testing.assert_array_equal(np.asarray(reward) > 0, final[:, 0])


def test_in_box_region_bounds():
  """`In` holds for a block resting in the box and not for one hovering above the walls or
  standing on the table just outside them (eager predicate on C MuJoCo states, no physics)."""
  task = SCENE1[0]
  scene, states = _states(task)
  goal = predicates.GoalChecker(scene, suites.problem(SUITE, task).goal)
  d = mujoco.MjData(scene.mj_model)
  nq, adr = scene.mj_model.nq, scene.entities["red_block_1"].qpos_adr
  base = _inside_box_row(scene, states[0], "red_block_1")
  cases = {0.0: True, blocks.BOX_HEIGHT + 0.01: False}
  for dz, ok in cases.items():
    row = base.copy()
    row[adr + 2] += dz
    init_states.apply_row(scene, row, d)
    assert bool(goal.check_view(predicates.PhysicsView.from_mujoco(d))) == ok, dz
  row = base.copy()
  row[adr:adr + 3] = states[0][nq:nq + 3] + (0.0, 0.11, 0.0225)  # beside the box, on the table
  init_states.apply_row(scene, row, d)
  assert not bool(goal.check_view(predicates.PhysicsView.from_mujoco(d)))


def test_bad_names_raise_naming_them():
  with pytest.raises(KeyError, match="pick_the_green_block"):
    referring.referring_spec("REFERRING_SCENE1_pick_the_green_block_and_place_it_in_the_wooden_box")
  with pytest.raises(KeyError, match="green"):
    blocks.block("green", "green_block_1")


@pytest.mark.slow
def test_expert_puts_the_named_block_in_the_box():
  """The project's scripted expert (box grasp, `In` place) on four states of a three-block task:
  at least three succeed (MJX float32 contacts make single episodes platform-dependent), and the
  distractors stay near where they started, outside the box (it moved the named block only)."""
  from mjx_envs import experts, rollout  # pylint: disable=import-outside-toplevel

  task = SCENE2[1]
  env = mjx_envs.load(f"{SUITE}/{task}", render_cameras=())
  expert = experts.make_expert(env)
  others = [o for o in env.object_names if o != "blue_block_1"]
  fn = rollout.make_rollout(env, expert, max_steps=env.config.episode_length)
  n = 4
  rows = env.init_states[:n]
  result = fn(jnp.asarray(rows, jnp.float32), jnp.arange(n, dtype=jnp.int32),
              jax.random.PRNGKey(0))
  success = np.asarray(result.success)
  assert success.sum() >= n - 1, (success, np.asarray(result.steps))
  box_xy = rows[:, env.mj_model.nq:env.mj_model.nq + 2]
  for o in others:
    adr = env.scene.entities[o].qpos_adr
    end = np.asarray(result.final_state.obs[f"privileged/{o}_pos"])
    # Pads passing a neighbour 5 cm away may nudge it (1.2 cm measured); 3 cm would be a push.
    assert np.abs(end - rows[:, adr:adr + 3]).max() < 0.03, o
    assert np.all(np.abs(end[:, :2] - box_xy).max(-1) > blocks.BOX_INNER_HALF), o  # not in it
