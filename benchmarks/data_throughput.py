"""Data-pipeline throughput: packed K-frame examples/s at 0, 1, 2 grain workers.

Shapes are the ``small`` config's (2 cameras of 64x64, K=8, C=10, P=A=7) on a synthetic
dataset written to a temporary directory. Prints a table and replaces the
"Data pipeline throughput" section of benchmarks/RESULTS.md (``--no-write`` to skip).

  python benchmarks/data_throughput.py            # defaults below
  python benchmarks/data_throughput.py --workers 0 4 --batch-size 64
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import sys
import tempfile
import time

import reflective_jax  # noqa: F401  (XLA flags before jax)
import grain
import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
import numpy as np
import tyro

from reflective_jax.data import pipeline, store
from reflective_jax.data.episode import Episode
from reflective_jax.model.configs import get_config




@dataclasses.dataclass(frozen=True)
class Args:
  workers: tuple[int, ...] = (0, 1, 2)
  batch_size: int = 32
  num_batches: int = 40          # timed batches per setting (after one warm-up batch)
  repeats: int = 3               # fresh iterator per repeat; the table gives the median
  episodes: int = 24
  steps: int = 160               # per episode (LIBERO demos are ~100-300 steps)
  read_threads: int = 2
  max_gap: int = 15
  write: bool = True             # update benchmarks/RESULTS.md


def write_dataset(root: str, args: Args, cfg) -> None:
  rng = np.random.default_rng(0)
  w = store.DatasetWriter(root)
  per_shard = 8
  for s in range(0, args.episodes, per_shard):
    eps = []
    for e in range(s, min(s + per_shard, args.episodes)):
      t, hw = args.steps, cfg.image_size
      eps.append(Episode(
          images={c: rng.integers(0, 256, (t, hw, hw, 3), dtype=np.uint8) for c in cfg.cameras},
          proprio=rng.normal(size=(t, cfg.proprio_dim)).astype(np.float32),
          actions=rng.normal(size=(t, cfg.action_dim)).astype(np.float32),
          instruction="pick up the red cube and place it in the bowl", task_id=e))
    w.write_shard(s // per_shard, eps)
  w.finalize({"suite": "benchmark"})


def measure(dcfg, cfg, num_batches: int) -> dict:
  t0 = time.perf_counter()
  it = pipeline.make_train_iterator(dcfg, cfg)
  try:
    next(it)
    startup = time.perf_counter() - t0
    t1 = time.perf_counter()
    for _ in range(num_batches):
      b = next(it)
    dt = time.perf_counter() - t1
  finally:
    if hasattr(it, "close"):
      it.close()
  return {"workers": dcfg.num_workers, "startup_s": startup, "ex_per_s": num_batches * dcfg.batch_size / dt,
          "batch_per_s": num_batches / dt, "mb_per_batch": pipeline.batch_nbytes(b) / 2**20}


def main(argv=None) -> None:
  args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv)
  cfg = get_config("small")
  rows, load = [], os.getloadavg()[0]
  with tempfile.TemporaryDirectory() as root:
    t0 = time.perf_counter()
    write_dataset(root, args, cfg)
    write_s = time.perf_counter() - t0
    for w in args.workers:
      dcfg = pipeline.DataConfig(path=root, batch_size=args.batch_size, max_gap=args.max_gap,
                                 num_workers=w, read_threads=args.read_threads)
      runs = sorted((measure(dcfg, cfg, args.num_batches) for _ in range(args.repeats)),
                    key=lambda r: r["ex_per_s"])
      rows.append(dict(runs[len(runs) // 2], lo=runs[0]["ex_per_s"], hi=runs[-1]["ex_per_s"]))
      print(f"workers={w}: {[round(r['ex_per_s']) for r in runs]} examples/s", flush=True)
  table = ["| workers | examples/s (median) | min-max | batches/s | first batch (s) | MiB/batch |",
           "|---:|---:|---:|---:|---:|---:|"]
  table += [f"| {r['workers']} | {r['ex_per_s']:.0f} | {r['lo']:.0f}-{r['hi']:.0f} | "
            f"{r['batch_per_s']:.1f} | "
            f"{r['startup_s']:.1f} | {r['mb_per_batch']:.1f} |" for r in rows]
  cmd = "python benchmarks/data_throughput.py " + " ".join(
      sys.argv[1:] if argv is None else argv)
  text = "\n".join([
      "## Data pipeline throughput (`benchmarks/data_throughput.py`)", "",
      f"- date: {datetime.date.today().isoformat()}",
      f"- device: {common.cpu_name()}, {os.cpu_count()} cores visible (host CPU; no accelerator used); "
      f"1-min load average {load:.2f} at start (the cores are shared)",
      f"- versions: python {platform.python_version()}, jax {jax.__version__}, "
      f"grain {grain.__version__ if hasattr(grain, '__version__') else '0.2.18'}, "
      f"numpy {np.__version__}",
      f"- command: `{cmd.strip()}`",
      f"- shapes: `small` config: {len(cfg.cameras)} cameras x {cfg.image_size}x"
      f"{cfg.image_size}, K={cfg.context_frames}, C={cfg.chunk}, G={args.max_gap}, "
      f"batch {args.batch_size}; synthetic dataset of {args.episodes} episodes x {args.steps} "
      f"steps (written in {write_s:.1f} s); {args.read_threads} read threads per process; "
      f"{args.num_batches} timed batches after one warm-up, {args.repeats} repeats", "",
      *table, ""])
  print(text)
  if args.write:
    common.update_results("data_throughput", text)
    print(f"updated {common.RESULTS}")


if __name__ == "__main__":
  main()
