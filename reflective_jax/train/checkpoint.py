"""Checkpoints of a run directory, with orbax's ``CheckpointManager``.

Run directory::

  RUN_DIR/config.json           the resolved TrainConfig (also inside every checkpoint)
  RUN_DIR/norm_stats.json       the normalisation statistics the policy is trained with
  RUN_DIR/metrics.jsonl, tb/    metrics (train.metrics)
  RUN_DIR/checkpoints/STEP/     items: params, train_state (step, opt_state), ema_params
                                (with EMA only), data (iterator state), config, norm_stats

Saves are asynchronous (``wait`` before reading them) and keep the newest ``keep``.
Params and their EMA are items of their own, so ``load_for_inference`` restores either
without building the optimizer (the EMA by default when the run keeps one). A resumed run
must have the same config as the checkpoint's, up to ``config.RESUMABLE`` fields;
otherwise it is refused, naming the fields.
"""

from __future__ import annotations

import json
import os
import shutil

import grain
import jax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from reflective_jax.data import stats as stats_lib
from reflective_jax.model import params as P
from reflective_jax.model import policy
from reflective_jax.train import config as config_lib
from reflective_jax.train import package

CKPT_DIR = "checkpoints"
ITEMS = ("params", "train_state", "ema_params", "data", "config", "norm_stats")
_RUN_FILES = ("config.json", "norm_stats.json", "metrics.jsonl", "tb", CKPT_DIR)


def _is_grain_iterator(it) -> bool:
  return isinstance(it, grain.DatasetIterator)


def _data_save(it):
  return grain.checkpoint.CheckpointSave(it) if _is_grain_iterator(it) else ocp.args.JsonSave(it.get_state())


def existing_steps(run_dir: str) -> list[int]:
  path = os.path.join(run_dir, CKPT_DIR)
  if not os.path.isdir(path):
    return []
  return sorted(int(d) for d in os.listdir(path) if d.isdigit())


def loaded_step(run_dir: str, step: int | None = None) -> int | None:
  """The step ``load_for_inference(run_dir, step)`` restores: ``step``, else the latest
  checkpoint's (None for a packaged checkpoint, which has no steps)."""
  steps = existing_steps(run_dir)
  return step if step is not None else (steps[-1] if steps else None)


def holds_run(run_dir: str) -> bool:
  return bool(existing_steps(run_dir)) or os.path.exists(os.path.join(run_dir, "metrics.jsonl"))


def prepare_run_dir(run_dir: str, *, resume: bool, overwrite: bool) -> None:
  """Refuses to reuse a run directory unless ``resume`` or ``overwrite``; ``overwrite``
  deletes the previous run's files (only those the trainer writes)."""
  if resume and overwrite:
    raise ValueError("--resume and --overwrite contradict each other; pass one")
  if holds_run(run_dir) and not (resume or overwrite):
    steps = existing_steps(run_dir)
    raise FileExistsError(f"{run_dir} already holds a run (checkpoints at steps {steps}); pass "
                          "--resume to continue it, --overwrite to delete it and start over, "
                          "or --run-dir to train elsewhere")
  if overwrite and jax.process_index() == 0:
    for name in _RUN_FILES:
      path = os.path.join(run_dir, name)
      if os.path.isdir(path):
        shutil.rmtree(path)
      elif os.path.exists(path):
        os.remove(path)
  if jax.process_count() > 1:          # nobody reads the directory before process 0 cleared it
    multihost_utils.sync_global_devices("prepare_run_dir")
  os.makedirs(run_dir, exist_ok=True)


def check_compatible(stored: dict, current: dict, where: str) -> None:
  changed = config_lib.diff(stored, current)
  if changed:
    raise ValueError(f"{where} was trained with a different config; differing fields: "
                     f"{'; '.join(changed)}. Resume with the original values, or use a new "
                     "--run-dir (or --overwrite)")


class Checkpointer:
  """The run's CheckpointManager; a context manager (closing waits for pending saves)."""

  def __init__(self, run_dir: str, keep: int = 3, async_save: bool = True):
    self.run_dir = os.path.abspath(run_dir)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=async_save)
    self.mngr = ocp.CheckpointManager(os.path.join(self.run_dir, CKPT_DIR), options=options,
                                      item_names=ITEMS)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def latest_step(self) -> int | None:
    return self.mngr.latest_step()

  def save(self, step: int, state, data_iter, cfg_dict: dict, norm_stats) -> None:
    ema = {} if state.ema_params is None else {"ema_params": ocp.args.StandardSave(state.ema_params)}
    self.mngr.save(step, args=ocp.args.Composite(
        params=ocp.args.StandardSave(state.params),
        train_state=ocp.args.StandardSave(state.replace(params=None, ema_params=None)),
        data=_data_save(data_iter),
        config=ocp.args.JsonSave(cfg_dict),
        norm_stats=ocp.args.JsonSave(norm_stats.to_dict()), **ema))

  def stored_config(self, step: int) -> dict:
    return self.mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config

  def restore(self, step: int, abstract_state, data_iter):
    """The train state at ``step`` (restored into ``abstract_state``'s shardings); moves
    ``data_iter`` to the position it had when the checkpoint was saved."""
    grain_it = _is_grain_iterator(data_iter)
    ema = abstract_state.ema_params
    out = self.mngr.restore(step, args=ocp.args.Composite(
        params=ocp.args.StandardRestore(abstract_state.params),
        train_state=ocp.args.StandardRestore(abstract_state.replace(params=None, ema_params=None)),
        data=grain.checkpoint.CheckpointRestore(data_iter) if grain_it else ocp.args.JsonRestore(),
        **({} if ema is None else {"ema_params": ocp.args.StandardRestore(ema)})))
    if not grain_it:
      data_iter.set_state(out.data)
    return out.train_state.replace(params=out.params,
                                   ema_params=None if ema is None else out.ema_params)

  def wait(self) -> None:
    self.mngr.wait_until_finished()

  def close(self) -> None:
    self.mngr.wait_until_finished()
    self.mngr.close()


def write_run_files(run_dir: str, cfg_dict: dict, norm_stats) -> None:
  if jax.process_index() != 0:
    return
  with open(os.path.join(run_dir, "config.json"), "w") as f:
    json.dump(cfg_dict, f, indent=1)
  norm_stats.save(os.path.join(run_dir, "norm_stats.json"))


def load_for_inference(run_dir: str, step: int | None = None, *, shardings=None,
                       ema: bool | None = None):
  """(TrainConfig, params, NormStats) of checkpoint ``step`` (default: the latest) of a run.

  ``ema``: restore the EMA of the parameters instead of the parameters (default: when the
  run keeps one, ``ema_decay > 0``); asking for it from a run without EMA is an error.

  ``params`` are float32 arrays in ``shardings`` (a tree like the params, or one sharding;
  default: the first local device). ``TrainConfig.model`` is the ``ModelConfig`` to
  evaluate with. ``run_dir`` may also be a packaged checkpoint (``train.package``: its
  one set of weights; ``step`` and ``ema`` do not apply).
  """
  if package.is_package(run_dir):
    if step is not None:
      raise ValueError(f"{run_dir} is a packaged checkpoint with one set of weights: drop --step")
    cfg, params, norm = package.load(run_dir)
    if shardings is not None:
      params = jax.device_put(params, shardings)
    return cfg, params, norm
  path = os.path.join(os.path.abspath(run_dir), CKPT_DIR)
  steps = existing_steps(run_dir)
  if not steps:
    raise FileNotFoundError(f"no checkpoints in {path}; train first (reflective-jax train ...)")
  step = steps[-1] if step is None else step
  if step not in steps:
    raise FileNotFoundError(f"no checkpoint at step {step} in {path}; available: {steps}")
  with ocp.CheckpointManager(path, item_names=ITEMS) as mngr:
    meta = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore(),
                                                      norm_stats=ocp.args.JsonRestore()))
    cfg = config_lib.from_dict(config_lib.TrainConfig, meta.config)
    if shardings is None:
      shardings = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    shapes = P.shapes(policy.policy_spec(cfg.model))
    if not isinstance(shardings, jax.sharding.Sharding):
      target = jax.tree.map(lambda s, h: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=h),
                            shapes, shardings)
    else:
      target = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=shardings),
                            shapes)
    use_ema = cfg.ema_decay > 0 if ema is None else ema
    if use_ema and cfg.ema_decay <= 0:
      raise ValueError(f"{run_dir} was trained without EMA (ema_decay=0): load it with ema=False")
    item = "ema_params" if use_ema else "params"
    params = mngr.restore(step, args=ocp.args.Composite(
        **{item: ocp.args.StandardRestore(target)}))[item]
  return cfg, params, stats_lib.NormStats.from_dict(meta.norm_stats)
