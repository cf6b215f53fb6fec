"""The cache's attention calls alone, at a model's shapes: XLA (dense mask), the
block-sparse kernel and the split-key decode kernel over a sweep of its tiles.

Two calls per K, each one layer's attention of the fast cached step (batch 1, bf16):
  advance  one frame's new tokens (the previous frame's tail and the current frame's
           head, logical positions [(K-2) F + F0, (K-1) F + F0); for K=1 the frame's
           head) against the window's keys (those positions still PAD there, as
           ``cache.advance`` sees them) and their own;
  act      the C query tokens of one Euler step against the window and themselves.
Layouts are the model's (``layout.make_layout``), the window full. A step runs the
advance ``depth`` times and act ``depth * num_denoise_steps`` times: the "per step"
column is the call's time scaled so. Each sample runs ``--reps`` calls in one compiled
loop, each call's queries the previous call's output added to the inputs' (so no call
can be hoisted or skipped): device time per call plus one elementwise add, without the
host's dispatch of every call, which alone exceeds a small call's device time (a
2026-12-23 H100 run that dispatched each call: act at base, 73 us per call).
Each decode candidate is ``DecodeBlocks``
(block_k, keys_per_split, rows_per_tile, num_warps); the advance also runs the
block-sparse kernel with each ``--pallas-blocks`` value as the model's
``advance_attention_blocks`` (fields over the model's ``attention_blocks``; default a
sweep of ``fwd_key_splits``, which gives each (query tile, head) several programs over
shares of its keys: one frame's queries fill few programs). ``--best`` writes the fastest
candidate of the advance at the largest K as ``BLOCK_K SPLIT ROWS WARPS`` (the form
``kv_cache.py --decode-blocks`` takes).

  python benchmarks/decode_kernel.py --model base --ks 1 8
  python benchmarks/decode_kernel.py --model small --ks 1 8 --best /tmp/best_tiles
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import shlex
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from reflective_jax.kernels import decode  # noqa: E402
from reflective_jax.model import attention, configs, masks  # noqa: E402
from reflective_jax.model import layout as layout_lib  # noqa: E402


def default_candidates() -> list[decode.DecodeBlocks]:
  """The kernel's default tiles, then (block_k 64, split) x rows at 4 warps, and the
  large tiles at 8 warps that suit a whole frame of queries at head dim 256."""
  out = [decode.DEFAULT_BLOCKS]
  grid = [(64, split, rows, 4) for split, rows in itertools.product((64, 128, 256, 1024), (16, 32, 64, 128))]
  for tiles in grid + [(64, 1024, 64, 8), (64, 1024, 128, 8)]:
    c = decode.DecodeBlocks().with_tiles(*tiles)
    if c not in out:
      out.append(c)
  return out


def parse_candidate(text: str) -> decode.DecodeBlocks:
  """``BLOCK_K,SPLIT,ROWS,WARPS`` -> DecodeBlocks."""
  values = text.split(",")
  if len(values) != len(decode.DecodeBlocks.TILE_FIELDS) or not all(v.strip().isdigit() for v in values):
    raise argparse.ArgumentTypeError(
        f"candidate {text!r} is not BLOCK_K,SPLIT,ROWS,WARPS (four integers)")
  return decode.DEFAULT_BLOCKS.with_tiles(*(int(v) for v in values))


def shapes(cfg) -> dict[str, tuple]:
  """name -> (query layout, key layout) [1, L] int32, and the calls per step."""
  lay = layout_lib.make_layout(cfg)
  frame, role = (np.asarray(a, np.int32) for a in lay.cache[:2])
  start, n = ((lay.K - 2) * lay.F + lay.F0, lay.F) if lay.K > 1 else (0, lay.F0)
  adv_q = (frame[start:start + n], role[start:start + n])
  window_roles = np.where(np.arange(len(role)) >= start, int(masks.Role.PAD), role)
  adv_k = (np.concatenate([frame, adv_q[0]]), np.concatenate([window_roles, adv_q[1]]))
  act_q = (np.full(cfg.chunk, lay.K - 1, np.int32), np.full(cfg.chunk, int(masks.Role.QUERY), np.int32))
  act_k = tuple(np.concatenate([a, b]) for a, b in zip((frame, role), act_q))
  as_batch = lambda t: tuple(jnp.asarray(a[None]) for a in t)
  return {"advance": (as_batch(adv_q), as_batch(adv_k), cfg.depth),
          "act": (as_batch(act_q), as_batch(act_k), cfg.depth * cfg.num_denoise_steps)}


def repeated(call, reps: int):
  """``call(q, k, v, *rest)`` ``reps`` times in one jitted loop; call i's queries are
  ``q + 1e-3 * out_{i-1}``, a data dependency that keeps every call."""
  def run(q, k, v, *rest):
    def body(_, q_i):
      return q + (1e-3 * call(q_i, k, v, *rest)).astype(q.dtype)
    return jax.lax.fori_loop(0, reps, body, q)
  return jax.jit(run)


def timed(cfg, q_lay, k_lay, backend, blocks, iters, reps, seed=0):
  """ms per attention call (``reps`` per compiled loop; inputs random bf16); ``blocks``:
  the decode kernel's ``DecodeBlocks``, or the block-sparse kernel's ``BlockSizes``
  (None: ``cfg.blocks()``)."""
  ks = jax.random.split(jax.random.key(seed), 3)
  lq, lk = q_lay[0].shape[1], k_lay[0].shape[1]
  q = jax.random.normal(ks[0], (1, lq, cfg.num_heads, cfg.head_dim), jnp.bfloat16)
  k = jax.random.normal(ks[1], (1, lk, cfg.num_kv_heads, cfg.head_dim), jnp.bfloat16)
  v = jax.random.normal(ks[2], (1, lk, cfg.num_kv_heads, cfg.head_dim), jnp.bfloat16)
  tiles = blocks if backend == "pallas" and blocks is not None else cfg.blocks()
  prepared = attention.prepare(backend, q_lay, k_lay, tiles)   # as the model: once per step
  static = {"pallas": {"block_sizes": tiles}, "decode": {"blocks": blocks}}.get(backend, {})
  fn = repeated(lambda q_, k_, v_, p: attention.attend(q_, k_, v_, q_lay, k_lay, backend=backend,
                                                       **p, **static), reps)
  return common.timeit_ms(fn, q, k, v, prepared, iters=iters) / reps


def name(c: decode.DecodeBlocks) -> str:
  return "decode " + ",".join(map(str, c.tiles()))


def write_fastest(path: str, flag: str, missing: str, line: str | None) -> None:
  """Writes ``line`` to ``path`` (the ``flag`` option's file; "" = not asked for), or says
  why not when no row ran (``line`` None)."""
  if not path:
    return
  if line is None:
    print(f"{flag}: {missing}; {path} not written")
    return
  with open(path, "w") as f:
    f.write(line + "\n")


DEFAULT_PALLAS_BLOCKS = ("", "fwd_key_splits=2", "fwd_key_splits=3", "fwd_key_splits=4",
                         "fwd_key_splits=5", "fwd_key_splits=6", "fwd_key_splits=8")


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--model", default="base")
  ap.add_argument("--ks", type=int, nargs="+", default=[1, 8])
  ap.add_argument("--candidates", type=parse_candidate, nargs="+", default=None,
                  help="decode tiles as BLOCK_K,SPLIT,ROWS,WARPS (default: a sweep)")
  ap.add_argument("--pallas-blocks", nargs="+", default=list(DEFAULT_PALLAS_BLOCKS), metavar="FIELDS",
                  help="the advance's block-sparse rows: ModelConfig.advance_attention_blocks "
                  "values ('' = the model's attention_blocks)")
  ap.add_argument("--calls", nargs="+", choices=("advance", "act"), default=["advance", "act"],
                  help="which of the cache's attention calls to time")
  ap.add_argument("--iters", type=int, default=5)
  ap.add_argument("--reps", type=int, default=20, help="calls per compiled loop (one sample)")
  ap.add_argument("--best", default="", help="write the advance's fastest tiles at the largest K here")
  ap.add_argument("--best-pallas", default="",
                  help="write the advance's fastest --pallas-blocks value at the largest K here")
  ap.add_argument("--results", default="", help="update this RESULTS.md's section")
  args = ap.parse_args(argv)
  candidates = args.candidates or default_candidates()
  base = configs.get_config(args.model)
  rows, best, best_pallas = [], {}, {}
  for k in args.ks:
    cfg = dataclasses.replace(base, context_frames=k, context="none" if k == 1 else base.context)
    for call, (q_lay, k_lay, per_step) in shapes(cfg).items():
      if call not in args.calls:
        continue
      pallas = [(("pallas " + fields).strip(), "pallas",
                 cfg.replace(advance_attention_blocks=fields).blocks("advance"), fields)
                for fields in (args.pallas_blocks if call == "advance" else ())]
      backends = [("xla", "xla", None, ""), *pallas, *((name(c), "decode", c, "") for c in candidates)]
      for label, backend, blocks, fields in backends:
        try:
          ms = timed(cfg, q_lay, k_lay, backend, blocks, args.iters, args.reps)
        except Exception as e:  # pylint: disable=broad-except  # a candidate that fails keeps the rest
          print(f"{args.model} K={k} {call} {label}: FAILED {common.failure_text(e)}", flush=True)
          rows.append((k, call, label, None, None))
          continue
        print(f"{args.model} K={k} {call} {label}: {ms * 1e3:.1f} us/call, "
              f"{ms * per_step:.2f} ms/step", flush=True)
        rows.append((k, call, label, ms, ms * per_step))
        if backend == "decode" and (best.get((k, call)) is None or ms < best[(k, call)][0]):
          best[(k, call)] = (ms, blocks)
        if backend == "pallas" and (best_pallas.get(k) is None or ms < best_pallas[k][0]):
          best_pallas[k] = (ms, label, fields)
  for (k, call), (ms, blocks) in best.items():
    print(f"fastest decode tiles, K={k} {call}: {name(blocks)} ({ms * 1e3:.1f} us)")
  for k, (ms, label, _) in best_pallas.items():
    print(f"fastest block-sparse row, K={k} advance: {label} ({ms * 1e3:.1f} us)")
  kmax = max(args.ks)
  fastest_pallas, fastest_decode = best_pallas.get(kmax), best.get((kmax, "advance"))
  write_fastest(args.best_pallas, "--best-pallas", f"no block-sparse row ran at K={kmax}",
                fastest_pallas and fastest_pallas[2])
  write_fastest(args.best, "--best", f"no decode candidate ran for the advance at K={kmax}",
                fastest_decode and " ".join(map(str, fastest_decode[1].tiles())))
  cmd = "python benchmarks/decode_kernel.py " + shlex.join(argv if argv is not None else sys.argv[1:])
  text = ("## Cache attention calls alone (`benchmarks/decode_kernel.py`)\n\n" + common.header(cmd)
          + f"- {args.model}: one layer's call, batch 1, bf16, median of {args.iters} samples of "
          f"{args.reps} calls in one compiled loop; per step = x depth (advance) or x depth x "
          "Euler steps (act)\n\n"
          "| K | call | backend | us / call | ms / step |\n|---:|---|---|---:|---:|\n"
          + "\n".join(f"| {k} | {call} | {label} | " + ("failed | failed |" if ms is None else
                                                     f"{ms * 1e3:.1f} | {step:.2f} |")
                      for k, call, label, ms, step in rows))
  print(text)
  if args.results:
    common.update_results("Cache attention calls alone", text, args.results)


if __name__ == "__main__":
  main()
