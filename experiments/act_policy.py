"""The trained Say-Dream-Act policy as an ``experiments.evaluate`` policy factory.

A directory written by ``experiments.train_action`` holds the action model's checkpoint
(``ckpt/``) and its model card ``act_model.json``: the ``ActConfig``, the proprio / action
statistics, the text encoder, and where the world model that imagines each task lives. This
module turns it into ``factory(env) -> policy`` for ``mjx_envs.evaluation``:

  python -m experiments.evaluate --suite libero_spatial --policy d4m --checkpoint runs/act

The policy's weights (action model, tokenizer, DiT) are handed to the compiled rollout as an
argument (``params`` / ``bind``, see ``mjx_envs.rollout.Policy``): closed over, a 2B world model
would be baked into the program as constants.
"""

from __future__ import annotations

import functools
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from d4m_jax import text as text_lib
from d4m_jax import video_files
from d4m_jax.act import config as act_config
from d4m_jax.act import dataset as act_data
from d4m_jax.act import imagination
from d4m_jax.act import model as act_model
from d4m_jax.act import normalization
from d4m_jax.act import policy as act_policy
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.data import frames as frames_lib
from d4m_jax.export import checkpoints

CARD = "act_model.json"
CARD_FORMAT = "d4m_jax.act.model_card/1"


def write_card(workdir: str, card: dict) -> str:
  """Writes ``workdir/act_model.json`` atomically; returns its path."""
  path = os.path.join(workdir, CARD)
  video_files.write_json(path, dict(card, format=CARD_FORMAT))
  return path


def read_card(directory: str) -> dict:
  """The model card of a ``train_action`` workdir.

  Raises:
    FileNotFoundError: no card (names the path). ValueError: another format or missing keys.
  """
  path = os.path.join(directory, CARD)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no action-model card; is {directory} an "
                            "experiments.train_action workdir?")
  with open(path) as f:
    card = json.load(f)
  if card.get("format") != CARD_FORMAT:
    raise ValueError(f"{path}: format {card.get('format')!r}, expected {CARD_FORMAT!r}")
  missing = [k for k in ("act_config", "normalizer", "text", "imagination") if k not in card]
  if missing:
    raise ValueError(f"{path}: the card lacks {missing}")
  return card


def make_text_encoder(spec: dict):
  """The text encoder a card describes (``{"kind": "hash", "length": L, "dim": D}``)."""
  spec = dict(spec)
  return text_lib.make_text_encoder(spec.pop("kind"), **spec)


def load_action_model(directory: str, step: int | None = None):
  """``(cfg, normalizer, graphdef, params, card)`` of a ``train_action`` workdir.

  Args:
    directory: the workdir (with ``act_model.json`` and ``ckpt/``).
    step: checkpoint step (default the latest).
  """
  card = read_card(directory)
  cfg = act_config.config_from_dict(card["act_config"], source=os.path.join(directory, CARD))
  norm = normalization.Normalizer.from_json(card["normalizer"], source=os.path.join(directory,
                                                                                    CARD))
  graphdef, abstract = act_model.init_abstract(cfg)
  params, _ = checkpoints.read_param_tree(directory, abstract, step=step)
  return cfg, norm, graphdef, jax.tree.map(jnp.asarray, params), card


def load_imaginer(card: dict, cfg: act_config.ActConfig, *, sampler: str | None = None,
                  num_steps: int | None = None) -> imagination.Imaginer | None:
  """The world model the card names, or None when the model does not use imagination."""
  spec = card["imagination"]
  if not cfg.use_imagination:
    return None
  wm = spec.get("world_model") or {}
  if not wm:
    raise ValueError(f"the action model was trained with imagination source "
                     f"{spec.get('source')!r}, which has no world model to imagine with at "
                     "evaluation time")
  return imaginer_from_spec(wm, cfg, sampler=sampler, num_steps=num_steps)


def imaginer_from_spec(wm: dict, cfg: act_config.ActConfig, *, sampler: str | None = None,
                       num_steps: int | None = None) -> imagination.Imaginer:
  """The ``Imaginer`` of a world-model spec (``train_action.world_model_spec``, as the card
  stores it) making ``cfg``'s keyframes; ``sampler`` / ``num_steps`` override the spec's."""
  icfg = imagination.ImaginerConfig.for_act(
    cfg, num_frames=int(wm["num_frames"]), resolution=tuple(wm["resolution"]),
    sampler=sampler or wm["sampler"], num_steps=int(num_steps or wm["num_steps"]))
  return imagination.Imaginer.from_dirs(wm["tokenizer_dir"], wm["dit_dir"], icfg,
                                        weights=wm.get("weights") or None)


def oracle_table(demos_dir: str, task: str, cfg: act_config.ActConfig) -> dict:
  """The scripted expert's keyframes of one task, keyed by their first frame.

  The oracle ablation evaluates a model with the demo's own keyframes in place of imagination.
  At evaluation time "the demo" of an initial state is the expert's recorded rollout from that
  same state (``experiments.collect`` stores each demo's ``init_index``): its first frame is the
  very render the policy sees at reset (same state, same settle steps, same renderer), so the
  policy finds its demo by the nearest first frame, inside the compiled rollout.

  Args:
    demos_dir: collected demos (``<task>_demo.hdf5`` files).
    task: the env's task name.
    cfg: the action model's config (K, sizes, camera).

  Returns:
    ``{"first": [N, S, S, 3] uint8, "videos": [N, K, Hi, Wi, 3] uint8}`` (S = cfg.image_size).

  Raises:
    FileNotFoundError: no demo file of ``task`` in ``demos_dir``.
  """
  path = os.path.join(demos_dir, f"{task}_demo.hdf5")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"oracle imagination: no demos of {task!r} ({path}); collect them "
                            "with python -m experiments.collect")
  with episodes_lib.open_episodes(path) as eps:
    camera = act_data.camera_key(cfg.imagined_camera)
    oracle = act_data.OracleKeyframes(eps, cfg)
    first = [frames_lib.resize_area(eps.frames(i, camera, [0]), (cfg.image_size,) * 2)[0]
             for i in range(len(eps))]
    videos = [np.asarray(oracle.imagined(i)) for i in range(len(eps))]
  return {"first": np.stack(first), "videos": np.stack(videos)}


def oracle_imagine(table: dict, first_frames, text, rng):
  """``imagine_fn`` of the oracle: the keyframes of the demo whose first frame is nearest."""
  del text, rng
  first = table["first"]
  frames = act_policy.resize_frames(first_frames, first.shape[1]).astype(jnp.float32)
  dist = jnp.mean(jnp.abs(frames[:, None] - first[None].astype(jnp.float32)), axis=(2, 3, 4))
  return table["videos"][jnp.argmin(dist, axis=1)]


class BoundPolicy:
  """A ``D4mPolicy`` rebuilt on whatever (possibly traced) weights it is bound to."""

  def __init__(self, build, params: dict):
    self._build, self.params = build, params
    self._policy = build(params)

  def bind(self, params: dict) -> "BoundPolicy":
    return BoundPolicy(self._build, params)

  def init(self, obs, key):
    return self._policy.init(obs, key)

  def __call__(self, carry, obs, key):
    return self._policy(carry, obs, key)

  def video_panel(self, carry):
    """The imagined keyframes [B, K, Hi, Wi, 3] beside the real frames in evaluation videos
    (the latest imagination when re-imagining); None without imagination."""
    return carry.imagined


def make_factory(directory: str, *, reimagine_every: int = 0, max_steps: int = 0,
                 sampler: str | None = None, num_steps: int | None = None,
                 ensemble: bool = True, step: int | None = None, oracle_demos: str = ""):
  """``factory(env) -> policy`` of a trained action model (and its world model).

  Args:
    directory: a ``train_action`` workdir.
    reimagine_every: re-imagine from the current frame every K policy steps (0: once).
    max_steps: history capacity (0: the env's episode length).
    sampler, num_steps: override the world model's sampler ("student" / "teacher") and steps.
    ensemble: ACT temporal ensembling (else each chunk runs open loop).
    step: action-model checkpoint step (default the latest).
    oracle_demos: imagine with the expert's own keyframes of each initial state, read from
      these collected demos (``oracle_table``), instead of the world model.
  """
  cfg, norm, graphdef, act_params, card = load_action_model(directory, step)
  imaginer = None
  if not oracle_demos:
    imaginer = load_imaginer(card, cfg, sampler=sampler, num_steps=num_steps)
  elif not cfg.use_imagination:
    raise ValueError(f"{directory}: the action model has no imagination to replace with "
                     "--oracle_demos")
  encoder = make_text_encoder(card["text"])
  wm_text = (card["imagination"].get("world_model") or {}).get("text")
  wm_encoder = make_text_encoder(wm_text) if (imaginer is not None and wm_text) else None
  params = {"act": act_params}
  if imaginer is not None:
    params["wm"] = imaginer.params

  def factory(env):
    steps = int(max_steps or env.config.episode_length)
    text = encoder.encode([env.language])[0]
    wm = None if wm_encoder is None else wm_encoder.encode([env.language])[0]
    task_params = dict(params)
    if oracle_demos:
      task_params["oracle"] = jax.tree.map(jnp.asarray, oracle_table(oracle_demos, env.task, cfg))

    def build(p):
      imagine_fn = None
      if imaginer is not None:
        imagine_fn = functools.partial(imaginer.apply, p["wm"])
      elif "oracle" in p:
        imagine_fn = functools.partial(oracle_imagine, p["oracle"])
      return act_policy.D4mPolicy(
        cfg, norm, functools.partial(act_model.predict, graphdef, p["act"]), imagine_fn, text,
        max_steps=steps, reimagine_every=reimagine_every, ensemble=ensemble,
        imagine_text_embedding=wm)

    return BoundPolicy(build, task_params)

  factory.task_agnostic = False
  factory.card = card
  return factory


def describe(factory) -> str:
  """One line about the loaded policy, for the evaluation log."""
  card = factory.card
  cfg = card["act_config"]
  spec = card["imagination"]
  return (f"d4m policy: action model {card.get('preset', '?')} ({cfg['dim_model']} wide, chunk "
          f"{cfg['chunk_size']}), imagination {spec.get('source')}"
          + (f" from {spec['world_model']['dit_dir']}" if spec.get("world_model") else ""))


def card_summary(card: dict) -> dict[str, Any]:
  """The parts of a card worth copying into an evaluation's JSON."""
  return {k: card[k] for k in ("preset", "imagination", "data") if k in card}
