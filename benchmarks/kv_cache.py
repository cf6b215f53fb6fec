"""Per-step policy latency vs context length K: cached (exact and fast eviction) vs
no cache, batch 1 (one robot), 10 denoising steps.

A cached step, in steady state (window full, so every step evicts):
  encode O_t once -> advance (commit A_{t-1}, O_t and observe O_t in one decoder pass)
  -> act (10 Euler steps); "fast, two passes" runs commit and observe as two passes;
"fast, unrolled" has no while loop (layers and Euler steps unrolled); "fast, pallas" uses
the block-sparse Pallas attention kernel (one kernel per layer-step) instead of XLA's;
"fast, pallas advance" only for advance (act stays on XLA), "fast, cudnn advance" cuDNN's
fused attention with the dense mask only for advance; "..., decode" runs act's
attention through the split-key kernel (``kernels/decode.py``); "fast, split" attends to the
cache's and the new tokens' keys as two parts under one softmax instead of concatenating them
in every layer-step (``ModelConfig.split_cache_attention``); "fast, ring" keeps the cache
as a ring of K slots, so eviction moves an index instead of copying the window
(``ModelConfig.ring_cache``), and "fast, ring, split" adds the split attention;
"fast, cudnn act" runs act's attention (the 10 queries of each layer-step against the
cache) as one cuDNN fused kernel with the dense mask instead of XLA's ~8 small ones,
"fast, ring, cudnn act" on the ring, and "fast, cudnn" advance's attention too;
"fast, decode advance" runs advance's attention (one frame's tokens against the window)
through the split-key kernel, tiled over the queries (act stays on XLA), and
"fast, ring, decode advance" on the ring, which the block-sparse kernel cannot serve;
"fast, decode, pallas advance" and "fast, decode, decode advance" run act through the
split-key kernel and advance through the block-sparse or split-key one (each call site
with its own tiles, ``ModelConfig.act_decode_tiles`` / ``advance_decode_tiles``);
"..., layers unrolled" runs the layers as straight-line code inside the Euler-step loop
(``scan_layers=False``), so each layer's weights and cached keys/values are static slices
that do not change between Euler steps, instead of a dynamic slice per loop iteration;
"..., serving weights" (any cached mode) runs on ``cache.serving_params``: each layer's
weights their own buffers and kv / gate_up already the GEMM's matrices, so no loop
iteration copies or transposes a weight (the layers then run one by one).
No cache: "prefix per chunk" re-encodes the whole K-frame window (images included)
once per chunk and then denoises against it; "full" recomputes the whole packed
sequence at every denoising step.

  python benchmarks/kv_cache.py --models small base --ks 1 2 4 8 --write
  python benchmarks/kv_cache.py --models small --ks 1 8 --modes fast --profile-dir /tmp/kvprof
  python benchmarks/kv_cache.py --models base --ks 8 --modes fast --profile-dir /tmp/kvprof \
      --hlo-dir /tmp/kvhlo          # + each top op's HLO instruction (shapes, JAX op, source)

``--cuda-graphs`` runs everything with XLA's command buffers (CUDA graphs) for every kind of
op, loops and conditionals included (``CUDA_GRAPH_FLAGS``): the host launches one graph per
step instead of each kernel and each loop iteration's predicate round trip.

Every row of a model is timed in the same rounds, one step of each per round (the order
rotated each round), after all of them are compiled and warm: the ratios compare steps
run side by side, so a drift of the machine during the run moves every row alike.

``--advance-blocks FIELDS...``, ``--act-decode-tiles TILES...`` and
``--advance-decode-tiles TILES...`` add rows "MODE [FIELDS]", "MODE [act TILES]" and
"MODE [advance TILES]": a mode whose call site runs that kernel, with that
``ModelConfig`` field changed, timed in the same rounds as the mode itself.

``--profile-dir`` traces ``--iters`` steady-state fast cached steps per (model, K) and adds
device time per kind of op for every K, and each K's top ops (``profile_summary.py``):
where the K-dependent part of the step goes.

Goal (docs/DESIGN.md §7): fast cached latency at K=8 <= 1.15x that at K=1 (paper: 1.43x).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import time
from typing import NamedTuple

sys.path.insert(0, os.path.dirname(__file__))
import reflective_jax  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402
import profile_summary  # noqa: E402
from reflective_jax.kernels import decode  # noqa: E402
from reflective_jax.model import batch as batch_lib, cache, configs, policy  # noqa: E402

MODES = ("fast", "exact", "fast, two passes", "fast, unrolled", "fast, pallas",
         "fast, pallas advance", "fast, cudnn advance", "fast, decode", "fast, unrolled, decode", "fast, split",
         "fast, ring", "fast, ring, split", "fast, cudnn act", "fast, ring, cudnn act", "fast, cudnn",
         "fast, layers unrolled", "fast, ring, layers unrolled", "fast, pallas advance, layers unrolled",
         "fast, decode advance", "fast, decode advance, layers unrolled", "fast, ring, decode advance",
         "fast, ring, decode advance, layers unrolled", "fast, decode, pallas advance",
         "fast, decode, decode advance", "fast, ring, decode, decode advance", "prefix per chunk",
         "full")


# XLA:GPU command buffers for all op kinds, WHILE and CONDITIONAL included (on-device loops via
# CUDA graph conditional nodes), and a graph for even the smallest sequence.
CUDA_GRAPH_FLAGS = ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,"
                    "WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1")


def add_xla_flags(flags: str, option: str) -> None:
  """Appends ``flags`` to XLA_FLAGS for command-line ``option``; XLA reads them only when jax
  creates its backends, so this must run before that."""
  from jax._src import xla_bridge  # pylint: disable=import-outside-toplevel
  if xla_bridge.backends_are_initialized():
    raise RuntimeError(f"{option} must be set before jax initialises its backends")
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()


def use_cuda_graphs() -> None:
  """Appends ``CUDA_GRAPH_FLAGS`` to XLA_FLAGS; must run before jax creates its backends."""
  add_xla_flags(CUDA_GRAPH_FLAGS, "--cuda-graphs")


class CachedMode(NamedTuple):
  eviction: str
  fused: bool = True              # commit + observe as one advance pass
  unroll: bool = False            # no loop over layers or Euler steps
  attention: str | None = None    # attention backend; None = the config's
  act_attention: str | None = None  # backend of act's denoising steps (ModelConfig.act_attention)
  advance_attention: str | None = None  # backend of the cache-writing passes (ModelConfig.advance_attention)
  split: bool = False             # ModelConfig.split_cache_attention: no cache/new key concat
  ring: bool = False              # ModelConfig.ring_cache: eviction moves an index, no copy
  layers_unrolled: bool = False   # scan_layers=False, Euler steps still a loop: each layer's
                                  # weights and cache a static slice, the same every step
  serving: bool = False           # cache.serving_params: per-layer weight buffers, kv and
                                  # gate_up as GEMM matrices (layers run one by one)


_CACHED = {"fast": CachedMode("fast"), "exact": CachedMode("exact"),
           "fast, two passes": CachedMode("fast", fused=False),
           "fast, unrolled": CachedMode("fast", unroll=True),
           "fast, pallas": CachedMode("fast", attention="pallas"),
           "fast, pallas advance": CachedMode("fast", attention="pallas", act_attention="xla"),
           "fast, cudnn advance": CachedMode("fast", attention="cudnn", act_attention="xla"),
           "fast, decode": CachedMode("fast", act_attention="decode"),
           "fast, unrolled, decode": CachedMode("fast", unroll=True, act_attention="decode"),
           "fast, split": CachedMode("fast", split=True),
           "fast, ring": CachedMode("fast", ring=True),
           "fast, ring, split": CachedMode("fast", split=True, ring=True),
           "fast, cudnn act": CachedMode("fast", act_attention="cudnn"),
           "fast, ring, cudnn act": CachedMode("fast", act_attention="cudnn", ring=True),
           "fast, cudnn": CachedMode("fast", attention="cudnn"),
           "fast, layers unrolled": CachedMode("fast", layers_unrolled=True),
           "fast, ring, layers unrolled": CachedMode("fast", ring=True, layers_unrolled=True),
           "fast, pallas advance, layers unrolled": CachedMode(
               "fast", attention="pallas", act_attention="xla", layers_unrolled=True),
           "fast, decode advance": CachedMode("fast", advance_attention="decode"),
           "fast, decode advance, layers unrolled": CachedMode(
               "fast", advance_attention="decode", layers_unrolled=True),
           "fast, ring, decode advance": CachedMode("fast", ring=True, advance_attention="decode"),
           "fast, ring, decode advance, layers unrolled": CachedMode(
               "fast", ring=True, advance_attention="decode", layers_unrolled=True),
           "fast, decode, pallas advance": CachedMode("fast", attention="pallas", act_attention="decode"),
           "fast, decode, decode advance": CachedMode("fast", act_attention="decode",
                                                      advance_attention="decode"),
           "fast, ring, decode, decode advance": CachedMode("fast", act_attention="decode",
                                                            advance_attention="decode", ring=True)}
# Every cached mode on cache.serving_params' weights (not in the default run).
SERVING = ", serving weights"
_CACHED.update({name + SERVING: m._replace(serving=True) for name, m in list(_CACHED.items())})



def cached_step(cfg, eviction, num_steps, fused=True, unroll=False):
  """encode O_t -> ``cache.advance`` (commit A_{t-1}, O_t and observe O_t in one decoder
  pass, as the evaluation policy runs) or, ``fused=False``, ``commit`` then ``observe``
  (two passes) -> ``act``. ``unroll``: layers and Euler steps as straight-line code
  (``scan_layers=False``, ``act(unroll=True)``): no while loop in the step."""
  if unroll:
    cfg = dataclasses.replace(cfg, scan_layers=False)

  def step(params, kv, prev_actions, images, proprio, tokens, mask, frame_step, noise):
    obs = policy.encode_observation(cfg, params, images, proprio)
    if fused:
      kv = cache.advance(cfg, params, kv, prev_actions, jnp.ones((tokens.shape[0],), bool), obs,
                         tokens, mask, frame_step, eviction)
    else:
      kv = cache.commit(cfg, params, kv, prev_actions, obs)
      kv = cache.observe(cfg, params, kv, obs, tokens, mask, frame_step, eviction)
    return kv, cache.act(cfg, params, kv, noise, num_steps, unroll=unroll)
  return jax.jit(step, donate_argnums=(1,))


def _steady_state(cfg, params, m: CachedMode, num_steps, ex, noise, serving=None):
  """The jitted cached step of mode ``m`` (on ``cfg`` changed as ``m`` says), the params it
  takes (``cache.serving_params``' form for ``m.serving``, built once per ``serving`` memo
  dict), a cache with its window full (so every further step evicts) and the step's inputs
  after the cache: (step, params, kv, args), batch 1."""
  cfg = _mode_config(cfg, m)
  if m.serving:
    memo = {} if serving is None else serving
    if "params" not in memo:   # the layout depends on the weights and dtype, not on K or mode
      memo["params"] = jax.jit(lambda p: cache.serving_params(cfg, p))(params)
    params = memo["params"]
  step = cached_step(cfg, m.eviction, num_steps, m.fused, m.unroll)
  args = (ex.actions[:, 0], ex.images[:, 0], ex.proprio[:, 0], ex.tokens, ex.token_mask,
          np.zeros((ex.tokens.shape[0],), np.int32), noise)
  kv = cache.reset(cfg, ex.tokens.shape[0])
  for _ in range(cfg.context_frames + 1):
    kv, out = step(params, kv, *args)
  jax.block_until_ready(out)
  return step, params, kv, args


def _mode_config(cfg, m: CachedMode):
  return dataclasses.replace(cfg, attention=m.attention or cfg.attention,
                             act_attention=m.act_attention or cfg.act_attention,
                             advance_attention=m.advance_attention or cfg.advance_attention,
                             split_cache_attention=m.split or cfg.split_cache_attention,
                             ring_cache=m.ring or cfg.ring_cache,
                             scan_layers=cfg.scan_layers and not m.layers_unrolled)


def mode_rows(cfg, modes, advance_blocks=(), act_tiles=(), advance_tiles=()
              ) -> list[tuple[str, str, dict[str, str]]]:
  """(row label, mode, ``ModelConfig`` overrides) per row: each mode as the config has it,
  then, for the cached modes whose call site runs the kernel, one row per value of
  ``advance_blocks`` (``advance_attention_blocks``, advance on the block-sparse kernel;
  "MODE [FIELDS]"), ``act_tiles`` (``act_decode_tiles``, act on the decode kernel;
  "MODE [act TILES]") and ``advance_tiles`` (``advance_decode_tiles``, advance on the
  decode kernel; "MODE [advance TILES]")."""
  rows = []
  for mode in modes:
    rows.append((mode, mode, {}))
    if mode not in _CACHED:
      continue
    run = _mode_config(cfg, _CACHED[mode])
    if run.advance_backend == "pallas":
      rows += [(f"{mode} [{v}]", mode, {"advance_attention_blocks": v}) for v in advance_blocks]
    if run.act_backend == "decode":
      rows += [(f"{mode} [act {v}]", mode, {"act_decode_tiles": v}) for v in act_tiles]
    if run.advance_backend == "decode":
      rows += [(f"{mode} [advance {v}]", mode, {"advance_decode_tiles": v}) for v in advance_tiles]
  return rows


def step_timer(cfg, params, mode, num_steps, serving=None):
  """A function that runs one more steady-state step of ``mode`` (compiled and warmed up
  here) and returns its wall time in ms; the cached modes carry their cache from call to
  call. ``serving``: a memo dict shared by the timers of one model's weights."""
  b = 1
  ex = batch_lib.fake_batch(cfg, b)
  noise = jnp.asarray(np.random.default_rng(0).normal(size=(b, cfg.chunk, cfg.action_dim)), jnp.float32)
  if mode in ("prefix per chunk", "full"):
    fn = (jax.jit(lambda p, bt, n: cache.act(cfg, p, cache.prefill(cfg, p, bt), n, num_steps))
          if mode == "prefix per chunk" else
          jax.jit(lambda p, bt, n: policy.sample_actions_uncached(cfg, p, bt, n, num_steps)))
    for _ in range(2):
      jax.block_until_ready(fn(params, ex, noise))

    def sample():
      t0 = time.perf_counter()
      jax.block_until_ready(fn(params, ex, noise))
      return (time.perf_counter() - t0) * 1e3
    return sample
  step, params, kv, args = _steady_state(cfg, params, _CACHED[mode], num_steps, ex, noise, serving)
  state = {"kv": kv}

  def sample():
    t0 = time.perf_counter()
    state["kv"], out = step(params, state["kv"], *args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) * 1e3
  return sample


def interleaved_medians(timers: dict, iters: int) -> dict[object, float]:
  """Median ms of ``iters`` samples of every timer, taken in rounds (one sample of each
  per round, the order rotated each round), so that every row sees the same drift of the
  machine: the K=8 / K=1 ratio compares steps timed side by side, not minutes apart."""
  keys = list(timers)
  samples = {key: [] for key in keys}
  for i in range(iters):
    for key in keys[i % len(keys):] + keys[:i % len(keys)]:
      samples[key].append(timers[key]())
  return {key: float(np.median(v)) for key, v in samples.items()}


PARTS = ("encode", "commit", "observe", "advance", "act")


def measure_parts(cfg, params, eviction, num_steps, iters) -> dict[str, float]:
  """Steady-state ms of each part of a cached step, each jitted alone (window full)."""
  ex = batch_lib.fake_batch(cfg, 1)
  noise = jnp.zeros((1, cfg.chunk, cfg.action_dim), jnp.float32)
  _, _, kv, args = _steady_state(cfg, params, CachedMode(eviction), num_steps, ex, noise)
  encode = jax.jit(lambda p, im, pr: policy.encode_observation(cfg, p, im, pr))
  obs = encode(params, args[1], args[2])
  fns = {
      "encode": (encode, (params, args[1], args[2])),
      "commit": (jax.jit(lambda p, c, a, o: cache.commit(cfg, p, c, a, o)), (params, kv, args[0], obs)),
      "observe": (jax.jit(lambda p, c, o, t, m, f: cache.observe(cfg, p, c, o, t, m, f, eviction)),
                  (params, kv, obs, args[3], args[4], args[5])),
      "advance": (jax.jit(lambda p, c, a, o, t, m, f: cache.advance(
          cfg, p, c, a, jnp.ones((1,), bool), o, t, m, f, eviction)),
                  (params, kv, args[0], obs, args[3], args[4], args[5])),
      "act": (jax.jit(lambda p, c, n: cache.act(cfg, p, c, n, num_steps)), (params, kv, noise)),
  }
  return {name: common.timeit_ms(fn, *a, iters=iters) for name, (fn, a) in fns.items()}


def profile_step(cfg, params, num_steps, iters, out_dir, mode: str = "fast", hlo_dir: str = ""
                 ) -> tuple[list, str, dict | None]:
  """Traces ``iters`` steady-state cached steps of ``mode`` (batch 1) into ``out_dir``;
  returns (``profile_summary.op_times`` of the trace's device lanes, what the lanes are,
  the step's HLO instructions from XLA's dump under ``hlo_dir``, None without one)."""
  ex = batch_lib.fake_batch(cfg, 1)
  noise = jnp.zeros((1, cfg.chunk, cfg.action_dim), jnp.float32)
  dumped_before = profile_summary.hlo_dumps(hlo_dir)
  step, params, kv, args = _steady_state(cfg, params, _CACHED[mode], num_steps, ex, noise)
  with jax.profiler.trace(out_dir, create_perfetto_trace=True):
    for _ in range(iters):
      kv, out = step(params, kv, *args)
    jax.block_until_ready(out)
  dump, hlo = profile_summary.newest_hlo_dump(hlo_dir, dumped_before), None
  if dump:
    with open(dump) as f:
      hlo = profile_summary.hlo_instructions(f.read())
  return (*profile_summary.trace_ops(out_dir), hlo)


def profile_text(profiles: dict, iters: int, top: int = 12) -> str:
  """Markdown: ms per step of each kind of op for every (model, K), then each one's ``top`` ops."""
  kinds = sorted({kd for ops, *_ in profiles.values() for kd in profile_summary.kind_ms(ops)} - {"total"})
  lines = ["Device self time per cached step (fast eviction unless the model names a mode), by kind of op (ms; "
           f"`--profile-dir`, {iters} steps traced):", "",
           "| model | K | total | " + " | ".join(kinds) + " |", "|---|---:|---:|" + "---:|" * len(kinds)]
  for (m, k), (ops, *_) in profiles.items():
    ms = profile_summary.kind_ms(ops, iters)
    lines.append(f"| {m} | {k} | {ms['total']:.3f} | " + " | ".join(f"{ms.get(kd, 0.0):.3f}" for kd in kinds) + " |")
  for (m, k), (ops, label, hlo) in profiles.items():
    lines += ["", f"Top ops, {m} K={k}:", "",
              profile_summary.markdown(ops, iters, top=top, lanes_label=label, hlo=hlo)]
  return "\n".join(lines)


def plot(results, path):
  """Latency-vs-K lines, one panel per model (``results[(model, mode, k)] = ms``)."""
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  panels = []
  for model in sorted({m for m, _, _ in results}):
    series = {mode: sorted((k, v) for (m, md, k), v in results.items() if m == model and md == mode)
              for mode in dict.fromkeys(md for m, md, _ in results if m == model)}
    ks = sorted({k for m, _, k in results if m == model})
    panels.append(Panel(f"{model}: per-step latency (ms) vs K", series, x_ticks=ks, log_x=True))
  line_panels(panels, path)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__)
  ap.add_argument("--models", nargs="+", default=["small"])
  ap.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4, 8])
  ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES + tuple(
      name for name in _CACHED if name.endswith(SERVING)),
                  help=f"default: every mode without '{SERVING[2:]}' (any cached mode takes it)")
  ap.add_argument("--num-steps", type=int, default=10)
  ap.add_argument("--iters", type=int, default=10)
  ap.add_argument("--plot", default=os.path.join(os.path.dirname(__file__), "kv_cache_latency.png"))
  ap.add_argument("--parts", action="store_true",
                  help="also time encode / commit / observe / advance / act alone (fast eviction) per K")
  ap.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
  ap.add_argument("--profile-dir", default="", help="also trace a cached step per K here")
  ap.add_argument("--profile-top", type=int, default=12, help="ops listed per traced (model, K)")
  ap.add_argument("--profile-modes", nargs="+", default=["fast"], choices=tuple(_CACHED),
                  help="the cached modes --profile-dir traces")
  ap.add_argument("--decode-blocks", type=int, nargs="+", metavar="N",
                  help="tiles of the decode kernel (modes '...decode...') at both call sites: "
                  "BLOCK_K KEYS_PER_SPLIT [ROWS_PER_TILE [NUM_WARPS]]; default each model's "
                  "ModelConfig.act_decode_tiles and advance_decode_tiles")
  ap.add_argument("--advance-blocks", nargs="+", default=[], metavar="FIELDS",
                  help="also run every mode whose advance runs the block-sparse kernel with "
                  "ModelConfig.advance_attention_blocks set to each of these (e.g. "
                  "'fwd_key_splits=4'), as rows 'MODE [FIELDS]' timed in the same rounds")
  for site in ("act", "advance"):
    ap.add_argument(f"--{site}-decode-tiles", nargs="+", default=[], metavar="TILES",
                    help=f"also run every mode whose {site} runs the decode kernel with "
                    f"ModelConfig.{site}_decode_tiles set to each of these (e.g. '64,128,16,4'), "
                    f"as rows 'MODE [{site} TILES]' timed in the same rounds")
  ap.add_argument("--hlo-dir", default="",
                  help="with --profile-dir: XLA dumps each traced step's optimized HLO here, and "
                       "the top ops list their HLO instructions")
  ap.add_argument("--cuda-graphs", action="store_true",
                  help="XLA command buffers (CUDA graphs) for all ops, loops included (GPU)")
  args = ap.parse_args(argv)
  if args.hlo_dir and not args.profile_dir:
    ap.error("--hlo-dir annotates the profile: pass --profile-dir as well")
  if args.hlo_dir:
    add_xla_flags(profile_summary.hlo_dump_flags(args.hlo_dir), "--hlo-dir")
  if args.cuda_graphs:
    use_cuda_graphs()
  for field, values in (("advance_attention_blocks", args.advance_blocks),
                        ("act_decode_tiles", args.act_decode_tiles),
                        ("advance_decode_tiles", args.advance_decode_tiles)):
    for value in values:
      try:
        configs.get_config("tiny", **{field: value})
      except ValueError as e:
        ap.error(str(e))
  if args.decode_blocks and not 2 <= len(args.decode_blocks) <= 4:
    ap.error("--decode-blocks takes BLOCK_K KEYS_PER_SPLIT [ROWS_PER_TILE [NUM_WARPS]]")
  tiles = ",".join(map(str, args.decode_blocks or ()))
  results, errors, parts, profiles, decode_tiles = {}, {}, {}, {}, {}
  for model in args.models:
    base = configs.get_config(model)
    if tiles:
      base = base.replace(act_decode_tiles=tiles, advance_decode_tiles=tiles)
    decode_tiles[model] = (base.act_decode_tiles, base.advance_decode_tiles)
    params = jax.jit(lambda k, c=base: policy.init(c, k))(jax.random.key(0))
    if base.dtype == "bfloat16":  # inference weights in bf16
      params = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    timers, serving = {}, {}
    for k in args.ks:
      cfg = dataclasses.replace(base, context_frames=k, context="none" if k == 1 else base.context)
      for label, mode, overrides in mode_rows(cfg, args.modes, args.advance_blocks,
                                              args.act_decode_tiles, args.advance_decode_tiles):
        try:
          timers[(model, label, k)] = step_timer(cfg.replace(**overrides), params, mode,
                                                 args.num_steps, serving)
          print(f"{model} K={k} {label}: compiled and warm", flush=True)
        except Exception as e:  # pylint: disable=broad-except  # one failing mode keeps the rest
          errors[(model, label, k)] = f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"
          print(f"{model} K={k} {label}: FAILED {errors[(model, label, k)]}", flush=True)
    for key, ms in interleaved_medians(timers, args.iters).items():
      results[key] = ms
      print(f"{key[0]} K={key[2]} {key[1]}: {ms:.2f} ms", flush=True)
    del timers, serving
    for k in args.ks:
      cfg = dataclasses.replace(base, context_frames=k, context="none" if k == 1 else base.context)
      if args.parts:
        parts[(model, k)] = measure_parts(cfg, params, "fast", args.num_steps, args.iters)
        print(f"{model} K={k} parts (ms): " + ", ".join(
            f"{n} {v:.2f}" for n, v in parts[(model, k)].items()), flush=True)
      for mode in args.profile_modes if args.profile_dir else ():
        label = model if mode == "fast" else f"{model} ({mode})"
        profiles[(label, k)] = profile_step(
            cfg, params, args.num_steps, args.iters,
            os.path.join(args.profile_dir, f"{model}-{mode.replace(', ', '-')}-k{k}"), mode,
            args.hlo_dir)
    del params
  rows = []
  for model in args.models:
    labels = dict.fromkeys(md for m, md, _ in (*results, *errors) if m == model)
    for mode in labels:
      vals = [results.get((model, mode, k)) for k in args.ks]
      ratio = (f"{vals[args.ks.index(8)] / vals[args.ks.index(1)]:.2f}x"
               if 1 in args.ks and 8 in args.ks and None not in vals else "n/a")
      cells = [f"{v:.1f}" if v is not None else "failed" for v in vals]
      rows.append(f"| {model} | {mode} | " + " | ".join(cells) + f" | {ratio} |")
  plot(results, args.plot)
  cmd = "python benchmarks/kv_cache.py " + shlex.join(argv if argv is not None else sys.argv[1:])
  text = ("## KV-cache policy latency (`benchmarks/kv_cache.py`)\n\n" + common.header(cmd) +
          f"- batch 1, {args.num_steps} denoising steps, median of {args.iters} steady-state steps "
          "(window full: every step evicts), every row of a model timed in the same rounds "
          "(one step of each per round); plot: `" + os.path.relpath(args.plot) + "`"
          + (f"; XLA_FLAGS += `{CUDA_GRAPH_FLAGS}`" if args.cuda_graphs else "")
          + ("; decode kernel tiles (" + ",".join(decode.DecodeBlocks.TILE_FIELDS) + "): " + "; ".join(
              f"{m} act {a}, advance {d}" for m, (a, d) in decode_tiles.items())
             if any("decode" in m for m in args.modes) else "") + "\n\n"
          "| model | mode | " + " | ".join(f"K={k} (ms)" for k in args.ks) + " | K=8 / K=1 |\n"
          "|---|---|" + "---:|" * (len(args.ks) + 1) + "\n" + "\n".join(rows))
  if errors:
    text += "\n\nFailed:\n" + "\n".join(f"- {m} {md} K={k}: `{e}`" for (m, md, k), e in errors.items())
  if parts:
    text += ("\n\nParts of the fast-eviction step, each jitted alone (ms):\n\n"
             "| model | K | " + " | ".join(PARTS) + " |\n|---|---:|" + "---:|" * len(PARTS) + "\n" +
             "\n".join(f"| {m} | {k} | " + " | ".join(f"{v[n]:.2f}" for n in PARTS) + " |"
                       for (m, k), v in parts.items()))
  if profiles:
    text += "\n\n" + profile_text(profiles, args.iters, args.profile_top)
  print(text)
  if args.write:
    common.update_results("kv_cache", text)


if __name__ == "__main__":
  main()
