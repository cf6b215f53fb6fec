"""Evaluation throughput: whole batched rollouts (``eval.rollout``) of a random-init VLA.

For each model config and batch size: one compiled rollout of ``--horizon`` environment
steps (nominal suite, tasks cycled over the batch, policy noise from the episode keys),
timed on its second call (the first compiles). Reported: episodes/s, policy steps/s
(chunks: observe + act + commit per episode), environment steps/s, and the policy-step
latency measured alone (``rollout.measure_latency``, act + commit at the batch one policy
call sees, ``--policy-batch`` or the whole batch, full K-slot window). A latency that does
not fit is reported as such and keeps the throughput row. A random policy rarely succeeds,
so episodes run the full horizon.

  python benchmarks/eval_throughput.py                                  # CPU defaults
  python benchmarks/eval_throughput.py --configs tiny small --batches 64 256 1024 2048 \
      --horizon 200                                                      # GPU
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import reflective_jax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from benchmarks import common  # noqa: E402
from reflective_jax.data import stats as stats_lib  # noqa: E402
from reflective_jax.envs import suite as suite_lib  # noqa: E402
from reflective_jax.eval import policies, rollout, suites  # noqa: E402
from reflective_jax.model import configs, policy as policy_lib  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
  configs: tuple[str, ...] = ("tiny", "small")
  batches: tuple[int, ...] = (64,)
  """episodes per compiled rollout (e.g. 64 256 1024 2048 on a GPU)"""
  horizon: int = 40
  """environment steps per episode (4 chunks at C=10)"""
  policy_batch: int = 0
  """episodes per policy call inside the rollout (0 = the whole batch; see rollout.rollout)"""
  context_frames: int = 8
  eviction: str = "fast"
  latency_repeats: int = 3
  write: bool = True
  """update benchmarks/RESULTS.md (section eval_throughput)"""


def _identity_stats(dim: int) -> stats_lib.DimStats:
  return stats_lib.DimStats(np.zeros(dim, np.float32), np.ones(dim, np.float32),
                            -np.ones(dim, np.float32), np.ones(dim, np.float32))


def measure(su, name: str, batch: int, args: Args) -> dict:
  cfg = configs.get_config(name, context_frames=args.context_frames)
  params = policy_lib.init(cfg, jax.random.key(0))
  norm = stats_lib.NormStats(_identity_stats(cfg.proprio_dim), _identity_stats(cfg.action_dim))
  pol = policies.VLAPolicy.create(cfg, params, norm, eviction=args.eviction)
  ev = suites.get_suite("nominal", horizon=args.horizon)
  per_task = -(-batch // 12)
  insts = suites.instances(ev, range(12), per_task)[:batch]
  eps = suites.make_episodes(ev, insts, pol)
  run = lambda: jax.block_until_ready(
      rollout.rollout(su, pol, eps, args.horizon, policy_batch=args.policy_batch or None))
  t0 = time.perf_counter()
  run()
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  res = run()
  wall = time.perf_counter() - t0
  chunks = rollout.num_chunks(args.horizon, cfg.chunk)
  try:
    lat = rollout.measure_latency(su, pol, eps, cfg.context_frames, args.latency_repeats,
                                  policy_batch=args.policy_batch or None)
  except Exception as e:  # pylint: disable=broad-except
    traceback.print_exc()
    lat = {"full_window_ms": None, "first_chunk_ms": None, "error": common.failure_text(e)}
  row = {"config": name, "params_M": policy_lib.param_count(cfg) / 1e6, "batch": batch,
         "first_call_s": first, "wall_s": wall, "episodes_per_s": batch / wall,
         "policy_steps_per_s": batch * chunks / wall,
         "env_steps_per_s": float(np.sum(np.asarray(res.steps))) / wall,
         "latency_ms": lat["full_window_ms"], "latency_first_ms": lat["first_chunk_ms"],
         "latency_error": lat.get("error"),
         "peak_mem_gib": common.peak_memory_gib()}
  print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
        flush=True)
  return row


def section(args: Args, rows: list[dict], load: float) -> str:
  cmd = "python benchmarks/eval_throughput.py " + " ".join(sys.argv[1:])
  lines = ["## Evaluation throughput (`benchmarks/eval_throughput.py`)", "",
           common.header(cmd.strip(), "mujoco", "mujoco-mjx").rstrip(),
           f"- setup: random-init VLA (K={args.context_frames}, {args.eviction} eviction, "
           f"10 Euler steps), nominal suite, 64x64 x 2 cameras, horizon {args.horizon} env steps "
           f"= {rollout.num_chunks(args.horizon, 10)} chunks of C=10, one jitted scan-of-vmap per "
           f"call (policy on {args.policy_batch or 'all'} episodes at a time), timed on the second call; latency: act + commit jitted alone at the policy batch, "
           "full window, median",
           f"- 1-min load average {load:.1f} at start (the cores may be shared); on CPU the "
           "`small` preset computes in bfloat16, which XLA:CPU emulates (slow)", "",
           "| config | params (M) | batch | episodes/s | policy steps/s | env steps/s | "
           "batched policy step (ms) | first call incl. compile (s) | peak device memory so far (GiB) |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
  lines += [f"| {r['config']} | {r['params_M']:.2f} | {r['batch']} | {r['error']} |" + " |" * 5
            if "error" in r else
            f"| {r['config']} | {r['params_M']:.2f} | {r['batch']} | {r['episodes_per_s']:.2f} | "
            f"{r['policy_steps_per_s']:.1f} | {r['env_steps_per_s']:.0f} | "
            + (r["latency_error"] if r.get("latency_ms") is None else f"{r['latency_ms']:.1f}") + " | "
            f"{r['first_call_s']:.0f} | "
            + ("n/a" if r.get("peak_mem_gib") is None else f"{r['peak_mem_gib']:.1f}") + " |"
            for r in rows]
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(Args, args=argv)
  load = os.getloadavg()[0]
  su = suite_lib.make(64)
  # An unknown config fails here, before any row.
  cfgs = {name: configs.get_config(name, context_frames=args.context_frames) for name in args.configs}
  rows = []
  for name in args.configs:
    for b in args.batches:
      try:
        rows.append(measure(su, name, b, args))
      except Exception as e:  # pylint: disable=broad-except
        # A batch that does not fit (small at 2048 asked 119 GiB of an H100 on 2026-12-13)
        # becomes a row, traceback in the log, and the sweep goes on.
        traceback.print_exc()
        rows.append({"config": name, "params_M": policy_lib.param_count(cfgs[name]) / 1e6, "batch": b,
                     "error": common.failure_text(e)})
        print(rows[-1], flush=True)
  text = section(args, rows, load)
  print(text)
  if args.write:
    common.update_results("eval_throughput", text)


if __name__ == "__main__":
  main()
