"""BDDL parser: LIBERO syntax in, frozen ProblemSpec out; malformed input names file:line:col."""

import glob
import os

import pytest

from mjx_envs.bddl import BDDLError, Predicate, language_from_filename, parse_bddl, parse_bddl_file
from mjx_envs.bddl.sexpr import read

# A small problem in LIBERO's syntax (written for this test): two regions on the table, a site
# region on a fixture, yaw and rgba fields, a multi-name declaration, a comment.
GOOD = """; a test problem
(define (problem LIBERO_Tabletop_Manipulation)
  (:domain robosuite)
  (:language Put the red mug on the plate)
  (:regions
    (mug_region
      (:target main_table)
      (:ranges ((-0.1 -0.2 0.0 -0.1)))
      (:yaw_rotation ((0.0 1.5)))
      (:rgba (0.5 0.5 0.5 1)))
    (plate_region (:target main_table) (:ranges ((0.1 0.1 0.12 0.12) (0.2 0.2 0.22 0.22))))
    (top_side (:target wooden_cabinet_1)))
  (:fixtures main_table - table wooden_cabinet_1 - wooden_cabinet)
  (:objects mug_1 mug_2 - red_coffee_mug plate_1 - plate)
  (:obj_of_interest mug_1 plate_1)
  (:init
    (On mug_1 main_table_mug_region)
    (on mug_2 wooden_cabinet_1_top_side)   ; LIBERO lower-cases predicate names
    (On plate_1 main_table_plate_region)
    (Open wooden_cabinet_1))
  (:goal (And (On mug_1 plate_1) (Close wooden_cabinet_1))))
"""


def test_parses_every_section():
  spec = parse_bddl(GOOD, "good.bddl")
  assert spec.problem == "LIBERO_Tabletop_Manipulation"
  assert spec.domain == "robosuite"
  assert spec.language == "Put the red mug on the plate"
  assert [r.full_name for r in spec.regions] == [
    "main_table_mug_region", "main_table_plate_region", "wooden_cabinet_1_top_side"]
  mug = spec.regions[0]
  assert mug.ranges == ((-0.1, -0.2, 0.0, -0.1),)
  assert mug.yaw_rotation == ((0.0, 1.5),)
  assert mug.rgba == (0.5, 0.5, 0.5, 1.0)
  assert len(spec.regions[1].ranges) == 2
  assert spec.regions[2].ranges == ()
  assert [(e.name, e.type) for e in spec.fixtures] == [
    ("main_table", "table"), ("wooden_cabinet_1", "wooden_cabinet")]
  # Several names before one "- type" all get that type, in order (the free-joint qpos order).
  assert [(e.name, e.type) for e in spec.objects] == [
    ("mug_1", "red_coffee_mug"), ("mug_2", "red_coffee_mug"), ("plate_1", "plate")]
  assert spec.obj_of_interest == ("mug_1", "plate_1")
  assert spec.init[1] == Predicate("On", ("mug_2", "wooden_cabinet_1_top_side"), 18, 5)
  assert [p.name for p in spec.init] == ["On", "On", "On", "Open"]
  assert [(p.name, p.args) for p in spec.goal] == [
    ("On", ("mug_1", "plate_1")), ("Close", ("wooden_cabinet_1",))]
  assert spec.region("main_table_plate_region").name == "plate_region"


def test_spec_is_frozen_and_hashable():
  spec = parse_bddl(GOOD)
  with pytest.raises(AttributeError):
    spec.language = "x"  # frozen dataclass
  assert hash(spec) == hash(parse_bddl(GOOD))


@pytest.mark.parametrize(
  "text, line, col, needle",
  [
    # unbalanced: the error points at the '(' that never closes
    ("(define (problem P)\n  (:domain robosuite)\n  (:language go", 3, 3, "expected ')'"),
    ("(define (problem P)))", 1, 21, "unexpected ')'"),
    ("define", 1, 1, "expected '('"),
    ("", 1, 1, "file is empty"),
    ("(define (problem P)) (extra)", 1, 22, "expected end of file"),
  ],
)
def test_syntax_errors_name_line_and_column(text, line, col, needle):
  with pytest.raises(BDDLError) as e:
    read(text, "bad.bddl")
  assert e.value.line == line and e.value.col == col, str(e.value)
  assert str(e.value).startswith(f"bad.bddl:{line}:{col}:")
  assert needle in str(e.value)


def _replace(old, new):
  assert old in GOOD
  return GOOD.replace(old, new, 1)


@pytest.mark.parametrize(
  "text, needle",
  [
    (_replace("(On mug_1 plate_1)", "(Above mug_1 plate_1)"), "unknown predicate 'Above'"),
    (_replace("(On mug_1 plate_1)", "(On mug_1)"), "On expects 2 argument(s), got 1"),
    (_replace("(On plate_1 main_table_plate_region)", "(On plate_1 main_table_shelf)"),
     "undeclared name(s) ['main_table_shelf']"),
    (_replace("(:target wooden_cabinet_1)", "(:target wooden_cabinet_9)"),
     "targets 'wooden_cabinet_9', which is not a declared"),
    (_replace("plate_1 - plate)", "plate_1 plate)"), "expected '- <type>'"),
    (_replace("((0.1 0.1 0.12 0.12)", "((0.1 0.1 0.12)"), "a list of 4 numbers, found 3 items"),
    (_replace("((0.1 0.1 0.12 0.12)", "((0.1 abc 0.12 0.12)"), "found 'abc'"),
    (_replace("((0.1 0.1 0.12 0.12)", "((0.3 0.1 0.12 0.12)"), "min > max"),
    (_replace("(:domain robosuite)", "(:domian robosuite)"), "expected a section"),
    (_replace("(:domain robosuite)", ""), "missing required section(s) [':domain']"),
    (_replace("(:goal (And (On mug_1 plate_1) (Close wooden_cabinet_1)))", "(:goal (And))"),
     "at least one predicate"),
    (_replace("mug_1 mug_2 - red_coffee_mug", "mug_1 mug_1 - red_coffee_mug"),
     "declared more than once"),
    (_replace("(:target main_table)\n      (:ranges", "(:ranges"), "expected a (:target"),
  ],
)
def test_malformed_problems_name_the_problem(text, needle):
  with pytest.raises(BDDLError) as e:
    parse_bddl(text, "task.bddl")
  msg = str(e.value)
  assert needle in msg, msg
  assert msg.startswith("task.bddl")


def test_unknown_predicate_error_points_at_it():
  text = _replace("(On mug_1 plate_1)", "(Above mug_1 plate_1)")
  with pytest.raises(BDDLError) as e:
    parse_bddl(text, "t.bddl")
  line = text[: text.index("(Above")].count("\n") + 1
  assert e.value.line == line


def test_parse_file_names_missing_path(tmp_path):
  path = tmp_path / "nope.bddl"
  with pytest.raises(BDDLError) as e:
    parse_bddl_file(path)
  assert str(path) in str(e.value)


def test_parse_file_reports_the_path(tmp_path):
  path = tmp_path / "broken.bddl"
  path.write_text(GOOD.replace("(:objects", "(:objectz"))
  with pytest.raises(BDDLError) as e:
    parse_bddl_file(path)
  assert str(e.value).startswith(f"{path}:")


def test_language_from_filename():
  assert language_from_filename(
    "libero/libero_spatial/pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate.bddl"
  ) == "pick up the black bowl on the stove and place it on the plate"
  # LIBERO-90/10 names carry a scene prefix that task.language drops.
  assert language_from_filename("KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet") == (
    "close the top drawer of the cabinet")


SHIPPED = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "..", "mjx_envs", "tasks",
                                        "bddl_files", "*", "*.bddl")))


def test_all_shipped_files_parse():
  # 4 LIBERO suites x 10 tasks + the 5 colour-referring tasks.
  assert len(SHIPPED) == 45
  for path in SHIPPED:
    spec = parse_bddl_file(path)
    suite = os.path.basename(os.path.dirname(path))
    # Languages and goals of the other suites: test_goal_suite, test_libero_10, test_referring.
    if suite not in ("libero_spatial", "libero_object"):
      continue
    # The two language strings of libero.md section 1 differ for Spatial and Object.
    task_lang = language_from_filename(path)
    assert task_lang.startswith("pick up the ") and spec.language.startswith("Pick the ")
    if suite == "libero_spatial":
      assert spec.goal == (Predicate("On", ("akita_black_bowl_1", "plate_1"), spec.goal[0].line,
                                     spec.goal[0].col),)
      assert len(spec.objects) == 5
    else:
      target = spec.objects[0].name
      assert [(p.name, p.args) for p in spec.goal] == [("In", (target, "basket_1_contain_region"))]
      assert spec.objects[1].type == "basket" and len(spec.objects) == 7
