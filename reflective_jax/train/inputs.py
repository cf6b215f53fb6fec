"""Training input: this process's share of each global batch, as ``jax.Array``s on the mesh.

Two sources, both with ``get_state``/``set_state`` for exact resumption:
  * a dataset (``data.path``): the grain pipeline of ``reflective_jax.data.pipeline``,
    process i of n reading records i::n (local batch B / n);
  * synthetic (``data.path == ""``): ``model.batch.fake_batch`` seeded by (data.seed,
    step, process), for smoke runs and benchmarks without a dataset. Its normalisation
    statistics are the identity.
"""

from __future__ import annotations

import logging

import jax
import numpy as np

from reflective_jax.data import pipeline
from reflective_jax.data import stats as stats_lib
from reflective_jax.model.batch import Batch, fake_batch
from reflective_jax.train import mesh as mesh_lib

log = logging.getLogger(__name__)


class SyntheticIterator:
  """Deterministic random batches: batch s of process p is ``fake_batch(seed=(seed, s, p))``."""

  def __init__(self, model_cfg, local_batch: int, seed: int, process: int):
    self.cfg, self.b, self.seed, self.process, self.step = model_cfg, local_batch, seed, process, 0

  def __iter__(self):
    return self

  def __next__(self) -> Batch:
    seed = int(np.random.SeedSequence([self.seed, self.step, self.process]).generate_state(1)[0])
    self.step += 1
    return fake_batch(self.cfg, self.b, seed=seed)

  def get_state(self) -> dict:
    return {"step": self.step}

  def set_state(self, state: dict) -> None:
    self.step = int(state["step"])

  def close(self) -> None:
    pass


def identity_stats(model_cfg) -> stats_lib.NormStats:
  def dims(d):
    return stats_lib.DimStats(mean=np.zeros(d, np.float32), std=np.ones(d, np.float32),
                              q01=-np.ones(d, np.float32), q99=np.ones(d, np.float32))
  return stats_lib.NormStats(proprio=dims(model_cfg.proprio_dim), actions=dims(model_cfg.action_dim))


def check_batch_size(batch_size: int, mesh: jax.sharding.Mesh, grad_accum: int = 1) -> None:
  """Raises naming the fix if the global batch does not split over the mesh and micro-batches."""
  div = mesh_lib.batch_divisor(mesh)
  need = div * grad_accum
  if batch_size % need:
    shape = "x".join(f"{a}={mesh.shape[a]}" for a in mesh_lib.BATCH_AXES)
    fix = ((batch_size // need) + 1) * need
    raise ValueError(f"DataConfig.batch_size={batch_size} is not divisible by {need} (mesh "
                     f"{shape} devices{f' x grad_accum={grad_accum}' if grad_accum > 1 else ''}); "
                     f"use e.g. --data.batch-size {fix}, or change --mesh")
  if batch_size % jax.process_count():
    raise ValueError(f"DataConfig.batch_size={batch_size} is not divisible by the "
                     f"{jax.process_count()} processes")


def make_input(cfg, mesh: jax.sharding.Mesh):
  """(iterator of local numpy ``Batch``es, NormStats) for ``cfg`` (a ``TrainConfig``)."""
  check_batch_size(cfg.data.batch_size, mesh, cfg.grad_accum)
  n, i = jax.process_count(), jax.process_index()
  if not cfg.data.path:
    log.warning("data.path is empty: training on synthetic random batches (smoke run)")
    return (SyntheticIterator(cfg.model, cfg.data.batch_size // n, cfg.data.seed, i),
            identity_stats(cfg.model))
  stats = pipeline.norm_stats_for(cfg.data, cfg.model)
  it = pipeline.make_train_iterator(cfg.data, cfg.model, shard_index=i, shard_count=n,
                                    norm_stats=stats)
  return it, stats


def to_device(batch: Batch, mesh: jax.sharding.Mesh) -> Batch:
  """Local numpy batch -> global arrays split over the batch axes of ``mesh``."""
  return pipeline.to_global_batch(batch, mesh, mesh_lib.BATCH_AXES)
