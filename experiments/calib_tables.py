"""The paper's Tables 2 and 3 on the identifiable calibration suite (``eval --suite calib``):
does triplet context let a policy infer a hidden shift that a reactive one cannot?

  python -m experiments.calib_tables --out runs/calib                       # every stage
  python -m experiments.calib_tables --out runs/calib --seeds 0 1 2 --variants calib_reactive_k1 calib_oao_k4
  python -m experiments.calib_tables --out runs/calib --stages report       # tables again

Stages (each skips what ``--out`` already holds, so calls can add seeds or variants):
  generate  compensating-expert demonstrations of the grasp tasks with achieved-pose
            proprio (``generate --proprio-frame achieved``), the rollout ids cycling
            through ``calib_common.CALIB_MIX``: half the episodes under a Rob.
            Calib-dagger bias drawn over the whole training range (+-30 mm per axis);
  bounds    the bias-blind expert (floor) and the compensating expert (ceiling) on the
            evaluation instances every variant gets;
  train     each (variant, seed) in its own process, ``--parallel`` at a time: train at
            one matched budget (experiments/calib_*.py: model, steps, optimizer; batch =
            ``frames_per_batch`` valid frames per step), then evaluate (``main``: nominal
            and hard Rob. Calib-dagger, N = ``eval_episodes_per_task`` x 9 per cell;
            ``extra``: extrapolation Rob. Calib-dagger and hard Camera-dagger, fewer), then
            ``reflective-jax probe``; names in ``--export`` are packaged (bf16) into
            OUT/export/NAME;
  report    OUT/RESULTS.md: Table 2 with the bounds, Tables 3a/3b, every variant paired
            with the reactive one on the same episodes (exact McNemar), per-seed rates,
            probe slopes, the goals; OUT/success_vs_bias.png and OUT/probe_slopes.png.

Every figure's commands are in RESULTS.md: one ``generate``, one ``train`` and two
``eval`` and one ``probe`` per run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import reflective_jax  # noqa: F401  (XLA flags before jax)
from experiments import calib_common, workers
from experiments.paper_tables import run_name

# name -> (context, K)
VARIANTS: dict[str, tuple[str, int]] = {
    "calib_reactive_k1": ("none", 1), "calib_o_k4": ("O", 4), "calib_oa_k4": ("OA", 4),
    "calib_oao_k4": ("OAO'", 4), "calib_oao_k2": ("OAO'", 2), "calib_oao_k8": ("OAO'", 8)}
BASELINE, HEADLINE = "calib_reactive_k1", "calib_oao_k4"
TABLE3A = ("calib_o_k4", "calib_oa_k4", "calib_oao_k4")
TABLE3B = ("calib_reactive_k1", "calib_oao_k2", "calib_oao_k4", "calib_oao_k8")
BOUNDS = {"blind_expert": "Bias-blind expert (floor)", "expert": "Compensating expert (ceiling)"}
# Evaluation groups of the calib suite: name -> (categories, which episodes-per-task field).
EVALS = {"main": (("nominal", "calib_hard"), "eval_episodes_per_task"),
         "extra": (("calib_extrap", "camera_hard"), "extra_episodes_per_task")}
COLUMNS = (("nominal", "Nominal"), ("calib_hard", "Rob. Calib† hard (in support)"),
           ("calib_extrap", "Rob. Calib† extrapolation"), ("camera_hard", "Camera† hard"))
FAST_CHECK = "calib-main-fast"     # the fast-eviction evaluation of --eviction-check
STAGES = ("generate", "bounds", "train", "report")
BOUNDS_JOB = "bounds"              # the bounds stage as a job of train_all
HARD = "calib_hard"


@dataclasses.dataclass(frozen=True)
class CalibArgs:
  out: str = "runs/calib"
  """output root: data/, bounds/, one run directory per (variant, seed), RESULTS.md"""
  variants: tuple[str, ...] = ("calib_reactive_k1", "calib_o_k4", "calib_oa_k4", "calib_oao_k4")
  seeds: tuple[int, ...] = (0,)
  stages: tuple[str, ...] = STAGES
  tasks: tuple[str, ...] = ()
  """task names for data, evaluation and probe (default: the calib suite's 9 grasp tasks)"""
  episodes_per_task: int = 60
  """attempted expert episodes per task"""
  blind_chunks: int = 0
  """> 0: demonstrations start bias-blind for U{0..blind_chunks} chunks, then compensate
  (``generate --blind-chunks``)"""
  image_size: int = 64
  max_steps: int = 160
  generate_batch: int = 256
  frames_per_batch: int = calib_common.FRAMES_PER_BATCH
  match_real_frames: bool = True
  """batch size = frames_per_batch / E[valid frames per example] (``sampler.mean_valid_frames``),
  so every variant sees the same number of real (non-padded) frames per step"""
  steps: int = 0
  """> 0: override the experiments' step count (the same for every variant)"""
  train_flags: str = ""
  """extra ``reflective-jax train`` flags, identical for every variant"""
  eval_episodes_per_task: int = 34
  """main cells (nominal, hard Rob. Calib-dagger): x 9 tasks = 306 episodes per cell"""
  extra_episodes_per_task: int = 17
  """extrapolation Rob. Calib-dagger and hard Camera-dagger: 153 episodes per cell (the
  same batch of 306 as the main cells: one compiled rollout serves both)"""
  eval_batch: int = 306
  eviction: str = "exact"
  """KV-cache eviction at evaluation (exact: every window encoded as in training)"""
  eviction_check: bool = False
  """also evaluate K > 1 variants' main cells with fast eviction (seed 0 only)"""
  probe_examples: int = 48
  switch_episodes: int = 32
  parallel: int = 2
  export: tuple[str, ...] = ()
  """run names (VARIANT or VARIANT-seedS) to package as bf16 checkpoints in OUT/export/"""


def _data(args: CalibArgs) -> Path:
  return Path(args.out) / "data"


def _run_dir(args: CalibArgs, name: str, seed: int = 0) -> Path:
  return Path(args.out) / run_name(name, seed)


def _shell(argv: list[str]) -> str:
  return "reflective-jax " + " ".join(shlex.quote(a) for a in argv)


def driver_command(args: CalibArgs) -> str:
  """The ``python -m experiments.calib_tables`` command line that makes these runs: every
  field that differs from its default, as a flag."""
  flags = []
  for f in dataclasses.fields(CalibArgs):
    v = getattr(args, f.name)
    if v == f.default or f.name == "stages":
      continue
    name = "--" + f.name.replace("_", "-")
    if isinstance(v, bool):
      flags.append(name if v else f"--no-{f.name.replace('_', '-')}")
    elif isinstance(v, tuple):
      flags += [name, *map(str, v)]
    elif isinstance(v, str) and v.startswith("-"):
      flags.append(f"{name}={shlex.quote(v)}")
    else:
      flags += [name, shlex.quote(str(v))]
  return " ".join(["python -m experiments.calib_tables", *flags])


def check(args: CalibArgs) -> None:
  bad = [v for v in args.variants if v not in VARIANTS]
  if bad:
    raise ValueError(f"unknown variants {bad}; valid: {list(VARIANTS)}")
  bad = [s for s in args.stages if s not in STAGES]
  if bad:
    raise ValueError(f"unknown stages {bad}; valid: {list(STAGES)}")
  if not args.seeds or len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
    raise ValueError(f"--seeds {list(args.seeds)}: give distinct seeds >= 0, e.g. --seeds 0 1 2")
  runs = {run_name(v, s) for v in VARIANTS for s in range(100)}
  bad = [e for e in args.export if e not in runs]
  if bad:
    raise ValueError(f"--export {bad}: name runs as VARIANT or VARIANT-seedS, e.g. calib_oao_k4")


# -------------------------------------------------------------------- commands
def generate_argv(args: CalibArgs) -> list[str]:
  from reflective_jax.eval import suites  # pylint: disable=import-outside-toplevel
  return ["generate", "--out", str(_data(args)), "--episodes-per-task", str(args.episodes_per_task),
          "--perturbations", *calib_common.CALIB_MIX, "--level", "train", "--proprio-frame",
          "achieved", "--tasks", *(args.tasks or suites.GRASP_TASKS), "--image-size", str(args.image_size),
          "--max-steps", str(args.max_steps), "--batch-size", str(args.generate_batch)] + (
              ["--blind-chunks", str(args.blind_chunks)] if args.blind_chunks else [])


def batch_size(args: CalibArgs, name: str) -> int:
  k = VARIANTS[name][1]
  if not args.match_real_frames or k == 1:
    return args.frames_per_batch // k
  from reflective_jax.data import sampler, store  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import loop  # pylint: disable=import-outside-toplevel
  if not (_data(args) / store.INDEX_FILE).is_file():
    raise FileNotFoundError(f"--match-real-frames needs the dataset in {_data(args)}: run the "
                            "generate stage first")
  cfg = loop.parse(_train_argv(args, name, 1, 0)[1:])
  valid = sampler.mean_valid_frames(store.Dataset(str(_data(args))).episode_lengths, k,
                                    cfg.model.chunk, cfg.data.max_gap, cfg.data.context_dropout)
  return max(1, round(args.frames_per_batch / valid))


def _train_argv(args: CalibArgs, name: str, batch: int, seed: int) -> list[str]:
  return (["train", name, "--data.path", str(_data(args)), "--run-dir", str(_run_dir(args, name, seed)),
           "--data.batch-size", str(batch), "--model.image-size", str(args.image_size),
           "--seed", str(seed)] + (["--steps", str(args.steps), "--ckpt-every", str(args.steps)]
                                   if args.steps > 0 else []) + shlex.split(args.train_flags))


def train_argv(args: CalibArgs, name: str, seed: int = 0) -> list[str]:
  return _train_argv(args, name, batch_size(args, name), seed)


def eval_argv(args: CalibArgs, group: str, out: Path, run_dir: str = "", policy: str = "vla",
              eviction: str | None = None) -> list[str]:
  cats, field = EVALS[group]
  argv = ["eval", "--suite", "calib", "--categories", *cats, "--episodes-per-task",
          str(getattr(args, field)), "--batch-size", str(args.eval_batch), "--image-size",
          str(args.image_size), "--gifs-per-category", "1", "--policy", policy, "--out", str(out)]
  argv += ["--tasks", *args.tasks] if args.tasks else []
  if policy == "vla":
    argv += ["--run-dir", run_dir, "--eviction", eviction or args.eviction]
  return argv


def probe_argv(args: CalibArgs, run_dir: Path) -> list[str]:
  return ["probe", "--run-dir", str(run_dir), "--examples", str(args.probe_examples),
          "--switch-episodes", str(args.switch_episodes), "--image-size", str(args.image_size),
          "--out", str(run_dir / "probe")] + (["--tasks", *args.tasks] if args.tasks else [])


def _eval_dirs(args: CalibArgs, name: str, seed: int) -> dict[str, Path]:
  run = _run_dir(args, name, seed)
  dirs = {g: run / "eval" / f"calib-{g}" for g in EVALS}
  if args.eviction_check and seed == 0 and VARIANTS[name][1] > 1:
    dirs[FAST_CHECK] = run / "eval" / FAST_CHECK
  return dirs


def _bound_dir(args: CalibArgs, policy: str, group: str) -> Path:
  return Path(args.out) / "bounds" / policy / f"calib-{group}"


# -------------------------------------------------------------------- stages
def _eval(argv: list[str], su, label: str) -> None:
  """Runs ``reflective-jax eval ARGV`` in this process on environment ``su``."""
  import tyro  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import run as eval_run  # pylint: disable=import-outside-toplevel
  print(f"calib: {_shell(argv)}", flush=True)
  eargs = tyro.cli(eval_run.EvalArgs, args=argv[1:])
  eval_run.evaluate(dataclasses.replace(eargs, label=label, progress=False), su=su)


def generate(args: CalibArgs) -> None:
  """In a child process, so the GPU memory MJX took is released before training starts."""
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  if (_data(args) / store.INDEX_FILE).is_file():
    print(f"calib: using the finished dataset in {_data(args)}; delete it to regenerate", flush=True)
    return
  cmd = [sys.executable, "-m", "reflective_jax.cli", *generate_argv(args)]
  if subprocess.run(cmd, check=False).returncode:
    raise RuntimeError(f"calib: generation failed: {_shell(generate_argv(args))}")


def bounds(args: CalibArgs) -> None:
  from reflective_jax.eval import suites  # pylint: disable=import-outside-toplevel
  su = suites.environment(suites.get_suite("calib"), args.image_size)
  for policy in BOUNDS:
    for group in EVALS:
      out = _bound_dir(args, policy, group)
      if not (out / "results.json").is_file():
        _eval(eval_argv(args, group, out, policy=policy), su, BOUNDS[policy])


def train_and_eval_one(args: CalibArgs, name: str, seed: int) -> None:
  """Trains (resuming a run that has a checkpoint), evaluates, probes, exports; the
  evaluations and the probe share one environment (one compiled rollout)."""
  from reflective_jax.eval import probe, suites  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  run = _run_dir(args, name, seed)
  argv = train_argv(args, name, seed)
  cfg = loop.parse(argv[1:])
  steps = checkpoint.existing_steps(str(run)) if run.is_dir() else []
  if not steps or max(steps) < cfg.steps:
    print(f"[{run.name}] {_shell(argv)}", flush=True)
    loop.train(cfg.replace(resume=bool(steps), overwrite=not steps, progress=False))
  su = suites.environment(suites.get_suite("calib"), args.image_size)
  for group, out in _eval_dirs(args, name, seed).items():
    if not (out / "results.json").is_file():
      fast = group == FAST_CHECK
      _eval(eval_argv(args, "main" if fast else group, out, str(run), eviction="fast" if fast else None),
            su, run.name)
  if not (run / "probe" / "probe.json").is_file():
    import tyro  # pylint: disable=import-outside-toplevel
    argv = probe_argv(args, run)
    print(f"calib: {_shell(argv)}", flush=True)
    probe.probe(tyro.cli(probe.ProbeArgs, args=argv[1:]), su=su)
  if run.name in args.export:
    export(args, run)


def export(args: CalibArgs, run: Path) -> Path:
  """Packages the run's final weights (bf16) with PROVENANCE.md into OUT/export/NAME."""
  from reflective_jax.train import checkpoint, package  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel
  cfg, params, norm = checkpoint.load_for_inference(str(run))
  out = Path(args.out) / "export" / run.name
  package.export(cfg, params, norm, str(out), overwrite=True)
  rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
  res = {c["name"]: c for g in EVALS for r in _results(run / "eval" / f"calib-{g}") for c in r["categories"]}
  prb = json.loads((run / "probe" / "probe.json").read_text())
  dev = jax.devices()[0]
  commit = os.environ.get("REFLECTIVE_JAX_COMMIT", "unknown")
  lines = [f"# {run.name}", "", f"- made: {time.strftime('%Y-%m-%d')}, {dev.platform} ({dev.device_kind}), "
           f"jax {jax.__version__}, commit {commit}",
           f"- trained {rows[-1]['step'] if rows else '?'} steps (final loss {rows[-1]['loss']:.4f} "
           f"summed over K frames)" if rows else "- training log missing",
           "- weights: bfloat16 (the final parameters), loaded back as float32", "",
           "Commands (from the repository root):", "", "```",
           driver_command(args) + "   # the whole family, or one step at a time:",
           _shell(generate_argv(args)),
           _shell(train_argv(args, run.name.split('-seed')[0], int(run.name.split('-seed')[1]) if '-seed' in run.name else 0)),
           *(_shell(eval_argv(args, g, run / "eval" / f"calib-{g}", str(run))) for g in EVALS),
           _shell(probe_argv(args, run)), "```", "",
           "Evaluation at training time (success %, Wilson 95%):", "",
           "| category | N | success |", "|---|---:|---:|",
           *(f"| {c} | {r['n']} | {_cell(r)} |" for c, r in res.items()), "",
           "Probe slopes (1, 1, 0 for a policy that reads A - O'): "
           + ", ".join(f"{k} {v['slope']:.2f}" for k, v in prb["slopes"].items()), ""]
  (out / "PROVENANCE.md").write_text("\n".join(lines))
  print(f"calib: packaged {run} -> {out}", flush=True)
  return out


def _evaluated(args: CalibArgs, name: str, seed: int) -> bool:
  run = _run_dir(args, name, seed)
  done = all((d / "results.json").is_file() for d in _eval_dirs(args, name, seed).values())
  return done and (run / "probe" / "probe.json").is_file() and (
      run.name not in args.export or (Path(args.out) / "export" / run.name / "PROVENANCE.md").is_file())


def _bounds_done(args: CalibArgs) -> bool:
  return all((_bound_dir(args, b, g) / "results.json").is_file() for b in BOUNDS for g in EVALS)


def train_all(args: CalibArgs, with_bounds: bool = False) -> None:
  """Runs every unfinished (variant, seed), ``--parallel`` processes at a time; with
  ``with_bounds`` the bounds' evaluations are one more job, started first and taking no
  slot (they are light: they overlap the first runs' training)."""
  jobs = [(run_name(v, s), v, s) for s in args.seeds for v in args.variants if not _evaluated(args, v, s)]
  if with_bounds and not _bounds_done(args):
    jobs.insert(0, (BOUNDS_JOB, BOUNDS_JOB, 0))
  workers.run_pool("experiments.calib_tables", jobs, dataclasses.asdict(args), args.parallel,
                   Path(args.out) / "logs", light=frozenset({BOUNDS_JOB}))


# -------------------------------------------------------------------- report
def _results(path: Path) -> list[dict]:
  f = path / "results.json"
  return [json.loads(f.read_text())] if f.is_file() else []


def episodes_of(dirs: list[Path]) -> dict[tuple, dict]:
  """(category, task id, rollout id) -> episode record, over the results in ``dirs``."""
  return {(e["category"], e["task_id"], e["rollout"]): e for d in dirs for r in _results(d)
          for e in r.get("episodes", [])}


def run_episodes(args: CalibArgs, name: str, seed: int, groups=tuple(EVALS)) -> dict[tuple, dict]:
  run = _run_dir(args, name, seed)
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


def _cell(c: dict | None) -> str:
  if c is None:
    return "–"
  lo, hi = c["ci95"]
  return f"{100 * c['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _p(p: float) -> str:
  return "p<0.001" if p < 1e-3 else f"p={p:.3f}"


def _seeds_done(args: CalibArgs, name: str) -> list[int]:
  return [s for s in args.seeds if run_episodes(args, name, s)]


def _probe(args: CalibArgs, name: str, seed: int) -> dict | None:
  f = _run_dir(args, name, seed) / "probe" / "probe.json"
  return json.loads(f.read_text()) if f.is_file() else None


def _table(rows: list[tuple[str, str, dict[str, dict | None]]]) -> list[str]:
  head = ["Method", "context, K"] + [label for _, label in COLUMNS]
  out = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * len(COLUMNS)]
  for label, ctx, cells in rows:
    out.append("| " + " | ".join([label, ctx] + [_cell(cells.get(c)) for c, _ in COLUMNS]) + " |")
  return out


def _variant_cells(args: CalibArgs, name: str, seeds: list[int]) -> dict[str, dict | None]:
  eps = [run_episodes(args, name, s) for s in seeds]
  return {c: pooled(eps, c) for c, _ in COLUMNS}


def _bias_bins(eps: dict[tuple, dict]) -> list[tuple[float, float]]:
  """(bin centre in mm, success rate) of calibration episodes binned by max |t| per axis."""
  edges = np.arange(20, 45, 5)
  rows = [(max(abs(v) for v in e["bias_pos_mm"]), e["success"]) for k, e in eps.items()
          if k[0] in ("calib_hard", "calib_extrap") and "bias_pos_mm" in e]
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
      worst = max(abs(x[k]["slope"]) for x in slopes[v] for k in x)
      out.append(f"- |slope| < 0.15 for {v}: {'met' if worst < 0.15 else 'not met'} (largest {worst:.3f}).")
  for cat in ("nominal", "camera_hard"):
    p = pairs.get(HEADLINE, {}).get(cat)
    if p:
      out.append(f"- No loss against reactive on {cat} (>= -3 points): "
                 f"{'met' if p['diff_points'] >= -3 else 'not met'} ({p['diff_points']:+.1f}, {_p(p['p'])}).")
  return out


def report(args: CalibArgs) -> str:
  """Writes OUT/RESULTS.md, OUT/success_vs_bias.png, OUT/probe_slopes.png, OUT/summary.json."""
  import jax  # pylint: disable=import-outside-toplevel
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  out = Path(args.out)
  if not out.is_dir():
    raise FileNotFoundError(f"calib report: {out} does not exist; run the other stages first")
  names = [v for v in VARIANTS if v in args.variants or _seeds_done(args, v)]
  seeds = {v: _seeds_done(args, v) for v in names}
  cells = {v: _variant_cells(args, v, seeds[v]) for v in names if seeds[v]}
  bound_cells = {}
  for b in BOUNDS:
    eps = episodes_of([_bound_dir(args, b, g) for g in EVALS])
    if eps:
      bound_cells[b] = {c: pooled([eps], c) for c, _ in COLUMNS}
  label = lambda v: f"{VARIANTS[v][0]}, K={VARIANTS[v][1]}"
  # Paired against the baseline, seed with seed.
  pair_cols = {}
  per_seed_hard = {}
  for v in names:
    if v == BASELINE:
      continue
    common = [s for s in seeds.get(v, []) if s in seeds.get(BASELINE, [])]
    by_seed = [(run_episodes(args, BASELINE, s), run_episodes(args, v, s)) for s in common]
    pair_cols[v] = {c: _pool_pairs([paired(b, o, c) for b, o in by_seed]) for c, _ in COLUMNS}
    per_seed_hard[v] = [paired(b, o, HARD) for b, o in by_seed]
  slopes = {v: [p["slopes"] for s in seeds[v] for p in [_probe(args, v, s)] if p] for v in names}
  switch = {v: [p["switch"] for s in seeds[v] for p in [_probe(args, v, s)] if p and p.get("switch")]
            for v in names}
  md = [f"## Identifiable calibration shift ({time.strftime('%Y-%m-%d')})", ""]
  devs = sorted({f"{r['device']['platform']} ({r['device']['kind']})" for v in names for s in seeds[v]
                 for g in EVALS for r in _results(_run_dir(args, v, s) / "eval" / f"calib-{g}")})
  md += [f"- trained and evaluated on: {', '.join(devs) or 'nothing yet'}; report written with jax "
         f"{jax.__version__}",
         f"- data: {args.episodes_per_task} attempted compensating-expert episodes x "
         f"{len(args.tasks) or 9} grasp tasks, "
         f"mix {', '.join(calib_common.CALIB_MIX)}, achieved-pose proprio, {args.image_size}² images",
         f"- budget: experiments/calib_common.py ({args.steps or calib_common.STEPS} steps, "
         f"{args.frames_per_batch} {'valid' if args.match_real_frames else 'supervised'} frames per step); "
         f"evaluation with {args.eviction} eviction, horizon 160",
         "- cells: success % [Wilson 95%], pooled over seeds; N per cell below each table", ""]
  rows = [(f"{v} ({len(seeds[v])} seed{'s' * (len(seeds[v]) != 1)})", label(v), cells[v])
          for v in (BASELINE, HEADLINE) if v in cells]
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
    md += [f"### Paired against {BASELINE} (same episodes, seed with seed)", "",
           "Per cell: difference in points; (episodes only the baseline solved / only the variant), "
           "exact two-sided McNemar p.", "",
           "| Method | " + " | ".join(l for _, l in COLUMNS) + " |", "|---|" + "---:|" * len(COLUMNS)]
    for v, cols in pair_cols.items():
      cs = [("–" if p is None else f"{p['diff_points']:+.1f} ({p['only_base']}/{p['only_other']}, {_p(p['p'])})")
            for p in (cols[c] for c, _ in COLUMNS)]
      md.append(f"| {v} | " + " | ".join(cs) + " |")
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
           "0 (both); a reactive one exactly 0. Mean ± sd over seeds; the bias switch: chunks after the "
           "switch until the achieved paths are within 0.3 of the bias difference.", "",
           "| run | proprio | actions | both | switch: chunks to re-converge |", "|---|---:|---:|---:|---:|"]
    for v in names:
      if not slopes[v]:
        continue
      cols = []
      for k in ("proprio", "actions", "both"):
        x = [s[k]["slope"] for s in slopes[v]]
        cols.append(f"{np.mean(x):.2f}" + (f" ± {np.std(x, ddof=1):.2f}" if len(x) > 1 else
                                           f" (s.e. {slopes[v][0][k]['stderr']:.2f})"))
      conv = [s["chunks_to_converge"] for s in switch[v]]
      cols.append(", ".join("never" if c is None else str(c) for c in conv) or "–")
      md.append(f"| {v} | " + " | ".join(cols) + " |")
    md.append("")
  fast = {v: episodes_of([_run_dir(args, v, 0) / "eval" / FAST_CHECK]) for v in names}
  fast = {v: e for v, e in fast.items() if e}
  if fast:
    md += ["### Eviction: fast against exact (seed 0, main cells)", "", "| run | eviction | Nominal | "
           "Rob. Calib† hard |", "|---|---|---:|---:|"]
    for v, e in fast.items():
      ex = run_episodes(args, v, 0, ("main",))
      for name, eps in (("exact", ex), ("fast", e)):
        md.append(f"| {v} | {name} | {_cell(pooled([eps], 'nominal'))} | {_cell(pooled([eps], HARD))} |")
    md.append("")
  goals = goal_lines(cells, pair_cols, per_seed_hard, slopes)
  md += ["### Goals", "", *goals, ""]
  # Plots.
  bias_series = {v: _bias_bins({k: e for s in seeds[v] for k, e in run_episodes(args, v, s).items()})
                 for v in names if seeds[v]}
  for b in bound_cells:
    bias_series[b] = _bias_bins(episodes_of([_bound_dir(args, b, g) for g in EVALS]))
  line_panels([Panel("success % vs max |bias| per axis (mm), hard + extrapolation", bias_series)],
              str(out / "success_vs_bias.png"), size=(620, 380))
  slope_panels = [Panel(f"{k}: -(change of command) mm vs shift mm",
                        {v: list(zip(slopes[v][0][k]["deltas_mm"], slopes[v][0][k]["mean_response_mm"]))
                         for v in names if slopes[v]}) for k in ("proprio", "actions", "both")]
  line_panels(slope_panels, str(out / "probe_slopes.png"), size=(420, 340))
  md += ["![success against bias magnitude](success_vs_bias.png)", "",
         "![probe responses (seed 0 of each variant)](probe_slopes.png)", ""]
  cmds = [f"{driver_command(args)}  # all of the below",
          _shell(generate_argv(args))]
  cmds += [_shell(eval_argv(args, g, _bound_dir(args, b, g), policy=b)) for b in BOUNDS for g in EVALS]
  for v in names:
    for s in seeds[v]:
      run = _run_dir(args, v, s)
      cfg_file = run / "config.json"
      batch = json.loads(cfg_file.read_text())["data"]["batch_size"] if cfg_file.is_file() else "?"
      cmds.append(_shell(_train_argv(args, v, batch, s)))
      cmds += [_shell(eval_argv(args, g, run / "eval" / f"calib-{g}", str(run))) for g in EVALS]
      cmds.append(_shell(probe_argv(args, run)))
  md += ["### Commands", "", "```", *cmds, "```", ""]
  text = "\n".join(md)
  (out / "RESULTS.md").write_text(text)
  (out / "summary.json").write_text(json.dumps(
      {"args": dataclasses.asdict(args), "cells": cells, "bounds": bound_cells, "paired": pair_cols,
       "slopes": slopes, "switch": switch, "goals": goals}, indent=1, default=float))
  print(text)
  return text


def run(args: CalibArgs) -> None:
  check(args)
  t0 = time.time()
  if "generate" in args.stages:
    generate(args)
    print(f"calib: data ready at t = {time.time() - t0:.0f} s", flush=True)
  if "train" in args.stages:
    train_all(args, with_bounds="bounds" in args.stages)
    print(f"calib: runs trained, evaluated and probed at t = {time.time() - t0:.0f} s", flush=True)
  elif "bounds" in args.stages:
    bounds(args)
    print(f"calib: bounds evaluated at t = {time.time() - t0:.0f} s", flush=True)
  if "report" in args.stages:
    report(args)


def main(argv: list[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else list(argv)
  worker = workers.worker_args(argv)
  if worker:                          # a worker process of train_all
    spec, variant, seed = worker
    args = CalibArgs(**spec)
    if variant == BOUNDS_JOB:
      bounds(args)
    else:
      train_and_eval_one(args, variant, seed)
    return
  import tyro  # pylint: disable=import-outside-toplevel
  run(tyro.cli(CalibArgs, args=argv, prog="python -m experiments.calib_tables", description=__doc__))


if __name__ == "__main__":
  main()
