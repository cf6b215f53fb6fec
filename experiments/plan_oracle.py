"""Does the suite policy read its context once its plan is exact? The calibration suite's
redraw data (``generate --bias-redraw``) with the expert's plan given as an input.

The expert of the redraw data plans in the achieved frame and commands its goal minus the
bias it believes, the one the previous chunk's consequence showed (``expert.late_estimate``):

  actions[t, :3] = g_t - e_t      g_t: the plan (where the TCP should be after step t)
                                  e_t: bias_schedule[j - 1] in chunk j = t // C, 0 in chunk 0

so the plan is recovered exactly from the recorded commands and the episode's schedule:
g_t = actions[t, :3] + e_t (``plan_positions``). ``derive`` writes two copies of a suite
dataset whose proprio carries three more dims, [proprio (7), g_t (3)]:

  visible   the plan in the new dims: a policy need not learn the plan from the images,
            only the bias it compensates, which the last consequence shows (A - O')
  blank     zeros in the new dims: the suite's own inputs, same layout and windows

Held-out episodes (every ``held_out_every``-th) are written apart and never trained on.
Each copy trains the same experiment (``--model.proprio-dim 10``) and is scored offline on
the held-out windows on the evaluation's chunk grid (query steps 0, C, 2C, ..., context
frames C apart), on the first command of the chunk sampled from zero noise, in mm:

  rms, reactive (rms(e_t): the plan alone), continue (the last context command), slope on
  b = target - plan (1 for a reader, 0 for a policy that commands its plan), and at the
  changes (windows whose compensated bias differs from that of the last context command:
  there continuing it is wrong) the joint slopes on b and on the jump, last command minus
  target (``read_check.fit_scores``: a reader 1, 0; continuation 1, 1; the plan alone 0, 0).

The closed-loop probe and evaluation need the plan at inference, so they do not apply.

  python -m experiments.plan_oracle --data runs/calib-cpu-redraw-4x/data --out runs/plan-oracle
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import shlex
from pathlib import Path

import numpy as np
import tyro

from experiments import context_signal, read_check
from reflective_jax.data.episode import Episode

PLAN = slice(7, 10)
COPIES = ("visible", "blank")


@dataclasses.dataclass(frozen=True)
class PlanOracleArgs:
  data: str = "runs/calib-cpu-redraw-4x/data"
  """a calibration-suite dataset written with ``generate --bias-redraw`` (achieved proprio)"""
  out: str = "runs/plan-oracle"
  """folder for the derived datasets, the runs and results.json / results.md"""
  copies: tuple[str, ...] = COPIES
  """which derived copies to train (module docstring)"""
  variant: str = "calib_oao_k4"
  held_out_every: int = 5
  """episodes 0, N, 2N, ... are held out"""
  frames_per_batch: int = 128
  steps: int = 1200
  eval_every: int = 0
  """also keep and score a checkpoint every this many steps; 0: the last only"""
  seed: int = 0
  score_only: bool = False
  """score the checkpoints the runs have, without training (a run stopped before ``steps``)"""
  train_flags: str = (read_check.CPU_MODEL_FLAGS
                      + " --data.num-workers 0 --log-every 50 --data.query-stride 10")
  """extra ``reflective-jax train`` flags (by default windows on the chunk grid, as scored)"""


def compensated_bias(perturbation: dict, num_steps: int, where: str = "episode") -> np.ndarray:
  """float32[T, 3]: the bias e_t the expert's command at step t compensates (module
  docstring). Raises ValueError for an episode without a bias schedule."""
  if "bias_schedule" not in perturbation:
    raise ValueError(f"{where}: no bias_schedule in its perturbation; the plan oracle needs "
                     f"data written with `reflective-jax generate --bias-redraw P`")
  chunk = int(perturbation["chunk_steps"])
  return context_signal.bias_per_step(perturbation, num_steps, chunk)[2].astype(np.float32)


def plan_positions(ep: Episode, where: str = "episode") -> np.ndarray:
  """float32[T, 3]: the expert's plan g_t = target_actions[t, :3] + e_t."""
  return ep.target_actions[:, :3] + compensated_bias(ep.perturbation, ep.num_steps, where)


def with_plan(ep: Episode, visible: bool, where: str = "episode") -> Episode:
  """``ep`` with proprio [T, P + 3]: the plan (``visible``) or zeros in the new dims."""
  extra = plan_positions(ep, where) if visible else np.zeros((ep.num_steps, 3), np.float32)
  return dataclasses.replace(ep, proprio=np.concatenate([ep.proprio, extra], 1).astype(np.float32))


def derive(src: str, out: str, held_out_every: int) -> dict[str, str]:
  """Writes (or reuses, when finished) ``{copy}/train`` and ``{copy}/held_out`` for both
  copies under ``out``; returns their paths by '{copy}/{split}'."""
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  paths = {f"{c}/{s}": str(Path(out) / c / s) for c in COPIES for s in ("train", "held_out")}
  metadata = {"generator": "experiments.plan_oracle", "source": src,
              "held_out_every": held_out_every}
  if all((Path(p) / store.INDEX_FILE).is_file() for p in paths.values()):
    written = store.Dataset(paths["visible/train"]).metadata
    if written != metadata:
      raise ValueError(f"{out} holds copies of {written.get('source')} with held_out_every="
                       f"{written.get('held_out_every')}, not of {src} with {held_out_every}; "
                       f"pass another --out")
    return paths
  ds = store.Dataset(src)
  if ds.spec["proprio_dim"] != PLAN.start:
    raise ValueError(f"{src}: proprio has {ds.spec['proprio_dim']} dims, the suite's {PLAN.start}")
  writers = {k: store.DatasetWriter(p, overwrite=True) for k, p in paths.items()}
  per_shard = 64
  for split, ids in (("train", [i for i in range(len(ds)) if i % held_out_every]),
                     ("held_out", list(range(0, len(ds), held_out_every)))):
    for shard, start in enumerate(range(0, len(ids), per_shard)):
      eps = [(ds.episode(i), ds.where(i)) for i in ids[start:start + per_shard]]
      for copy in COPIES:
        writers[f"{copy}/{split}"].write_shard(
            shard, [with_plan(ep, copy == "visible", where) for ep, where in eps])
  for w in writers.values():
    w.finalize(metadata)
  return paths


def grid_windows(ds, chunk: int) -> list[tuple[int, int]]:
  """(episode, query step) of every window on the chunk grid whose consequence lies inside
  the episode."""
  return [(i, q) for i in range(len(ds)) for q in range(0, ds.info(i).length - chunk, chunk)]


def truths(ds, windows: list[tuple[int, int]], chunk: int) -> dict[str, np.ndarray]:
  """float[N, 3] target, plan, last context command (NaN in chunk 0) and bool[N] change
  (the compensated bias differs from the last context command's) of ``windows``."""
  out = {k: [] for k in ("target", "plan", "last", "change")}
  for i, group in itertools.groupby(windows, key=lambda w: w[0]):
    ep = ds.view(i)
    commands = np.asarray(ep.target_actions)
    bias = compensated_bias(ep.perturbation, ep.num_steps, ds.where(i))
    for _, q in group:
      out["target"].append(commands[q, :3])
      out["plan"].append(commands[q, :3] + bias[q])
      out["last"].append(np.asarray(ep.actions[q - 1, :3]) if q >= chunk else np.full(3, np.nan))
      out["change"].append(q >= chunk and bool(np.any(np.abs(bias[q] - bias[q - 1]) > 1e-6)))
  return {k: np.asarray(v) for k, v in out.items()}


def score(command: np.ndarray, truth: dict[str, np.ndarray]) -> dict:
  """The module docstring's scores of first commands float[N, 3] against ``truths``."""
  target, plan, last, change = truth["target"], truth["plan"], truth["last"], truth["change"]
  out = read_check.fit_scores(command, target, plan)
  valid = np.all(np.isfinite(last), axis=1)
  out["continue_mm"] = read_check.rms_mm(last[valid] - target[valid])
  out["at_changes"] = read_check.fit_scores(command[change], target[change], plan[change],
                                            last[change])
  out["at_changes"]["continue_mm"] = read_check.rms_mm(last[change] - target[change])
  return out


def predict_first_commands(run_dir: str, data: str, windows: list[tuple[int, int]],
                           step: int | None = None, batch_size: int = 64) -> np.ndarray:
  """float[N, 3]: the first command position of checkpoint ``step``'s chunk at each window
  (contexts at the evaluation stride, zero noise)."""
  from reflective_jax.data import pipeline, store  # pylint: disable=import-outside-toplevel
  from reflective_jax.model.batch import Batch  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  tcfg, params, norm = checkpoint.load_for_inference(run_dir, step)
  cfg = tcfg.model
  pack = pipeline.PackExample(store.Dataset(data), cfg,
                              tcfg.data.replace(path=data, max_gap=0, context_dropout=0.0), norm)
  first_command = read_check.first_command_sampler(cfg, params, norm, tcfg.data.normalization)
  out = []
  for start in range(0, len(windows), batch_size):
    part = windows[start:start + batch_size]
    examples = [pack.random_map(np.array(w, np.int64), np.random.default_rng(0)) for w in part]
    out.append(first_command(Batch(**{k: np.stack([e[k] for e in examples]) for k in examples[0]})))
  return np.concatenate(out)


def train_argv(args: PlanOracleArgs, data: str, run_dir: str) -> list[str]:
  from experiments.calib_tables import VARIANTS  # pylint: disable=import-outside-toplevel
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  k = VARIANTS[args.variant][1]
  every = args.eval_every or args.steps
  size = store.Dataset(data).spec["cameras"]["third_person"][0]
  return [args.variant, "--data.path", data, "--run-dir", run_dir, "--data.batch-size",
          str(args.frames_per_batch // k), "--model.image-size", str(size),
          "--model.proprio-dim", str(PLAN.stop), "--seed", str(args.seed), "--steps",
          str(args.steps), "--ckpt-every", str(every), "--keep", str(-(-args.steps // every)),
          *shlex.split(args.train_flags)]


def markdown(results: dict) -> str:
  lines = ["| copy | step | rms (mm) | reactive (mm) | continue (mm) | slope on b | at changes: "
           "windows | rms (mm) | reactive (mm) | continue (mm) | slope on b | slope on the jump |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for copy, curve in results["copies"].items():
    for s, r in curve.items():
      j = r["at_changes"]
      lines.append(f"| {copy} | {s} | {r['rms_mm']:.1f} | {r['reactive_mm']:.1f} | "
                   f"{r['continue_mm']:.1f} | {r['slope']:.2f} | {j['examples']} | "
                   f"{j['rms_mm']:.1f} | {j['reactive_mm']:.1f} | {j['continue_mm']:.1f} | "
                   f"{j['slope']:.2f} | {j['copy_slope']:.2f} |")
  return "\n".join(lines) + "\n"


def check(args: PlanOracleArgs) -> None:
  """Raises ValueError naming the argument and the fix."""
  from experiments.calib_tables import VARIANTS  # pylint: disable=import-outside-toplevel
  if args.variant not in VARIANTS or VARIANTS[args.variant][1] < 2:
    raise ValueError(f"--variant {args.variant!r}: needs a calibration variant with context "
                     f"(K >= 2); valid: {', '.join(v for v in VARIANTS if VARIANTS[v][1] > 1)}")
  if bad := [c for c in args.copies if c not in COPIES]:
    raise ValueError(f"--copies: unknown {bad}; valid: {', '.join(COPIES)}")
  read_check.check_at_least(args, (("held_out_every", 2), ("steps", 1), ("eval_every", 0)))
  if args.frames_per_batch % VARIANTS[args.variant][1]:
    raise ValueError(f"--frames-per-batch {args.frames_per_batch} is not divisible by the "
                     f"variant's K={VARIANTS[args.variant][1]}")


def run(args: PlanOracleArgs) -> dict:
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  check(args)
  paths = derive(args.data, str(Path(args.out) / "data"), args.held_out_every)
  results = {"args": dataclasses.asdict(args), "copies": {}}
  for copy in args.copies:
    run_dir = str(Path(args.out) / copy / args.variant)
    argv = train_argv(args, paths[f"{copy}/train"], run_dir)
    have = checkpoint.existing_steps(run_dir)
    if args.score_only and not have:
      raise ValueError(f"--score-only: {run_dir} has no checkpoint; train it first (drop "
                       f"--score-only)")
    if not args.score_only and max(have or [0]) < args.steps:
      print(f"plan_oracle: reflective-jax train {shlex.join(argv)}", flush=True)
      loop.train(loop.parse(argv).replace(overwrite=True, progress=False))
    held_out = paths[f"{copy}/held_out"]
    ds = store.Dataset(held_out)
    chunk = json.loads((Path(run_dir) / "config.json").read_text())["model"]["chunk"]
    windows = grid_windows(ds, chunk)
    truth = truths(ds, windows, chunk)
    results["copies"][copy] = {
        s: score(predict_first_commands(run_dir, held_out, windows, s), truth)
        for s in sorted(checkpoint.existing_steps(run_dir))}
    print(f"plan_oracle: {copy}: {results['copies'][copy]}", flush=True)
  (Path(args.out) / "results.json").write_text(json.dumps(results, indent=1))
  (Path(args.out) / "results.md").write_text(markdown(results))
  print(markdown(results), flush=True)
  return results


def main(argv: list[str] | None = None) -> None:
  run(tyro.cli(PlanOracleArgs, args=argv, prog="python -m experiments.plan_oracle",
               description=__doc__))


if __name__ == "__main__":
  main()
