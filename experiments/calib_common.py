"""Shared settings of the calibration family (the ``calib`` suite, experiments/RESULTS.md):
one reduced model trained from scratch, one dataset, one matched budget.

The model sits between ``tiny`` and ``small`` (patch 16, VLM width 256 x 4 layers, ViT
128 x 2, action expert 128): small enough that a variant trains, evaluates and is probed
in a few minutes on one GPU, and that its bf16 inference weights ship in the repository.
The VLM gets the full learning rate from step 0 (nothing pretrained to protect).

Data: ``reflective-jax generate --proprio-frame achieved`` over the grasp tasks with the
mix of ``CALIB_MIX`` (half of the episodes carry a Rob. Calib-dagger bias drawn over the
whole training range, +-30 mm per axis). ``max_gap=0``: training windows use the
evaluation stride, so the evaluated regime is the trained one. Batch: ``FRAMES_PER_BATCH``
supervised frames per step (batch size x K); ``experiments/calib_tables.py`` can match
*valid* frames instead.
"""

from __future__ import annotations

from experiments.common import apply_overrides
from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import get_config as model_config
from reflective_jax.model.configs import with_context
from reflective_jax.train.config import TrainConfig
from reflective_jax.train.optim import OptimConfig

FRAMES_PER_BATCH = 256
STEPS = 3000
DATA_PATH = "data/calib"
CALIB_MIX = ("robot_calib_wide", "none", "robot_calib_wide", "camera_dagger")
POSITION_DIMS = (0, 1, 2)   # the TCP position in actions and proprio: relative-action variants
REDUCED_MODEL = dict(patch_size=16, width=256, depth=4, mlp_dim=1024, num_heads=4, head_dim=64,
                     vit_width=128, vit_depth=2, vit_heads=2, vit_mlp_dim=512, expert_width=128,
                     expert_mlp_dim=512)


def calib_family(name: str, context: str, k: int, *, relative_actions: bool = False,
                 **overrides) -> TrainConfig:
  """``relative_actions``: positions relative to the chunk's proprio (``POSITION_DIMS``)."""
  model = with_context(model_config("small", **REDUCED_MODEL), context, k)
  cfg = TrainConfig(
      name=name, model=model,
      data=DataConfig(path=DATA_PATH, batch_size=FRAMES_PER_BATCH // k, max_gap=0, num_workers=2,
                      allow_short_episodes=True,
                      relative_action_dims=POSITION_DIMS if relative_actions else ()),
      optim=OptimConfig(lr=3e-4, vlm_lr_mult=1.0, freeze_vlm_steps=0, warmup_steps=100),
      steps=STEPS, log_every=25, ckpt_every=STEPS, keep=1)
  return apply_overrides(cfg, **overrides)
