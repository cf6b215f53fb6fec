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
  report    ``experiments/paper_report.py``: ``OUT/RESULTS.md`` (tables with N and Wilson
            95% intervals, each variant paired with reactive_k1 on the same episodes (exact
            McNemar), per-seed rates with ``--seeds``, the goal checks, the commands),
            ``OUT/curves.png`` (training loss per run) and ``OUT/summary.json``.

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

import reflective_jax  # noqa: F401  (XLA flags before jax)
from experiments import paper_report, workers
from experiments.paper_report import (ARGS_FILE, BLIND, TRAIN_MIX, VARIANTS, made_with, run_name,
                                     run_path, shell_command)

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
          str(run_path(args, name, seed)), "--data.batch-size", str(batch), "--model.image-size",
          str(args.image_size), "--seed", str(seed), "--data.allow-short-episodes",
          *shlex.split(args.train_flags), *shlex.split(args.extra_train_flags)] + (
              ["--time-limit-s", str(args.train_seconds)] if args.train_seconds > 0 else [])


def train_argv(args: PaperArgs, name: str, batch: int | None = None, seed: int = 0) -> list[str]:
  """``reflective-jax train`` argv of variant ``name`` with ``seed`` (batch: default ``batch_size``)."""
  return _train_argv(args, name, batch_size(args, name) if batch is None else batch, seed)


def eval_names(args: PaperArgs, name: str) -> tuple[str, ...]:
  """The evaluation directories (RUN/eval/NAME) variant ``name`` gets."""
  blind = args.blind_eval and VARIANTS[name][1] > 1
  return ("nominal", "plus-hard") + ((BLIND,) if blind else ())


def eval_argv(args: PaperArgs, name: str, suite: str, seed: int = 0) -> list[str]:
  """``reflective-jax eval`` argv of variant ``name`` (trained with ``seed``) for one of
  ``eval_names``. Every seed is evaluated on the same instances."""
  blind = suite == BLIND
  suite = "plus-hard" if blind else suite
  run_dir = run_path(args, name, seed)
  out = ["eval", "--run-dir", str(run_dir), "--suite", suite, "--episodes-per-task",
         str(args.eval_episodes_per_task), "--batch-size", str(args.eval_batch), "--image-size",
         str(args.image_size), "--gifs-per-category", "1"]
  out += ["--tasks", *args.tasks] if args.tasks else []
  # The blind evaluation's directory is named here, not left to eval's default.
  out += ["--blind-context", "--out", str(run_dir / "eval" / BLIND)] if blind else []
  return out + (["--horizon", str(args.horizon)] if args.horizon else [])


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
    raise RuntimeError(f"paper: generation failed: {shell_command(generate_argv(args))}")


def _evaluated(args: PaperArgs, name: str, seed: int) -> bool:
  return all((run_path(args, name, seed) / "eval" / s / "results.json").is_file()
             for s in eval_names(args, name))


def train_and_eval_one(args: PaperArgs, name: str, seed: int = 0) -> None:
  """Trains variant ``name`` with ``seed`` (resuming if its run directory holds a
  checkpoint) and evaluates it."""
  from reflective_jax.envs import suite as suite_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import run as eval_run  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  import tyro  # pylint: disable=import-outside-toplevel
  run_dir, label = run_path(args, name, seed), run_name(name, seed)
  argv = train_argv(args, name, seed=seed)[1:]
  cfg = loop.parse(argv)
  steps = checkpoint.existing_steps(str(run_dir)) if run_dir.is_dir() else []
  done = max(steps) if steps else None
  if done is None or done < cfg.steps:
    # A directory without a checkpoint holds a run that died before its first save.
    cfg = cfg.replace(resume=done is not None, overwrite=done is None, progress=False)
    print(f"[{label}] train: {shell_command(['train'] + argv)}", flush=True)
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


def _variant_batch(args: PaperArgs, name: str, seed: int = 0) -> int | None:
  """The batch size the run trained with (its config.json), else the one it would train
  with; None if that needs a dataset that is not there (``match_real_frames``)."""
  path = run_path(args, name, seed) / "config.json"
  if path.is_file():
    return int(json.loads(path.read_text())["data"]["batch_size"])
  try:
    return batch_size(args, name)
  except FileNotFoundError:
    return None


def commands(args: PaperArgs, batches: dict[str, int | None]) -> list[str]:
  """The command lines that reproduce the runs of ``args``: this driver's, the ``generate``,
  and each (variant, seed)'s ``train`` (batch size from ``batches``, by run name) and
  ``eval`` commands; a comment for a run that is not there."""
  runs = [(v, s) for s in args.seeds for v in args.variants]
  return [f"python -m experiments.paper_tables --out {args.out}  # all of the below",
          shell_command(generate_argv(args))] + [c for v, s in runs for c in (
      [f"# {run_name(v, s)}: not run"] if not run_path(args, v, s).is_dir() else
      [(shell_command(train_argv(args, v, batches[run_name(v, s)], s)) if batches[run_name(v, s)] else
        f"# {run_name(v, s)}: not trained; its batch size needs the dataset (--match-real-frames)"),
       *(shell_command(eval_argv(args, v, e, s)) for e in eval_names(args, v))])]


def report(args: PaperArgs) -> str:
  """The report stage: ``paper_report.report`` with every run's batch size and the commands
  that reproduce the runs, both from the arguments the runs were made with (``made_with``)."""
  made, _ = made_with(args)
  batches = {run_name(v, s): _variant_batch(made, v, s) for s in made.seeds for v in made.variants}
  return paper_report.report(args, batches, commands(made, batches))


# Fields that may differ between calls (seeds: each seed has its own run directories).
_RUN_ONLY = ("out", "variants", "stages", "parallel", "blind_eval", "seeds")


def _save_args(args: PaperArgs) -> None:
  """Records the arguments of the runs in ``args.out``; refuses to mix in runs made with
  different data, model or budget arguments (a later call may add other variants)."""
  _, differ = made_with(args)
  if differ:
    raise ValueError(f"{args.out} holds runs made with other values of {differ} "
                     f"(see {Path(args.out) / ARGS_FILE}); pass a new --out, or the same values")
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  made = {k: v for k, v in dataclasses.asdict(args).items() if k not in _RUN_ONLY}
  (out / ARGS_FILE).write_text(json.dumps(made, indent=1))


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
