"""Can the policy learn to read its context at all? A synthetic dataset where the read
is the only way to predict the command, trained and scored with the project's own model,
pipeline and trainer.

Every episode has a hidden offset ``b`` (the calibration bias: uniform over +-``bias_m``
per position axis, drawn once per episode) and a goal position that jumps to a fresh
uniform point every ``goal_hold`` steps or fewer (1: at every step). At step t:

  proprio[t] = [x_t (3), g_t (3), 0]        x_t: the achieved position; g_t: the goal
  actions[t] = [g_t + b (3), 0, 0, 0, 0]    the command that reaches the goal under b
  x_{t+1}    = actions[t, :3] - b = g_t     the environment removes b (instant tracking)

Images are black. So one frame (x_t, g_t) never shows b; the consequence of every past
chunk does: its last command minus the achieved position after it is exactly b. Because
the goal jumps at every step (by default), continuing the context's last command is no
better than guessing (its error is that of two independent goals).
A policy that reads A - O' predicts the command exactly; the best reactive policy
predicts g_t and misses by b.

Two options bring the process nearer the calibration suite's redraw data, where the
bias changes mid-episode, the expert compensates late, and the plan comes from images:

  bias_redraw q   at each step t >= 1 the offset b_t is redrawn with probability q, and
                  the command compensates the offset one step late:
                  actions[t, :3] = g_t + b_{t-1}, x_{t+1} = actions[t, :3] - b_t. The
                  last consequence before step t still shows b_{t-1} exactly, so the read
                  g_t + (A - O') stays exact, while continuing the last command misses by
                  b_{t-1} - b_{t-2} in the windows right after a redraw.
  goal_noise_m s  the proprio shows the goal plus fresh N(0, s^2) noise per axis at every
                  step (the plan known only roughly); scores use the true goal, from a
                  noise-free copy of the held-out episodes read in lockstep.
  goal_in_image   the proprio's goal dims are zero and the image shows the goal instead
                  (``goal_image``: a red spot at its (x, y) and a green one at its (x, z)),
                  so the plan has to be learned from pixels, as in the suite; scores use
                  the true goal from the held-out episodes' copy, as with goal noise.
  redraw_every C  the offset may change only at steps C, 2C, ... (each with probability
                  bias_redraw) and the commands compensate it C steps late: the commands
                  of block j compensate block j-1's offset, block 0's nothing (the suite's
                  ``generate --bias-redraw`` with its one-chunk-late expert, C = the
                  chunk). With bias_redraw 0 the episode keeps one offset and starts
                  bias-blind for C steps (``generate --blind-chunks 1``). At the first
                  step of block j the last consequence shows block j-1's offset exactly,
                  which every command of the block compensates: on that grid the read
                  g_t + (A - O') is exact for a whole chunk of C commands, and continuing
                  the last command misses after every change (and at block 1). Inside a
                  block after a change the consequence already shows the new offset.
                  Train with ``--data.query-stride C`` for windows on the grid alone.

Scored on held-out episodes (the first command of the query frame's chunk, sampled from
zero noise), in mm:

  rms          rms(command - target)
  reactive     rms(g_t - target) = rms(b): the best any policy without context can do
               (with exact goals)
  continue     rms(last context command - target): repeating the context's last command
  slope        least-squares slope of (command - g_t) on (target - g_t) = b, pooled over
               axes: 1 for a reader, 0 for a reactive policy
  at jumps     on the windows whose target differs from the last context command (a goal
               jump or a change of the compensated offset; every window with a context
               frame when goals never hold), the slopes of a joint fit on b and on the
               jump (last context command - target): a reader gives 1, 0; continuing the
               last command 1, 1; a reactive policy 0, 0

  python -m experiments.read_check --out runs/read-check [--steps 1200] [--variants ...]
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shlex
from pathlib import Path

import numpy as np
import tyro

from reflective_jax.data.episode import Episode

CAMERA = "third_person"
POSITION = slice(0, 3)
GOAL = slice(3, 6)
# The CPU-scale model of the calibration runs (experiments/RESULTS.md, Commands).
CPU_MODEL_FLAGS = ("--model.patch-size 8 --model.width 128 --model.depth 2 --model.mlp-dim 256 "
                   "--model.num-heads 2 --model.head-dim 64 --model.vit-width 64 --model.vit-depth 1 "
                   "--model.vit-heads 1 --model.vit-mlp-dim 128 --model.expert-width 64 "
                   "--model.expert-mlp-dim 128")


@dataclasses.dataclass(frozen=True)
class ReadCheckArgs:
  out: str = "runs/read-check"
  """folder for the two datasets, the runs and results.json / results.md"""
  variants: tuple[str, ...] = ("calib_oao_k4", "calib_reactive_k1")
  """experiments to train (calibration-family names; their model is overridden by
  ``--train-flags``)"""
  episodes: int = 256
  """training episodes"""
  held_out_episodes: int = 0
  """held-out episodes, from another seed; 0: a quarter of ``episodes``. Runs with the same
  count and seed score on the same held-out episodes, whatever their training set"""
  steps_per_episode: int = 80
  bias_m: float = 0.03
  """half-range of the hidden offset per axis, metres (the calibration suite's training band)"""
  goal_m: float = 0.15
  """half-range of the goal per axis, metres"""
  goal_hold: int = 1
  """most steps a goal holds (each hold is uniform over 1..this); 1: a fresh goal every step"""
  bias_redraw: float = 0.0
  """probability that the offset is redrawn at a step, compensated one step late (module
  docstring); 0: one offset per episode"""
  goal_noise_m: float = 0.0
  """std (m) of the noise on the goal the proprio shows, fresh at every step; 0: exact"""
  goal_in_image: bool = False
  """the goal drawn in the image instead of given in the proprio (module docstring)"""
  redraw_every: int = 1
  """steps between the offset's possible changes, compensated this many steps late (module
  docstring); 1: at every step, one step late"""
  image_size: int = 16
  frames_per_batch: int = 128
  """supervised frames per step: batch size = this / K"""
  steps: int = 1200
  eval_every: int = 0
  """also keep and score a checkpoint every this many steps (the learning curve); 0: the last only"""
  seed: int = 0
  eval_examples: int = 512
  train_flags: str = CPU_MODEL_FLAGS + " --data.num-workers 0 --log-every 50"
  """extra ``reflective-jax train`` flags"""


def synthetic_episode(rng: np.random.Generator, steps: int, goal_hold: int, bias_m: float,
                      goal_m: float, image_size: int, bias_redraw: float = 0.0,
                      goal_noise_m: float = 0.0, redraw_every: int = 1,
                      goal_in_image: bool = False) -> tuple[Episode, np.ndarray]:
  """One episode of the module docstring's process, and its true goals float[T, 3] (the
  proprio's goal dims are these plus the noise; with ``goal_in_image`` they are zero and
  the image is ``goal_image`` of them). ``perturbation['bias']`` is the offset
  at step 0; with redraws, ``perturbation['redraws']`` counts its changes; with
  ``redraw_every`` > 1, ``perturbation['blind_steps']`` is that block length."""
  bias = rng.uniform(-bias_m, bias_m, 3).astype(np.float32)
  goals = np.empty((steps, 3), np.float32)
  t = 0
  while t < steps:
    n = int(rng.integers(1, goal_hold + 1))
    goals[t:t + n] = rng.uniform(-goal_m, goal_m, 3)
    t += n
  biases = np.broadcast_to(bias, (steps, 3)).copy()          # b_t, in force at step t
  redraws = 0
  if bias_redraw > 0:
    for t in np.flatnonzero(rng.random(steps) < bias_redraw):
      if t > 0 and t % redraw_every == 0:
        biases[t:] = rng.uniform(-bias_m, bias_m, 3)
        redraws += 1
  if redraw_every == 1:
    compensated = np.concatenate([biases[:1], biases[:-1]])  # b_{t-1}: one step late
  else:                                                      # one block late, block 0 blind
    compensated = np.concatenate([np.zeros((redraw_every, 3), np.float32), biases[:-redraw_every]])[:steps]
  actions = np.zeros((steps, 7), np.float32)
  actions[:, POSITION] = goals + compensated
  start = rng.uniform(-goal_m, goal_m, (1, 3)).astype(np.float32)
  # x_{t+1} = actions[t] - b_t, written so that a constant offset leaves x_{t+1} = g_t exactly
  achieved = np.concatenate([start, goals[:-1] + (compensated[:-1] - biases[:-1])])
  proprio = np.zeros((steps, 7), np.float32)
  proprio[:, POSITION], proprio[:, GOAL] = achieved, goals
  if goal_noise_m > 0:
    proprio[:, GOAL] += rng.normal(0.0, goal_noise_m, (steps, 3)).astype(np.float32)
  if goal_in_image:
    images = goal_image(proprio[:, GOAL], goal_m, image_size)
    proprio[:, GOAL] = 0.0
  else:
    images = np.zeros((steps, image_size, image_size, 3), np.uint8)
  perturbation = ({"bias": bias.tolist()} | ({"redraws": redraws} if bias_redraw > 0 else {})
                  | ({"blind_steps": redraw_every} if redraw_every > 1 else {}))
  return Episode(images={CAMERA: images}, proprio=proprio, actions=actions,
                 instruction="reach the goal", task_name="read_check",
                 perturbation=perturbation), goals


def goal_image(goals: np.ndarray, goal_m: float, image_size: int,
               spot_px: float = 1.0) -> np.ndarray:
  """uint8[T, S, S, 3] from goals float[T, 3] in +-``goal_m``: a Gaussian spot of std
  ``spot_px`` pixels, peak 255, in red at column x, row y and in green at column x, row z
  (each axis's range spanning pixel centres 0..S-1, so the spot's intensities place it
  below a pixel); blue is zero. Raises ValueError for a range, size or spot that draws
  nothing."""
  if goal_m <= 0 or spot_px <= 0 or image_size < 2:
    raise ValueError(f"goal_image needs goal_m > 0, spot_px > 0 and image_size >= 2, got "
                     f"goal_m={goal_m}, spot_px={spot_px}, image_size={image_size}; pass the "
                     f"goals' half-range in metres and a spot std in pixels")
  px = (np.clip(goals, -goal_m, goal_m) / goal_m + 1.0) / 2.0 * (image_size - 1)   # [T, 3]
  grid = np.arange(image_size, dtype=np.float32)
  bump = lambda c: np.exp(-0.5 * np.square((grid - c[:, None]) / spot_px))       # [T, S]
  x, y, z = bump(px[:, 0]), bump(px[:, 1]), bump(px[:, 2])
  image = np.zeros((len(goals), image_size, image_size, 3), np.float32)
  image[..., 0] = y[:, :, None] * x[:, None, :]
  image[..., 1] = z[:, :, None] * x[:, None, :]
  return np.round(image * 255).astype(np.uint8)


def write_dataset(root: str, episodes: int, seed: int, args: ReadCheckArgs,
                  clean_root: str | None = None) -> str:
  """Writes (or reuses, when finished) the dataset of ``episodes`` synthetic episodes and,
  with ``clean_root``, the same episodes with the true goals in the proprio there."""
  from reflective_jax.data import store  # pylint: disable=import-outside-toplevel
  roots = [root] + ([clean_root] if clean_root else [])
  if all((Path(r) / store.INDEX_FILE).is_file() for r in roots):
    return root
  rng = np.random.default_rng(seed)
  writers = [store.DatasetWriter(r) for r in roots]
  per_shard = 64
  for i, start in enumerate(range(0, episodes, per_shard)):
    drawn = [synthetic_episode(rng, args.steps_per_episode, args.goal_hold, args.bias_m,
                               args.goal_m, args.image_size, args.bias_redraw, args.goal_noise_m,
                               args.redraw_every, args.goal_in_image)
             for _ in range(min(per_shard, episodes - start))]
    writers[0].write_shard(i, [ep for ep, _ in drawn])
    if clean_root:
      writers[1].write_shard(i, [_with_goals(ep, goals) for ep, goals in drawn])
  for w in writers:
    w.finalize({"generator": "experiments.read_check", "seed": seed})
  return root


def _with_goals(ep: Episode, goals: np.ndarray) -> Episode:
  proprio = ep.proprio.copy()
  proprio[:, GOAL] = goals
  return dataclasses.replace(ep, proprio=proprio)


def fit_scores(command, target, goal, last=None) -> dict[str, float]:
  """rms and the least-squares slopes of (command - goal) on b = target - goal and, with
  ``last``, jointly on the jump last - target (pooled over axes)."""
  offset, bias = (command - goal).ravel(), (target - goal).ravel()
  x = bias[:, None] if last is None else np.stack([bias, (last - target).ravel()], 1)
  coef = np.linalg.lstsq(x, offset, rcond=None)[0] if len(offset) else np.full(x.shape[1], np.nan)
  out = {"rms_mm": rms_mm(command - target), "reactive_mm": rms_mm(target - goal),
         "slope": float(coef[0]), "examples": len(target)}
  if last is not None:
    out["copy_slope"] = float(coef[1])
  return out


def rms_mm(x: np.ndarray) -> float:
  return float(np.sqrt(np.mean(np.square(x))) * 1000) if x.size else float("nan")


def score(command: np.ndarray, target: np.ndarray, goal: np.ndarray,
          last_context_command: np.ndarray | None) -> dict:
  """The module docstring's scores; every argument float[N, 3] in metres (the last
  context command None for K=1, NaN where that frame is padding). With context,
  ``at_jumps`` scores the windows whose target differs from the last context command (the
  goal jumped or the compensated offset changed; all of them when goals never hold):
  there continuing it is wrong and only the read gives the offset, and the fit on b and
  on the jump tells a reader (slopes 1, 0) from a policy that continues the command
  (1, 1) and a reactive one (0, 0)."""
  out = fit_scores(command, target, goal)
  if last_context_command is not None:
    valid = np.all(np.isfinite(last_context_command), axis=1)
    out["continue_mm"] = rms_mm(last_context_command[valid] - target[valid])
    jump = valid & np.any(np.abs(last_context_command - target) > 1e-5, axis=1)
    out["at_jumps"] = fit_scores(command[jump], target[jump], goal[jump], last_context_command[jump])
  return out


def first_command_sampler(cfg, params, norm, normalization: str):
  """batch -> float[B, 3]: the position of the first command of the query frame's chunk,
  sampled from zero noise (10 Euler steps, full recomputation) and unnormalised."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from reflective_jax.data import stats as stats_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.model import policy  # pylint: disable=import-outside-toplevel
  sample = jax.jit(functools.partial(policy.sample_actions_uncached, cfg, num_steps=10))

  def first_command(batch) -> np.ndarray:
    noise = jnp.zeros((batch.batch_size, cfg.chunk, cfg.action_dim), jnp.float32)
    chunk = np.asarray(sample(params, batch, noise))[:, 0, :norm.actions.dim]
    return stats_lib.unnormalize(chunk, norm.actions, normalization)[:, POSITION]

  return first_command


def evaluate(run_dir: str, data: str, examples: int, step: int | None = None,
             seed: int = 1, clean_data: str | None = None) -> dict:
  """Scores checkpoint ``step`` (default: the latest) of ``run_dir`` on ``examples``
  windows of the dataset ``data``; with ``clean_data`` (the same episodes with the true
  goals, ``write_dataset``'s ``clean_root``) the goal is read from its windows, drawn in
  lockstep. Raises if the two streams' windows differ."""
  from reflective_jax.data import pipeline  # pylint: disable=import-outside-toplevel
  from reflective_jax.data import stats as stats_lib  # pylint: disable=import-outside-toplevel
  from reflective_jax.model.batch import Batch  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  tcfg, params, norm = checkpoint.load_for_inference(run_dir, step)
  cfg, mode = tcfg.model, tcfg.data.normalization
  dcfg = tcfg.data.replace(path=data, seed=seed, num_workers=0, context_dropout=0.0)
  ds = pipeline.make_dataset(dcfg, cfg, shard_index=0, shard_count=1, norm_stats=norm)
  clean = ds if clean_data is None else pipeline.make_dataset(
      dcfg.replace(path=clean_data), cfg, shard_index=0, shard_count=1, norm_stats=norm)
  first_command = first_command_sampler(cfg, params, norm, mode)
  act = lambda x: stats_lib.unnormalize(x[..., :norm.actions.dim], norm.actions, mode)
  parts: dict[str, list[np.ndarray]] = {"command": [], "target": [], "goal": [], "last": []}
  for s in range(-(-examples // dcfg.batch_size)):
    batch = Batch(**ds[s])
    parts["command"].append(first_command(batch))
    parts["target"].append(act(batch.targets[:, -1])[:, 0, POSITION])
    truth = batch if clean is ds else Batch(**clean[s])
    if truth is not batch and not np.array_equal(truth.targets, batch.targets):
      raise ValueError(f"{clean_data}: its windows differ from those of {data}; write both "
                       f"with write_dataset(..., clean_root=) from one seed")
    prop = stats_lib.unnormalize(truth.proprio[:, -1, :norm.proprio.dim], norm.proprio, mode)
    parts["goal"].append(prop[:, GOAL])
    if cfg.context_frames > 1:
      last = act(batch.actions[:, -2])[:, -1, POSITION]
      parts["last"].append(np.where(batch.frame_valid[:, -2, None], last, np.nan))
  cat = {k: np.concatenate(v)[:examples] for k, v in parts.items() if v}
  return score(cat["command"], cat["target"], cat["goal"], cat.get("last"))


def train_argv(args: ReadCheckArgs, name: str, data: str) -> list[str]:
  from experiments.calib_tables import VARIANTS  # pylint: disable=import-outside-toplevel
  k = VARIANTS[name][1]
  every = args.eval_every or args.steps
  return [name, "--data.path", data, "--run-dir", str(Path(args.out) / name),
          "--data.batch-size", str(args.frames_per_batch // k), "--model.image-size",
          str(args.image_size), "--model.cameras", CAMERA, "--seed", str(args.seed),
          "--steps", str(args.steps), "--ckpt-every", str(every),
          "--keep", str(-(-args.steps // every)), *shlex.split(args.train_flags)]


def markdown(results: dict) -> str:
  lines = ["| variant | rms (mm) | reactive bound (mm) | continue (mm) | slope on b | "
           "at jumps: windows | rms (mm) | slope on b | slope on the jump |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for name, r in results["variants"].items():
    j = r.get("at_jumps")
    cont = f"{r['continue_mm']:.1f}" if "continue_mm" in r else "-"
    jumps = (f"{j['examples']} | {j['rms_mm']:.1f} | {j['slope']:.2f} | {j['copy_slope']:.2f}"
             if j else "- | - | - | -")
    lines.append(f"| {name} | {r['rms_mm']:.1f} | {r['reactive_mm']:.1f} | {cont} | "
                 f"{r['slope']:.2f} | {jumps} |")
  for name, curve in results.get("curves", {}).items():
    lines += ["", f"{name}, by training step:", "", "| step | rms (mm) | at jumps: "
              "rms (mm) | slope on b | slope on the jump |", "|---:|---:|---:|---:|---:|"]
    lines += [f"| {s} | {r['rms_mm']:.1f} | {r['at_jumps']['rms_mm']:.1f} | "
              f"{r['at_jumps']['slope']:.2f} | {r['at_jumps']['copy_slope']:.2f} |"
              for s, r in curve.items() if "at_jumps" in r]
  return "\n".join(lines) + "\n"


def check_at_least(args, bounds: tuple[tuple[str, int], ...]) -> None:
  """Raises ValueError naming the first ``(field, low)`` of ``bounds`` where ``args.field``
  is below ``low``, as its command-line flag."""
  for field, low in bounds:
    if getattr(args, field) < low:
      raise ValueError(f"--{field.replace('_', '-')} must be >= {low}, got {getattr(args, field)}")


def check(args: ReadCheckArgs) -> None:
  """Raises ValueError naming the argument and the fix."""
  from experiments.calib_tables import VARIANTS  # pylint: disable=import-outside-toplevel
  unknown = [v for v in args.variants if v not in VARIANTS]
  if unknown:
    raise ValueError(f"--variants: unknown {unknown}; valid: {', '.join(VARIANTS)}")
  for name in args.variants:
    k = VARIANTS[name][1]
    if args.frames_per_batch % k:
      raise ValueError(f"--frames-per-batch {args.frames_per_batch} is not divisible by K={k} of "
                       f"{name}; use a multiple of {k}")
  check_at_least(args, (("goal_hold", 1), ("episodes", 4), ("steps", 1), ("eval_every", 0),
                        ("eval_examples", 1), ("redraw_every", 1), ("held_out_episodes", 0)))
  if not 0.0 <= args.bias_redraw <= 1.0:
    raise ValueError(f"--bias-redraw must be a probability in [0, 1], got {args.bias_redraw}")
  if args.goal_noise_m < 0:
    raise ValueError(f"--goal-noise-m must be >= 0 (a std in metres), got {args.goal_noise_m}")
  if args.redraw_every >= args.steps_per_episode:
    raise ValueError(f"--redraw-every {args.redraw_every} leaves no step after the first block of "
                     f"a {args.steps_per_episode}-step episode; use fewer than --steps-per-episode")


def run(args: ReadCheckArgs) -> dict:
  from reflective_jax.train import checkpoint, loop  # pylint: disable=import-outside-toplevel
  check(args)
  out = Path(args.out)
  train_data = write_dataset(str(out / "data"), args.episodes, args.seed, args)
  clean = str(out / "held_out_clean") if args.goal_noise_m > 0 or args.goal_in_image else None
  held_out = write_dataset(str(out / "held_out"), args.held_out_episodes or args.episodes // 4,
                           args.seed + 1000, args, clean)
  results = {"args": dataclasses.asdict(args), "variants": {}}
  for name in args.variants:
    argv = train_argv(args, name, train_data)
    run_dir = out / name
    done = run_dir.is_dir() and max(checkpoint.existing_steps(str(run_dir)) or [0]) >= args.steps
    if not done:
      print(f"read_check: reflective-jax train {shlex.join(argv)}", flush=True)
      loop.train(loop.parse(argv).replace(overwrite=True, progress=False))
    results["variants"][name] = evaluate(str(run_dir), held_out, args.eval_examples,
                                         clean_data=clean)
    print(f"read_check: {name}: {results['variants'][name]}", flush=True)
    if args.eval_every:
      steps = sorted(checkpoint.existing_steps(str(run_dir)))
      results.setdefault("curves", {})[name] = {
          s: evaluate(str(run_dir), held_out, args.eval_examples, s, clean_data=clean)
          for s in steps}
  (out / "results.json").write_text(json.dumps(results, indent=1))
  (out / "results.md").write_text(markdown(results))
  print(markdown(results), flush=True)
  return results


def main(argv: list[str] | None = None) -> None:
  run(tyro.cli(ReadCheckArgs, args=argv, prog="python -m experiments.read_check",
               description=__doc__))


if __name__ == "__main__":
  main()
