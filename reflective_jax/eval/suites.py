"""Evaluation suites (paper App. C): named sets of perturbation categories over the task
registry, with their horizons, and the deterministic episode instances.

  nominal    no perturbation (the LIBERO-like in-distribution testbed).
  plus       the seven LIBERO-Plus categories: Camera, Robot (initial state), Language
             (paraphrase), Light, Background, Noise, Layout; at the ``train`` level of
             each family, as LIBERO-Plus evaluates on the distribution its training set
             was drawn from.
  plus-hard  LIBERO-Plus-Hard: Camera-dagger (all cameras) and Rob. Calib-dagger (a
             hidden command bias), at the ``heldout`` level (ranges disjoint from the
             training ones, see ``envs.perturb``).
  calib      the identifiable calibration suite: proprio reports the achieved pose, so
             no single frame shows the bias (``SuiteConfig.proprio_frame``); grasp tasks
             only (pick-place and stacking; pushing barely depends on the bias);
             nominal, Rob. Calib-dagger (``robot_calib_wide``) at the ``hard`` level
             (20-30 mm per axis, inside the training range: fresh instances), the same
             at ``heldout`` (30-40 mm: extrapolation, reported apart), and Camera-dagger
             at ``hard`` (the top third of its training ranges); horizon 160 steps, the
             generator's episode limit, so no policy runs longer than its demonstrations.

Which proprio each suite uses: ``nominal``, ``plus`` and ``plus-hard`` the believed pose
(the first design, kept so earlier results reproduce; with no bias both frames agree),
``calib`` the achieved pose (the bias is identifiable only from context).

Instance (task t, rollout r) of a category is a pure function of (t, r, family, level):
the perturbation is ``perturb.for_episode(NAMESPACE, t, r, family, level)`` and the
reset and policy keys fold fixed constants into ``perturb.episode_key(NAMESPACE, t, r)``.
The namespace differs from the data generator's, and is shared by all categories, so
every method and every category sees the same initial layouts for (t, r).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from reflective_jax.envs import perturb, suite as suite_lib, tasks
from reflective_jax.eval.rollout import Episodes

NAMESPACE = "tabletop-eval"
_RESET_FOLD, _POLICY_FOLD = 1000, 1001


@dataclasses.dataclass(frozen=True)
class Category:
  name: str       # CLI / JSON name
  label: str      # table column
  family: str     # perturb family ("none" for nominal)
  level: str = "train"


@dataclasses.dataclass(frozen=True)
class EvalSuite:
  name: str
  title: str
  categories: tuple[Category, ...]
  horizon: int    # environment steps per episode
  proprio_frame: str = "believed"   # SuiteConfig.proprio_frame of the environment
  task_names: tuple[str, ...] = ()  # the default task set (empty: all tasks)

  @property
  def category_names(self) -> tuple[str, ...]:
    return tuple(c.name for c in self.categories)


_PLUS = (Category("camera", "Camera", "camera"), Category("robot", "Robot", "robot_init"),
         Category("language", "Lang", "language"), Category("light", "Light", "light"),
         Category("background", "Bg", "background"), Category("noise", "Noise", "noise"),
         Category("layout", "Layout", "layout"))
_HARD = (Category("camera_dagger", "Camera†", "camera_dagger", "heldout"),
         Category("robot_calib_dagger", "Rob. Calib†", "robot_calib_dagger", "heldout"))

GRASP_TASKS = tuple(t.name for t in tasks.TASKS if t.kind in ("pick_place", "stack"))
_CALIB = (Category("nominal", "Nominal", "none"),
          Category("calib_hard", "Rob. Calib† (hard)", "robot_calib_wide", "hard"),
          Category("calib_extrap", "Rob. Calib† (extrapolation)", "robot_calib_wide", "heldout"),
          Category("camera_hard", "Camera† (hard)", "camera_dagger", "hard"))

SUITES: dict[str, EvalSuite] = {
    "nominal": EvalSuite("nominal", "Nominal", (Category("nominal", "Nominal", "none"),), 200),
    "plus": EvalSuite("plus", "LIBERO-Plus", _PLUS, 240),
    "plus-hard": EvalSuite("plus-hard", "LIBERO-Plus-Hard", _HARD, 240),
    "calib": EvalSuite("calib", "Identifiable calibration shift", _CALIB, 160, "achieved",
                       GRASP_TASKS),
}
# Canonical column order across suites (paper Table 2).
CATEGORY_ORDER: tuple[str, ...] = tuple(dict.fromkeys(c.name for s in SUITES.values()
                                                      for c in s.categories))


def get_suite(name: str, categories: Sequence[str] | None = None, level: str | None = None,
              horizon: int | None = None) -> EvalSuite:
  """Suite ``name``, optionally restricted to ``categories``, with the level and horizon
  overridden. Unknown names raise listing the valid ones."""
  if name not in SUITES:
    raise ValueError(f"unknown eval suite {name!r}; valid: {sorted(SUITES)}")
  s = SUITES[name]
  cats = s.categories
  if categories:
    bad = [c for c in categories if c not in s.category_names]
    if bad:
      raise ValueError(f"unknown categories {bad} for suite {name!r}; valid: {list(s.category_names)}")
    cats = tuple(c for c in cats if c.name in categories)
  if level is not None:
    if level not in perturb.LEVELS:
      raise ValueError(f"unknown perturbation level {level!r}; valid: {perturb.LEVELS}")
    cats = tuple(dataclasses.replace(c, level=level) for c in cats)
  if horizon is not None and horizon < 1:
    raise ValueError(f"horizon must be >= 1 environment step, got {horizon}")
  return dataclasses.replace(s, categories=cats, horizon=horizon or s.horizon)


def environment(suite: EvalSuite, image_size: int = 64) -> suite_lib.Suite:
  """The MJX environment ``suite`` runs in (its proprio frame, ``image_size`` renders)."""
  return suite_lib.make(image_size, proprio_frame=suite.proprio_frame)


def check_environment(suite: EvalSuite, env: suite_lib.Suite) -> None:
  """Refuses an environment built for another proprio frame than the suite's."""
  if env.config.proprio_frame != suite.proprio_frame:
    raise ValueError(f"suite {suite.name!r} runs with proprio_frame={suite.proprio_frame!r}, the "
                     f"environment passed has {env.config.proprio_frame!r} (build it with "
                     "suites.environment(suite))")


def resolve_tasks(task_names: Sequence[str] | None,
                  suite: EvalSuite | None = None) -> tuple[int, ...]:
  """Task ids for names (if None: the suite's default task set, else all tasks); unknown
  names list the valid ones."""
  if not task_names and suite is not None and suite.task_names:
    task_names = suite.task_names
  if not task_names:
    return tuple(range(len(tasks.TASKS)))
  return tuple(tasks.TASK_NAMES.index(tasks.get_task(n).name) for n in task_names)


@dataclasses.dataclass(frozen=True)
class Instance:
  """One episode of the evaluation: host-side metadata for the report."""
  category: str
  task_id: int
  rollout_id: int
  instruction: str


def instances(suite: EvalSuite, task_ids: Sequence[int], episodes_per_task: int,
              first_rollout: int = 0) -> list[Instance]:
  """Every (category, task, rollout) of the evaluation, category-major."""
  if episodes_per_task < 1:
    raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
  out = []
  for cat in suite.categories:
    tid = np.repeat(np.asarray(task_ids, np.int32), episodes_per_task)
    rid = np.tile(np.arange(first_rollout, first_rollout + episodes_per_task, dtype=np.int32),
                  len(task_ids))
    para = np.zeros(len(tid), np.int32)
    if cat.family == "language":
      para = np.asarray(_perturbations(cat, tid, rid).paraphrase)
    out += [Instance(cat.name, int(t), int(r), tasks.TASKS[int(t)].instruction(int(p)))
            for t, r, p in zip(tid, rid, para)]
  return out


def _perturbations(cat: Category, task_ids, rollout_ids) -> perturb.Perturbation:
  fn = lambda t, r: perturb.for_episode(NAMESPACE, t, r, cat.family, cat.level)
  return jax.jit(jax.vmap(fn))(jnp.asarray(task_ids), jnp.asarray(rollout_ids))


def make_episodes(suite: EvalSuite, batch: Sequence[Instance], policy) -> Episodes:
  """The batched ``Episodes`` of ``batch`` (any mix of the suite's categories)."""
  cats = {c.name: c for c in suite.categories}
  tid = np.array([i.task_id for i in batch], np.int32)
  rid = np.array([i.rollout_id for i in batch], np.int32)
  pert = jax.tree.map(lambda x: jnp.zeros((len(batch),) + x.shape, x.dtype), perturb.nominal())
  for name in dict.fromkeys(i.category for i in batch):
    sel = np.array([i.category == name for i in batch])
    p = _perturbations(cats[name], tid[sel], rid[sel])
    pert = jax.tree.map(lambda a, b: a.at[np.flatnonzero(sel)].set(b), pert, p)
  keys = jax.vmap(lambda t, r: perturb.episode_key(NAMESPACE, t, r))(jnp.asarray(tid), jnp.asarray(rid))
  fold = lambda c: jax.vmap(lambda k: jax.random.fold_in(k, c))(keys)
  return Episodes(task=tasks.stack_specs([tasks.TASKS[int(t)] for t in tid]), perturbation=pert,
                  reset_key=fold(_RESET_FOLD), policy_key=fold(_POLICY_FOLD),
                  prepared=policy.prepare([i.instruction for i in batch]))


def perturbation_dicts(suite: EvalSuite, batch: Sequence[Instance]) -> list[dict]:
  """JSON descriptions of each instance's hidden perturbation (for the report)."""
  cats = {c.name: c for c in suite.categories}
  out = []
  for inst in batch:
    c = cats[inst.category]
    p = perturb.for_episode(NAMESPACE, inst.task_id, inst.rollout_id, c.family, c.level)
    out.append(perturb.to_dict(p, c.family, c.level))
  return out
