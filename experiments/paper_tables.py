"""The paper's Tables 2 and 3 on the built-in MJX suite: reactive vs reflective, and the
context-composition (O / OA / OAO') and context-length (K = 1, 2, 4, 8) ablations.

  python -m experiments.paper_tables --out runs/paper                  # every stage
  python -m experiments.paper_tables --out runs/paper --stages report  # tables again

Stages (each skips what ``--out`` already holds, so a run can go on in a later job):
  generate  scripted-expert demonstrations over all tasks, the rollout ids cycling through
            nominal, train-range Camera-dagger and train-range Rob. Calib-dagger (the expert
            compensates the bias, so demonstrations depend on the hidden perturbation);
  train     every variant at one matched budget: the same data, steps, supervised frames
            per batch (batch size x K), model and optimizer; ``--parallel`` variants at a
            time, each in its own process (they share one GPU: compilation overlaps);
  eval      each variant right after its training, in the same process: nominal, and
            plus-hard at the held-out level (Camera-dagger, Rob. Calib-dagger), on the
            evaluation instances every method shares (``eval.suites``);
  report    ``OUT/RESULTS.md`` (tables with N and Wilson 95% intervals, each variant
            paired with reactive_k1 on the same episodes (exact McNemar), per-seed rates
            with ``--seeds``, the goal checks, the commands), ``OUT/curves.png``
            (training loss per run) and ``OUT/summary.json``.

``--seeds`` trains every variant once per seed on the same data (seed s > 0 in
``OUT/VARIANT-seed{s}``); cells pool the seeds.

Everything a variant's training takes beyond ``experiments/<variant>.py`` is in
``--train-flags`` (passed to ``reflective-jax train`` verbatim), so each run is
reproducible with one ``reflective-jax train`` and two ``reflective-jax eval`` commands,
which RESULTS.md lists.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import reflective_jax  # noqa: F401  (XLA flags before jax)
from experiments import workers

# name -> (context, K); the K family of experiments/ (common.family).
VARIANTS: dict[str, tuple[str, int]] = {
    "reactive_k1": ("none", 1), "ablation_O": ("O", 8), "ablation_OA": ("OA", 8),
    "k2": ("OAO'", 2), "k4": ("OAO'", 4), "reflective_k8": ("OAO'", 8)}
TRAIN_MIX = ("none", "camera_dagger", "robot_calib_dagger")
HARD = ("camera_dagger", "robot_calib_dagger")
COLUMNS = (("camera_dagger", "Camera†"), ("robot_calib_dagger", "Rob. Calib†"), ("nominal", "Nominal"))
STAGES = ("generate", "train", "report")
# A model between `tiny` and `small`, trained from scratch (so the VLM gets the full LR, no
# freeze). On 2026-12-12 it reached 87% nominal on 4 tasks as `ablation_O` after 1,500 steps
# of 14.7 ms on an H100 (experiments/RESULTS.md). max-gap 5: the suite's ~60-step episodes
# left K=8 with ~2 valid frames at the default G=15. Two data workers: the GPU host's
# 16-core CPU packs 3,019 examples/s with 2 workers against 1,563 with none
# (benchmarks/RESULTS.md), and --match-real-frames asks ~97 K=8 examples per step.
REDUCED_MODEL_FLAGS = ("--model.patch-size 16 --model.width 256 --model.depth 4 --model.mlp-dim 1024 "
                       "--model.num-heads 4 --model.head-dim 64 --model.vit-width 128 --model.vit-depth 2 "
                       "--model.vit-heads 2 --model.vit-mlp-dim 512 --model.expert-width 128 "
                       "--model.expert-mlp-dim 512")
TRAIN_FLAGS = ("--steps 1500 --optim.lr 3e-4 --optim.vlm-lr-mult 1.0 --optim.freeze-vlm-steps 0 "
               "--optim.warmup-steps 100 --data.max-gap 5 --data.num-workers 2 --log-every 25 "
               "--ckpt-every 1500 --keep 1 "
               + REDUCED_MODEL_FLAGS)


@dataclasses.dataclass(frozen=True)
class PaperArgs:
  out: str = "runs/paper"
  """output root: data/, one run directory per variant, RESULTS.md, curves.png"""
  variants: tuple[str, ...] = tuple(VARIANTS)
  stages: tuple[str, ...] = STAGES
  """generate, train (includes each variant's evaluation), report"""
  tasks: tuple[str, ...] = ()
  """task names for data and evaluation (default: all 12)"""
  episodes_per_task: int = 60
  """attempted expert episodes per task (12 tasks; one third per perturbation of the mix)"""
  image_size: int = 64
  max_steps: int = 160
  """expert episode length limit"""
  generate_batch: int = 256
  frames_per_batch: int = 256
  """batch size x K, equal across variants (K=1: 256 examples of 1 frame; K=8: 32 of 8)"""
  match_real_frames: bool = False
  """instead, give every variant frames_per_batch *valid* (non-padded) frames per batch on
  average: batch size = frames_per_batch / E[valid frames per example], computed exactly
  from the dataset's episode lengths, K, C and --data.max-gap (``sampler.mean_valid_frames``).
  Short episodes leave K=8 windows mostly padding (2.6-3.0 of 8 frames valid on 2026-12-12)"""
  train_flags: str = TRAIN_FLAGS
  """extra ``reflective-jax train`` flags (one string), identical for every variant"""
  extra_train_flags: str = ""
  """appended to ``train_flags`` for every variant, e.g. '--model.no-use-proprio' (the
  no-proprio ablation of experiments/RESULTS.md)"""
  train_seconds: float = 0.0
  """> 0: each variant stops training after this many seconds of steps (compilation not
  counted) and evaluates what it reached; the report says when step counts differ. A
  safety cap only: on 2026-12-12 a 200 s cap with 4 variants sharing one H100 stopped
  them at 525-1,250 of 1,500 steps, which voided the comparison"""
  blind_eval: bool = False
  """also evaluate every K>1 variant on plus-hard with its context window emptied before
  every chunk (``eval --blind-context``, into RUN/eval/plus-hard-blind): does the model
  read its context? The report then adds a table"""
  eval_episodes_per_task: int = 25
  """per category: x 12 tasks (300 episodes per cell at 25)"""
  eval_batch: int = 300
  horizon: int | None = None
  """evaluation horizon (default: each suite's)"""
  parallel: int = 2
  """variants trained at once (processes); each gets 1/parallel of the GPU memory. On
  2026-12-12, 4 at once made each step 5x slower than alone (70-88 ms against 14.7 ms;
  GPU time-slicing and host-side packing not separated), fewer steps/s in total than one"""
  seeds: tuple[int, ...] = (0,)
  """training seeds; every variant trains once per seed on the same data (seed 0 in
  OUT/VARIANT, seed s in OUT/VARIANT-seed{s}). The report pools a variant's seeds and lists
  each seed's rates, so between-seed spread is visible next to the Wilson intervals"""


def _data_dir(args: PaperArgs) -> Path:
  return Path(args.out) / "data"


def run_name(name: str, seed: int = 0) -> str:
  """The run directory's name (under ``--out``) of variant ``name`` trained with ``seed``."""
  return name if seed == 0 else f"{name}-seed{seed}"


def _run_dir(args: PaperArgs, name: str, seed: int = 0) -> Path:
  return Path(args.out) / run_name(name, seed)


def _check(args: PaperArgs) -> None:
  bad = [v for v in args.variants if v not in VARIANTS]
  if bad:
    raise ValueError(f"unknown variants {bad}; valid: {list(VARIANTS)}")
  bad = [s for s in args.stages if s not in STAGES]
  if bad:
    raise ValueError(f"unknown stages {bad}; valid: {list(STAGES)}")
  if not args.seeds or len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
    raise ValueError(f"--seeds {list(args.seeds)}: give distinct seeds >= 0, e.g. --seeds 0 1 2")
  for name in args.variants:
    k = VARIANTS[name][1]
    if args.frames_per_batch % k and not args.match_real_frames:
      raise ValueError(f"--frames-per-batch {args.frames_per_batch} is not divisible by K={k} "
                       f"of {name}: pick a multiple of 8")


# -------------------------------------------------------------------- commands


def generate_argv(args: PaperArgs) -> list[str]:
  return ["generate", "--out", str(_data_dir(args)), "--episodes-per-task",
          str(args.episodes_per_task), "--perturbations", *TRAIN_MIX, "--level", "train",
          "--image-size", str(args.image_size), "--max-steps", str(args.max_steps),
          "--batch-size", str(args.generate_batch)] + (["--tasks", *args.tasks] if args.tasks else [])


def _episode_lengths(args: PaperArgs):
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  if not (_data_dir(args) / store.INDEX_FILE).is_file():
    raise FileNotFoundError(f"--match-real-frames needs the dataset in {_data_dir(args)}: run the "
                            "generate stage first")
  return store.Dataset(str(_data_dir(args))).episode_lengths


def batch_size(args: PaperArgs, name: str) -> int:
  """Examples per batch of variant ``name``: frames_per_batch / K, or, with
  ``match_real_frames``, frames_per_batch / E[valid frames per example]."""
  k = VARIANTS[name][1]
  if not args.match_real_frames or k == 1:
    return args.frames_per_batch // k
  from reflective_jax.data import sampler  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import loop  # pylint: disable=import-outside-toplevel
  cfg = loop.parse(_train_argv(args, name, 1, 0)[1:])
  valid = sampler.mean_valid_frames(_episode_lengths(args), k, cfg.model.chunk, cfg.data.max_gap,
                                    cfg.data.context_dropout)
  return max(1, round(args.frames_per_batch / valid))


def _train_argv(args: PaperArgs, name: str, batch: int, seed: int) -> list[str]:
  return ["train", name, "--data.path", str(_data_dir(args)), "--run-dir",
          str(_run_dir(args, name, seed)), "--data.batch-size", str(batch), "--model.image-size",
          str(args.image_size), "--seed", str(seed), "--data.allow-short-episodes",
          *shlex.split(args.train_flags), *shlex.split(args.extra_train_flags)] + (
              ["--time-limit-s", str(args.train_seconds)] if args.train_seconds > 0 else [])


def train_argv(args: PaperArgs, name: str, batch: int | None = None, seed: int = 0) -> list[str]:
  """``reflective-jax train`` argv of variant ``name`` with ``seed`` (batch: default ``batch_size``)."""
  return _train_argv(args, name, batch_size(args, name) if batch is None else batch, seed)


BLIND = "plus-hard-blind"   # the evaluation directory of --blind-eval


def eval_names(args: PaperArgs, name: str) -> tuple[str, ...]:
  """The evaluation directories (RUN/eval/NAME) variant ``name`` gets."""
  blind = args.blind_eval and VARIANTS[name][1] > 1
  return ("nominal", "plus-hard") + ((BLIND,) if blind else ())


def eval_argv(args: PaperArgs, name: str, suite: str, seed: int = 0) -> list[str]:
  """``reflective-jax eval`` argv of variant ``name`` (trained with ``seed``) for one of
  ``eval_names``. Every seed is evaluated on the same instances."""
  blind = suite == BLIND
  suite = "plus-hard" if blind else suite
  run_dir = _run_dir(args, name, seed)
  out = ["eval", "--run-dir", str(run_dir), "--suite", suite, "--episodes-per-task",
         str(args.eval_episodes_per_task), "--batch-size", str(args.eval_batch), "--image-size",
         str(args.image_size), "--gifs-per-category", "1"]
  out += ["--tasks", *args.tasks] if args.tasks else []
  # The blind evaluation's directory is named here, not left to eval's default.
  out += ["--blind-context", "--out", str(run_dir / "eval" / BLIND)] if blind else []
  return out + (["--horizon", str(args.horizon)] if args.horizon else [])


def _shell(argv: list[str]) -> str:
  return "reflective-jax " + " ".join(shlex.quote(a) for a in argv)


# -------------------------------------------------------------------- stages


def generate(args: PaperArgs) -> None:
  """Writes the dataset in a child process: a parent that ran MJX on the GPU would keep
  its preallocated GPU memory while the training processes start (on 2026-12-12 this
  left them 10% of an H100 and three of four variants died out of memory)."""
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  if (_data_dir(args) / store.INDEX_FILE).is_file():
    print(f"paper: using the finished dataset in {_data_dir(args)} "
          f"({len(store.Dataset(str(_data_dir(args))))} episodes); delete it to regenerate", flush=True)
    return
  cmd = [sys.executable, "-m", "reflective_jax.cli", *generate_argv(args)]  # resumable per shard
  if subprocess.run(cmd, check=False).returncode:
    raise RuntimeError(f"paper: generation failed: {_shell(generate_argv(args))}")


def _evaluated(args: PaperArgs, name: str, seed: int) -> bool:
  return all((_run_dir(args, name, seed) / "eval" / s / "results.json").is_file()
             for s in eval_names(args, name))


def train_and_eval_one(args: PaperArgs, name: str, seed: int = 0) -> None:
  """Trains variant ``name`` with ``seed`` (resuming if its run directory holds a
  checkpoint) and evaluates it."""
  from reflective_jax.envs import suite as suite_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import run as eval_run  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  import tyro  # pylint: disable=import-outside-toplevel
  run_dir, label = _run_dir(args, name, seed), run_name(name, seed)
  argv = train_argv(args, name, seed=seed)[1:]
  cfg = loop.parse(argv)
  steps = checkpoint.existing_steps(str(run_dir)) if run_dir.is_dir() else []
  done = max(steps) if steps else None
  if done is None or done < cfg.steps:
    # A directory without a checkpoint holds a run that died before its first save.
    cfg = cfg.replace(resume=done is not None, overwrite=done is None, progress=False)
    print(f"[{label}] train: {_shell(['train'] + argv)}", flush=True)
    loop.train(cfg)
  su = suite_lib.make(args.image_size)
  for suite in eval_names(args, name):
    if (run_dir / "eval" / suite / "results.json").is_file():
      continue
    eargs = tyro.cli(eval_run.EvalArgs, args=eval_argv(args, name, suite, seed)[1:])
    eval_run.evaluate(dataclasses.replace(eargs, label=label, progress=False), su=su)


def train_all(args: PaperArgs) -> None:
  """Runs ``--parallel`` (variant, seed) processes at a time, seed by seed; a failing run is
  reported, not hidden."""
  jobs = [(run_name(v, s), v, s) for s in args.seeds for v in args.variants if not _evaluated(args, v, s)]
  workers.run_pool("experiments.paper_tables", jobs, dataclasses.asdict(args), args.parallel,
                   Path(args.out) / "logs")


# -------------------------------------------------------------------- report


EVAL_DIRS = ("nominal", "plus-hard")


def _results_files(args: PaperArgs, name: str, seed: int, dirs: tuple[str, ...]) -> list[dict]:
  """The parsed RUN/eval/DIR/results.json of one run, for the ``dirs`` that exist."""
  paths = [_run_dir(args, name, seed) / "eval" / d / "results.json" for d in dirs]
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


def _variant_batch(args: PaperArgs, name: str, seed: int = 0) -> int | None:
  """The batch size the run trained with (its config.json), else the one it would train
  with; None if that needs a dataset that is not there (``match_real_frames``)."""
  path = _run_dir(args, name, seed) / "config.json"
  if path.is_file():
    return int(json.loads(path.read_text())["data"]["batch_size"])
  try:
    return batch_size(args, name)
  except FileNotFoundError:
    return None


def _metrics(args: PaperArgs, name: str, seed: int = 0) -> list[dict]:
  """The logged rows of one run's metrics.jsonl ([] before it trained)."""
  path = _run_dir(args, name, seed) / "metrics.jsonl"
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


def _cell(c: dict | None) -> str:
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
    lines.append("| " + " | ".join([name, ctx, str(k)] + [_cell(cats.get(c)) for c, _ in COLUMNS]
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
    cells = [_cell(d.get(c)) for c in hard for d in (res[v], blind[v])]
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


BASELINE = "reactive_k1"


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
      path = _run_dir(args, v, s) / "norm_stats.json"
      if path.is_file():
        groups.setdefault(path.read_text(), []).append(run_name(v, s))
  return list(groups.values())


def _eval_devices(args: PaperArgs) -> str:
  """The devices the evaluation files say the runs were evaluated (and trained) on."""
  kinds = {f"{d['platform']} ({d['kind']})" for v in args.variants for s in args.seeds
           for r in _results_files(args, v, s, EVAL_DIRS) for d in [r.get("device")] if d}
  return ", ".join(sorted(kinds)) or "unknown (no evaluation files yet)"


# Rates are ratios of counts: compare point differences with a margin far below 1/N.
_EPS = 1e-9


def common_seeds(args: PaperArgs, names: tuple[str, ...]) -> tuple[int, ...]:
  """The seeds of ``args.seeds`` that every variant of ``names`` has evaluated (so a
  comparison between them pools the same seeds); variants with no evaluation are ignored."""
  done = [{s for s in args.seeds if _load_seed(args, v, s)} for v in names]
  done = [d for d in done if d]
  return tuple(s for s in args.seeds if all(s in d for d in done))


def goal_checks(res: dict[str, dict[str, dict]],
                composition: dict[str, dict[str, dict]] | None = None) -> list[str]:
  """The issue's goals, each as 'met' / 'not met' / 'not measured' with the numbers:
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


ARGS_FILE = "paper_args.json"
# Fields that may differ between calls (seeds: each seed has its own run directories).
_RUN_ONLY = ("out", "variants", "stages", "parallel", "blind_eval", "seeds")


def _save_args(args: PaperArgs) -> None:
  """Records the arguments of the runs in ``args.out``; refuses to mix in runs made with
  different data, model or budget arguments (a later call may add other variants)."""
  _, differ = _made_with(args)
  if differ:
    raise ValueError(f"{args.out} holds runs made with other values of {differ} "
                     f"(see {Path(args.out) / ARGS_FILE}); pass a new --out, or the same values")
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  made = {k: v for k, v in dataclasses.asdict(args).items() if k not in _RUN_ONLY}
  (out / ARGS_FILE).write_text(json.dumps(made, indent=1))


def _made_with(args: PaperArgs) -> tuple[PaperArgs, list[str]]:
  """The arguments the runs in ``args.out`` were made with (``ARGS_FILE``, written by the
  generate/train stages), and the fields where the current command line differs."""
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


def report(args: PaperArgs) -> str:
  """Writes OUT/RESULTS.md, OUT/curves.png and OUT/summary.json; returns the Markdown.
  Data, budget and commands are described with the arguments the runs were made with."""
  import jax  # pylint: disable=import-outside-toplevel
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  out = Path(args.out)
  if not out.is_dir():
    raise FileNotFoundError(f"paper report: {out} does not exist; run the generate and train "
                            "stages first (--stages generate train report), or pass the --out of that run")
  args, differ = _made_with(args)
  res = {v: _load(args, v) for v in args.variants}
  runs = [(v, s) for s in args.seeds for v in args.variants]      # every (variant, seed)
  logged = {run_name(v, s): _metrics(args, v, s) for v, s in runs}
  batches = {run_name(v, s): _variant_batch(args, v, s) for v, s in runs}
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
  cmds = [_shell(generate_argv(args))] + [c for v, s in runs for c in (
      [f"# {run_name(v, s)}: not run"] if not _run_dir(args, v, s).is_dir() else
      [(_shell(train_argv(args, v, batches[run_name(v, s)], s)) if batches[run_name(v, s)] else
        f"# {run_name(v, s)}: not trained; its batch size needs the dataset (--match-real-frames)"),
       *(_shell(eval_argv(args, v, e, s)) for e in eval_names(args, v))])]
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
      "### Commands", "", "```", f"python -m experiments.paper_tables --out {args.out}  # all of the below",
      *cmds, "```", ""])
  (out / "RESULTS.md").write_text(md)
  (out / "summary.json").write_text(json.dumps(
      {"args": dataclasses.asdict(args), "results": res, "trained": trained,
       "goals": goals}, indent=1, default=float))
  print(md)
  return md


def run(args: PaperArgs) -> None:
  _check(args)
  t0 = time.time()
  if {"generate", "train"} & set(args.stages):
    _save_args(args)
  if "generate" in args.stages:
    generate(args)
    print(f"paper: data ready at t = {time.time() - t0:.0f} s", flush=True)
  if "train" in args.stages:
    train_all(args)
    print(f"paper: variants trained and evaluated at t = {time.time() - t0:.0f} s", flush=True)
  if "report" in args.stages:
    report(args)


def main(argv: list[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else list(argv)
  worker = workers.worker_args(argv)
  if worker:                          # a worker process of train_all
    spec, variant, seed = worker
    train_and_eval_one(PaperArgs(**spec), variant, seed)
    return
  import tyro  # pylint: disable=import-outside-toplevel
  run(tyro.cli(PaperArgs, args=argv, prog="python -m experiments.paper_tables", description=__doc__))


if __name__ == "__main__":
  main()
