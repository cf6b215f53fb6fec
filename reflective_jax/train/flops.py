"""FLOP accounting and MFU of a training step (what ``metrics.Logger`` records as rates).

FLOPs (MaxText's convention): a training step costs 3x its forward pass (forward +
two backward matmuls); remat recomputation is not counted. Per example:

  dense      6 x sum over weight matrices of (parameters x tokens the matrix is applied to):
             ViT weights x image tokens, VLM-expert weights x prefix tokens, action-expert
             weights x query tokens, projectors x their inputs; embedding lookups, norms
             and biases are not matmuls and are left out.
  attention  3 x 4 x (allowed (q, k) pairs of the static layout, from
             ``masks.allowed_pairs``) x heads x head_dim per decoder layer (QK^T and PV),
             plus 3 x 4 x (image tokens)^2 x vit_width per ViT layer and image.

``unread_flops_per_example``: the part of that count the loss never reads, the last
decoder layer's prefix queries, attention rows, out-projection and MLP (the query stream
reads that layer's prefix keys and values only). The count credits it, as a count of 6 x
parameters x tokens does; ``ModelConfig.layer_loop`` "explicit" does not compute it, so
``throughput`` reports MFU both ways: ``mfu`` over the whole count, ``mfu_read`` over the
work the loss reads.

The layout is the static training one with every frame and instruction token valid, so
PAD tokens are not credited (nor the prefix's ``pad_prefix_to`` padding). ``tokens/s``
counts decoder tokens (prefix + query slots).
Peak FLOP/s per device come from ``PEAK_FLOPS`` (dense bf16); on CPU MFU is n/a.
"""

from __future__ import annotations

import math

from reflective_jax.model import layout as layout_lib
from reflective_jax.model import masks, policy
from reflective_jax.model.configs import ModelConfig

# Dense bf16 peak FLOP/s per device, by a substring of ``jax.Device.device_kind``.
PEAK_FLOPS = (("H100", 989e12), ("H200", 989e12), ("H20", 148e12), ("A100", 312e12),
              ("L40S", 362e12), ("RTX 4090", 165e12), ("TPU v4", 275e12), ("TPU v5 lite", 197e12),
              ("TPU v5p", 459e12), ("TPU v5", 459e12), ("TPU v6", 918e12))


def peak_flops(device) -> float | None:
  """Peak dense bf16 FLOP/s of ``device``, None if unknown (CPU)."""
  if device.platform == "cpu":
    return None
  for key, value in PEAK_FLOPS:
    if key in device.device_kind:
      return value
  return None


def sequence_lengths(cfg: ModelConfig) -> dict[str, int]:
  lay = layout_lib.make_layout(cfg)
  k, n_img = cfg.context_frames, len(cfg.cameras) * cfg.num_patches
  images = len(cfg.cameras) * (k + (k - 1 if cfg.context == "OAO'" else 0))
  return {"prefix": int(lay.train_prefix[0].size) - lay.prefix_padding, "query": k * cfg.chunk,
          "images": images, "image_tokens": images * cfg.num_patches, "n_img_per_frame": n_img}


def allowed_pairs(cfg: ModelConfig) -> int:
  """Allowed (q, k) pairs of one example's decoder sequence, all frames valid."""
  return int(masks.allowed_pairs(*layout_lib.make_layout(cfg).training_sequence))


def _matmul_params(tree) -> int:
  names = {"qkv", "o", "fc1", "fc2", "patch", "proj", "q", "kv", "gate_up", "down", "w1", "w2",
           "ada_attn", "ada_mlp", "expert_final_ada", "action_in", "action_out"}
  total = 0
  for key, value in tree.items():
    if isinstance(value, dict):
      total += _matmul_params(value)
    elif key in names:
      total += math.prod(value.shape)
  return total


def train_flops_per_example(cfg: ModelConfig) -> dict[str, float]:
  """{'dense', 'attention', 'total'} training FLOPs of one example (see module docstring)."""
  spec = policy.policy_spec(cfg)
  n = sequence_lengths(cfg)
  k, past = cfg.context_frames, cfg.context_frames - 1
  dec = spec["decoder"]
  uses = [  # (params, tokens the matrices see)
      (_matmul_params(spec["vit"]), n["image_tokens"]),
      (_matmul_params(dec["layers"]["vlm"]), n["prefix"]),
      (_matmul_params(dec["layers"]["expert"]) + _matmul_params({"expert_final_ada": dec["expert_final_ada"]})
       + _matmul_params({"action_in": spec["action_in"], "action_out": spec["action_out"]}), n["query"]),
      (_matmul_params(spec["flow_time"]), k),
      (_matmul_params(spec["time_token"]), k),
      (_matmul_params(spec["proprio_proj"]), k + (past if cfg.context == "OAO'" else 0)),
      (_matmul_params(spec["action_proj"]), past if cfg.context in ("OA", "OAO'") else 0),
  ]
  dense = 6.0 * sum(p * t for p, t in uses)
  attn = 12.0 * allowed_pairs(cfg) * cfg.num_heads * cfg.head_dim * cfg.depth
  attn += 12.0 * n["images"] * cfg.num_patches ** 2 * cfg.vit_width * cfg.vit_depth
  return {"dense": dense, "attention": attn, "total": dense + attn}


def unread_flops_per_example(cfg: ModelConfig) -> float:
  """Training FLOPs of one example that ``train_flops_per_example`` credits to the last
  decoder layer's prefix outputs, which no loss reads: 6 x that layer's VLM query,
  out-projection and MLP parameters x prefix tokens, plus its attention over the allowed
  pairs of the prefix rows (see the module docstring)."""
  vlm = policy.policy_spec(cfg)["decoder"]["layers"]["vlm"]
  per_layer = sum(math.prod(vlm[name].shape[1:]) for name in ("q", "o", "gate_up", "down"))
  frame, role = layout_lib.make_layout(cfg).training_sequence
  prefix = sequence_lengths(cfg)["prefix"]
  prefix_rows = int(masks.block_causal_mask(frame, role)[:prefix].sum())
  return 6.0 * per_layer * prefix + 12.0 * prefix_rows * cfg.num_heads * cfg.head_dim


def tokens_per_example(cfg: ModelConfig) -> int:
  n = sequence_lengths(cfg)
  return n["prefix"] + n["query"]


def throughput(cfg: ModelConfig, batch_size: int, seconds_per_step: float, devices) -> dict:
  """examples/s, tokens/s, achieved TFLOP/s per device, MFU and MFU of the work the loss
  reads (``mfu_read``, without ``unread_flops_per_example``; None where unknown)."""
  flops = train_flops_per_example(cfg)["total"] * batch_size
  read = flops - unread_flops_per_example(cfg) * batch_size
  peak = peak_flops(devices[0])
  per_dev = flops / seconds_per_step / len(devices)
  return {"examples_per_s": batch_size / seconds_per_step,
          "tokens_per_s": batch_size * tokens_per_example(cfg) / seconds_per_step,
          "tflops_per_device": per_dev / 1e12,
          "mfu": None if peak is None else per_dev / peak,
          "mfu_read": None if peak is None else read / seconds_per_step / len(devices) / peak}
