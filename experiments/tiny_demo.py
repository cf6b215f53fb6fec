"""CPU smoke run: the `tiny` model (64x64 images, patch 16, K=8) for a couple of minutes.

Goal: exercise the whole trainer (mesh, sharded state, step, metrics, checkpoints, resume)
  on a laptop or CI; the README demo trains it on a small generated dataset.
Expected figure: none; on synthetic batches the total loss (summed over K=8 frames) falls
  from ~20 to ~15 in 60 steps, which only checks the plumbing.
Hardware: CPU, 2 cores: ~1 min to compile, then ~0.5-1.3 s per step at batch 8 (60 steps).
Launch:
  reflective-jax train tiny_demo                                   # synthetic batches
  reflective-jax train tiny_demo --data.path data/tiny --overwrite # a generated dataset
"""

from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import get_config as model_config
from reflective_jax.train.config import TrainConfig
from reflective_jax.train.optim import OptimConfig

from experiments import common


def get_config(**overrides):
  cfg = TrainConfig(
      name="tiny_demo", model=model_config("tiny", image_size=64, patch_size=16),
      data=DataConfig(path="", batch_size=8, max_gap=15),
      optim=OptimConfig(lr=1e-3, freeze_vlm_steps=20, warmup_steps=10),
      steps=60, log_every=10, ckpt_every=30, keep=2)
  return common.apply_overrides(cfg, **overrides)
