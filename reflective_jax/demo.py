"""``reflective-jax demo``: what triplet context buys, on a laptop CPU in minutes.

By default the demo loads the two policies shipped in ``checkpoints/`` (a reactive K=1
policy and a reflective OAO' K=4 policy, trained by ``experiments/calib_tables.py`` on
the identifiable calibration suite; each folder's PROVENANCE.md says how), and

  1. evaluates both, and the bias-blind expert (floor) and the compensating expert
     (ceiling), on the same episodes of the ``calib`` suite: nominal and a hidden
     calibration bias of 20-30 mm per axis (``eval --suite calib``);
  2. probes the reflective policy's context use (``reflective-jax probe``: how its
     commands move when the context's proprio or actions are shifted);
  3. prints one table (success with N and Wilson 95% intervals, the probe's slopes) and
     writes side-by-side GIFs of the two policies on the same biased episode.

``--from-scratch`` runs the whole machinery instead (generate -> train ``tiny_demo`` ->
evaluate -> report); a few CPU minutes of training are not expected to solve tasks.

Everything goes under ``--out`` (default ``runs/demo``); an ``--out`` that holds another
demo is refused unless ``--overwrite``. A persistent compilation cache in
``OUT/.jax_cache`` makes reruns faster.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

SHIPPED = {"reactive": "calib_reactive_k1", "reflective": "calib_oao_k4"}
SUMMARY = "demo.json"


@dataclasses.dataclass(frozen=True)
class DemoArgs:
  out: str = "runs/demo"
  """output directory"""
  checkpoints: str = "checkpoints"
  """folder of the shipped policies (calib_reactive_k1/, calib_oao_k4/)"""
  tasks: tuple[str, ...] = ("put_red_cube_in_bowl", "stack_red_cube_on_green_cube")
  """grasp tasks to evaluate (one pick-place, one stacking; the shipped policies trained on them)"""
  episodes_per_task: int = 8
  """evaluation episodes per task and category (N = tasks x this per cell)"""
  probe_examples: int = 12
  overwrite: bool = False
  """replace a demo already in --out"""
  from_scratch: bool = False
  """generate -> train tiny_demo -> evaluate -> report instead (the machinery, no result)"""
  scratch_episodes_per_task: int = 4
  """--from-scratch: generated demonstrations per task (12 tasks)"""
  scratch_train_steps: int = 150
  scratch_horizon: int = 120
  compile_cache: bool = True


def prepare_out(args: DemoArgs) -> Path:
  """The output folder, refusing one that holds another demo unless ``--overwrite``."""
  out = Path(args.out)
  if (out / SUMMARY).exists() or (out / "run").exists() or (out / "eval").exists():
    if not args.overwrite:
      raise FileExistsError(f"{out} holds another demo; pass --overwrite to replace it, or "
                            "--out NEW_FOLDER")
    for sub in ("eval", "run", "data", "probe", "gifs", SUMMARY, "table.md"):
      p = out / sub
      if p.is_dir():
        shutil.rmtree(p)
      elif p.exists():
        p.unlink()
  out.mkdir(parents=True, exist_ok=True)
  if args.compile_cache and not jax.config.jax_compilation_cache_dir:
    jax.config.update("jax_compilation_cache_dir", str((out / ".jax_cache").resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return out


def check_shipped(folder: str, image_size: int | None = None) -> tuple[dict[str, str], int]:
  """(role -> package path of each shipped policy, their image size); a missing,
  corrupted or mismatched one (another camera set or action size than the suite's,
  images of another size than ``image_size`` or than the other policy's) is named with
  the fix."""
  from reflective_jax.eval import policies  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import package  # pylint: disable=import-outside-toplevel
  paths = {}
  for role, name in SHIPPED.items():
    path = os.path.join(folder, name)
    if not package.is_package(path):
      raise FileNotFoundError(
          f"shipped policy {path} is missing ({package.PARAMS_FILE} not found): restore it with "
          f"`git checkout -- {path}`, pass --checkpoints FOLDER, or run `reflective-jax demo "
          "--from-scratch`")
    cfg, _, _ = package.load(path)       # names a corrupted or mismatched file
    image_size = cfg.model.image_size if image_size is None else image_size
    try:
      policies.check_compatible(cfg.model, image_size)
    except ValueError as e:
      raise ValueError(f"shipped policy {path}: {e}") from None
    paths[role] = path
  return paths, image_size


def _side_by_side(left: str, right: str, out: str, labels: tuple[str, str]) -> str | None:
  """One GIF of two evaluation GIFs of the same episode, left | right, labelled."""
  import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import report  # pylint: disable=import-outside-toplevel
  if not (os.path.isfile(left) and os.path.isfile(right)):
    return None
  a, b = (list(imageio.mimread(p)) for p in (left, right))
  n = max(len(a), len(b))
  a, b = a + [a[-1]] * (n - len(a)), b + [b[-1]] * (n - len(b))
  frames = []
  for fa, fb in zip(a, b):
    fa, fb = np.asarray(fa)[..., :3], np.asarray(fb)[..., :3]
    h = max(fa.shape[0], fb.shape[0])
    pad = lambda f: np.pad(f, ((0, h - f.shape[0]), (0, 0), (0, 0)), constant_values=255)
    row = np.concatenate([pad(fa), np.full((h, 6, 3), 255, np.uint8), pad(fb)], 1)
    img = Image.new("RGB", (row.shape[1], h + 14), (255, 255, 255))
    img.paste(Image.fromarray(row), (0, 14))
    draw = ImageDraw.Draw(img)
    draw.text((4, 1), labels[0], fill=(0, 0, 0))
    draw.text((fa.shape[1] + 10, 1), labels[1], fill=(0, 0, 0))
    frames.append(np.asarray(img))
  report.write_gif(out, frames)
  return out


def _cell(c: dict | None) -> str:
  if not c:
    return "–"
  lo, hi = c["ci95"]
  return f"{100 * c['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] (N={c['n']})"


def table(rows: list[tuple[str, dict, dict | None]]) -> str:
  """The demo's one table: per policy, Nominal and hard Rob. Calib-dagger success with N and
  Wilson intervals, and the probe's slopes where measured."""
  lines = ["| policy | Nominal | Rob. Calib† (hidden bias 20-30 mm/axis) | probe slope: proprio / actions / both |",
           "|---|---:|---:|---:|"]
  for label, cats, slopes in rows:
    s = ("–" if not slopes else
         " / ".join(f"{slopes[k]['slope']:.2f}" for k in ("proprio", "actions", "both")))
    lines.append(f"| {label} | {_cell(cats.get('nominal'))} | {_cell(cats.get('calib_hard'))} | {s} |")
  return "\n".join(lines)


def run_shipped(args: DemoArgs) -> dict:
  from reflective_jax.eval import probe, run as eval_run, suites  # pylint: disable=import-outside-toplevel
  t0 = time.time()
  paths, image_size = check_shipped(args.checkpoints)
  out = prepare_out(args)
  stages: dict[str, float] = {}
  ev = suites.get_suite("calib")
  su = suites.environment(ev, image_size)
  evals = {}
  jobs = [("reactive", "vla", paths["reactive"]), ("reflective", "vla", paths["reflective"]),
          ("blind_expert", "blind_expert", ""), ("expert", "expert", "")]
  labels = {"reactive": "reactive K=1 (shipped)", "reflective": "reflective OAO' K=4 (shipped)",
            "blind_expert": "bias-blind expert (floor)", "expert": "compensating expert (ceiling)"}
  for i, (role, policy, run_dir) in enumerate(jobs, 1):
    print(f"\n=== [{i}/{len(jobs) + 1}] evaluate {labels[role]} on calib: nominal and Rob. Calib† "
          f"(t = {time.time() - t0:.0f} s)", flush=True)
    ts = time.time()
    evals[role] = eval_run.evaluate(eval_run.EvalArgs(
        run_dir=run_dir, policy=policy, suite="calib", categories=("nominal", "calib_hard"),
        tasks=args.tasks, episodes_per_task=args.episodes_per_task,
        batch_size=len(args.tasks) * 2 * args.episodes_per_task,
        gifs_per_category=1, latency_repeats=0, eviction="exact", label=labels[role],
        image_size=image_size, out=str(out / "eval" / role)), su=su)
    stages[f"eval_{role}_s"] = time.time() - ts
  print(f"\n=== [{len(jobs) + 1}/{len(jobs) + 1}] probe the reflective policy's context "
        f"(t = {time.time() - t0:.0f} s)", flush=True)
  ts = time.time()
  prb = probe.probe(probe.ProbeArgs(run_dir=paths["reflective"], examples=args.probe_examples,
                                    tasks=args.tasks,
                                    deltas_mm=(-20.0, 0.0, 20.0), switch_episodes=0, rebias_chunks=(),
                                    image_size=image_size, out=str(out / "probe")), su=su)
  stages["probe_s"] = time.time() - ts
  cats = {role: {c["name"]: c for c in r["categories"]} for role, r in evals.items()}
  rows = [(labels[r], cats[r], prb["slopes"] if r == "reflective" else None)
          for r in ("reactive", "reflective", "blind_expert", "expert")]
  md = table(rows)
  gifs = []
  for name in sorted(os.listdir(out / "eval" / "reactive" / "gifs")):
    if name.startswith("calib_hard"):
      g = _side_by_side(str(out / "eval" / "reactive" / "gifs" / name),
                        str(out / "eval" / "reflective" / "gifs" / name),
                        str(out / "gifs" / f"reactive_vs_reflective_{name}"),
                        ("reactive K=1", "reflective OAO' K=4"))
      gifs += [g] if g else []
  stages["total_s"] = time.time() - t0
  (out / "table.md").write_text(md + "\n")
  summary = {"mode": "shipped", "stages": stages, "table": md, "gifs": gifs,
             "checkpoints": paths, "device": jax.devices()[0].device_kind,
             "date": time.strftime("%Y-%m-%d")}
  (out / SUMMARY).write_text(json.dumps(summary, indent=1, default=float))
  print("\n" + md + "\n")
  print("Same episodes for every row (calib suite: achieved-pose proprio, so no single frame shows "
        "the bias). A reflective policy that reads the residual A - O' of its own commands has "
        "probe slopes near 1 / 1 / 0; a reactive one cannot respond (0 / 0 / 0).")
  for g in gifs:
    print(f"demo: side by side on the same biased episode: {g}")
  print("demo: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in stages.items()) + f"; outputs in {out}")
  return summary


def run_from_scratch(args: DemoArgs) -> dict:
  """generate -> train tiny_demo -> evaluate (nominal, Rob. Calib-dagger) -> report."""
  from reflective_jax import generate as generate_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import report, run as eval_run, suites  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import loop  # pylint: disable=import-outside-toplevel
  t0 = time.time()
  out = prepare_out(args)
  print("demo --from-scratch: the whole machinery on this CPU. A tiny model trained for a few CPU "
        "minutes is not expected to solve tasks: expect success near 0%; the shipped policies "
        "(`reflective-jax demo`) show a learned result.", flush=True)
  stages = {}
  banner = lambda i, text: print(f"\n=== [{i}/4] {text}  (t = {time.time() - t0:.0f} s)", flush=True)
  banner(1, f"generate {args.scratch_episodes_per_task} expert episodes per task")
  ts = time.time()
  data = out / "data"
  generate_lib.generate(generate_lib.GenerateArgs(
      out=data, episodes_per_task=args.scratch_episodes_per_task,
      perturbations=("none", "robot_calib_wide"), proprio_frame="achieved",
      max_steps=args.scratch_horizon, batch_size=16, overwrite=True))
  stages["generate_s"] = time.time() - ts
  banner(2, f"train tiny_demo for {args.scratch_train_steps} steps")
  ts = time.time()
  run_dir = out / "run"
  cfg = loop.parse(["tiny_demo", "--data.path", str(data), "--run-dir", str(run_dir),
                    "--steps", str(args.scratch_train_steps), "--ckpt-every", str(args.scratch_train_steps),
                    "--log-every", "25", "--mesh", "1", "1", "--data.allow-short-episodes", "--overwrite"])
  metrics = loop.train(cfg)
  stages["train_s"] = time.time() - ts
  banner(3, "evaluate: nominal and Rob. Calib† (hidden bias, calib suite)")
  ts = time.time()
  ev = suites.get_suite("calib")
  res = eval_run.evaluate(eval_run.EvalArgs(
      run_dir=str(run_dir), suite="calib", categories=("nominal", "calib_hard"),
      episodes_per_task=1, horizon=args.scratch_horizon, batch_size=18, gifs_per_category=1,
      latency_repeats=3, label="tiny_demo (OAO', K=8)", out=str(out / "eval")),
      su=suites.environment(ev, cfg.model.image_size))
  stages["eval_s"] = time.time() - ts
  banner(4, "report")
  md = report.compare_table([[res]], [res["label"]])
  (out / "table.md").write_text(md)
  stages["total_s"] = time.time() - t0
  summary = {"mode": "from_scratch", "stages": stages, "final_train_metrics": metrics, "table": md}
  (out / SUMMARY).write_text(json.dumps(summary, indent=1, default=float))
  print(md)
  print("demo: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in stages.items()) + f"; outputs in {out}")
  return summary


def run(args: DemoArgs) -> dict:
  return run_from_scratch(args) if args.from_scratch else run_shipped(args)


def main(argv: list[str] | None = None) -> None:
  import tyro  # pylint: disable=import-outside-toplevel
  args = tyro.cli(DemoArgs, args=sys.argv[1:] if argv is None else argv, prog="reflective-jax demo",
                  description=__doc__)
  run(args)
