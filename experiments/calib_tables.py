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
            ``frames_per_batch`` valid frames per step), then ``reflective-jax probe``,
            then evaluate (``main``: nominal and hard Rob. Calib-dagger, N =
            ``eval_episodes_per_task`` x 9 per cell; ``extra``: extrapolation Rob.
            Calib-dagger and hard Camera-dagger, fewer); with ``--probe-every N`` each
            earlier checkpoint (every N steps) is probed too; names in ``--export`` are
            packaged (bf16) into OUT/export/NAME;
  report    ``experiments/calib_report.py``: OUT/RESULTS.md (Table 2 with the bounds,
            Tables 3a/3b, every variant paired with the reactive one of its action space
            on the same episodes (exact McNemar), per-seed rates, probe slopes, the goals), OUT/success_vs_bias.png
            and OUT/probe_slopes.png.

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

import reflective_jax  # noqa: F401  (XLA flags before jax)
from experiments import calib_common, calib_report, workers
from experiments.calib_report import (BOUNDS, EVALS, FAST_CHECK, VARIANTS, bound_dir,
                                      probe_step_dir, results_in, run_path)
from experiments.paper_report import rate_cell, run_name, shell_command

STAGES = ("generate", "bounds", "train", "report")
BOUNDS_JOB = "bounds"              # the bounds stage as a job of train_all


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
  action_noise: float = 0.0
  """> 0: std (m) of the per-chunk exploration offset on the executed commands, the
  targets staying the expert's (``generate --action-noise``)"""
  bias_redraw: float = 0.0
  """> 0: the calibration bias is redrawn at each chunk boundary with this probability and
  the expert compensates one chunk late (``generate --bias-redraw``)"""
  blind_mix: float = 0.0
  """> 0: each chunk executes bias-blind commands in free space with this probability, the
  targets staying the compensating expert's (``generate --blind-mix``)"""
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
  probe_every: int = 0
  """> 0: save a checkpoint every N steps (it sets ``--ckpt-every N`` and keeps them all) and
  probe each earlier one too (RUN/probe/step-S/, after the evaluations); the report shows
  the slopes over training, i.e. whether the read is still being learned when the budget ends"""
  parallel: int = 2
  export: tuple[str, ...] = ()
  """run names (VARIANT or VARIANT-seedS) to package as bf16 checkpoints in OUT/export/"""


def _data(args: CalibArgs) -> Path:
  return Path(args.out) / "data"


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
  if args.probe_every < 0:
    raise ValueError(f"--probe-every {args.probe_every}: give a step interval > 0, or 0 to probe "
                     "only the final checkpoint")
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
              ["--blind-chunks", str(args.blind_chunks)] if args.blind_chunks else []) + (
              ["--action-noise", str(args.action_noise)] if args.action_noise else []) + (
              ["--bias-redraw", str(args.bias_redraw)] if args.bias_redraw else []) + (
              ["--blind-mix", str(args.blind_mix)] if args.blind_mix else [])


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
                                    cfg.model.chunk, cfg.data.max_gap, cfg.data.context_dropout,
                                    cfg.data.query_stride)
  return max(1, round(args.frames_per_batch / valid))


def _train_argv(args: CalibArgs, name: str, batch: int, seed: int) -> list[str]:
  """With ``probe_every`` its checkpoint flags come last, overriding any in ``train_flags``:
  a checkpoint every ``probe_every`` steps, all kept (one more for a time-limit cut)."""
  argv = (["train", name, "--data.path", str(_data(args)), "--run-dir", str(run_path(args, name, seed)),
           "--data.batch-size", str(batch), "--model.image-size", str(args.image_size),
           "--seed", str(seed)] + (["--steps", str(args.steps), "--ckpt-every", str(args.steps)]
                                   if args.steps > 0 else []) + shlex.split(args.train_flags))
  if args.probe_every > 0:
    from reflective_jax.train import loop  # pylint: disable=import-outside-toplevel
    steps = loop.parse(argv[1:]).steps
    argv += ["--ckpt-every", str(args.probe_every), "--keep", str(steps // args.probe_every + 2)]
  return argv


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


def probe_argv(args: CalibArgs, run_dir: Path, step: int | None = None) -> list[str]:
  """The final checkpoint's probe (into RUN/probe), or checkpoint ``step``'s (RUN/probe/step-S,
  without the re-biased replay: the slopes over training come from the cheaper shifts)."""
  out = run_dir / "probe" if step is None else probe_step_dir(run_dir, step)
  return (["probe", "--run-dir", str(run_dir), "--examples", str(args.probe_examples),
           "--switch-episodes", str(args.switch_episodes), "--image-size", str(args.image_size),
           "--out", str(out)] + (["--step", str(step), "--rebias-chunks", "0"] if step is not None else [])
          + (["--tasks", *args.tasks] if args.tasks else []))


def earlier_steps(args: CalibArgs, run_dir: Path) -> list[int]:
  """The checkpoints before the final one that ``probe_every`` has probed (none without it)."""
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  if args.probe_every <= 0 or not run_dir.is_dir():
    return []
  return sorted(checkpoint.existing_steps(str(run_dir)))[:-1]


def _eval_dirs(args: CalibArgs, name: str, seed: int) -> dict[str, Path]:
  run = run_path(args, name, seed)
  dirs = {g: run / "eval" / f"calib-{g}" for g in EVALS}
  if args.eviction_check and seed == 0 and VARIANTS[name][1] > 1:
    dirs[FAST_CHECK] = run / "eval" / FAST_CHECK
  return dirs


# -------------------------------------------------------------------- stages
def _eval(argv: list[str], su, label: str) -> None:
  """Runs ``reflective-jax eval ARGV`` in this process on environment ``su``."""
  import tyro  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import run as eval_run  # pylint: disable=import-outside-toplevel
  print(f"calib: {shell_command(argv)}", flush=True)
  eargs = tyro.cli(eval_run.EvalArgs, args=argv[1:])
  eval_run.evaluate(dataclasses.replace(eargs, label=label, progress=False), su=su)


def _probe(argv: list[str], su) -> None:
  """Runs ``reflective-jax probe ARGV`` in this process on environment ``su``."""
  import tyro  # pylint: disable=import-outside-toplevel
  from reflective_jax.eval import probe  # pylint: disable=import-outside-toplevel
  print(f"calib: {shell_command(argv)}", flush=True)
  probe.probe(dataclasses.replace(tyro.cli(probe.ProbeArgs, args=argv[1:]), progress=False), su=su)


def generate(args: CalibArgs) -> None:
  """In a child process, so the GPU memory MJX took is released before training starts."""
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  if (_data(args) / store.INDEX_FILE).is_file():
    print(f"calib: using the finished dataset in {_data(args)}; delete it to regenerate", flush=True)
    return
  cmd = [sys.executable, "-m", "reflective_jax.cli", *generate_argv(args)]
  if subprocess.run(cmd, check=False).returncode:
    raise RuntimeError(f"calib: generation failed: {shell_command(generate_argv(args))}")


def bounds(args: CalibArgs) -> None:
  from reflective_jax.eval import suites  # pylint: disable=import-outside-toplevel
  su = suites.environment(suites.get_suite("calib"), args.image_size)
  for policy in BOUNDS:
    for group in EVALS:
      out = bound_dir(args, policy, group)
      if not (out / "results.json").is_file():
        _eval(eval_argv(args, group, out, policy=policy), su, BOUNDS[policy])


def train_and_eval_one(args: CalibArgs, name: str, seed: int) -> None:
  """Trains (resuming a run that has a checkpoint), probes, evaluates, exports; the probe
  and the evaluations share one environment (one compiled rollout). The probe, the
  cheaper measurement, comes first, so a run cut during its evaluations still says
  whether the policy reads its context."""
  from reflective_jax.eval import suites  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  run = run_path(args, name, seed)
  argv = train_argv(args, name, seed)
  cfg = loop.parse(argv[1:])
  steps = checkpoint.existing_steps(str(run)) if run.is_dir() else []
  if not steps or max(steps) < cfg.steps:
    print(f"[{run.name}] {shell_command(argv)}", flush=True)
    loop.train(cfg.replace(resume=bool(steps), overwrite=not steps, progress=False))
  su = suites.environment(suites.get_suite("calib"), args.image_size)
  if not (run / "probe" / "probe.json").is_file():
    _probe(probe_argv(args, run), su)
  for group, out in _eval_dirs(args, name, seed).items():
    if not (out / "results.json").is_file():
      fast = group == FAST_CHECK
      _eval(eval_argv(args, "main" if fast else group, out, str(run), eviction="fast" if fast else None),
            su, run.name)
  for step in earlier_steps(args, run):
    if not (probe_step_dir(run, step) / "probe.json").is_file():
      _probe(probe_argv(args, run, step), su)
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
  res = {c["name"]: c for g in EVALS for r in results_in(run / "eval" / f"calib-{g}") for c in r["categories"]}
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
           shell_command(generate_argv(args)),
           shell_command(train_argv(args, run.name.split('-seed')[0], int(run.name.split('-seed')[1]) if '-seed' in run.name else 0)),
           *(shell_command(eval_argv(args, g, run / "eval" / f"calib-{g}", str(run))) for g in EVALS),
           shell_command(probe_argv(args, run)), "```", "",
           "Evaluation at training time (success %, Wilson 95%):", "",
           "| category | N | success |", "|---|---:|---:|",
           *(f"| {c} | {r['n']} | {rate_cell(r)} |" for c, r in res.items()), "",
           "Probe slopes (1, 1, 0 for a policy that reads A - O'): "
           + ", ".join(f"{k} {v['slope']:.2f}" for k, v in prb["slopes"].items()), ""]
  (out / "PROVENANCE.md").write_text("\n".join(lines))
  print(f"calib: packaged {run} -> {out}", flush=True)
  return out


def _evaluated(args: CalibArgs, name: str, seed: int) -> bool:
  run = run_path(args, name, seed)
  done = all((d / "results.json").is_file() for d in _eval_dirs(args, name, seed).values())
  done = done and all((probe_step_dir(run, s) / "probe.json").is_file()
                      for s in earlier_steps(args, run))
  return done and (run / "probe" / "probe.json").is_file() and (
      run.name not in args.export or (Path(args.out) / "export" / run.name / "PROVENANCE.md").is_file())


def unfinishable(args: CalibArgs, jobs: list[tuple[str, str, int]]) -> list[str]:
  """The runs among ``jobs`` (unfinished) that hold a probe or an evaluation but no
  checkpoint (a report folder copied into ``--out``): finishing one would train it again
  and mix two trainings' figures in one run, since training is not bit-reproducible
  from machine to machine."""
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  out = []
  for name, variant, seed in jobs:
    run = run_path(args, variant, seed)
    made = [*run.glob("probe/probe.json"), *run.glob("eval/*/results.json")]
    if made and not checkpoint.existing_steps(str(run)):
      out.append(name)
  return out


def _bounds_done(args: CalibArgs) -> bool:
  return all((bound_dir(args, b, g) / "results.json").is_file() for b in BOUNDS for g in EVALS)


def train_all(args: CalibArgs, with_bounds: bool = False) -> None:
  """Runs every unfinished (variant, seed), ``--parallel`` processes at a time; with
  ``with_bounds`` the bounds' evaluations are one more job, started first and taking no
  slot (they are light: they overlap the first runs' training)."""
  jobs = [(run_name(v, s), v, s) for s in args.seeds for v in args.variants if not _evaluated(args, v, s)]
  stale = unfinishable(args, jobs)
  if stale:
    raise ValueError(f"calib: runs {stale} hold probes or evaluations but no checkpoint, and "
                     "finishing them would train them again; delete those run directories to "
                     "retrain them, or leave out what they lack (--eviction-check, --probe-every, --export)")
  if with_bounds and not _bounds_done(args):
    jobs.insert(0, (BOUNDS_JOB, BOUNDS_JOB, 0))
  workers.run_pool("experiments.calib_tables", jobs, dataclasses.asdict(args), args.parallel,
                   Path(args.out) / "logs", light=frozenset({BOUNDS_JOB}))


# -------------------------------------------------------------------- report
def commands(args: CalibArgs, runs: dict[str, list[int]]) -> list[str]:
  """The command lines that reproduce ``runs`` (variant -> seeds): this driver's, the
  ``generate``, the bounds' evaluations, and each run's ``train`` (batch size from its
  config.json, '?' before it trained), evaluations and ``probe``."""
  cmds = [f"{driver_command(args)}  # all of the below",
          shell_command(generate_argv(args))]
  cmds += [shell_command(eval_argv(args, g, bound_dir(args, b, g), policy=b)) for b in BOUNDS for g in EVALS]
  for v, seeds in runs.items():
    for s in seeds:
      run = run_path(args, v, s)
      cfg_file = run / "config.json"
      batch = json.loads(cfg_file.read_text())["data"]["batch_size"] if cfg_file.is_file() else "?"
      cmds.append(shell_command(_train_argv(args, v, batch, s)))
      cmds += [shell_command(eval_argv(args, g, run / "eval" / f"calib-{g}", str(run))) for g in EVALS]
      cmds.append(shell_command(probe_argv(args, run)))
      cmds += [shell_command(probe_argv(args, run, step)) for step in earlier_steps(args, run)]
  return cmds


def report(args: CalibArgs) -> str:
  """The report stage: ``calib_report.report`` with the commands that reproduce its runs."""
  return calib_report.report(args, commands(args, calib_report.reported_runs(args)))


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
