"""The report of ``experiments/paper_tables.py``: reads its output root and writes
``OUT/RESULTS.md`` (Tables 2 and 3 with N and Wilson 95% intervals, each variant paired
with reactive_k1 on the same episodes (exact McNemar), per-seed rates with several seeds,
the goal checks, the commands it is given), ``OUT/curves.png`` (training loss per run)
and ``OUT/summary.json``.

The output root holds ``ARGS_FILE`` (the arguments the runs were made with) and one run
directory per (variant, seed), ``run_path``: its ``eval/DIR/results.json`` for the
``EVAL_DIRS`` (and ``BLIND``), ``metrics.jsonl``, ``config.json`` and ``norm_stats.json``.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import reflective_jax  # noqa: F401  (XLA flags before jax)

if TYPE_CHECKING:
  from experiments.paper_tables import PaperArgs

# name -> (context, K); the K family of experiments/ (common.family).
VARIANTS: dict[str, tuple[str, int]] = {
    "reactive_k1": ("none", 1), "ablation_O": ("O", 8), "ablation_OA": ("OA", 8),
    "k2": ("OAO'", 2), "k4": ("OAO'", 4), "reflective_k8": ("OAO'", 8)}
TRAIN_MIX = ("none", "camera_dagger", "robot_calib_dagger")
HARD = ("camera_dagger", "robot_calib_dagger")
COLUMNS = (("camera_dagger", "Camera†"), ("robot_calib_dagger", "Rob. Calib†"), ("nominal", "Nominal"))
EVAL_DIRS = ("nominal", "plus-hard")
BLIND = "plus-hard-blind"   # the evaluation directory of --blind-eval
BASELINE = "reactive_k1"
ARGS_FILE = "paper_args.json"
# Rates are ratios of counts: compare point differences with a margin far below 1/N.
_EPS = 1e-9


def run_name(name: str, seed: int = 0) -> str:
  """The run directory's name (under ``--out``) of variant ``name`` trained with ``seed``."""
  return name if seed == 0 else f"{name}-seed{seed}"


def run_path(args: PaperArgs, name: str, seed: int = 0) -> Path:
  """The run directory of variant ``name`` trained with ``seed``."""
  return Path(args.out) / run_name(name, seed)


def made_with(args: PaperArgs) -> tuple[PaperArgs, list[str]]:
  """The arguments the runs in ``args.out`` were made with (``ARGS_FILE``, written by the
  driver's generate/train stages), and the fields where the current command line differs."""
  path = Path(args.out) / ARGS_FILE
  if not path.is_file():
    return args, []
  stored = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(path.read_text()).items()}
  # Before --seeds, one `seed` trained every variant into OUT/VARIANT: seed 0 is that layout.
  legacy_seed = stored.pop("seed", 0)
  if legacy_seed != 0:
    raise ValueError(f"{path} records runs trained with seed {legacy_seed} in OUT/VARIANT, where "
                     f"seed 0 now lives; move them to OUT/VARIANT-seed{legacy_seed} and delete "
                     "the `seed` entry, or pass a new --out")
  made = dataclasses.replace(args, **stored)
  return made, sorted(k for k in stored if getattr(args, k) != stored[k])


def _results_files(args: PaperArgs, name: str, seed: int, dirs: tuple[str, ...]) -> list[dict]:
  """The parsed RUN/eval/DIR/results.json of one run, for the ``dirs`` that exist."""
  paths = [run_path(args, name, seed) / "eval" / d / "results.json" for d in dirs]
  return [json.loads(p.read_text()) for p in paths if p.is_file()]


def _load_seed(args: PaperArgs, name: str, seed: int, dirs: tuple[str, ...] = EVAL_DIRS
               ) -> dict[str, dict]:
  """category name -> category result dict (rate, n, successes, ci95, ...) of one run."""
  return {c["name"]: c for r in _results_files(args, name, seed, dirs) for c in r["categories"]}


def _load(args: PaperArgs, name: str, dirs: tuple[str, ...] = EVAL_DIRS,
          seeds: tuple[int, ...] | None = None) -> dict[str, dict]:
  """category name -> result of variant ``name`` pooled over the seeds evaluated (of
  ``seeds``, default ``args.seeds``): successes and episodes summed, the Wilson interval of
  the pooled rate, ``seeds`` = how many. One seed gives its results unchanged. (Pooled
  intervals treat seeds as more episodes; the per-seed table shows the spread between them.)"""
  seeds = args.seeds if seeds is None else seeds
  per_seed = [r for r in (_load_seed(args, name, s, dirs) for s in seeds) if r]
  if len(per_seed) == 1:
    return {c: {**r, "seeds": 1} for c, r in per_seed[0].items()}
  from reflective_jax.eval import report as report_lib  # pylint: disable=import-outside-toplevel
  out = {}
  for cat in dict.fromkeys(c for r in per_seed for c in r):
    rows = [r[cat] for r in per_seed if cat in r]
    pooled = report_lib.rate_summary(sum(r["successes"] for r in rows), sum(r["n"] for r in rows))
    out[cat] = {"name": cat, "label": rows[0].get("label", cat), **pooled, "seeds": len(rows)}
  return out


def _episodes(args: PaperArgs, name: str, dirs: tuple[str, ...]) -> dict[tuple, bool]:
  """(seed, category, task id, rollout id) -> success over every evaluated seed of ``name``;
  {} where the results files carry no episode list."""
  return {(s, e["category"], e["task_id"], e["rollout"]): bool(e["success"])
          for s in args.seeds for r in _results_files(args, name, s, dirs)
          for e in r.get("episodes", [])}


def _metrics(args: PaperArgs, name: str, seed: int = 0) -> list[dict]:
  """The logged rows of one run's metrics.jsonl ([] before it trained)."""
  path = run_path(args, name, seed) / "metrics.jsonl"
  if not path.is_file():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _curve(rows: list[dict], k: int, batch: int | None = None) -> list[tuple[float, float]]:
  """(x, training loss per supervised frame) per logged row; x is the step, or with ``batch``
  the real (non-padded) frames seen so far in thousands: the sum over logging intervals of
  steps x batch x that row's mean valid frames per example."""
  # The loss is summed over the K frames of an example: per supervised frame it is loss/valid.
  out, seen, prev = [], 0.0, 0
  for r in rows:
    if "loss" not in r:
      continue
    valid = max(r.get("valid_frames", k), 1e-6)
    seen += (r["step"] - prev) * (batch or 0) * valid
    prev = r["step"]
    out.append((seen / 1e3 if batch else r["step"], r["loss"] / valid))
  return out


def _hard_avg(cats: dict[str, dict]) -> float | None:
  """Mean success over Camera-dagger and Rob. Calib-dagger; None if either is missing."""
  return sum(cats[h]["rate"] for h in HARD) / len(HARD) if all(h in cats for h in HARD) else None


def shell_command(argv: list[str]) -> str:
  """``reflective-jax ARGV`` as a shell line, each argument quoted where it needs it."""
  return "reflective-jax " + " ".join(shlex.quote(a) for a in argv)


def rate_cell(c: dict | None) -> str:
  """A rate summary as 'success % [Wilson 95% interval]'; '–' for None."""
  if c is None:
    return "–"
  lo, hi = c["ci95"]
  return f"{100 * c['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _table(rows: list[tuple[str, dict]]) -> str:
  head = ["Method", "context", "K"] + [label for _, label in COLUMNS] + ["Avg (Camera†, Rob. Calib†)"]
  lines = ["| " + " | ".join(head) + " |", "|---|---|---:|" + "---:|" * (len(head) - 3)]
  for name, cats in rows:
    ctx, k = VARIANTS[name]
    hard = _hard_avg(cats)
    avg = "–" if hard is None else f"{100 * hard:.1f}"
    lines.append("| " + " | ".join([name, ctx, str(k)] + [rate_cell(cats.get(c)) for c, _ in COLUMNS]
                                   + [avg]) + " |")
  return "\n".join(lines)


def _blind_table(args: PaperArgs, res: dict[str, dict[str, dict]]) -> list[str]:
  """Markdown lines comparing plus-hard with and without the context (``--blind-eval``);
  [] when no variant has a blind evaluation."""
  blind = {v: _load(args, v, (BLIND,)) for v in args.variants}
  rows = [v for v in args.variants if blind[v]]
  if not rows:
    return []
  hard = [c for c, _ in COLUMNS if c != "nominal"]
  labels = dict(COLUMNS)
  head = ["Method", "context", "K"] + [f"{labels[c]}{s}" for c in hard for s in ("", ", context emptied")]
  lines = ["### Does the model read its context? (plus-hard, context emptied before every chunk)", "",
           "Same checkpoints and instances; `eval --blind-context` drops the window before each "
           "decision, so every chunk is decided as at an episode's first step.", "",
           "| " + " | ".join(head) + " |", "|---|---|---:|" + "---:|" * (len(head) - 3)]
  for v in rows:
    ctx, k = VARIANTS[v]
    cells = [rate_cell(d.get(c)) for c in hard for d in (res[v], blind[v])]
    lines.append("| " + " | ".join([v, ctx, str(k), *cells]) + " |")
  return lines + [""]


def _seed_table(args: PaperArgs) -> list[str]:
  """Markdown lines: every run's rates per column, and each variant's mean and standard
  deviation over seeds; [] with one seed."""
  if len(args.seeds) < 2:
    return []
  head = ["Method", "seed"] + [label for _, label in COLUMNS]
  lines = ["### Per seed", "", "Each seed trained on the same data and was evaluated on the same "
           "instances; the last row of a variant is the mean ± standard deviation over its seeds.", "",
           "| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * len(COLUMNS)]
  for v in args.variants:
    runs = {s: _load_seed(args, v, s) for s in args.seeds}
    runs = {s: r for s, r in runs.items() if r}
    for s, r in runs.items():
      lines.append("| " + " | ".join([v, str(s)] + [_pct(r.get(c)) for c, _ in COLUMNS]) + " |")
    if len(runs) > 1:
      stats = []
      for c, _ in COLUMNS:
        x = [100 * r[c]["rate"] for r in runs.values() if c in r]
        stats.append(f"{np.mean(x):.1f} ± {np.std(x, ddof=1):.1f}" if len(x) > 1 else "–")
      lines.append("| " + " | ".join([f"**{v}**", "mean ± sd"] + stats) + " |")
  return lines + [""]


def _pct(c: dict | None) -> str:
  return "–" if c is None else f"{100 * c['rate']:.1f}"


def _paired_table(args: PaperArgs) -> list[str]:
  """Markdown lines: every variant against ``BASELINE`` on the same episodes (same seed,
  task and rollout id): the difference in points, the discordant pairs and the exact
  McNemar p-value; [] when the baseline or the episode lists are missing."""
  from reflective_jax.eval import report as report_lib  # pylint: disable=import-outside-toplevel
  base = _episodes(args, BASELINE, EVAL_DIRS)
  others = [v for v in args.variants if v != BASELINE]
  if not base or not others:
    return []
  labels = dict(COLUMNS)
  lines = [f"### Paired against {BASELINE} (same instances)", "",
           f"Per cell: variant minus {BASELINE} in points; (episodes only {BASELINE} solved / "
           f"only the variant solved), exact two-sided McNemar p; each seed is paired with the same "
           "seed of the baseline.", "",
           "| Method | " + " | ".join(labels[c] for c, _ in COLUMNS) + " |",
           "|---|" + "---:|" * len(COLUMNS)]
  for v in others:
    eps = _episodes(args, v, EVAL_DIRS)
    cells = []
    for cat, _ in COLUMNS:
      keys = [k for k in eps if k[1] == cat and k in base]
      if not keys:
        cells.append("–")
        continue
      only_base = sum(base[k] and not eps[k] for k in keys)
      only_v = sum(eps[k] and not base[k] for k in keys)
      p = report_lib.mcnemar_exact(only_base, only_v)
      p_text = "p<0.001" if p < 1e-3 else f"p={p:.3f}"
      cells.append(f"{100 * (only_v - only_base) / len(keys):+.1f} ({only_base}/{only_v}, {p_text})")
    lines.append("| " + " | ".join([v, *cells]) + " |")
  return lines + [""]


def data_groups(args: PaperArgs) -> list[list[str]]:
  """Runs grouped by the normalisation statistics they trained with (RUN/norm_stats.json,
  computed from the dataset): more than one group means the runs saw different data, e.g.
  a dataset regenerated on another device (its expert keeps other episodes). Runs without
  the file are left out."""
  groups: dict[str, list[str]] = {}
  for s in args.seeds:
    for v in args.variants:
      path = run_path(args, v, s) / "norm_stats.json"
      if path.is_file():
        groups.setdefault(path.read_text(), []).append(run_name(v, s))
  return list(groups.values())


def _eval_devices(args: PaperArgs) -> str:
  """The devices the evaluation files say the runs were evaluated (and trained) on."""
  kinds = {f"{d['platform']} ({d['kind']})" for v in args.variants for s in args.seeds
           for r in _results_files(args, v, s, EVAL_DIRS) for d in [r.get("device")] if d}
  return ", ".join(sorted(kinds)) or "unknown (no evaluation files yet)"


def common_seeds(args: PaperArgs, names: tuple[str, ...]) -> tuple[int, ...]:
  """The seeds of ``args.seeds`` that every variant of ``names`` has evaluated (so a
  comparison between them pools the same seeds); variants with no evaluation are ignored."""
  done = [{s for s in args.seeds if _load_seed(args, v, s)} for v in names]
  done = [d for d in done if d]
  return tuple(s for s in args.seeds if all(s in d for d in done))


def goal_checks(res: dict[str, dict[str, dict]],
                composition: dict[str, dict[str, dict]] | None = None) -> list[str]:
  """The goals, each as 'met' / 'not met' / 'not measured' with the numbers:
  reactive_k1 vs reflective_k8 from ``res``, the context composition (ablation_O,
  ablation_OA, reflective_k8) from ``composition`` (default ``res``)."""
  out = []
  composition = res if composition is None else composition
  r, f = res.get("reactive_k1", {}), res.get("reflective_k8", {})
  if "robot_calib_dagger" in r and "robot_calib_dagger" in f:
    a, b = r["robot_calib_dagger"], f["robot_calib_dagger"]
    gap = 100 * (b["rate"] - a["rate"])
    apart = b["ci95"][0] > a["ci95"][1]
    out.append(f"- Reflective K=8 ≥ 10 points above reactive K=1 on Rob. Calib†, intervals apart: "
               f"{'met' if gap >= 10 - _EPS and apart else 'not met'} ({gap:+.1f} points; intervals "
               f"{'do not overlap' if apart else 'overlap'}).")
  else:
    out.append("- Rob. Calib† gap: not measured.")
  if "nominal" in r and "nominal" in f:
    gap = 100 * (f["nominal"]["rate"] - r["nominal"]["rate"])
    out.append(f"- Reflective no more than 2 points below reactive nominally: "
               f"{'met' if gap >= -2 - _EPS else 'not met'} ({gap:+.1f} points).")
  else:
    out.append("- Nominal gap: not measured.")
  o, oa, oao = (_hard_avg(composition.get(v, {})) for v in ("ablation_O", "ablation_OA", "reflective_k8"))
  if None not in (o, oa, oao):
    out.append(f"- OAO' above both O and OA (average of Camera† and Rob. Calib†): "
               f"{'met' if oao > max(o, oa) else 'not met'} (O {100 * o:.1f}, OA {100 * oa:.1f}, "
               f"OAO' {100 * oao:.1f}).")
  else:
    out.append("- Context composition: not measured.")
  return out


def _budget_line(trained: dict[str, dict]) -> str:
  steps = {v: t["steps"] for v, t in trained.items()}
  if len(set(steps.values())) <= 1:
    return f"Matched budget: every variant trained {next(iter(steps.values()), 0)} steps."
  return ("**Budgets not matched**: the time limit stopped the variants at different steps ("
          + ", ".join(f"{v} {n}" for v, n in steps.items()) + ").")


def report(args: PaperArgs, batches: dict[str, int | None], commands: list[str]) -> str:
  """Writes OUT/RESULTS.md, OUT/curves.png and OUT/summary.json; returns the Markdown.
  Data and budget are described with the arguments the runs were made with (``made_with``).
  ``batches``: run name -> the batch size the run trained (or would train) with, None where
  not known; ``commands``: the command lines that reproduce the runs, listed last."""
  import jax  # pylint: disable=import-outside-toplevel
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  out = Path(args.out)
  if not out.is_dir():
    raise FileNotFoundError(f"paper report: {out} does not exist; run the generate and train "
                            "stages first (--stages generate train report), or pass the --out of that run")
  args, differ = made_with(args)
  res = {v: _load(args, v) for v in args.variants}
  runs = [(v, s) for s in args.seeds for v in args.variants]      # every (variant, seed)
  logged = {run_name(v, s): _metrics(args, v, s) for v, s in runs}
  k_of = {run_name(v, s): VARIANTS[v][1] for v, s in runs}
  by_step = {r: _curve(rows, k_of[r]) for r, rows in logged.items() if rows}
  by_frames = {r: _curve(rows, k_of[r], batches[r]) for r, rows in logged.items() if rows and batches[r]}
  line_panels([Panel("training loss per supervised frame vs step", by_step),
               Panel("... vs real frames seen (thousands)", by_frames)],
              str(out / "curves.png"), size=(560, 400))
  trained = {v: {"steps": rows[-1]["step"], "final_loss": rows[-1]["loss"],
                 "step_time_s": rows[-1].get("step_time_s"), "batch": batches[v],
                 "valid_frames": float(np.mean([r.get("valid_frames", np.nan) for r in rows]))}
             for v, rows in logged.items() if rows}
  # Each goal pools only the seeds its variants share (a variant with more seeds is not
  # compared on seeds the other lacks).
  pair, trio = ("reactive_k1", "reflective_k8"), ("ablation_O", "ablation_OA", "reflective_k8")
  goal_seeds = {g: common_seeds(args, g) for g in (pair, trio)}
  goal_res = {g: {v: _load(args, v, seeds=s) for v in g} for g, s in goal_seeds.items()}
  goals = goal_checks(goal_res[pair], goal_res[trio])
  goals += [f"- The {' / '.join(g)} goals pool seeds {', '.join(map(str, s))} only: the seeds "
            "all of them were evaluated with." for g, s in goal_seeds.items()
            if len(args.seeds) > 1 and s != args.seeds and all(goal_res[g].values())]
  ns = sorted({c["n"] for cats in res.values() for c in cats.values()})
  cell_n = "/".join(map(str, ns)) if ns else "none evaluated yet"
  table2 = [(v, res[v]) for v in ("reactive_k1", "reflective_k8") if v in res]
  table3a = [(v, res[v]) for v in ("ablation_O", "ablation_OA", "reflective_k8") if v in res]
  table3b = [(v, res[v]) for v in ("reactive_k1", "k2", "k4", "reflective_k8") if v in res]
  dev = jax.devices()[0]
  groups = data_groups(args)
  data_warning = ([f"- **These runs did not all train on the same data**: their normalisation "
                   f"statistics differ, in groups {groups}. Compare within a group only."]
                  if len(groups) > 1 else [])
  seeds_note = (f"; seeds {', '.join(map(str, args.seeds))} pooled per cell (N summed over "
                "seeds; see the per-seed table for the spread)" if len(args.seeds) > 1 else "")
  md = "\n".join([
      "## Results", "",
      f"- date of the report: {time.strftime('%Y-%m-%d')}; runs trained and evaluated on: "
      f"{_eval_devices(args)}; report written on {dev.platform} ({dev.device_kind}) with "
      f"jax {jax.__version__}",
      f"- data: {args.episodes_per_task} attempted expert episodes per task x "
      f"{len(args.tasks) or 12} tasks, mix "
      f"{', '.join(TRAIN_MIX)} (train ranges); {args.image_size}x{args.image_size} images",
      f"- budget (every variant): {args.frames_per_batch} "
      f"{'valid (non-padded) frames per batch on average' if args.match_real_frames else 'supervised frames per batch (batch size x K, padding included)'}; "
      f"flags `{' '.join(filter(None, (args.train_flags, args.extra_train_flags)))}`",
      *data_warning,
      *([f"- described with the arguments stored in `{ARGS_FILE}` when the runs were made; "
         f"this report's command line differs in {differ}"] if differ else []),
      f"- evaluation: N = {cell_n} episodes per cell (from the evaluation files); "
      "plus-hard at the held-out level; "
      f"cells are success % [Wilson 95% interval]{seeds_note}", "",
      "### Table 2: reactive vs reflective", "", _table(table2), "",
      "### Table 3a: context composition (K = 8)", "", _table(table3a), "",
      "### Table 3b: context length (OAO')", "", _table(table3b), "",
      *_blind_table(args, res),
      *_paired_table(args),
      *_seed_table(args),
      "### Goals", "", *goals, "",
      "### Training", "", _budget_line(trained), "", "![training curves](curves.png)", "",
      "Real frames per batch = batch size x the mean of the logged `valid_frames` (frames that "
      "are not padding).", "",
      "| variant | steps | batch | valid frames / example | real frames / batch | "
      "final loss (sum over K frames) | step time (s) |", "|---|---:|---:|---:|---:|---:|---:|",
      *[f"| {v} | {t['steps']} | {t['batch'] or '–'} | {t['valid_frames']:.2f} | "
        + (f"{t['batch'] * t['valid_frames']:.0f}" if t["batch"] else "–")
        + f" | {t['final_loss']:.4f} | "
        + (f"{t['step_time_s']:.4f} |" if t.get("step_time_s") else "– |") for v, t in trained.items()], "",
      "### Commands", "", "```", *commands, "```", ""])
  (out / "RESULTS.md").write_text(md)
  (out / "summary.json").write_text(json.dumps(
      {"args": dataclasses.asdict(args), "results": res, "trained": trained,
       "goals": goals}, indent=1, default=float))
  print(md)
  return md

