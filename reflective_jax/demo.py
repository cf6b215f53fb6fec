"""``reflective-jax demo``: the whole loop on a CPU in under ten minutes.

  1. generate  expert demonstrations in the MJX suite (nominal + calibration-shifted);
  2. train     the ``tiny_demo`` experiment on them;
  3. eval      the checkpoint nominally and under Rob. Calib-dagger (held-out bias);
  4. report    the table, side by side (``reflective-jax compare``).

Everything goes under ``--out`` (default ``runs/demo``): ``data/``, ``run/`` (with
``run/eval/{nominal,plus-hard}/`` reports and GIFs), ``table.md`` and ``demo.json`` (stage
wall times). A persistent compilation cache in ``OUT/.jax_cache`` makes reruns faster.
The tiny model trained for a few minutes is not expected to solve tasks: the demo
shows the machinery, not a result.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax


@dataclasses.dataclass(frozen=True)
class DemoArgs:
  out: str = "runs/demo"
  """output directory"""
  episodes_per_task: int = 4
  """generated demonstrations per task (12 tasks; half nominal, half calibration-shifted)"""
  train_steps: int = 150
  eval_episodes_per_task: int = 2
  horizon: int = 120
  """environment steps per evaluation episode"""
  overwrite: bool = True
  """regenerate and retrain if OUT already holds a demo"""
  compile_cache: bool = True


def _banner(i: int, text: str, t0: float) -> None:
  print(f"\n=== [{i}/4] {text}  (t = {time.time() - t0:.0f} s)", flush=True)


def run(args: DemoArgs) -> dict:
  from reflective_jax import generate as generate_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.envs import suite as suite_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import report, run as eval_run  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import loop  # pylint: disable=import-outside-toplevel

  t0 = time.time()
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  if args.compile_cache and not jax.config.jax_compilation_cache_dir:
    jax.config.update("jax_compilation_cache_dir", str((out / ".jax_cache").resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  stages = {}

  _banner(1, f"generate {args.episodes_per_task} expert episodes per task", t0)
  ts = time.time()
  data = out / "data"
  generate_lib.generate(generate_lib.GenerateArgs(
      out=data, episodes_per_task=args.episodes_per_task,
      perturbations=("none", "robot_calib_dagger"), max_steps=args.horizon, batch_size=16,
      overwrite=args.overwrite))
  stages["generate_s"] = time.time() - ts

  _banner(2, f"train tiny_demo for {args.train_steps} steps", t0)
  ts = time.time()
  run_dir = out / "run"
  cfg = loop.parse(["tiny_demo", "--data.path", str(data), "--run-dir", str(run_dir),
                    "--steps", str(args.train_steps), "--ckpt-every", str(args.train_steps),
                    "--log-every", "25", "--mesh", "1", "1", "--data.allow-short-episodes"]
                   + (["--overwrite"] if args.overwrite else []))
  metrics = loop.train(cfg)
  stages["train_s"] = time.time() - ts

  _banner(3, "evaluate: nominal and Rob. Calib† (held-out bias)", t0)
  ts = time.time()
  su = suite_lib.make(cfg.model.image_size)
  results = []
  for suite, cats in (("nominal", ()), ("plus-hard", ("robot_calib_dagger",))):
    results.append(eval_run.evaluate(eval_run.EvalArgs(
        run_dir=str(run_dir), suite=suite, categories=cats,
        episodes_per_task=args.eval_episodes_per_task, horizon=args.horizon,
        batch_size=12 * args.eval_episodes_per_task, gifs_per_category=2, latency_repeats=3,
        label="tiny_demo (OAO', K=8)"), su=su))
  stages["eval_s"] = time.time() - ts

  _banner(4, "report", t0)
  table = report.compare_table([results], [results[0]["label"]])
  (out / "table.md").write_text(table)
  stages["total_s"] = time.time() - t0
  summary = {"stages": stages, "final_train_metrics": metrics,
             "results": [os.path.join(str(run_dir), "eval", r["suite"], "results.json") for r in results]}
  (out / "demo.json").write_text(json.dumps(summary, indent=1, default=float))
  print(table)
  print("demo: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in stages.items()) + f"; outputs in {out}")
  return summary


def main(argv: list[str] | None = None) -> None:
  import tyro  # pylint: disable=import-outside-toplevel
  args = tyro.cli(DemoArgs, args=sys.argv[1:] if argv is None else argv, prog="reflective-jax demo",
                  description=__doc__)
  run(args)
