"""Matmul efficiency at a model's own training shapes: each dense layer's three GEMMs
(forward ``y = x @ w``, input gradient ``dx = dy @ w.T``, weight gradient ``dw = x.T @ dy``)
timed alone, in TFLOP/s, at the real token count M and at M padded up to ``--pad-to``.

The rows per layer use the token counts at the given batch: the ViT sees every image's
patches, the VLM's layers the prefix tokens of ``Layout.training_sequence``, the action
expert's its query tokens. Weights are
f32 masters cast to the compute dtype inside the jitted function (as the train step does),
and both gradients are autodiff's (the weight gradient comes back in f32). This tells a slow GEMM in a training profile
apart from a slow shape: if the padded M is much faster, the token count is the problem.

  python benchmarks/gemm_shapes.py --model base --batch 4          # on the GPU machine
  python benchmarks/gemm_shapes.py --model tiny --batch 2 --iters 1  # CPU check
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
from reflective_jax.model.configs import get_config  # noqa: E402
from reflective_jax.model.layout import make_layout  # noqa: E402
from reflective_jax.train import flops  # noqa: E402


def layer_shapes(cfg, batch: int) -> list[tuple[str, int, int, int]]:
  """(name, M, D_in, D_out) of every dense layer of one layer of ``cfg``'s ViT (every image
  of ``batch`` examples, ``flops.sequence_lengths``), VLM (prefix tokens, with any
  ``pad_prefix_to`` padding) and expert (query tokens)."""
  n = flops.sequence_lengths(cfg)
  m_prefix = batch * make_layout(cfg).train_prefix[0].size   # with its padding: what GEMMs see
  m_query, m_vit = batch * n["query"], batch * n["image_tokens"]
  hd, hq, hkv = cfg.head_dim, cfg.num_heads, cfg.num_kv_heads
  w = cfg.vit_width
  rows = [("vit qkv", m_vit, w, 3 * w), ("vit o", m_vit, w, w),
          ("vit mlp_in", m_vit, w, cfg.vit_mlp_dim), ("vit mlp_out", m_vit, cfg.vit_mlp_dim, w)]
  for tag, m, width, mlp in (("vlm", m_prefix, cfg.width, cfg.mlp_dim),
                             ("expert", m_query, cfg.expert_width, cfg.expert_mlp_dim)):
    rows += [(f"{tag} q", m, width, hq * hd), (f"{tag} kv", m, width, 2 * hkv * hd),
             (f"{tag} o", m, hq * hd, width), (f"{tag} gate_up", m, width, 2 * mlp),
             (f"{tag} down", m, mlp, width)]
  return rows


def _gemms(dtype):
  """The three jitted GEMMs of a dense layer ``x @ w.astype(dtype)`` with f32 master weight
  ``w``, the gradients as autodiff writes them (XLA drops the unused forward)."""
  layer = lambda x, w: x @ w.astype(dtype)
  fwd = jax.jit(layer)
  dx = jax.jit(lambda x, w, dy: jax.vjp(lambda x: layer(x, w), x)[1](dy)[0])
  dw = jax.jit(lambda x, w, dy: jax.vjp(lambda w: layer(x, w), w)[1](dy)[0])   # f32, as w
  return fwd, dx, dw


def time_layer(m: int, d: int, f: int, dtype, iters: int) -> dict[str, float]:
  """Milliseconds and TFLOP/s of the forward, input-gradient and weight-gradient GEMMs."""
  k = jax.random.split(jax.random.key(0), 3)
  x = jax.random.normal(k[0], (m, d), dtype)
  dy = jax.random.normal(k[1], (m, f), dtype)
  w = jax.random.normal(k[2], (d, f), jnp.float32) / math.sqrt(d)
  fwd, dx, dw = _gemms(dtype)
  out = {}
  for name, fn, args in (("fwd", fwd, (x, w)), ("dx", dx, (x, w, dy)), ("dw", dw, (x, w, dy))):
    ms = common.timeit_ms(fn, *args, iters=iters)
    out[f"{name}_ms"] = ms
    out[f"{name}_tflops"] = 2 * m * d * f / (ms * 1e-3) / 1e12
  return out


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--model", default="base")
  ap.add_argument("--batch", type=int, default=4)
  ap.add_argument("--pad-to", type=int, default=128, help="also time M rounded up to this")
  ap.add_argument("--iters", type=int, default=10)
  ap.add_argument("--only", default="", help="comma-separated layer names (default: all)")
  args = ap.parse_args(argv)
  cfg = get_config(args.model)
  dtype = jnp.dtype(cfg.dtype)
  print(common.header(" ".join(["python benchmarks/gemm_shapes.py", *(argv or sys.argv[1:])])))
  print("| layer | M | D_in | D_out | fwd ms (TFLOP/s) | dx ms (TFLOP/s) | dw ms (TFLOP/s) |")
  print("|---|---:|---:|---:|---:|---:|---:|")
  only = {s.strip() for s in args.only.split(",") if s.strip()}
  for name, m, d, f in layer_shapes(cfg, args.batch):
    if only and name not in only:
      continue
    padded = -(-m // args.pad_to) * args.pad_to
    for mm in dict.fromkeys((m, padded)):
      r = time_layer(mm, d, f, dtype, args.iters)
      cells = " | ".join(f"{r[g + '_ms']:.3f} ({r[g + '_tflops']:.0f})" for g in ("fwd", "dx", "dw"))
      print(f"| {name} | {mm} | {d} | {f} | {cells} |", flush=True)


if __name__ == "__main__":
  main()
