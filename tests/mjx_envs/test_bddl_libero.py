"""LIBERO's own BDDL layout: parsing its files' quirks, building scenes from them, listing every
missing name at once, and `python -m mjx_envs.bddl check`.

The files are written here in LIBERO's layout (its indentation, its `(:ranges (\\n (...)\\n))`
nesting, float noise such as 0.060000000000000005, the leftover `bowl_drainer_1` regions of every
LIBERO-Goal file, regions in `:obj_of_interest`), built from our shipped Goal problem.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from mjx_envs.bddl import BDDLError, parse_bddl, parse_bddl_file
from mjx_envs.bddl.__main__ import check_file, main
from mjx_envs.objects import UnknownObjectTypeError
from mjx_envs.tasks import scene as scene_lib
from mjx_envs.tasks import suites

GOAL = "libero_goal"


def _num(x: float) -> str:
  # LIBERO's generator writes region bounds as computed floats (centre +- half-width).
  return repr(x + 1e-17 if x == 0.06 else x)


def libero_layout(problem, language=None, extra_regions=(), obj_of_interest=None, goal=None,
                  problem_class=None, fixtures=None, objects=None, init=None) -> str:
  """A problem rendered the way LIBERO's generator lays out its `.bddl` files."""
  out = [f"(define (problem {problem_class or problem.problem})", "  (:domain robosuite)",
         f"  (:language {language or problem.language})", "    (:regions"]
  regions = [(r.name, r.target, r.ranges, r.yaw_rotation) for r in problem.regions]
  for name, target, ranges, yaw in regions + list(extra_regions):
    out += [f"      ({name}", f"          (:target {target})"]
    if ranges:
      out += ["          (:ranges ("]
      out += [f"              ({' '.join(_num(v) for v in row)})" for row in ranges]
      out += ["            )", "          )"]
    if yaw:
      out += ["          (:yaw_rotation ("]
      out += [f"              ({' '.join(repr(v) for v in row)})" for row in yaw]
      out += ["            )", "          )"]
    out += ["      )"]
  out += ["    )", "", "  (:fixtures"]
  out += [f"    {e.name} - {e.type}" for e in problem.fixtures] if fixtures is None else fixtures
  out += ["  )", "", "  (:objects"]
  out += [f"    {e.name} - {e.type}" for e in problem.objects] if objects is None else objects
  out += ["  )", "", "  (:obj_of_interest"]
  out += [f"    {n}" for n in (obj_of_interest or problem.obj_of_interest)]
  out += ["  )", "", "  (:init"]
  out += [f"    ({p.name} {' '.join(p.args)})" for p in problem.init] if init is None else init
  goal = goal or " ".join(f"({p.name} {' '.join(p.args)})" for p in problem.goal)
  out += ["  )", "", "  (:goal", f"    (And {goal})", "  )", "", ")", ""]
  return "\n".join(out)


DRAINER = (("right_region", "bowl_drainer_1", (), ()), ("left_region", "bowl_drainer_1", (), ()))


@pytest.fixture(scope="module")
def shipped():
  return suites.problem(GOAL, "open_the_middle_drawer_of_the_cabinet")


def test_libero_goal_layout_parses_like_our_file_and_keeps_drainer_regions_unbound(shipped):
  text = libero_layout(shipped, extra_regions=DRAINER,
                       obj_of_interest=("wooden_cabinet_1_middle_region",))
  assert "0.060000000000000005" in text  # the float noise LIBERO's files carry
  spec = parse_bddl(text, "open_the_middle_drawer_of_the_cabinet.bddl")
  assert [(r.full_name, r.yaw_rotation) for r in spec.regions] == [
    (r.full_name, r.yaw_rotation) for r in shipped.regions]
  for ours, theirs in zip(shipped.regions, spec.regions):  # equal up to LIBERO's float noise
    np.testing.assert_allclose(theirs.ranges, ours.ranges, rtol=0, atol=1e-12)
  assert (spec.fixtures, spec.objects, spec.language) == (
    shipped.fixtures, shipped.objects, shipped.language)
  assert [(p.name, p.args) for p in spec.init + spec.goal] == [
    (p.name, p.args) for p in shipped.init + shipped.goal]
  assert spec.obj_of_interest == ("wooden_cabinet_1_middle_region",)  # a region, as LIBERO writes
  assert [r.full_name for r in spec.unbound_regions] == [
    "bowl_drainer_1_right_region", "bowl_drainer_1_left_region"]
  # With the suite's other goals (which decide the contacts kept) it builds our shared Goal scene:
  # unbound regions add nothing.
  built = scene_lib.build_scene(spec, suites.problems(GOAL))
  ours = suites.scene(GOAL, "open_the_middle_drawer_of_the_cabinet")
  assert (built.mj_model.nq, built.mj_model.nsite) == (ours.mj_model.nq, ours.mj_model.nsite)
  assert built.contact_report() == ours.contact_report()


def test_a_predicate_on_an_unbound_region_names_it_and_why(shipped):
  text = libero_layout(shipped, extra_regions=DRAINER,
                       goal="(On akita_black_bowl_1 bowl_drainer_1_right_region)")
  with pytest.raises(BDDLError) as e:
    parse_bddl(text, "drainer.bddl")
  msg = str(e.value)
  assert msg.startswith("drainer.bddl:") and "['bowl_drainer_1_right_region']" in msg
  assert "targets 'bowl_drainer_1', which is not a declared fixture or object" in msg
  with pytest.raises(BDDLError, match="obj_of_interest.*'bowl_drainer_1_left_region'"):
    parse_bddl(libero_layout(shipped, extra_regions=DRAINER,
                             obj_of_interest=("bowl_drainer_1_left_region",)))


def test_kitchen_problem_class_builds_on_the_tabletop_arena(shipped):
  """LIBERO_Kitchen_Tabletop_Manipulation has the tabletop's table (libero.md section 2); its
  regions target `kitchen_table`."""
  text = libero_layout(shipped, problem_class="LIBERO_Kitchen_Tabletop_Manipulation")
  text = text.replace("main_table", "kitchen_table").replace("- table", "- kitchen_table")
  scene = scene_lib.build_scene(parse_bddl(text, "kitchen.bddl"))
  assert scene.arena_kind == "tabletop" and scene.entities["kitchen_table"].kind == "arena"
  site = scene.sites["kitchen_table_stove_front_region"]
  assert site.parent is None and site.size[:2] == pytest.approx((0.04, 0.04))
  assert scene.mj_model.nq == suites.scene(GOAL, "turn_on_the_stove").mj_model.nq


def _living_room(shipped) -> str:
  """A living-room-like file of a problem class we lack (a LIBERO fork's coffee table): its arena,
  table, a white bowl, a yellow book and a lid site are missing; the cabinet lost its init region."""
  text = libero_layout(
    shipped, problem_class="LIBERO_Coffee_Table_Manipulation",
    extra_regions=(("lid_region", "wooden_cabinet_1", (), ()),),
    objects=["    white_bowl_1 - white_bowl", "    yellow_book_1 - yellow_book",
             "    akita_black_bowl_1 - akita_black_bowl", "    cream_cheese_1 - cream_cheese",
             "    wine_bottle_1 - wine_bottle", "    plate_1 - plate"],
    init=[f"    ({p.name} {' '.join(p.args)})" for p in shipped.init
          if p.args[0] != "wooden_cabinet_1"]
    + ["    (On white_bowl_1 main_table_plate_region)",
       "    (On yellow_book_1 main_table_plate_region)"])
  return text.replace("main_table - table", "main_table - coffee_table")


def test_every_missing_name_is_listed_in_one_error_before_anything_is_built(shipped, monkeypatch):
  spec = parse_bddl(_living_room(shipped), "living_room.bddl")

  def never(*_):
    raise AssertionError("the arena was built although names were missing")

  monkeypatch.setattr(scene_lib.arena, "make_arena", never)
  with pytest.raises(scene_lib.MissingNamesError) as e:
    scene_lib.build_scene(spec)
  err = e.value
  assert isinstance(err, scene_lib.SceneError) and isinstance(err, UnknownObjectTypeError)
  assert err.report.problem_class == "LIBERO_Coffee_Table_Manipulation"
  assert err.missing == ["coffee_table", "white_bowl", "yellow_book"]
  assert err.report.sites == ("wooden_cabinet_1_lid_region",)
  assert err.report.unplaced == ("wooden_cabinet_1",)
  msg = str(err)
  assert msg.startswith("living_room.bddl: cannot build the scene:")
  for name in err.report.names():
    assert name in msg
  assert scene_lib.find_missing(spec) == err.report


def test_check_command_reports_each_file(tmp_path, shipped, capsys):
  good = tmp_path / "open_the_middle_drawer_of_the_cabinet.bddl"
  good.write_text(libero_layout(shipped, extra_regions=DRAINER))
  missing = tmp_path / "LIVING_ROOM_SCENE9_put_the_mugs_on_the_plate.bddl"
  missing.write_text(_living_room(shipped))
  broken = tmp_path / "broken.bddl"
  broken.write_text(libero_layout(shipped).replace("(:goal", "(:gaol"))

  assert main(["check", str(good), str(missing), str(broken)]) == 1
  out = capsys.readouterr().out.splitlines()
  rows = {line.split()[0]: line.split(None, 3)[1:] for line in out[1:4]}
  assert rows[good.name] == ["yes", "yes", "-"]
  assert rows[missing.name][:2] == ["yes", "no"]
  assert rows[missing.name][2] == ("LIBERO_Coffee_Table_Manipulation, coffee_table, white_bowl, "
                                   "yellow_book, wooden_cabinet_1_lid_region, wooden_cabinet_1")
  assert rows[broken.name] == ["no", "no", "-"]
  text = "\n".join(out)
  assert "1/3 built" in text and "expected a section" in text
  assert f"{good}: unbound region(s) ignored: bowl_drainer_1_right_region" in text
  assert check_file(str(good)).built and not check_file(str(missing)).built


def test_check_command_runs_as_a_module_on_the_shipped_goal_files():
  files = [suites.bddl_path(GOAL, t) for t in suites.get_suite(GOAL).tasks]
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  res = subprocess.run([sys.executable, "-m", "mjx_envs.bddl", "check", *files], cwd=root,
                       capture_output=True, text=True, timeout=300, check=False)
  assert res.returncode == 0, res.stdout + res.stderr
  assert "10/10 built" in res.stdout
  assert all(parse_bddl_file(f).problem == "LIBERO_Tabletop_Manipulation" for f in files)
