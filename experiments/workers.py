"""Worker processes of the experiment drivers: each (variant, seed) job runs as
``python -m MODULE --one VARIANT --seed S --spec JSON`` with its own log, a few at a time,
sharing one GPU (each gets 0.9 / parallel of its memory, nothing preallocated)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def run_pool(module: str, jobs: list[tuple[str, str, int]], spec: dict, parallel: int, logs: Path,
             light: frozenset[str] = frozenset()) -> None:
  """Runs ``jobs`` = [(log name, variant, seed)], ``parallel`` at a time; jobs named in
  ``light`` (e.g. evaluations that barely load the GPU) take no slot. A failing job is
  reported, not hidden: RuntimeError after all have run."""
  env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / max(parallel, 1):.3f}",
             XLA_PYTHON_CLIENT_PREALLOCATE="false")
  logs.mkdir(parents=True, exist_ok=True)
  todo, running, failed = list(jobs), {}, []
  busy = lambda: sum(1 for n in running if n not in light)
  while todo or running:
    while todo and (todo[0][0] in light or busy() < max(parallel, 1)):
      name, variant, seed = todo.pop(0)
      log = open(logs / f"{name}.log", "a")
      cmd = [sys.executable, "-m", module, "--one", variant, "--seed", str(seed), "--spec", json.dumps(spec)]
      running[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, time.time())
      print(f"{module}: started {name} (log {logs / (name + '.log')})", flush=True)
    time.sleep(2)
    for name, (proc, log, t0) in list(running.items()):
      if proc.poll() is None:
        continue
      log.close()
      del running[name]
      status = "done" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
      print(f"{module}: {name} {status} after {time.time() - t0:.0f} s", flush=True)
      if proc.returncode:
        failed.append(name)
  if failed:
    raise RuntimeError(f"runs {failed} failed; see {logs}/<run>.log")


def worker_args(argv: list[str]) -> tuple[dict, str, int] | None:
  """(spec, variant, seed) if ``argv`` is a worker's command line, else None."""
  if argv[:1] != ["--one"]:
    return None
  spec = json.loads(argv[argv.index("--spec") + 1])
  return ({k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}, argv[1],
          int(argv[argv.index("--seed") + 1]))
