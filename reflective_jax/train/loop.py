"""``reflective-jax train EXPERIMENT [--field value ...]``: the training loop as a staged script.

Stages: distributed, mesh, input, model + optimizer, state (fresh and born sharded, or
restored), step, loop (log, checkpoint, NaN check). ``train(cfg)`` runs one
``TrainConfig`` and returns the last logged metrics; ``main(argv)`` parses the command
line (an experiment from ``experiments/`` as a tyro subcommand, plus typed overrides).

Examples::

  reflective-jax train --help                         # lists the experiments
  reflective-jax train tiny_demo                      # CPU smoke run, synthetic data
  reflective-jax train reflective_k8 --data.path data/suite --mesh -1 1
  reflective-jax train base_pi05 --data.path D --mesh 1 -1 --resume
"""

from __future__ import annotations

import logging
import sys
import time

import experiments
import jax
import numpy as np
import tyro

from reflective_jax.train import checkpoint as ckpt_lib
from reflective_jax.train import config as config_lib
from reflective_jax.train import flops, inputs, metrics
from reflective_jax.train import mesh as mesh_lib
from reflective_jax.train import step as step_lib
from reflective_jax.train.config import TrainConfig

log = logging.getLogger(__name__)


def _initialize_distributed(cfg: TrainConfig) -> None:
  kwargs = {}
  if cfg.coordinator_address:
    kwargs["coordinator_address"] = cfg.coordinator_address
  if cfg.num_processes is not None:
    kwargs["num_processes"] = cfg.num_processes
  if cfg.process_id is not None:
    kwargs["process_id"] = cfg.process_id
  jax.distributed.initialize(**kwargs)


def _host_metrics(m) -> dict[str, float]:
  return {k: float(v) for k, v in jax.device_get(m).items()}


def train(cfg: TrainConfig) -> dict[str, float]:
  """Runs (or resumes) ``cfg``; returns the metrics of the last logged step."""
  # ---------------------------------------------------------------- distributed
  if cfg.distributed and not jax.distributed.is_initialized():
    _initialize_distributed(cfg)
  is_main = jax.process_index() == 0
  run_dir = cfg.resolved_run_dir
  cfg_dict = config_lib.to_dict(cfg)

  # ---------------------------------------------------------------- mesh
  mesh = mesh_lib.make_mesh(cfg.mesh)
  inputs.check_batch_size(cfg.data.batch_size, mesh, cfg.grad_accum)
  ckpt_lib.prepare_run_dir(run_dir, resume=cfg.resume, overwrite=cfg.overwrite)
  ckpt = ckpt_lib.Checkpointer(run_dir, keep=cfg.keep, async_save=cfg.async_checkpoints)
  start = ckpt.latest_step() if cfg.resume else None
  if start is not None:
    ckpt_lib.check_compatible(ckpt.stored_config(start), cfg_dict, f"{run_dir} (step {start})")

  # ---------------------------------------------------------------- input
  data_iter, norm_stats = inputs.make_input(cfg, mesh)

  # ---------------------------------------------------------------- model + optimizer
  tx = step_lib.make_optimizer(cfg)
  shapes = step_lib.policy_shapes(cfg)
  shardings = step_lib.state_shardings(cfg, mesh, tx)
  mesh_lib.assert_params_sufficiently_sharded(shapes, shardings.params, mesh)

  # ---------------------------------------------------------------- state
  if start is not None:
    state = ckpt.restore(start, step_lib.abstract_state(cfg, mesh, tx), data_iter)
    log.info("resumed %s from step %d", run_dir, start)
  else:
    state = step_lib.init_state(cfg, mesh, tx)
    if cfg.init_from:                      # pretrained weights over the fresh ones
      from reflective_jax import weights  # pylint: disable=import-outside-toplevel
      state = step_lib.state_from_params(cfg, mesh, tx, weights.load_into(cfg.init_from, state.params, cfg.model))
      log.info("initialised from %s", cfg.init_from)
    start = 0
  ckpt_lib.write_run_files(run_dir, cfg_dict, norm_stats)

  # ---------------------------------------------------------------- step
  # Logged steps run the program that also reports param_norm and update_norm; the others
  # skip those two reductions (make_train_step: they cost ~1.5% of a base_pi05 step).
  programs = {True: step_lib.make_train_step(cfg, mesh, tx, norms=True),
              False: step_lib.make_train_step(cfg, mesh, tx, norms=False)}
  per_example = flops.train_flops_per_example(cfg.model)
  log.info("%s: %d parameters, %.3g train GFLOPs/example, mesh %s", cfg.name,
           sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes)), per_example["total"] / 1e9,
           dict(mesh.shape))

  # ---------------------------------------------------------------- loop
  logger = metrics.Logger(run_dir, cfg.steps, start, enabled=is_main, progress=cfg.progress)
  last_saved = ckpt.latest_step()
  pending, last = None, {}                 # (step, device metrics) awaiting a host check
  t0, t0_step = time.perf_counter(), start
  t_loop = None                            # the time limit's clock starts after compilation
  try:
    for step in range(start + 1, cfg.steps + 1):
      out_of_time = (cfg.time_limit_s > 0 and t_loop is not None
                     and time.perf_counter() - t_loop > cfg.time_limit_s)
      final = step == cfg.steps or out_of_time
      log_now, save_now = step % cfg.log_every == 0 or final, step % cfg.ckpt_every == 0 or final
      batch = inputs.to_device(next(data_iter), mesh)
      with jax.transfer_guard("disallow"):
        state, m = programs[log_now](state, batch)
      if pending is not None:              # checked one step late: no stall on dispatch
        metrics.check_finite(pending[0], _host_metrics(pending[1]), last_saved, run_dir)
      pending = (step, m)
      logger.advance()
      if step == start + 1:                # exclude compilation from the timings
        jax.block_until_ready(m)
        if cfg.log_every > 1 and not final:   # the other program too, before the clock starts
          programs[not log_now] = programs[not log_now].lower(state, batch).compile()
        t0, t0_step = time.perf_counter(), step
        t_loop = t0
      if log_now or save_now:
        host = _host_metrics(m)
        metrics.check_finite(step, host, last_saved, run_dir)
        pending = None
        if log_now:
          dt = (time.perf_counter() - t0) / (step - t0_step) if step > t0_step else None
          rates = flops.throughput(cfg.model, cfg.data.batch_size, dt, jax.devices()) if dt else {}
          last = {**host, "step_time_s": dt, **rates}
          logger.log(step, last)
          t0, t0_step = time.perf_counter(), step
        if save_now:
          ckpt.save(step, state, data_iter, cfg_dict, norm_stats)
          last_saved = step
      if out_of_time:
        log.info("%s: time limit of %.0f s reached at step %d of %d; checkpoint saved (--resume "
                 "continues)", cfg.name, cfg.time_limit_s, step, cfg.steps)
        break
    if pending is not None:
      metrics.check_finite(pending[0], _host_metrics(pending[1]), last_saved, run_dir)
  finally:
    logger.close()
    ckpt.close()
    if hasattr(data_iter, "close"):
      data_iter.close()
  return last


# -------------------------------------------------------------------- command line


def parse(argv: list[str]) -> TrainConfig:
  """``EXPERIMENT [--field value ...]`` -> the resolved TrainConfig.

  Every experiment of ``experiments.EXPERIMENTS`` is a tyro subcommand whose defaults are
  that experiment's config; tyro parses the overrides, prints ``--help`` (the experiments
  with their one-line summaries, or one experiment's fields) and rejects unknown names and
  flags (exit status 2, naming the valid ones)."""
  configs = {name: (experiments.summary(name), experiments.get_experiment(name)())
             for name in experiments.EXPERIMENTS}
  return tyro.extras.overridable_config_cli(configs, args=list(argv), prog="reflective-jax train",
                                            description="Train a named experiment.")


def main(argv: list[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else list(argv)
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
  logging.getLogger("reflective_jax").setLevel(logging.INFO)
  cfg = parse(argv)
  try:
    train(cfg)
  except (ValueError, FileExistsError, FloatingPointError) as e:
    raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
  main()
