"""The report of ``experiments/calib_tables.py``: reads its output root and writes
``OUT/RESULTS.md`` (Table 2 with the bounds, Tables 3a/3b, every variant paired with the
reactive one on the same episodes (exact McNemar), per-seed rates, probe slopes, fast
against exact eviction, the goals, the commands it is given), ``OUT/success_vs_bias.png``,
``OUT/probe_slopes.png`` and ``OUT/summary.json``.

The output root holds the bounds' evaluations, ``bound_dir``, and one run directory per
(variant, seed), ``run_path``: its ``eval/calib-GROUP/results.json`` for the ``EVALS``
groups (and ``eval/FAST_CHECK``), ``probe/probe.json`` (and ``probe_step_dir``'s for earlier
checkpoints) and ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import reflective_jax  # noqa: F401  (XLA flags before jax)
from experiments import calib_common
from experiments.paper_report import rate_cell, run_name
from reflective_jax.eval import probe as probe_lib
from reflective_jax.eval.probe import CONTEXT_KINDS

PROBE_LABELS = {"proprio": "proprio", "actions": "actions", "both": "both",
                "consequence": "last consequence", "outcome": "outcome"}   # column heads, by probe kind


def probe_kinds(slopes: list[dict]) -> list[str]:
  """The probe's fixed kinds, then the re-biased replays any of ``slopes`` holds, by J."""
  rebias = {k for s in slopes for k in s if probe_lib.is_rebias(k)}
  return list(probe_lib.KINDS) + sorted(rebias, key=probe_lib.rebias_length)


def probe_label(kind: str) -> str:
  return (f"re-biased replay, J = {probe_lib.rebias_length(kind)}" if probe_lib.is_rebias(kind)
          else PROBE_LABELS[kind])


def slope_cell(entries: list[dict], seeds: int) -> str:
  """One probe kind's table cell over a variant's seeds: mean ± sd (s.e. for one entry),
  '–' without entries, and how many seeds where ``entries`` has fewer than ``seeds``."""
  if not entries:
    return "–"
  x = [e["slope"] for e in entries]
  some = f"{len(x)} seed{'s' if len(x) > 1 else ''}" if len(x) < seeds else ""
  if len(x) > 1:
    return f"{np.mean(x):.2f} ± {np.std(x, ddof=1):.2f}" + (f" ({some})" if some else "")
  return f"{x[0]:.2f} (s.e. {entries[0]['stderr']:.2f}{', ' + some if some else ''})"

if TYPE_CHECKING:
  from experiments.calib_tables import CalibArgs

# name -> (context, K)
VARIANTS: dict[str, tuple[str, int]] = {
    "calib_reactive_k1": ("none", 1), "calib_o_k4": ("O", 4), "calib_oa_k4": ("OA", 4),
    "calib_oao_k4": ("OAO'", 4), "calib_oao_k2": ("OAO'", 2), "calib_oao_k8": ("OAO'", 8),
    "calib_oao_cmd_k4": ("OAO', O' paired with its command", 4),
    "calib_reactive_rel_k1": ("none, relative actions", 1),
    "calib_oao_rel_k4": ("OAO', relative actions", 4)}
BASELINE, HEADLINE = "calib_reactive_k1", "calib_oao_k4"
# Each variant is paired with the reactive policy of its own action space.
BASELINE_OF = {"calib_oao_rel_k4": "calib_reactive_rel_k1"}
TABLE3A = ("calib_o_k4", "calib_oa_k4", "calib_oao_k4")
TABLE3B = ("calib_reactive_k1", "calib_oao_k2", "calib_oao_k4", "calib_oao_k8")
BOUNDS = {"blind_expert": "Bias-blind expert (floor)",
          "late_expert": "One-chunk-late expert (what reading the context can reach)",
          "expert": "Compensating expert (ceiling)"}
# Evaluation groups of the calib suite: name -> (categories, which episodes-per-task field).
EVALS = {"main": (("nominal", "calib_hard"), "eval_episodes_per_task"),
         "extra": (("calib_extrap", "camera_hard"), "extra_episodes_per_task")}
COLUMNS = (("nominal", "Nominal"), ("calib_hard", "Rob. Calib† hard (in support)"),
           ("calib_extrap", "Rob. Calib† extrapolation"), ("camera_hard", "Camera† hard"))
FAST_CHECK = "calib-main-fast"     # the fast-eviction evaluation of --eviction-check
HARD = "calib_hard"


def run_path(args: CalibArgs, name: str, seed: int = 0) -> Path:
  """The run directory of variant ``name`` trained with ``seed``."""
  return Path(args.out) / run_name(name, seed)


def bound_dir(args: CalibArgs, policy: str, group: str) -> Path:
  """The evaluation directory of bound ``policy`` (of ``BOUNDS``) on the ``group`` of ``EVALS``."""
  return Path(args.out) / "bounds" / policy / f"calib-{group}"


def results_in(path: Path) -> list[dict]:
  """The parsed results.json of evaluation directory ``path``: [] or one."""
  f = path / "results.json"
  return [json.loads(f.read_text())] if f.is_file() else []


def episodes_of(dirs: list[Path]) -> dict[tuple, dict]:
  """(category, task id, rollout id) -> episode record, over the results in ``dirs``."""
  return {(e["category"], e["task_id"], e["rollout"]): e for d in dirs for r in results_in(d)
          for e in r.get("episodes", [])}


def run_episodes(args: CalibArgs, name: str, seed: int, groups=tuple(EVALS)) -> dict[tuple, dict]:
  run = run_path(args, name, seed)
  return episodes_of([run / "eval" / f"calib-{g}" for g in groups])


def pooled(eps_by_seed: list[dict[tuple, dict]], category: str) -> dict | None:
  """The Wilson summary of ``category`` pooled over seeds (N summed); None if absent."""
  from reflective_jax.eval import report as report_lib  # pylint: disable=import-outside-toplevel
  rows = [e for eps in eps_by_seed for k, e in eps.items() if k[0] == category]
  if not rows:
    return None
  return {**report_lib.rate_summary(sum(e["success"] for e in rows), len(rows)),
          "seeds": sum(any(k[0] == category for k in eps) for eps in eps_by_seed)}


def paired(base: dict[tuple, dict], other: dict[tuple, dict], category: str) -> dict | None:
  """The difference other - base on the shared episodes of ``category``: points, the
  discordant pairs and the exact McNemar p; None without shared episodes."""
  from reflective_jax.eval import report as report_lib  # pylint: disable=import-outside-toplevel
  keys = [k for k in other if k[0] == category and k in base]
  if not keys:
    return None
  only_base = sum(base[k]["success"] and not other[k]["success"] for k in keys)
  only_other = sum(other[k]["success"] and not base[k]["success"] for k in keys)
  return {"n": len(keys), "only_base": only_base, "only_other": only_other,
          "diff_points": 100 * (only_other - only_base) / len(keys),
          "p": report_lib.mcnemar_exact(only_base, only_other)}


def _pool_pairs(pairs: list[dict]) -> dict | None:
  from reflective_jax.eval import report as report_lib  # pylint: disable=import-outside-toplevel
  pairs = [p for p in pairs if p]
  if not pairs:
    return None
  n, a, b = (sum(p[k] for p in pairs) for k in ("n", "only_base", "only_other"))
  return {"n": n, "only_base": a, "only_other": b, "diff_points": 100 * (b - a) / n,
          "p": report_lib.mcnemar_exact(a, b)}


def _p(p: float) -> str:
  return "p<0.001" if p < 1e-3 else f"p={p:.3f}"


def _seeds_done(args: CalibArgs, name: str) -> list[int]:
  return [s for s in args.seeds if run_episodes(args, name, s)]


def reported_runs(args: CalibArgs) -> dict[str, list[int]]:
  """variant -> its seeds (of ``args.seeds``) that have evaluations, for the variants the
  report lists: those of ``args.variants`` and any other with an evaluated seed, in
  ``VARIANTS`` order."""
  return {v: seeds for v in VARIANTS for seeds in [_seeds_done(args, v)] if v in args.variants or seeds}


def _probe(args: CalibArgs, name: str, seed: int) -> dict | None:
  f = run_path(args, name, seed) / "probe" / "probe.json"
  return probe_lib.read_result(str(f)) if f.is_file() else None


def probe_step_dir(run: Path, step: int) -> Path:
  """Where the probe of checkpoint ``step`` of ``run`` goes (``calib_tables --probe-every``)."""
  return run / "probe" / f"step-{step}"


def probes_over_training(args: CalibArgs, name: str, seed: int) -> list[tuple[int | None, dict]]:
  """(step, probe.json) of every probed checkpoint of a run, in step order, the final one
  last; empty unless earlier checkpoints were probed."""
  run = run_path(args, name, seed)
  earlier = sorted((int(d.name.removeprefix("step-")), d) for d in run.glob("probe/step-*")
                   if (d / "probe.json").is_file())
  final = _probe(args, name, seed)
  if not earlier or final is None:
    return []
  return ([(step, probe_lib.read_result(str(d / "probe.json"))) for step, d in earlier]
          + [(final.get("policy", {}).get("checkpoint_step"), final)])


def _table(rows: list[tuple[str, str, dict[str, dict | None]]]) -> list[str]:
  head = ["Method", "context, K"] + [label for _, label in COLUMNS]
  out = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * len(COLUMNS)]
  for label, ctx, cells in rows:
    out.append("| " + " | ".join([label, ctx] + [rate_cell(cells.get(c)) for c, _ in COLUMNS]) + " |")
  return out


def _variant_cells(args: CalibArgs, name: str, seeds: list[int]) -> dict[str, dict | None]:
  eps = [run_episodes(args, name, s) for s in seeds]
  return {c: pooled(eps, c) for c, _ in COLUMNS}


def bias_bins(eps_by_seed: list[dict[tuple, dict]]) -> list[tuple[float, float]]:
  """(bin centre in mm, success rate) of the calibration episodes of every seed (each
  seed's episodes counted: seeds share their instances) binned by max |t| per axis."""
  edges = np.arange(20, 45, 5)
  rows = [(max(abs(v) for v in e["bias_pos_mm"]), e["success"]) for eps in eps_by_seed
          for k, e in eps.items() if k[0] in ("calib_hard", "calib_extrap") and "bias_pos_mm" in e]
  out = []
  for lo, hi in zip(edges[:-1], edges[1:]):
    sel = [s for m, s in rows if lo <= m < hi]
    if sel:
      out.append(((lo + hi) / 2, 100 * float(np.mean(sel))))
  return out


def goal_lines(cells: dict[str, dict], pairs: dict[str, dict[str, dict | None]],
               per_seed: dict[str, list[dict]], slopes: dict[str, list[dict]]) -> list[str]:
  """Each goal as met / not met / not measured, with its numbers. ``pairs``: variant ->
  category -> the pooled pairing against the baseline; ``per_seed``: variant -> each
  seed's pairing on hard Rob. Calib-dagger."""
  out = []
  f, o = cells.get(HEADLINE, {}), cells.get("calib_o_k4", {})
  pr = pairs.get(HEADLINE, {}).get(HARD)
  if pr:
    seeds_pos = [p for p in per_seed.get(HEADLINE, []) if p]
    every = bool(seeds_pos) and all(p["diff_points"] > 0 for p in seeds_pos)
    ok = pr["diff_points"] >= 30 and every and pr["p"] < 0.01 and len(seeds_pos) >= 3
    out.append(f"- OAO' >= reactive + 30 points on hard Rob. Calib† over >= 3 seeds, every seed positive, "
               f"paired p < 0.01: {'met' if ok else 'not met'} ({pr['diff_points']:+.1f} points over "
               f"{len(seeds_pos)} seed(s); per seed "
               + ", ".join(f"{p['diff_points']:+.1f}" for p in seeds_pos) + f"; {_p(pr['p'])}).")
  else:
    out.append("- OAO' vs reactive on hard Rob. Calib†: not measured.")
  if f.get(HARD) and f.get("nominal"):
    gap = 100 * (f["nominal"]["rate"] - f[HARD]["rate"])
    out.append(f"- OAO' within 10 points of its own nominal success under hard Rob. Calib†: "
               f"{'met' if gap <= 10 else 'not met'} (nominal {100 * f['nominal']['rate']:.1f}, "
               f"hard {100 * f[HARD]['rate']:.1f}: {gap:.1f} points apart).")
  if f.get(HARD) and o.get(HARD):
    gap = 100 * (f[HARD]["rate"] - o[HARD]["rate"])
    out.append(f"- OAO' >= O + 10 points on hard Rob. Calib†: {'met' if gap >= 10 else 'not met'} "
               f"({gap:+.1f} points, pooled rates).")
  else:
    out.append("- OAO' vs O: not measured.")
  s = slopes.get(HEADLINE)
  if s:
    m = {k: float(np.mean([x[k]["slope"] for x in s])) for k in ("proprio", "actions", "both")}
    ok = 0.7 <= m["proprio"] <= 1.3 and 0.7 <= m["actions"] <= 1.3 and abs(m["both"]) < 0.15
    out.append(f"- OAO' intervention slopes in [0.7, 1.3] (proprio, actions) and |both| < 0.15: "
               f"{'met' if ok else 'not met'} (proprio {m['proprio']:.2f}, actions {m['actions']:.2f}, "
               f"both {m['both']:.2f}; mean over {len(s)} seed(s)).")
  for v in (BASELINE, "calib_o_k4"):
    if slopes.get(v):
      worst = max(abs(x[k]["slope"]) for x in slopes[v] for k in x if k in CONTEXT_KINDS)
      out.append(f"- |slope| < 0.15 for {v}: {'met' if worst < 0.15 else 'not met'} (largest {worst:.3f}).")
  for cat in ("nominal", "camera_hard"):
    p = pairs.get(HEADLINE, {}).get(cat)
    if p:
      out.append(f"- No loss against reactive on {cat} (>= -3 points): "
                 f"{'met' if p['diff_points'] >= -3 else 'not met'} ({p['diff_points']:+.1f}, {_p(p['p'])}).")
  return out


def report(args: CalibArgs, commands: list[str]) -> str:
  """Writes OUT/RESULTS.md, OUT/success_vs_bias.png, OUT/probe_slopes.png, OUT/summary.json;
  returns the Markdown. ``commands``: the command lines that reproduce the runs of
  ``reported_runs``, listed last."""
  import jax  # pylint: disable=import-outside-toplevel
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  out = Path(args.out)
  if not out.is_dir():
    raise FileNotFoundError(f"calib report: {out} does not exist; run the other stages first")
  seeds = reported_runs(args)
  names = list(seeds)
  cells = {v: _variant_cells(args, v, seeds[v]) for v in names if seeds[v]}
  bound_cells = {}
  for b in BOUNDS:
    eps = episodes_of([bound_dir(args, b, g) for g in EVALS])
    if eps:
      bound_cells[b] = {c: pooled([eps], c) for c, _ in COLUMNS}
  label = lambda v: f"{VARIANTS[v][0]}, K={VARIANTS[v][1]}"
  # Paired against the variant's baseline, seed with seed.
  pair_cols = {}
  per_seed_hard = {}
  baselines = {BASELINE, *BASELINE_OF.values()}
  for v in names:
    base = BASELINE_OF.get(v, BASELINE)
    if v in baselines or not seeds.get(base):
      continue
    common = [s for s in seeds.get(v, []) if s in seeds.get(base, [])]
    by_seed = [(run_episodes(args, base, s), run_episodes(args, v, s)) for s in common]
    pair_cols[v] = {c: _pool_pairs([paired(b, o, c) for b, o in by_seed]) for c, _ in COLUMNS}
    per_seed_hard[v] = [paired(b, o, HARD) for b, o in by_seed]
  slopes = {v: [p["slopes"] for s in seeds[v] for p in [_probe(args, v, s)] if p] for v in names}
  switch = {v: [p["switch"] for s in seeds[v] for p in [_probe(args, v, s)] if p and p.get("switch")]
            for v in names}
  kinds = probe_kinds([x for v in names for x in slopes[v]])
  md = [f"## Identifiable calibration shift ({time.strftime('%Y-%m-%d')})", ""]
  devs = sorted({f"{r['device']['platform']} ({r['device']['kind']})" for v in names for s in seeds[v]
                 for g in EVALS for r in results_in(run_path(args, v, s) / "eval" / f"calib-{g}")})
  md += [f"- trained and evaluated on: {', '.join(devs) or 'nothing yet'}; report written with jax "
         f"{jax.__version__}",
         f"- data: {args.episodes_per_task} attempted compensating-expert episodes x "
         f"{len(args.tasks) or 9} grasp tasks, "
         f"mix {', '.join(calib_common.CALIB_MIX)}, achieved-pose proprio, {args.image_size}² images"
         + "".join(f", --{f.replace('_', '-')} {getattr(args, f)}" for f in
                   ("blind_chunks", "action_noise", "bias_redraw", "blind_mix") if getattr(args, f, 0)),
         f"- budget: experiments/calib_common.py ({args.steps or calib_common.STEPS} steps, "
         f"{args.frames_per_batch} {'valid' if args.match_real_frames else 'supervised'} frames per step); "
         f"evaluation with {args.eviction} eviction, horizon 160",
         "- cells: success % [Wilson 95%], pooled over seeds; N per cell below each table", ""]
  in_table2 = (BASELINE, HEADLINE) + tuple(
      v for v in names if v not in (BASELINE, HEADLINE) + TABLE3A + TABLE3B)
  rows = [(f"{v} ({len(seeds[v])} seed{'s' * (len(seeds[v]) != 1)})", label(v), cells[v])
          for v in in_table2 if v in cells]
  rows += [(BOUNDS[b], "privileged", bound_cells[b]) for b in BOUNDS if b in bound_cells]
  md += ["### Table 2: reactive vs reflective, with the bounds", "", *_table(rows), ""]
  ns = sorted({c["n"] for cs in list(cells.values()) + list(bound_cells.values()) for c in cs.values() if c})
  md += [f"N per cell: {', '.join(map(str, ns))}.", ""]
  for title, group in (("Table 3a: context composition (K = 4)", (BASELINE,) + TABLE3A),
                       ("Table 3b: context length (OAO')", TABLE3B)):
    r3 = [(f"{v} ({len(seeds[v])})", label(v), cells[v]) for v in group if v in cells]
    if len(r3) > 1:
      md += [f"### {title}", "", *_table(r3), ""]
  if pair_cols:
    md += ["### Paired against the reactive policy (same episodes, seed with seed)", "",
           f"Each variant against {BASELINE}, or the reactive policy of its own action space "
           "(`BASELINE_OF`). Per cell: difference in points; (episodes only the baseline solved / "
           "only the variant), exact two-sided McNemar p.", "",
           "| Method | baseline | " + " | ".join(l for _, l in COLUMNS) + " |",
           "|---|---|" + "---:|" * len(COLUMNS)]
    for v, cols in pair_cols.items():
      cs = [("–" if p is None else f"{p['diff_points']:+.1f} ({p['only_base']}/{p['only_other']}, {_p(p['p'])})")
            for p in (cols[c] for c, _ in COLUMNS)]
      md.append(f"| {v} | {BASELINE_OF.get(v, BASELINE)} | " + " | ".join(cs) + " |")
    md.append("")
  multi = [v for v in names if len(seeds[v]) > 1]
  if multi:
    md += ["### Per seed (success %)", "", "| run | " + " | ".join(l for _, l in COLUMNS) + " |",
           "|---|" + "---:|" * len(COLUMNS)]
    for v in multi:
      for s in seeds[v]:
        eps = [run_episodes(args, v, s)]
        md.append(f"| {run_name(v, s)} | " + " | ".join(
            "–" if (c := pooled(eps, col)) is None else f"{100 * c['rate']:.1f}" for col, _ in COLUMNS) + " |")
    md.append("")
  if any(slopes.values()):
    md += ["### Does the policy read its context? (`reflective-jax probe`)", "",
           "Slope beta of the commanded position against a context shift delta (module docstring of "
           "`reflective_jax/eval/probe.py`): a policy that reads A - O' gives 1 (proprio), 1 (actions), "
           "0 (both), 1 (the last consequence alone), 1 (outcome: the last consequence and the current "
           "frame's proprio together); one that continues its last command 0, 1, -1, 0, 0; one that "
           "repeats its last chunk relative to the current frame 1, 1, 0, 0, -1; "
           "a reactive one exactly 0 in the first four, and in outcome its own response to the current "
           "frame. The re-biased replay re-simulates and re-renders the context's commands under the "
           "bias moved by delta (images too): 1 for a reader of A - O' from proprio or images, 0 for "
           "continuation, the reactive policy's its response to the moved current frame ('–': probed "
           "before it existed). Mean ± sd over seeds; the bias switch: chunks after the "
           "switch until the achieved paths are within 0.3 of the bias difference.", "",
           "| run | " + " | ".join(probe_label(k) for k in kinds) + " | switch: chunks to re-converge |",
           "|---|" + "---:|" * (len(kinds) + 1)]
    for v in names:
      if not slopes[v]:
        continue
      cols = [slope_cell([s[k] for s in slopes[v] if k in s], len(slopes[v])) for k in kinds]
      conv = [s["chunks_to_converge"] for s in switch[v]]
      cols.append(", ".join("never" if c is None else str(c) for c in conv) or "–")
      md.append(f"| {v} | " + " | ".join(cols) + " |")
    md.append("")
  over_training = {run_name(v, s): probes for v in names for s in seeds[v]
                   for probes in [probes_over_training(args, v, s)] if probes}
  if over_training:
    md += ["### The probe over training (`--probe-every`)", "",
           "The same probe on the run's earlier checkpoints: slopes still moving towards 1, 1, 0, 1, 1 "
           "at the last step say the budget ended before the read was learned.", "",
           "| run | step | " + " | ".join(probe_label(k) for k in kinds) + " |",
           "|---|---:|" + "---:|" * len(kinds)]
    for run, probes in over_training.items():
      for step, p in probes:
        md.append(f"| {run} | {'final' if step is None else step} | " + " | ".join(
            f"{p['slopes'][k]['slope']:.2f}" if k in p["slopes"] else "–" for k in kinds) + " |")
    md.append("")
  fast = {v: episodes_of([run_path(args, v, 0) / "eval" / FAST_CHECK]) for v in names}
  fast = {v: e for v, e in fast.items() if e}
  if fast:
    md += ["### Eviction: fast against exact (seed 0, main cells)", "", "| run | eviction | Nominal | "
           "Rob. Calib† hard |", "|---|---|---:|---:|"]
    for v, e in fast.items():
      ex = run_episodes(args, v, 0, ("main",))
      for name, eps in (("exact", ex), ("fast", e)):
        md.append(f"| {v} | {name} | {rate_cell(pooled([eps], 'nominal'))} | "
                  f"{rate_cell(pooled([eps], HARD))} |")
    md.append("")
  goals = goal_lines(cells, pair_cols, per_seed_hard, slopes)
  md += ["### Goals", "", *goals, ""]
  # Plots.
  bias_series = {v: bias_bins([run_episodes(args, v, s) for s in seeds[v]])
                 for v in names if seeds[v]}
  for b in bound_cells:
    bias_series[b] = bias_bins([episodes_of([bound_dir(args, b, g) for g in EVALS])])
  line_panels([Panel("success % vs max |bias| per axis (mm), hard + extrapolation", bias_series)],
              str(out / "success_vs_bias.png"), size=(620, 380))
  slope_panels = [Panel(f"{k}: -(change of command) mm vs shift mm",
                        {v: list(zip(slopes[v][0][k]["deltas_mm"], slopes[v][0][k]["mean_response_mm"]))
                         for v in names if slopes[v] and k in slopes[v][0]}) for k in kinds]
  line_panels(slope_panels, str(out / "probe_slopes.png"), size=(420, 340))
  md += ["![success against bias magnitude](success_vs_bias.png)", "",
         "![probe responses (seed 0 of each variant)](probe_slopes.png)", ""]
  md += ["### Commands", "", "```", *commands, "```", ""]
  text = "\n".join(md)
  (out / "RESULTS.md").write_text(text)
  (out / "summary.json").write_text(json.dumps(
      {"args": dataclasses.asdict(args), "cells": cells, "bounds": bound_cells, "paired": pair_cols,
       "slopes": slopes, "switch": switch, "goals": goals,
       "slopes_over_training": {run: [[step, {k: v["slope"] for k, v in p["slopes"].items()}]
                                      for step, p in probes] for run, probes in over_training.items()}},
      indent=1, default=float))
  print(text)
  return text
