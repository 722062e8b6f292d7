"""Stage planning from a task's goal and scene, and `make_expert` for any LIBERO-style task.

  stages = plan_stages(env.problem, env.scene)  # e.g. (Stage("open", "..._top_region"),
                                                 #       Stage("pick_place", "akita_black_bowl_1",
                                                 #             "..._top_region", goal_index=0))
  expert = make_expert(env)    # ScriptedExpert for one pick-and-place, else a SequenceExpert

Rules (one stage per goal predicate, in goal order, plus what the scene requires first):
- `Open` / `Close` of a drawer region or a fixture -> "open" / "close" (`articulated.drawer_skill`
  for a drawer region, `door.door_skill` for a fixture's hinged door); `Turnon` / `Turnoff` of a
  fixture -> "turn_on" / "turn_off". A predicate the problem's `:init` already states (LIBERO-10's
  stove that starts on) gets no stage.
- `On` / `In` (object, target): "pick_place" when the object can be grasped
  (`grasps.grasp_set`), else "push" onto a table region (LIBERO-Goal's plate).
- A place into a region that an articulation shuts (a drawer's region, a region of a fixture with
  a door) is preceded by "open" of it unless `:init` states it open or an earlier stage opens it:
  LIBERO-Goal's "open the top drawer and put the bowl inside" has only `In` as its goal.
- "close" of a drawer / fixture comes after every place into it, whatever the goal's order
  (LIBERO-10 writes `Close` before `In` for "put the bowl in the drawer and close it").

`make_expert` sends two places into one region site to its two sides (`shared_region`: both
groceries in the basket, both moka pots on the stove), and an `In` place into a slot narrower than
the object's length to `reorient.slot_place_skill`, which turns it in the hand (the book). A
pick-and-place into what a drawer or door shuts chooses its grasp for the place too
(`place_grasp.PlaceAwareGrasp`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from mjx_envs.experts import (articulated, door, grasps, place_grasp, push, reorient, scripted,
                              shared_region, transit)
from mjx_envs.experts.config import ExpertConfig
from mjx_envs.experts.sequence import SequenceExpert
from mjx_envs.experts.spec import task_spec
from mjx_envs.tasks import libero_env, predicates

KINDS = ("pick_place", "push", "open", "close", "turn_on", "turn_off")
_ARTICULATION = {"Open": "open", "Close": "close", "Turnon": "turn_on", "Turnoff": "turn_off"}


@dataclasses.dataclass(frozen=True)
class Stage:
  """One stage of a plan.

  Attributes:
    kind: one of `KINDS`.
    target: the object moved (pick_place, push), else the region site or fixture acted on.
    place: where the object goes (pick_place, push): an object or a region site; else "".
    goal_index: the goal predicate this stage achieves; -1 for a prerequisite.
  """

  kind: str
  target: str
  place: str = ""
  goal_index: int = -1


def _graspable(scene, obj: str) -> bool:
  try:
    grasps.grasp_set(scene.object_models[obj])
  except ValueError:
    return False
  return True


def _shutter(scene, region: str) -> str | None:
  """The Open/Close argument that shuts `region` (the drawer region itself, or the fixture whose
  door encloses it), or None when nothing can shut it."""
  site = scene.sites.get(region)
  if site is None:
    return None
  if site.joint_names:
    return region
  parent = scene.entities.get(site.parent) if site.parent else None
  if parent is not None and any(_kind(j) == "door" for j in parent.joint_names):
    return site.parent
  return None


def _kind(joint: str) -> str:
  try:
    return predicates.joint_kind(joint)
  except predicates.PredicateError:
    return ""


def _shuts(scene, closed: str, place: str) -> bool:
  return _shutter(scene, place) == closed if place in scene.sites else False


def plan_stages(problem, scene) -> tuple[Stage, ...]:
  """The stages that achieve `problem.goal` in `scene` (rules in the module docstring).

  Raises:
    ValueError: a predicate no skill handles (naming the task file and the predicate).
  """
  init = {(p.name, tuple(p.args)) for p in problem.init}
  stages: list[Stage] = []
  for i, p in enumerate(problem.goal):
    args = tuple(p.args)
    if p.name in _ARTICULATION and len(args) == 1:
      if (p.name, args) not in init:
        stages.append(Stage(_ARTICULATION[p.name], args[0], goal_index=i))
      continue
    if p.name not in ("On", "In") or len(args) != 2:
      raise ValueError(f"{problem.source}: no skill for goal predicate {p.name}{args}")
    obj, place = args
    if obj not in scene.object_models or not scene.object_models[obj].movable:
      raise ValueError(f"{problem.source}: {p.name}{args}: {obj!r} is not a movable object")
    shutter = _shutter(scene, place)
    opened = any(s.kind == "open" and s.target == shutter for s in stages)
    if shutter is not None and ("Open", (shutter,)) not in init and not opened:
      stages.append(Stage("open", shutter))
    if _graspable(scene, obj):
      stages.append(Stage("pick_place", obj, place, i))
    elif place in scene.sites and scene.sites[place].parent is None:
      stages.append(Stage("push", obj, place, i))
    else:
      raise ValueError(f"{problem.source}: {p.name}{args}: {obj!r} is too wide to grasp and "
                       f"{place!r} is not a table region it could be pushed into")
  # Closing comes after every place into what it closes.
  ordered = list(stages)
  for s in stages:
    if s.kind != "close":
      continue
    later = [j for j, t in enumerate(ordered)
             if t.kind in ("pick_place", "push") and _shuts(scene, s.target, t.place)]
    if later and ordered.index(s) < max(later):
      ordered.remove(s)
      ordered.insert(max(later), s)
  return tuple(ordered)


def build_skill(env: Any, stage: Stage, config: ExpertConfig):
  """The skill of one stage (`skills.MoveSkill` or `scripted.ScriptedExpert`)."""
  scene = env.scene
  if stage.kind == "pick_place":
    if _turns(env, stage):
      return reorient.slot_place_skill(scene, stage.target, stage.place, _target_key(env, stage),
                                       config)
    expert = scripted.ScriptedExpert(task_spec(env, goal_index=stage.goal_index), config)
    # Into what a drawer or a door shuts, the palm must fit at the place too.
    return place_grasp.PlaceAwareGrasp(expert) if _shutter(scene, stage.place) else expert
  if stage.kind == "push":
    return push.push_skill(scene, stage.target, stage.place, _target_key(env, stage), config)
  if stage.kind in ("open", "close"):
    if stage.target in scene.sites:
      return articulated.drawer_skill(scene, stage.target, stage.kind == "open", config)
    return door.door_skill(scene, stage.target, stage.kind == "close", config)
  if stage.kind in ("turn_on", "turn_off"):
    return articulated.knob_skill(scene, stage.target, stage.kind == "turn_on", config)
  raise ValueError(f"unknown stage kind {stage.kind!r} (expected one of {KINDS})")


def _target_key(env: Any, stage: Stage) -> str:
  """Observation stem (`privileged/<key>_pos`) of the place of the goal `stage` achieves."""
  return libero_env.goal_target_key(len(env.problem.goal), stage.goal_index)


def _turns(env: Any, stage: Stage) -> bool:
  """An `In` place that needs the object turned in the hand (`reorient.needs_turn`)."""
  return (stage.kind == "pick_place" and env.problem.goal[stage.goal_index].name == "In"
          and reorient.needs_turn(env.scene, stage.target, stage.place))


def make_expert(env: Any, config: ExpertConfig | None = None, **overrides: Any):
  """The scripted expert of a task env: `scripted.ScriptedExpert` for a single pick-and-place,
  else a `SequenceExpert` over `plan_stages`, with a `transit.clear_skill` before every
  pick-and-place or push that follows another stage.

  Args:
    env: a `LiberoTaskEnv` (wrappers are unwrapped) whose observations include `privileged/...`.
    config: an `ExpertConfig` (default: `ExpertConfig()`).
    **overrides: config fields to replace, e.g. `randomize=False`.

  Raises:
    ValueError: a goal no skill handles, or an env OSC scale that differs from the expert's.
  """
  base = getattr(env, "unwrapped", env)
  stages = plan_stages(base.problem, base.scene)
  if (len(stages) == 1 and stages[0].kind == "pick_place" and len(base.problem.goal) == 1
      and not _turns(base, stages[0])):
    return scripted.make_expert(env, config, **overrides)
  base, config = scripted.expert_config_for(env, config, **overrides)
  staged = _spread_shared_places(base, stages, [build_skill(base, s, config) for s in stages])
  skills, names = [], []
  for k, s in enumerate(stages):
    if k > 0 and s.kind in ("pick_place", "push"):
      # Up and over what the previous stage left the hand next to (done at once if nothing is).
      skills.append(transit.clear_skill(base.scene, s.target, config))
      names.append(f"clear:{s.target}")
    skills.append(staged[k])
    names.append(f"{s.kind}:{s.target}")
  moved = [s.target for s in stages if s.kind in ("pick_place", "push")]
  return SequenceExpert(tuple(skills), record_obj=moved[0] if moved else "goal_object",
                        names=tuple(names))


def _spread_shared_places(env: Any, stages: tuple[Stage, ...], skills: list) -> list:
  """Wraps two pick-and-place stages into the same region site in `shared_region.OffsetPlace`,
  the first to the region's far side from the second object, the second to its near side."""
  sites = env.scene.sites
  places = [i for i, s in enumerate(stages) if s.kind == "pick_place" and s.place in sites]
  for place in dict.fromkeys(stages[i].place for i in places):
    pair = [i for i in places if stages[i].place == place]
    if len(pair) != 2:  # one place: the centre; three or more: no LIBERO task, left as is
      continue
    objects = (stages[pair[0]].target, stages[pair[1]].target)
    spread = shared_region.spread_for(env.scene, objects, sites[place].size)
    for i, sign in zip(pair, (-1.0, 1.0)):
      skills[i] = shared_region.OffsetPlace(skills[i], _target_key(env, stages[i]), objects[1],
                                            spread, sign)
  return skills
