"""Evaluation reports: success per task, per category and averaged, with the number of
episodes and Wilson 95% intervals; JSON, Markdown tables shaped like the paper's
Tables 2 and 3, rollout GIFs, and ``reflective-jax compare RUN...``.

Averages follow the paper: the unweighted mean of the category success rates; its
interval is the Wilson interval of the pooled counts (exact when every category has
the same N, as ``eval`` produces).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import sys
import textwrap
from typing import Sequence

import numpy as np
import tyro

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
  """The Wilson score interval of a binomial proportion (0/0 gives [0, 1])."""
  if n < 0 or not 0 <= successes <= max(n, 0):
    raise ValueError(f"wilson: need 0 <= successes <= n, got {successes}/{n}")
  if n == 0:
    return 0.0, 1.0
  p, z2 = successes / n, z * z
  denom = 1 + z2 / n
  centre = (p + z2 / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(only_a: int, only_b: int) -> float:
  """Two-sided exact McNemar p-value for paired binary outcomes: ``only_a`` pairs where only
  A succeeded, ``only_b`` where only B did (concordant pairs carry no information). Under
  H0 the discordant pairs split Binomial(only_a + only_b, 1/2); p = 2 P(X <= min), capped at 1."""
  if only_a < 0 or only_b < 0:
    raise ValueError(f"mcnemar_exact: counts must be >= 0, got {only_a}, {only_b}")
  n, m = only_a + only_b, min(only_a, only_b)
  if n == 0:
    return 1.0
  tail = sum(math.comb(n, i) for i in range(m + 1)) / 2 ** n
  return min(1.0, 2 * tail)


def rate_summary(successes: int, n: int) -> dict:
  """{n, successes, rate, ci95 (Wilson)} of ``successes`` out of ``n`` episodes."""
  lo, hi = wilson(successes, n)
  return {"n": int(n), "successes": int(successes), "rate": successes / n if n else float("nan"),
          "ci95": [lo, hi]}


def summarize(suite, episodes: Sequence[dict]) -> dict:
  """Per-category and per-task rates of ``episodes`` (dicts with category, task,
  success, steps), in the suite's category order, plus the average."""
  cats = []
  for c in suite.categories:
    eps = [e for e in episodes if e["category"] == c.name]
    if not eps:
      continue
    per_task = {}
    for name in dict.fromkeys(e["task"] for e in eps):
      te = [e for e in eps if e["task"] == name]
      per_task[name] = rate_summary(sum(e["success"] for e in te), len(te))
    ok = [e["steps"] for e in eps if e["success"]]
    cats.append({"name": c.name, "label": c.label, "family": c.family, "level": c.level,
                 **rate_summary(sum(e["success"] for e in eps), len(eps)),
                 "mean_steps_to_success": float(np.mean(ok)) if ok else None,
                 "physics_diverged": sum(bool(e.get("physics_diverged")) for e in eps),
                 "per_task": per_task})
  n, k = sum(c["n"] for c in cats), sum(c["successes"] for c in cats)
  avg = {**rate_summary(k, n), "rate": float(np.mean([c["rate"] for c in cats])) if cats else float("nan")}
  return {"categories": cats, "average": avg}


def _pct(x) -> str:
  return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def markdown(results: dict) -> str:
  """Table 2-shaped summary (one row), then N and intervals per category and per task."""
  cats, avg = results["categories"], results["average"]
  head = ["Method"] + [c["label"] for c in cats] + ["Avg"]
  row = [results.get("label", "policy")] + [_pct(c["rate"]) for c in cats] + [_pct(avg["rate"])]
  out = [f"**{results.get('title', results['suite'])}** — success (%), "
         f"{results['episodes_per_task']} episodes per task, horizon {results['horizon']} steps",
         "", _table(head, [row]), "",
         _table(["Category", "N", "Success", "Wilson 95%"],
                [[c["label"], str(c["n"]), f"{c['successes']}", _ci(c)] for c in cats]
                + [["Avg", str(avg["n"]), str(avg["successes"]), _ci(avg)]])]
  tasks = list(dict.fromkeys(t for c in cats for t in c["per_task"]))
  if tasks:
    out += ["", _table(["Task"] + [c["label"] for c in cats],
                       [[t] + [_pct(c["per_task"][t]["rate"]) if t in c["per_task"] else "–"
                               for c in cats] for t in tasks])]
  div = sum(c.get("physics_diverged", 0) for c in cats)
  if div:
    out += ["", f"{div} episode(s) stopped because the physics went non-finite (counted as failures)."]
  lat = results.get("latency")
  if lat:
    out += ["", f"Policy latency (act + commit, jitted alone, batch {lat['batch']}, "
                f"K={lat['context_frames']}): first chunk {lat['first_chunk_ms']:.1f} ms, full "
                f"window {lat['full_window_ms']:.1f} ms per batched step "
                f"({lat['per_episode_full_window_ms']:.2f} ms per episode)."]
  return "\n".join(out) + "\n"


def _ci(r: dict) -> str:
  return f"[{_pct(r['ci95'][0])}, {_pct(r['ci95'][1])}]"


def _table(head: list[str], rows: list[list[str]]) -> str:
  lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
  return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def write(results: dict, out_dir: str) -> tuple[str, str]:
  """Writes results.json and results.md into ``out_dir``; returns their paths."""
  os.makedirs(out_dir, exist_ok=True)
  js, md = os.path.join(out_dir, "results.json"), os.path.join(out_dir, "results.md")
  with open(js, "w") as f:
    json.dump(results, f, indent=1)
  with open(md, "w") as f:
    f.write(markdown(results))
  return js, md


# ----------------------------------------------------------------------------- GIFs
def gif_frames(third: np.ndarray, wrist: np.ndarray, text: str, status: Sequence[str],
               scale: int = 3) -> list[np.ndarray]:
  """Frames uint8[T, H, W, 3] of both cameras side by side, upscaled, with ``text`` (the
  instruction) above and ``status[t]`` below, drawn with PIL."""
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel
  out = []
  for t in range(third.shape[0]):
    row = np.concatenate([third[t], np.full((third.shape[1], 2, 3), 255, np.uint8), wrist[t]], 1)
    img = Image.fromarray(row).resize((row.shape[1] * scale, row.shape[0] * scale), Image.NEAREST)
    lines = textwrap.wrap(text, max(20, img.width // 7)) or [""]
    band = 12 * len(lines) + 6
    canvas = Image.new("RGB", (img.width, img.height + band + 16), (255, 255, 255))
    canvas.paste(img, (0, band))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
      draw.text((4, 3 + 12 * i), line, fill=(0, 0, 0))
    draw.text((4, band + img.height + 3), status[t], fill=(0, 0, 0))
    out.append(np.asarray(canvas))
  return out


def write_gif(path: str, frames: list[np.ndarray], fps: float = 4.0) -> None:
  import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)


# ----------------------------------------------------------------------------- compare
def load_results(path: str) -> list[dict]:
  """A results.json, or every RUN_DIR/eval/*/results.json of a run directory."""
  if os.path.isfile(path):
    files = [path]
  else:
    files = sorted(glob.glob(os.path.join(path, "eval", "*", "results.json"))) or sorted(
        glob.glob(os.path.join(path, "results.json")))
  if not files:
    raise FileNotFoundError(f"no evaluation results under {path!r} (expected a results.json or "
                            f"{os.path.join(path, 'eval', 'SUITE', 'results.json')}); run "
                            "`reflective-jax eval` first")
  out = []
  for f in files:
    with open(f) as fh:
      out.append(json.load(fh))
  return out


def compare_table(runs: Sequence[Sequence[dict]], labels: Sequence[str],
                  categories: Sequence[str] | None = None) -> str:
  """One row per run. Without ``categories``: every category seen, grouped by suite in
  the canonical order, each suite of several followed by its Avg (Table 2). With ``categories``:
  those columns and one Avg over them (Table 3)."""
  from reflective_jax.eval import suites as suites_lib  # pylint: disable=import-outside-toplevel
  per_run = [{c["name"]: (c, r["suite"]) for r in rs for c in r["categories"]} for rs in runs]
  seen = {n: v for d in per_run for n, v in d.items()}
  if categories:
    bad = [c for c in categories if c not in seen]
    if bad:
      raise ValueError(f"categories {bad} are in none of the results; present: {sorted(seen)}")
    groups = [("", list(categories))]
  else:
    groups = [(s, [n for n in suites_lib.CATEGORY_ORDER if n in seen and seen[n][1] == s])
              for s in suites_lib.SUITES]
    groups = [(s, ns) for s, ns in groups if ns]
  with_avg = lambda names: len(names) > 1 or len(groups) == 1
  head = ["Method"]
  for suite, names in groups:
    head += [seen[n][0]["label"] for n in names]
    if with_avg(names):
      head.append(f"Avg ({suites_lib.SUITES[suite].title})" if suite and len(groups) > 1 else "Avg")
  rows = []
  for label, d in zip(labels, per_run):
    row = [label]
    for _, names in groups:
      rates = [d[n][0]["rate"] if n in d else None for n in names]
      row += [_pct(r) for r in rates]
      if with_avg(names):
        row.append(_pct(float(np.mean(rates))) if rates and None not in rates else "–")
    rows.append(row)
  best = _bold_best(rows)
  ns = sorted({c["n"] for d in per_run for c, _ in d.values()})
  note = f"Success rates (%); N per category: {', '.join(map(str, ns))}; bold: best per column."
  return _table(head, best) + "\n\n" + note + "\n"


def _bold_best(rows: list[list[str]]) -> list[list[str]]:
  if len(rows) < 2:
    return rows
  out = [list(r) for r in rows]
  for j in range(1, len(rows[0])):
    vals = [float(r[j]) if r[j] != "–" else -1.0 for r in rows]
    top = max(vals)
    if top >= 0 and vals.count(top) < len(vals):
      for r, v in zip(out, vals):
        if v == top:
          r[j] = f"**{r[j]}**"
  return out


@dataclasses.dataclass(frozen=True)
class CompareArgs:
  """Put several evaluations side by side (paper Tables 2 and 3)."""
  runs: tyro.conf.Positional[tuple[str, ...]]
  """run directories (RUN/eval/*/results.json) or results.json files"""
  labels: tuple[str, ...] = ()
  """row labels (default: each run's label)"""
  categories: tuple[str, ...] = ()
  """restrict to these columns with one Avg (e.g. camera camera_dagger robot_calib_dagger)"""
  out: str = ""
  """also write the table to this Markdown file"""


def compare_main(argv: list[str] | None = None) -> None:
  args = tyro.cli(CompareArgs, args=sys.argv[1:] if argv is None else argv,
                  prog="reflective-jax compare")
  runs = [load_results(p) for p in args.runs]
  if args.labels and len(args.labels) != len(runs):
    raise ValueError(f"--labels has {len(args.labels)} entries for {len(runs)} runs")
  labels = list(args.labels) or [rs[0].get("label", p) for rs, p in zip(runs, args.runs)]
  table = compare_table(runs, labels, args.categories or None)
  print(table)
  if args.out:
    with open(args.out, "w") as f:
      f.write(table)
