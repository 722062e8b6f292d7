"""Grasp choice that also looks at the place, for places into what a drawer or a door shuts.

  skill = PlaceAwareGrasp(scripted.ScriptedExpert(spec, config))

`scripted.ScriptedExpert` chooses its grasp candidate at `init` by the clearance of the pads and
the palm from what stands around the object where it is picked. The hand keeps its yaw and its
offset from the object until it lets go, so the same candidate also decides where the palm is at
the place. Into a region a fixture encloses that matters: on LIBERO-10 task 3 ("put the black bowl
in the bottom drawer") the rim grasp on the bowl's wall towards the cabinet put the palm capsule
(20 cm along the fingers) over the cabinet, which stopped the lowering 13 cm above the drawer's
floor; the dropped bowl bounced out of the drawer (states 0 and 2 of the first four), while grasps
with the fingers along the cabinet's front went down into it.

`PlaceAwareGrasp` re-chooses the candidate when the skill starts: each candidate is scored with
`ScriptedExpert.grasp_scores` twice, at the pick (as the expert does) and moved rigidly with the
object to the place target, and the candidate whose worse score is best wins (ties: the expert's
own order). The wrapped expert is otherwise unchanged.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from mjx_envs.experts import grasps
from mjx_envs.experts.skills import Batched


class PlaceAwareGrasp(Batched):
  """`scripted.ScriptedExpert` whose grasp candidate also clears the place (module docstring).

  Args:
    expert: the wrapped `ScriptedExpert`.
  """

  def __init__(self, expert: Any):
    self.expert = expert
    self.spec = expert.spec
    self.name = getattr(expert, "name", type(expert).__name__)

  def scores(self, obs) -> tuple[Any, Any]:
    """([K] scores at the pick, [K] scores at the place) of the grasp candidates in one world."""
    s = self.spec
    obj_pos, obj_quat = obs[f"privileged/{s.obj}_pos"], obs[f"privileged/{s.obj}_quat"]
    points, axes = grasps.candidate_grasps(s.grasp, obj_pos, obj_quat)
    pick = self.expert.grasp_scores(obs, obj_pos, points, axes)
    # Where the object's origin is let go (the expert's own place rule).
    place_xy, place_z = self.expert.place_target(
      obs, float(s.grasp.points[0, 2]))
    place = jnp.concatenate([place_xy, jnp.reshape(place_z, (1,))])
    moved = points - obj_pos + place
    # (`toward` is the place itself here: no carry direction, as for every non-neck grasp.)
    at_place = self.expert.grasp_scores(obs, place, moved, axes, closed=True)
    return pick, at_place

  def init_single(self, obs, key=None):
    carry = self.expert.init_single(obs, key)
    pick, at_place = self.scores(obs)
    return carry.replace(candidate=jnp.argmax(jnp.minimum(pick, at_place)).astype(jnp.int32))

  def step_single(self, carry, obs, key):
    return self.expert.step_single(carry, obs, key)
