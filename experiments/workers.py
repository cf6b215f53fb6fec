"""Worker processes of the experiment drivers: each (variant, seed) job runs as
``python -m MODULE --one VARIANT --seed S --spec JSON`` with its own log, a few at a time,
sharing one GPU (each gets 0.9 / parallel of its memory, nothing preallocated). A job that
fails beside others runs once more alone with 0.9 of the memory: the jobs resume what they
finished (checkpoints, probes, evaluations), and a share of the GPU too small for one
evaluation's rollout is the failure seen most (4 jobs on one H200)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _memory_env(parallel: int) -> dict[str, str]:
  return dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / max(parallel, 1):.3f}",
              XLA_PYTHON_CLIENT_PREALLOCATE="false")


def _pool(module: str, jobs: list[tuple[str, str, int]], spec: dict, parallel: int, logs: Path,
          light: frozenset[str]) -> list[tuple[str, str, int]]:
  """Runs ``jobs``, ``parallel`` at a time (light ones take no slot); returns those that
  failed."""
  env = _memory_env(parallel)
  todo, running, failed = list(jobs), {}, []
  busy = lambda: sum(1 for n in running if n not in light)
  while todo or running:
    while todo and (todo[0][0] in light or busy() < max(parallel, 1)):
      job = todo.pop(0)
      name, variant, seed = job
      log = open(logs / f"{name}.log", "a")
      cmd = [sys.executable, "-m", module, "--one", variant, "--seed", str(seed), "--spec", json.dumps(spec)]
      running[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, time.time(), job)
      print(f"{module}: started {name} (log {logs / (name + '.log')})", flush=True)
    time.sleep(0.5)
    for name, (proc, log, t0, job) in list(running.items()):
      if proc.poll() is None:
        continue
      log.close()
      del running[name]
      status = "done" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
      print(f"{module}: {name} {status} after {time.time() - t0:.0f} s", flush=True)
      if proc.returncode:
        failed.append(job)
  return failed


def run_pool(module: str, jobs: list[tuple[str, str, int]], spec: dict, parallel: int, logs: Path,
             light: frozenset[str] = frozenset()) -> None:
  """Runs ``jobs`` = [(log name, variant, seed)], ``parallel`` at a time; jobs named in
  ``light`` (e.g. evaluations that barely load the GPU) take no slot. With ``parallel`` > 1
  each failed job then runs once more, alone (``parallel`` = 1's memory share). A job that
  still fails is reported, not hidden: RuntimeError after all have run."""
  logs.mkdir(parents=True, exist_ok=True)
  failed = _pool(module, jobs, spec, parallel, logs, light)
  if failed and parallel > 1:
    print(f"{module}: running {[j[0] for j in failed]} again, one at a time", flush=True)
    failed = [f for job in failed for f in _pool(module, [job], spec, 1, logs, frozenset())]
  if failed:
    raise RuntimeError(f"runs {[j[0] for j in failed]} failed; see {logs}/<run>.log")


def worker_args(argv: list[str]) -> tuple[dict, str, int] | None:
  """(spec, variant, seed) if ``argv`` is a worker's command line, else None."""
  if argv[:1] != ["--one"]:
    return None
  spec = json.loads(argv[argv.index("--spec") + 1])
  return ({k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}, argv[1],
          int(argv[argv.index("--seed") + 1]))
