"""One block-causal training step over K frames vs K separate steps over truncated
contexts (frames 1..k for k = 1..K), for the `small` model.

  python benchmarks/packed_vs_separate.py --model small --ks 2 4 8 --batch 8 [--attention pallas]

With `xla` attention (dense masked softmax) a step's time grows with L^2 at large K, which
caps the ratio near (K+1)(2K+1)/(6K) (3.2x at K=8); time proportional to frames gives
(K+1)/2 (4.5x). A block-sparse backend (`pallas`, `splash`) computes only allowed pairs.

Goal (docs/DESIGN.md §7): packed >= 4x faster than separate passes at K=8.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import reflective_jax  # noqa: E402,F401
import jax  # noqa: E402

import common  # noqa: E402
from reflective_jax.model import batch as batch_lib, configs, policy  # noqa: E402


def train_step_fn(cfg):
  """fwd+bwd of the packed loss (an SGD update, so the step does all the work)."""

  @jax.jit
  def step(params, batch, rng):
    grads = jax.grad(lambda p: policy.loss(cfg, p, batch, rng)[0])(params)
    return jax.tree.map(lambda p, g: p - 1e-4 * g, params, grads)

  return step


def main(argv=None) -> dict[int, float]:
  """Prints the table (and writes it with --write); returns {k: packed step ms} for k = 1..max K."""
  ap = argparse.ArgumentParser(description=__doc__)
  ap.add_argument("--model", default="small")
  ap.add_argument("--ks", type=int, nargs="+", default=[2, 4, 8])
  ap.add_argument("--batch", type=int, default=8)
  ap.add_argument("--iters", type=int, default=5)
  ap.add_argument("--attention", default="", choices=("",) + configs.ATTENTION_BACKENDS,
                  help="attention backend for every step (default: the model config's)")
  ap.add_argument("--overrides", default="", help="ModelConfig overrides, e.g. depth=1,width=64")
  ap.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
  args = ap.parse_args(argv)
  overrides = {}
  for kv in filter(None, args.overrides.split(",")):
    k, v = kv.split("=")
    overrides[k] = type(getattr(configs.ModelConfig(), k))(v)
  if args.attention:
    overrides["attention"] = args.attention
  base = configs.get_config(args.model, **overrides)
  params = policy.init(base, jax.random.key(0))
  rng = jax.random.key(1)
  times: dict[int, float] = {}
  rows = []
  for K in sorted(set(k for K in args.ks for k in range(1, K + 1))):
    cfg = dataclasses.replace(base, context_frames=K)
    batch = batch_lib.fake_batch(cfg, args.batch)
    times[K] = common.timeit_ms(train_step_fn(cfg), params, batch, rng, iters=args.iters)
    print(f"K={K}: packed step {times[K]:.2f} ms", flush=True)
  for K in args.ks:
    separate = sum(times[k] for k in range(1, K + 1))
    rows.append(f"| {K} | {times[K]:.2f} | {separate:.2f} | {separate / times[K]:.2f}x |")
  cmd = "python benchmarks/packed_vs_separate.py " + " ".join(argv if argv is not None else sys.argv[1:])
  text = ("## Packed vs separate training passes (`benchmarks/packed_vs_separate.py`)\n\n"
          + common.header(cmd) +
          f"- model: `{args.model}` {overrides or ''}, batch {args.batch}, dtype {base.dtype}, "
          f"attention `{base.attention}`, "
          f"fwd+bwd+SGD update, median of {args.iters}\n"
          "- separate = sum of the packed step times over truncated contexts k = 1..K "
          "(each a full step on frames 1..k)\n\n"
          "| K | packed (ms) | K separate passes (ms) | speed-up |\n|---:|---:|---:|---:|\n"
          + "\n".join(rows))
  print(text)
  if args.write:
    common.update_results("packed_vs_separate", text)
  return times


if __name__ == "__main__":
  main()
