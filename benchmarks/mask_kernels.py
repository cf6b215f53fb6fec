"""Block-causal attention kernels side by side: XLA, cuDNN + dense mask, tokamax, ours.

Goal: at K=8, ~300 tokens/frame, B=4, H=16, D=128, bf16, training
fwd+bwd on an H100, ours >= 1.5x faster than cuDNN with the dense mask and >= 3x faster
than XLA, within 5x of the physical limit.

FLOP convention: a forward pass costs 4 * allowed_pairs * E per head (QK^T and PV, a
multiply-add = 2 flops), forward+backward 3.5x that (the backward's 5 matmuls, of which
one recomputes QK^T, = 2.5x the forward's 2). TFLOP/s are over *allowed* pairs only. The
physical limit is allowed-pair FLOPs / the bf16 matmul rate measured in the same run
(8192^3 jnp.dot); "x limit" = measured time / that limit.

Layout per frame (range order): 16 LANG, 1 TIME, 130 OBS, 10 QUERY, 10 ACTION, 133 CONSEQ
(300 tokens); the last frame has no ACTION/CONSEQ; PAD tokens fill up to a multiple of 128.

  python benchmarks/mask_kernels.py                    # full table (GPU), writes JSON
  python -m pytest -m gpu tests/test_kernels.py        # correctness on this GPU (JAX_PLATFORMS=)
  python benchmarks/mask_kernels.py --results benchmarks/RESULTS.md --from-json F.json
  python benchmarks/mask_kernels.py --ks 1,2,8 --no-tune --profile-dir /tmp/mkprof  # + where
      # each row's fwd+bwd time goes, by op (profile_summary.py)
  python benchmarks/mask_kernels.py --model base --backends pallas,cudnn   # a model's own
      # training shape (its layout in memory order, heads, KV heads, head dim; --batch
      # examples), tuned there: the shape the train step runs
  python benchmarks/mask_kernels.py --ks 8 --prepared  # + 'BACKEND (prepared)' rows: what
      # a backend derives from the layouts alone (our plan, cuDNN's dense mask, tokamax's
      # ranges) built once outside the timed call, as a model's layers share it; the
      # plain rows close over constant layouts (ours builds its plan while tracing them,
      # the others build theirs in the call)
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import os
import platform
import sys
import traceback

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
import profile_summary  # noqa: E402  (benchmarks/profile_summary.py)
import jax.numpy as jnp
import numpy as np

from reflective_jax.kernels import block_sparse
from reflective_jax.model import attention, configs, masks
from reflective_jax.model import layout as layout_lib

R = masks.Role
FRAME = ((R.LANG, 16), (R.TIME, 1), (R.OBS, 130), (R.QUERY, 10), (R.ACTION, 10),
         (R.CONSEQ, 133))


def layout(num_frames: int, batch: int, multiple: int = 128, model_order: bool = False):
  """(frame ids, roles) int32 [B, L], range order (or the model's [prefix | query])."""
  frames, roles = [], []
  for f in range(num_frames):
    for role, n in FRAME:
      if f == num_frames - 1 and role in (R.ACTION, R.CONSEQ):
        continue
      frames += [f] * n
      roles += [int(role)] * n
  frames, roles = np.array(frames), np.array(roles)
  if model_order:
    order = np.argsort(roles == R.QUERY, kind="stable")
    frames, roles = frames[order], roles[order]
  pad = -len(roles) % multiple
  frames = np.concatenate([frames, np.zeros(pad, int)])
  roles = np.concatenate([roles, np.full(pad, int(R.PAD))])
  tile = lambda x: jnp.asarray(np.tile(x[None], (batch, 1)), jnp.int32)
  return tile(frames), tile(roles)


def model_shape(name: str, batch: int):
  """A model config's training attention: ((frame ids, roles) int32 [B, L] in the decoder's
  memory order, every frame valid), K, Hq, Hkv, E."""
  cfg = configs.get_config(name)
  frame, role = layout_lib.make_layout(cfg).training_sequence
  tile = lambda x: jnp.asarray(np.tile(x[None], (batch, 1)), jnp.int32)
  return (tile(frame), tile(role)), cfg.context_frames, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim


def shape_layout(args, num_frames: int, model_order: bool = False):
  """The layout timed for ``num_frames``: ``--model``'s own, else the synthetic frames."""
  if args.model:
    return model_shape(args.model, args.batch)[0]
  return layout(num_frames, args.batch, model_order=model_order)


PROFILE_CALLS = 5   # fwd+bwd calls per --profile-dir trace


def profile_fwdbwd(fb, args, out_dir: str) -> str:
  """Traces ``PROFILE_CALLS`` calls of the compiled ``fb(*args)`` into ``out_dir``; returns
  ``profile_summary``'s markdown of the trace (ms per call by kind of op, the top ops)."""
  jax.block_until_ready(fb(*args))
  with jax.profiler.trace(out_dir, create_perfetto_trace=True):
    for _ in range(PROFILE_CALLS):
      out = fb(*args)
    jax.block_until_ready(out)
  return profile_summary.summarize(out_dir, steps=PROFILE_CALLS, top=12)


# Back-to-back calls per timed sample: the first call's launch latency (0.1-0.3 ms from
# Python to the GPU) is spread over them. With 3 (before 2026-12-24) it added ~0.14 ms to
# each of our K=8 fwd+bwd calls (1.454 ms wall against 1.31 ms of kernels in the profile,
# H100) and 0.26 ms to cuDNN's; as a model's layers queue their calls, 20.
INNER_CALLS = 20


def timeit(fn, *args, samples: int = 5, inner: int = INNER_CALLS) -> float:
  """Median ms per call over ``samples`` batches of ``inner`` back-to-back calls."""
  return common.timeit_ms(fn, *args, warmup=2, iters=samples, inner=inner)


def matmul_tflops(n: int = 8192) -> float:
  a, b = [jax.random.normal(k, (n, n), jnp.bfloat16) for k in jax.random.split(
      jax.random.PRNGKey(1), 2)]
  ms = timeit(jax.jit(jnp.dot), a, b, samples=9, inner=5)
  return 2 * n ** 3 / (ms * 1e-3) / 1e12


def _tokamax_ranges(q_layout, k_layout):
  del k_layout  # self-attention in range order: one range form serves both sides
  _, _, k_end, q_start, q_end = masks.range_form(q_layout, q_layout)
  return {"ranges": (k_end, q_start, q_end)}


def _tokamax(q, k, v, q_layout, k_layout, num_frames, ranges=None):
  from tokamax._src.ops.attention import base as tk_base  # pylint: disable=import-outside-toplevel
  from tokamax._src.ops.attention import pallas_mosaic_gpu as tk_mgpu  # pylint: disable=import-outside-toplevel
  k_end, q_start, q_end = ranges or _tokamax_ranges(q_layout, k_layout)["ranges"]
  mask = tk_base.Mask(q_start=q_start[:, None], q_end=q_end[:, None],
                      k_end=k_end[:, None])
  return tk_mgpu.PallasMosaicGpuFlashAttention()(q, k, v, mask=mask)


def backend_fn(name: str, num_frames: int, blocks=None):
  if name == "tokamax":
    return functools.partial(_tokamax, num_frames=num_frames)
  if name == "pallas":
    return functools.partial(attention.attend, backend="pallas", block_sizes=blocks)
  return functools.partial(attention.attend, backend=name)


def prepare(name: str, q_layout, k_layout, blocks, head_dim: int) -> dict:
  """What backend ``name`` (of ``backend_fn``) derives from the layouts alone (keyword
  arguments of its ``backend_fn``): ``attention.prepare``'s plan or dense mask, tokamax's
  range form."""
  if name == "tokamax":
    return _tokamax_ranges(q_layout, k_layout)
  return attention.prepare(name, q_layout, k_layout,
                           blocks or block_sparse.BlockSizes.for_head_dim(head_dim))


def _last_arg(fn, last, *args):
  return fn(*args, last)


def make_fns(fn, q_layout, k_layout, prepared: dict | None = None):
  """Jitted (fwd(q, k, v), fwdbwd(q, k, v, do)) over the layouts; with ``prepared`` (the
  backend's layout-only inputs, ``prepare``) passed into the jitted call as arguments, so
  the timed call runs the attention alone (else the backend builds them in the call)."""
  fwd = jax.jit(lambda q, k, v, extra: fn(q, k, v, q_layout, k_layout, **extra))

  @jax.jit
  def fwdbwd(q, k, v, do, extra):
    out, vjp = jax.vjp(lambda a, b, c: fn(a, b, c, q_layout, k_layout, **extra), q, k, v)
    return out, vjp(do)

  extra = prepared or {}
  return functools.partial(_last_arg, fwd, extra), functools.partial(_last_arg, fwdbwd, extra)


def inputs(batch, length, heads, kv_heads, head_dim, seed=0):
  ks = jax.random.split(jax.random.PRNGKey(seed), 4)
  q = jax.random.normal(ks[0], (batch, length, heads, head_dim), jnp.bfloat16)
  k = jax.random.normal(ks[1], (batch, length, kv_heads, head_dim), jnp.bfloat16)
  v = jax.random.normal(ks[2], (batch, length, kv_heads, head_dim), jnp.bfloat16)
  do = jax.random.normal(ks[3], q.shape, jnp.bfloat16)
  return q, k, v, do


# --------------------------------------------------------------------------- tuning

# Sweeps per head dim around its default (BlockSizes.for_head_dim(E)), each varying one
# kernel's fields while the others keep the default's, so the change in time is that
# kernel's alone; ``tune`` combines the best of each sweep.
# E=256, round 1 (H100, 2026-12-13, RESULTS.md): around the query-major 32x32 dK/dV default
# (23.4 ms fwd+bwd), key-major dK/dV (scores k q^T: the key tile is every matmul's M, as
# Hopper's wgmma wants >= 64 per warp group) with 64x64 tiles and 8 warps won (19.5 ms),
# and dq 64x64 with 4 warps (21.1 ms); together 17.2 ms, now the default. Round 2 (below)
# varies stages and tile shapes around those winners, and the forward's tiles (its winner,
# 3 dK/dV stages, is now the default and left the sweep). Round 3 (2026-12-22): the dK/dV
# program per KV head that loops over its query heads (``dkv_group_loop``; base has 8 per KV head).
# Round 4 (H100, 2026-12-25, not in the sweep): 16 warps, half the registers a thread for the
# float32 accumulators, lost everywhere: dK/dV 64x64 29.5 ms and 32x128 46.1 ms fwd+bwd
# against the default's 15.0; forward 128x64 5.28 against 3.14 ms; 64x128 and 128x128 dK/dV
# and 256x64 and 128x128 forward tiles need more shared memory than the card has.
# Round 5 (H100, 2026-12-25, gpu_runs/2026-12-25/run9-mask8.log): dK from the stored dS tiles
# (``dk_from_ds``), so the dK/dV kernel holds one accumulator; 64x64 tiles at 4 warps won,
# 12.47 ms against 14.97 for the former default (8 warps, dK in that kernel), 14.57 for
# ``dk_from_ds`` at 8 warps; 32x128 16.2, 64x128 with 1 stage 14.2 (2 stages: out of shared
# memory), 32x64 at 4 warps 15.7, 16x128 21.3 (these four left the sweep). Rounds 1-3's other
# dK/dV members (group loop, 1 stage, 128x64, 64x32, 128x32, E split in two) lost to the
# default of their day and left it too. Round 6 (H100, 2026-12-25, run11-mask8.log): the group
# loop again, now that it stores dS (each KV head's program sums dV over its 8 query heads:
# no float32 partials), 14.5-15.7 ms, and 2 stages, 12.63 against 12.53 ms for the default.
# Round 7 (H100, 2026-12-25, run12-mask8.log): the dS readers' own launches and the dK one's
# query heads over S programs; S = 4 won the final round, 12.08 against 12.47 ms for S = 1
# (S = 2: 12.20), and became the default; 8 warps or 4 stages for either reader (S = 1) took
# 12.35-12.42 ms in the sweep, against 12.41 for the default there.
_FWD_FIELDS = ("block_q", "block_k", "num_warps", "num_stages")
_DQ_FIELDS = ("block_q_dq", "block_k_dq", "num_warps_bwd", "num_stages_bwd", "dq_from_ds")
_DKV_FIELDS = ("block_q_dkv", "block_k_dkv", "num_warps_dkv", "num_stages_dkv", "dkv_splits",
               "dkv_key_major", "dkv_group_loop", "dk_from_ds")
_DQ_DS_FIELDS = ("num_warps_dq_ds", "num_stages_dq_ds")
_DK_DS_FIELDS = ("num_warps_dk_ds", "num_stages_dk_ds", "dk_ds_head_splits")
# Each sweep's kernel and the fields it owns; the tuner's combination takes each kernel's
# fields from its sweep's fastest.
KERNEL_FIELDS = {"fwd": _FWD_FIELDS, "dq": _DQ_FIELDS, "dkv": _DKV_FIELDS,
                 "dq_ds": _DQ_DS_FIELDS, "dk_ds": _DK_DS_FIELDS}
_fwd = lambda bq, bk, warps, stages=2: dict(zip(_FWD_FIELDS, (bq, bk, warps, stages)))
_dq_ds = lambda warps, stages: dict(zip(_DQ_DS_FIELDS, (warps, stages)))
_dk_ds = lambda warps, stages, splits=1: dict(zip(_DK_DS_FIELDS, (warps, stages, splits)))
_dq = lambda bq, bk, warps, stages=2: dict(zip(_DQ_FIELDS, (bq, bk, warps, stages, False)))
_dkv = lambda bq, bk, warps, stages=2, splits=1, key_major=True, group_loop=False, dk=False: dict(
    zip(_DKV_FIELDS, (bq, bk, warps, stages, splits, key_major, group_loop, dk)))
# E=128 (2026-12-22): the default is the all-64x64, 4-warp candidate of 2026-12-12's three
# (forward 0.69 ms at K=8 against tokamax's 0.39, the whole of our fwd+bwd gap to it):
# larger forward tiles with 8 warps, and the key-major dK/dV kernel, which won at E=256 but was
# never timed at E=128. A forward that ran its whole tile list as one loop, masking a tile
# under a branch, was slower at all three tiles it was timed at (H100, 2026-12-24: 0.439
# against 0.414 ms at the default 64x64), and is gone. The key-major dK/dV kernel at 64x64,
# 4.5% ahead in both rounds on an H100 that day, became the default; the sweep times the
# query-major one in its place. Likewise the 128x64, 8-warp dQ tiles (3-5% ahead on two
# H200s) replaced the 64x64, 4-warp ones, which the dQ sweep now times. Taking dQ from the
# dS tiles the dK/dV kernel stores (``dq_from_ds``) then won at both head dims (H100,
# 2026-12-24: 1.07 against 1.19 ms at E=128, 14.97 against 16.75 ms at base's E=256 shape)
# and became the default: every dQ member (``_dq``) is the recomputing dQ kernel at its
# tiles (the first at E=128 is that kernel's former default), and dK/dV members that cannot
# store dS (query-major, split, group loop) run with it at the default's dQ tiles.
SWEEPS = {
    128: {"fwd": [_fwd(128, 64, 8, stages=3), _fwd(128, 128, 8), _fwd(128, 64, 4, stages=3),
                  _fwd(64, 128, 4, stages=3), _fwd(128, 32, 4, stages=3), _fwd(64, 64, 4, stages=4),
                  _fwd(128, 128, 8, stages=3)],
          "dq": [_dq(128, 64, 8, stages=3), _dq(128, 64, 8), _dq(64, 64, 4, stages=3),
                 _dq(64, 128, 4), _dq(128, 32, 4, stages=3), _dq(64, 64, 8, stages=3),
                 _dq(64, 32, 4, stages=3)],
          "dkv": [_dkv(64, 64, 4, stages=3, key_major=False), _dkv(64, 64, 8, stages=3),
                  _dkv(32, 64, 4, stages=3),
                  _dkv(64, 128, 8), _dkv(32, 128, 8, stages=3), _dkv(128, 64, 8),
                  _dkv(64, 128, 8, key_major=False), _dkv(32, 128, 4, stages=3, key_major=False)]},
    256: {"dkv": [_dkv(64, 64, 4, stages=3, group_loop=True, dk=True),
                  _dkv(64, 64, 8, stages=3, group_loop=True, dk=True),
                  _dkv(64, 64, 4, dk=True), _dkv(64, 64, 4, group_loop=True, dk=True),
                  _dkv(64, 64, 8, stages=3, dk=True), _dkv(64, 64, 8, stages=3),
                  _dkv(64, 128, 8, stages=1, dk=True)],
          "dq": [_dq(64, 64, 4, stages=3), _dq(64, 64, 4, stages=1), _dq(128, 64, 8),
                 _dq(64, 128, 4), _dq(128, 64, 4), _dq(64, 32, 4, stages=3)],
          "fwd": [_fwd(128, 128, 8), _fwd(128, 32, 8, stages=3), _fwd(64, 128, 4)],
          # The launches of the kernels that read the stored dS tiles (the default's: the
          # dK/dV kernel's 4 warps, 3 stages), and the dK one's query heads over S programs
          # (its grid at base: 130 k tiles x 4 examples x S; the default's S = 4).
          "dq_ds": [_dq_ds(8, 3), _dq_ds(4, 4), _dq_ds(8, 4)],
          "dk_ds": [_dk_ds(4, 3, splits=1), _dk_ds(4, 3, splits=2), _dk_ds(4, 3, splits=8),
                    _dk_ds(8, 3, splits=4), _dk_ds(4, 4, splits=4)]},
}


DEFAULT_BLOCKS = "pallas (default blocks)"   # row name of the kernel at its default tiles
FINALISTS = 3   # measured candidates timed again beside the per-kernel combination


def _fields(blocks, names) -> dict:
  return {f: getattr(blocks, f) for f in names}


def pinned_default(head_dim: int) -> "block_sparse.BlockSizes":
  """``BlockSizes.for_head_dim`` with its launches that default to another kernel's written
  out (dK/dV's ``num_warps_dkv``, ``num_stages_dkv``; the dS readers' ``*_dq_ds``,
  ``*_dk_ds``), so changing one kernel's warps or stages leaves the others'."""
  base = block_sparse.BlockSizes.for_head_dim(head_dim)
  (warps, stages), dq_ds, dk_ds = base.dkv_launch, base.dq_ds_launch, base.dk_ds_launch
  return dataclasses.replace(base, num_warps_dkv=warps, num_stages_dkv=stages,
                             num_warps_dq_ds=dq_ds[0], num_stages_dq_ds=dq_ds[1],
                             num_warps_dk_ds=dk_ds[0], num_stages_dk_ds=dk_ds[1])


def candidates(head_dim: int) -> list[tuple[str, "block_sparse.BlockSizes"]]:
  """[(kind, BlockSizes)] to time: the default ('default', its dK/dV launch pinned so a dq
  sweep leaves that kernel alone) and each sweep's members ('fwd', 'dq', 'dkv'); none for
  a head dim without sweeps."""
  if head_dim not in SWEEPS:
    return []
  base = pinned_default(head_dim)
  return [("default", base)] + [(kind, dataclasses.replace(base, **fields))
                                for kind, sweep in SWEEPS[head_dim].items() for fields in sweep]


def tune(head_dim, args, log):
  """Best block sizes among ``candidates`` (None: there are none for this head dim, so
  the kernel's defaults are timed). A combination takes the forward's fields from the
  fastest forward, the dQ and dK/dV fields each from the fastest fwd+bwd of their sweep
  and the default; it, the ``FINALISTS`` fastest other candidates and the default are timed
  again, and the fastest fwd+bwd of that final round is returned."""
  cands = candidates(head_dim)
  sweeps = getattr(args, "sweeps", None)         # --sweeps: only these kernels' members
  if sweeps:
    cands = [(kind, c) for kind, c in cands if kind in ("default", *sweeps)]
  if not cands:
    log(f"tune E={head_dim}: no candidate block sizes (they exist for "
        f"{sorted(SWEEPS)}); timing the defaults")
    return None
  lay = shape_layout(args, 8)
  hkv = getattr(args, "model_kv_heads", args.heads)   # set by main with --model
  q, k, v, do = inputs(args.batch, lay[0].shape[1], args.heads, hkv, head_dim)
  res, fwd_ms = [], {}                 # the forward is timed once per distinct fwd fields
  for kind, c in cands:
    try:
      fwd, fb = make_fns(backend_fn("pallas", 8, c), lay, lay)
      key = tuple(_fields(c, _FWD_FIELDS).values())
      if key not in fwd_ms:
        fwd_ms[key] = timeit(fwd, q, k, v)
      res.append((kind, c, fwd_ms[key], timeit(fb, q, k, v, do)))
      log(f"tune E={head_dim} [{kind}] {c}: fwd {res[-1][2]:.3f} ms fwd+bwd {res[-1][3]:.3f} ms")
    except Exception as e:  # pylint: disable=broad-except
      log(f"tune E={head_dim} [{kind}] {c}: FAILED {type(e).__name__}: {str(e)[:300]}")
  if not res:
    return None
  fastest = lambda kinds, key: min((r for r in res if r[0] in kinds), key=key, default=None)
  best_f = min(res, key=lambda r: r[2])[1]
  best = cands[0][1]
  for kind, names in KERNEL_FIELDS.items():
    if kind == "fwd":                  # the forward's fields: its own fastest, below
      continue
    part = fastest({"default", kind}, lambda r: r[3])
    if part is not None:
      best = dataclasses.replace(best, **_fields(part[1], names))
  best = dataclasses.replace(best, **_fields(best_f, _FWD_FIELDS))
  # The per-kernel combination need not be the fastest whole (on an H100, 2026-12-23, the
  # E=128 combination took 1.54 ms where its dQ sweep's best alone took 1.38), and sweep
  # times spread by ~5%: the combination is timed again beside the fastest measured
  # candidates and the default, and the fastest of these is chosen.
  default = cands[0][1]
  ranked = [(kind, c) for kind, c, _, _ in sorted(res, key=lambda r: r[3])
            if c not in (best, default)]
  final = []
  finalists = [("combined", best)] + ranked[:FINALISTS]
  if best != default:
    finalists.append(("default", default))
  for kind, c in finalists:
    try:
      ms = timeit(make_fns(backend_fn("pallas", 8, c), lay, lay)[1], q, k, v, do, samples=9)
    except Exception as e:  # pylint: disable=broad-except
      log(f"tune E={head_dim} final [{kind}] {c}: FAILED {type(e).__name__}: {str(e)[:300]}")
      continue
    final.append((ms, kind, c))
    log(f"tune E={head_dim} final [{kind}] {c}: fwd+bwd {ms:.3f} ms")
  if final:
    best = min(final, key=lambda f: f[0])[2]
  log(f"tune E={head_dim} chosen {best}")
  return best


# --------------------------------------------------------------------------- main

def given_blocks(fields: str, head_dim: int) -> "block_sparse.BlockSizes | None":
  """``--blocks``' fields (``BlockSizes`` repr fields, e.g. "block_q_dq=128,num_warps_bwd=8")
  over ``pinned_default(head_dim)``, or None without them."""
  if not fields:
    return None
  return block_sparse.BlockSizes.parse(fields, defaults=pinned_default(head_dim))


def run(args, log):
  rows, profiles = [], []
  rate = matmul_tflops(args.matmul_n)
  log(f"bf16 matmul {args.matmul_n}^3: {rate:.0f} TFLOP/s")
  blocks = {}
  configs = []
  for e in args.head_dims:
    for kf in args.ks:
      configs.append((kf, e, getattr(args, "model_kv_heads", args.heads)))
      if kf == 8 and args.kv_heads:
        configs.append((kf, e, args.kv_heads))
  # The goal's shape first, then K=8 at E=256, GQA, the other K at E=128, then E=256.
  def priority(c):
    kf, e, hkv = c
    order = [(8, 128, args.heads), (8, 256, args.heads), (8, 128, args.kv_heads)]
    return (order.index(c), 0) if c in order else (3 + (e != 128), kf)
  configs.sort(key=priority)
  for kf, e, hkv in configs:
    if e not in blocks:  # tune just before the first row that needs it
      blocks[e] = tune(e, args, log) if args.tune else given_blocks(args.blocks, e)
    both = (kf, e, hkv) == (8, 128, args.heads) and not args.model
    for model_order in ((False, True) if both else (False,)):
      lay = shape_layout(args, kf, model_order)
      length = lay[0].shape[1]
      pairs = int(masks.allowed_pairs(lay[0][:1], lay[1][:1])[0]) * args.batch * args.heads
      q, k, v, do = inputs(args.batch, length, args.heads, hkv, e)
      names = ("pallas",) if model_order else tuple(args.backends)
      tuned_off_default = blocks.get(e) is not None and blocks[e] != pinned_default(e)
      if tuned_off_default and "pallas" in names and not model_order:
        names += (DEFAULT_BLOCKS,)   # the tuned set was chosen at K=8: the defaults beside it
      runs = [(name, False) for name in names]
      if getattr(args, "prepared", False):
        runs = [(name, prep) for name in names for prep in (False, True)]
      for name, prep in runs:
        if name == "tokamax" and hkv != args.heads:
          continue
        row = dict(K=kf, L=length, E=e, Hq=args.heads, Hkv=hkv, backend=name
                   + (" (prepared)" if prep else "")
                   + (" (model order)" if model_order else "")
                   + (f" ({args.model} layout)" if args.model else ""), pairs=pairs,
                   density=pairs / (args.batch * args.heads * length ** 2))
        try:
          backend, tiles = ("pallas", None) if name == DEFAULT_BLOCKS else (name, blocks.get(e))
          fn = backend_fn(backend, kf, tiles)
          fwd, fb = make_fns(fn, lay, lay, prepare(backend, lay, lay, tiles, e) if prep else None)
          row["fwd_ms"] = timeit(fwd, q, k, v)
          row["fwdbwd_ms"] = timeit(fb, q, k, v, do)
          if getattr(args, "profile_dir", "") and not model_order:
            tag = f"K{kf}-E{e}-Hkv{hkv}-{name.replace(' ', '_').strip('()')}"
            text = profile_fwdbwd(fb, (q, k, v, do), os.path.join(args.profile_dir, tag))
            profiles.append((f"{name}, K={kf}, E={e}, Hkv={hkv}", text))
            log(f"Profile of fwd+bwd, {profiles[-1][0]} (per call):\n{text}")
        except Exception as ex:  # pylint: disable=broad-except
          row["error"] = f"{type(ex).__name__}: {str(ex).splitlines()[0][:200]}"
          log(traceback.format_exc()[-1500:])
        for mode, mult in (("fwd", 1.0), ("fwdbwd", 3.5)):
          if f"{mode}_ms" in row:
            flops = 4 * pairs * e * mult
            row[f"{mode}_tflops"] = flops / (row[f"{mode}_ms"] * 1e-3) / 1e12
            row[f"{mode}_limit_ms"] = flops / (rate * 1e12) * 1e3
        rows.append(row)
        log(json.dumps(row))
        if args.json:
          with open(args.json + "l", "a") as f:
            f.write(json.dumps(row) + "\n")
  return dict(rows=rows, matmul_tflops=rate, batch=args.batch, heads=args.heads,
              inner_calls=INNER_CALLS,
              blocks={str(e): str(b) for e, b in blocks.items()}, model=args.model,
              profiles=profiles)


def section(data) -> str:
  meta = data["meta"]
  shape = ("~300 tokens/frame (16 LANG, 1 TIME, 130 OBS, 10 QUERY, 10 ACTION, 133 CONSEQ; last "
           "frame without ACTION/CONSEQ; PAD to a multiple of 128)")
  if data.get("model"):
    shape = (f"the `{data['model']}` model's training layout in its memory order "
             "([prefix | query], every frame valid)")
  out = ["## Mask kernels (`benchmarks/mask_kernels.py`)", "",
         f"{meta['date']} · {meta['device']} · jax {meta['jax']} · tokamax "
         f"{meta['tokamax']} · bf16 matmul measured {data['matmul_tflops']:.0f} TFLOP/s",
         f"Command: `{meta['command']}`", "",
         f"B={data['batch']}, Hq={data['heads']}, bf16, {shape}. Each time: the median of 5 "
         f"samples of {data.get('inner_calls', 3)} back-to-back calls. "
         "TFLOP/s over allowed pairs: fwd 4·pairs·E, fwd+bwd ×3.5. "
         "'×limit' = time ÷ (allowed-pair FLOPs ÷ measured matmul rate). "
         "'(model order)': the model's [prefix | query] memory order, which our wrapper "
         "permutes into range order and back. '(prepared)': what the backend derives from "
         "the layouts alone (our plan, the dense mask, tokamax's ranges) is built outside "
         "the timed call, as a model's layers share it. 'pallas' rows use the block sizes below "
         f"(with --tune, chosen at K=8); '{DEFAULT_BLOCKS}', there when those differ from "
         "the defaults, uses BlockSizes.for_head_dim(E).",
         "",
         "| K | L | E | Hkv | backend | fwd ms | fwd TFLOP/s | fwd ×limit | fwd+bwd ms | "
         "fwd+bwd TFLOP/s | fwd+bwd ×limit |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
  for r in data["rows"]:
    if "error" in r and "fwd_ms" not in r:
      out.append(f"| {r['K']} | {r['L']} | {r['E']} | {r['Hkv']} | {r['backend']} | "
                 f"not measured: {r['error'][:80]} | | | | | |")
      continue
    cells = []
    for mode in ("fwd", "fwdbwd"):
      if f"{mode}_ms" in r:
        cells += [f"{r[mode + '_ms']:.3f}", f"{r[mode + '_tflops']:.0f}",
                  f"{r[mode + '_ms'] / r[mode + '_limit_ms']:.1f}"]
      else:
        cells += ["—"] * 3
    out.append(f"| {r['K']} | {r['L']} | {r['E']} | {r['Hkv']} | {r['backend']} | "
               + " | ".join(cells) + " |")
  at = f"at the `{data['model']}` shape" if data.get("model") else f"at Hkv={data['heads']}"
  out += ["", f"Speed-ups of ours (fwd+bwd) {at}:", ""]
  # rows of --model carry "(MODEL layout)" after the backend name: compare like with like
  by = {(r["K"], r["E"], r["Hkv"], r["backend"].removesuffix(f" ({data.get('model')} layout)")): r
        for r in data["rows"]}
  for (kf, e, hkv, name), r in sorted(by.items()):
    if (name not in ("pallas", "pallas (prepared)") or "fwdbwd_ms" not in r
        or (hkv != data["heads"] and not data.get("model"))):
      continue
    suffix = name.removeprefix("pallas")
    parts = [f"{other} {by[(kf, e, hkv, other + suffix)]['fwdbwd_ms'] / r['fwdbwd_ms']:.2f}×"
             for other in ("xla", "cudnn", "tokamax")
             if "fwdbwd_ms" in by.get((kf, e, hkv, other + suffix), {})]
    out.append(f"- K={kf}, E={e}{', each' + suffix if suffix else ''}: vs " + ", ".join(parts))
  out += ["", f"Block sizes used: {data['blocks']}"]
  for title, text in data.get("profiles", ()):
    out += ["", f"Where fwd+bwd goes, {title} (self time per call, {PROFILE_CALLS} calls "
            "traced; `--profile-dir`):", "", text]
  return "\n".join(out)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ints = lambda s: [int(x) for x in s.split(",") if x]
  p.add_argument("--ks", type=ints, default=[1, 2, 4, 8, 16])
  p.add_argument("--head-dims", type=ints, default=[128, 256])
  p.add_argument("--batch", type=int, default=4)
  p.add_argument("--heads", type=int, default=16)
  p.add_argument("--kv-heads", type=int, default=2, help="GQA variant at K=8 (0: none)")
  p.add_argument("--backends", type=lambda s: s.split(","),
                 default=["pallas", "cudnn", "xla", "tokamax"])
  p.add_argument("--tune", action=argparse.BooleanOptionalAction, default=True)
  p.add_argument("--sweeps", type=lambda s: s.split(","), default=None,
                 help="tune only these kernels' sweeps (of fwd,dq,dkv,dq_ds,dk_ds; default "
                      "all)")
  p.add_argument("--blocks", default="",
                 help="with --no-tune: time the pallas rows at these BlockSizes fields over the "
                      "defaults (e.g. 'block_q_dq=128,num_warps_bwd=8'), with rows at the "
                      "defaults beside them")
  p.add_argument("--matmul-n", type=int, default=8192, help="size of the rate probe")
  p.add_argument("--json", default=None, help="write rows here")
  p.add_argument("--results", default=None, help="update this RESULTS.md section")
  p.add_argument("--from-json", default=None, help="render --results from a saved run")
  p.add_argument("--prepared", action="store_true",
                 help="also time each backend with its layout-only inputs built "
                      "outside the timed call: rows 'BACKEND (prepared)'")
  p.add_argument("--profile-dir", default="",
                 help="also trace each row's fwd+bwd here and tabulate its ops")
  p.add_argument("--model", default="",
                 help="time (and tune at) this model config's training shape instead of the "
                      "synthetic frames; sets --ks, --head-dims, --heads, --kv-heads from it")
  args = p.parse_args(argv)
  if set(args.sweeps or ()) - set(KERNEL_FIELDS):
    p.error(f"--sweeps {','.join(args.sweeps)}: valid names are {', '.join(KERNEL_FIELDS)}")
  if args.blocks and args.tune:
    p.error("--blocks times given block sizes instead of tuning: add --no-tune")
  try:
    for e in args.head_dims:
      given_blocks(args.blocks, e)
  except ValueError as ex:
    p.error(f"--blocks: {ex}")
  if args.model:
    try:
      _, kf, hq, hkv, e = model_shape(args.model, 1)
    except KeyError as ex:
      p.error(f"--model: {ex.args[0]}")
    args.ks, args.head_dims, args.heads, args.kv_heads = [kf], [e], hq, 0
    args.model_kv_heads = hkv
  log = lambda s: print(s, flush=True)

  if args.from_json:
    common.update_results("mask_kernels", section(json.load(open(args.from_json))), args.results)
    return 0
  try:
    import tokamax  # pylint: disable=import-outside-toplevel
    tk_version = tokamax.__version__
  except Exception as e:  # pylint: disable=broad-except
    tk_version = f"not installed ({type(e).__name__}: {str(e)[:80]})"
    args.backends = [b for b in args.backends if b != "tokamax"]
  data = run(args, log)
  data["meta"] = dict(
      date=datetime.date.today().isoformat(), device=jax.devices()[0].device_kind,
      jax=jax.__version__, tokamax=tk_version, python=platform.python_version(),
      command="python benchmarks/mask_kernels.py " + " ".join(argv or sys.argv[1:]))
  if args.json:
    json.dump(data, open(args.json, "w"), indent=1)
  text = section(data)
  print(text)
  if args.results:
    common.update_results("mask_kernels", text, args.results)
  return 0


if __name__ == "__main__":
  sys.exit(main())
