"""LIBERO objects and fixtures as primitive compounds, and the registry that builds them.

  model = make_object("akita_black_bowl", "akita_black_bowl_1")
  body = model.add_to(spec, pos=(0.0, 0.2, 0.9))

`require_types` checks a whole scene's types at once and names every unknown one.
"""

from __future__ import annotations

from typing import Callable, Iterable

from mjx_envs.objects import (
  blocks,
  fixtures,
  groceries,
  kitchen,
  kitchenware,
  study,
  tabletop,
  white_cabinet,
)
from mjx_envs.objects.base import Articulation, Geom, ObjectModel, Site

# BDDL type name -> builder(instance_name). `table` and `floor` are arena fixtures (made by
# `mjx_envs.arena.make_arena`), so they are listed in ARENA_FIXTURES instead.
OBJECT_TYPES: dict[str, Callable[[str], ObjectModel]] = {
  "akita_black_bowl": tabletop.akita_black_bowl,
  "plate": tabletop.plate,
  "glazed_rim_porcelain_ramekin": tabletop.glazed_rim_porcelain_ramekin,
  "cookies": tabletop.cookies,
  # Articulated fixtures with pullable handles and a turnable knob (LIBERO-Goal needs them; the
  # Spatial scene shares them).
  "wooden_cabinet": fixtures.wooden_cabinet,
  "flat_stove": fixtures.flat_stove,
  "microwave": fixtures.microwave,
  "wine_rack": fixtures.wine_rack,
  "wine_bottle": kitchen.wine_bottle,
  "basket": groceries.basket,
  "alphabet_soup": groceries.alphabet_soup,
  "tomato_sauce": groceries.tomato_sauce,
  "cream_cheese": groceries.cream_cheese,
  "butter": groceries.butter,
  "chocolate_pudding": groceries.chocolate_pudding,
  "milk": groceries.milk,
  "orange_juice": groceries.orange_juice,
  "ketchup": groceries.ketchup,
  "bbq_sauce": groceries.bbq_sauce,
  "salad_dressing": groceries.salad_dressing,
  # Referring suite (`mjx_envs.tasks.referring`): single-colour blocks and a wooden box fixture.
  "red_block": blocks.red_block,
  "blue_block": blocks.blue_block,
  "yellow_block": blocks.yellow_block,
  "wooden_box": blocks.wooden_box,
  # LIBERO-10 (kitchen, living-room and study scenes).
  "porcelain_mug": kitchenware.porcelain_mug,
  "white_yellow_mug": kitchenware.white_yellow_mug,
  "red_coffee_mug": kitchenware.red_coffee_mug,
  "moka_pot": kitchenware.moka_pot,
  "chefmate_8_frypan": kitchenware.chefmate_8_frypan,
  "white_cabinet": white_cabinet.white_cabinet,
  "desk_caddy": study.desk_caddy,
  "black_book": study.black_book,
}
# Arena fixture type -> the arena kind that has it. LIBERO's kitchen table is the tabletop arena's
# table (same size and height, libero.md section 2).
ARENA_FIXTURES = {"table": "tabletop", "kitchen_table": "tabletop", "floor": "floor",
                  "living_room_table": "living_room", "study_table": "study"}


class UnknownObjectTypeError(KeyError):
  """One or more BDDL types have no builder; the message lists all of them."""

  def __init__(self, missing: list[str], context: str = ""):
    self.missing = missing
    where = f"{context}: " if context else ""
    super().__init__(
      f"{where}unknown object type(s) {missing}; known types: "
      f"{sorted(OBJECT_TYPES) + sorted(ARENA_FIXTURES)}")

  def __str__(self) -> str:  # KeyError would quote the whole message
    return self.args[0]


def require_types(type_names: Iterable[str], context: str = "") -> None:
  """Raises `UnknownObjectTypeError` naming every type in `type_names` that cannot be built."""
  missing = sorted({t for t in type_names if t not in OBJECT_TYPES and t not in ARENA_FIXTURES})
  if missing:
    raise UnknownObjectTypeError(missing, context)


def make_object(type_name: str, name: str) -> ObjectModel:
  """Builds the model of one object or fixture instance.

  Args:
    type_name: the BDDL type, e.g. `plate`.
    name: the instance name, e.g. `plate_1`.

  Returns:
    An `ObjectModel`; call `.add_to(spec, pos, quat)` to put it in a scene.

  Raises:
    UnknownObjectTypeError: when `type_name` has no builder (arena fixtures `table`/`floor`
      included: those come from `make_arena`).
  """
  if type_name not in OBJECT_TYPES:
    raise UnknownObjectTypeError([type_name])
  return OBJECT_TYPES[type_name](name)


__all__ = [
  "ARENA_FIXTURES",
  "Articulation",
  "Geom",
  "OBJECT_TYPES",
  "ObjectModel",
  "Site",
  "UnknownObjectTypeError",
  "make_object",
  "require_types",
]
