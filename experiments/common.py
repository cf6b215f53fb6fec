"""Shared settings of the K family: ``small`` model, one dataset, matched frame budget.

Measured cost (benchmarks/RESULTS.md, 2026-12-12): ``reflective_k8`` trains at 372 ms per
step on one H100 (batch 32 x K=8, remat, ``xla`` attention; 3.7% MFU), so the configured
30,000 steps take about 3.1 h per K=8 variant. ``experiments/paper_tables.py`` runs shorter,
matched budgets that fit 10-minute GPU jobs.
"""

from __future__ import annotations

import dataclasses

from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import get_config as model_config
from reflective_jax.model.configs import with_context
from reflective_jax.train.config import TrainConfig
from reflective_jax.train.optim import OptimConfig

FRAMES_PER_BATCH = 256        # batch size x K, equal across the family
DATA_PATH = "data/suite"      # written by `reflective-jax generate` (override --data.path)


def family(name: str, context: str, k: int, **overrides) -> TrainConfig:
  model = with_context(model_config("small"), context, k)
  cfg = TrainConfig(
      name=name, model=model,
      data=DataConfig(path=DATA_PATH, batch_size=FRAMES_PER_BATCH // k, max_gap=15, num_workers=2),
      optim=OptimConfig(lr=1e-4, vlm_lr_mult=0.1, freeze_vlm_steps=2000, warmup_steps=1000),
      steps=30_000, log_every=50, ckpt_every=2_000, keep=3)
  return apply_overrides(cfg, **overrides)


def apply_overrides(cfg: TrainConfig, **overrides) -> TrainConfig:
  """Top-level field overrides; nested configs take dicts (``model={"depth": 2}``)."""
  names = {f.name for f in dataclasses.fields(TrainConfig)}
  bad = set(overrides) - names
  if bad:
    raise KeyError(f"unknown TrainConfig fields {sorted(bad)}; valid: {sorted(names)}")
  for key in ("model", "data", "optim"):
    if isinstance(overrides.get(key), dict):
      overrides[key] = dataclasses.replace(getattr(cfg, key), **overrides[key])
  return dataclasses.replace(cfg, **overrides)
