"""Paper scale: Gemma-2B-shaped VLM + SigLIP So400m/14 at 224 + a 300M action expert, K=8.

Goal: the paper's model size, for throughput/MFU benchmarks and for users with real data
  (e.g. LIBERO imported with `reflective-jax import-libero --image-size 224`).
Expected figure: paper Table 1/2 (LIBERO, LIBERO-Plus) needs pretrained pi0.5 or PaliGemma
  weights (`reflective-jax import-weights`, README "Pretrained weights"); from scratch,
  treat it as a benchmark config.
  Throughput at batch 4 with these defaults (attention "pallas", remat policy
  "attention_q_saveable", the training layers through the explicit layer loop with the
  last 9 scanned layers keeping their MLP's gate and up, Adam's first moment in bfloat16,
  the ViT's attention through cuDNN): 45.1% and 45.2% MFU (43.0% and 43.1% of the read
  work), 1,194.5 and 1,191.2 ms a step and 72.7 GiB at peak in two calls on one H100,
  against 41.9% and 1,285.3 ms for the layer scan with float32 moments (benchmarks/RESULTS.md,
  2026-12-25). The bfloat16 first moment frees 6.3 GiB, room for 3 more kept layers
  (~2 GiB each) under the 75.6 GiB that XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 gives on an
  80 GB H100; with a float32 moment 6 layers fit (44.8-45.0%, 73.0 GiB) and 7 do not, nor
  do 10 with the bfloat16 moment. With FSDP over 8 GPUs each card holds an eighth of the
  parameters, gradients and Adam moments, which leaves room for more kept layers
  (--model.keep-mlp-layers, at most depth - 1 = 17; not measured).
Hardware: 8 x H100 80GB with FSDP (the paper: 8 GPUs, batch 4 per GPU at K=8, ZeRO-2);
  ~3.4B parameters: f32 master weights + Adam moments (f32 nu, bf16 mu) are ~34 GB (+14 GB gradients), so shard them (--mesh 1 -1).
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
                                             layer_loop="explicit", keep_mlp_layers=9,
                                             vit_attention="cudnn"),
      data=DataConfig(path="data/libero224", batch_size=32, max_gap=15, num_workers=4),
      optim=OptimConfig(lr=1e-4, vlm_lr_mult=0.1, freeze_vlm_steps=5000, warmup_steps=1000,
                        mu_dtype="bfloat16"),
      steps=90_000, mesh=(1, -1), log_every=50, ckpt_every=5_000, keep=2)
  return common.apply_overrides(cfg, **overrides)
