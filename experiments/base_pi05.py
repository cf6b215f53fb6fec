"""Paper scale: Gemma-2B-shaped VLM + SigLIP So400m/14 at 224 + a 300M action expert, K=8.

Goal: the paper's model size, for throughput/MFU benchmarks and for users with real data
  (e.g. LIBERO imported with `reflective-jax import-libero --image-size 224`).
Expected figure: paper Table 1/2 (LIBERO, LIBERO-Plus) needs pretrained pi0.5 or PaliGemma
  weights (`reflective-jax import-weights`, README "Pretrained weights"); from scratch,
  treat it as a benchmark config.
  Throughput: 42.0-42.2% MFU on one H100 at batch 4 with these defaults (attention "pallas",
  remat policy "attention_q_saveable", the fastest measured pair that fits 80 GB, and the
  ViT's attention through cuDNN), 65.2 GiB at peak; with the attention backward's delta from
  its own kernel (now a default) a step is 0.6-0.7% shorter on another H100
  (benchmarks/RESULTS.md, 2026-12-25).
Hardware: 8 x H100 80GB with FSDP (the paper: 8 GPUs, batch 4 per GPU at K=8, ZeRO-2);
  ~3.4B parameters: f32 master weights + Adam moments are ~41 GB (+14 GB gradients), so shard them (--mesh 1 -1).
Launch:
  reflective-jax train base_pi05 --data.path data/libero224 --mesh 1 -1
  # multi-host: add --distributed on every process (see the README)
"""

from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import get_config as model_config
from reflective_jax.train.config import TrainConfig
from reflective_jax.train.optim import OptimConfig

from experiments import common


def get_config(**overrides):
  cfg = TrainConfig(
      name="base_pi05", model=model_config("base", context_frames=8, remat=True, attention="pallas",
                                             remat_policy="attention_q_saveable",
                                             vit_attention="cudnn"),
      data=DataConfig(path="data/libero224", batch_size=32, max_gap=15, num_workers=4),
      optim=OptimConfig(lr=1e-4, vlm_lr_mult=0.1, freeze_vlm_steps=5000, warmup_steps=1000),
      steps=90_000, mesh=(1, -1), log_every=50, ckpt_every=5_000, keep=2)
  return common.apply_overrides(cfg, **overrides)
