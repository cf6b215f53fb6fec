"""``reflective-jax generate``: expert demonstrations in the MJX tabletop suite.

N episodes per task; episode r of task t runs under perturbation family
``perturbations[r % len(perturbations)]`` at ``level``, sampled from (suite, t, r), so
every run of the same arguments writes the same data. Episodes run in batches (one
jitted, vmapped expert rollout per shard); only successful ones are kept, each cut
``post_success_steps`` after its first success (it must still be a success there).
Shards are written atomically and skipped when present, so an interrupted run
resumes; an existing finalized dataset is refused unless ``--overwrite``.

  reflective-jax generate --out data/tabletop --episodes-per-task 20 \
      --perturbations none robot_calib_dagger camera_dagger
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import tqdm
import tyro

from reflective_jax import array_typing as at
from reflective_jax.cameras import CAMERAS
from reflective_jax.data import store
from reflective_jax.data.episode import Episode
from reflective_jax.envs import expert, perturb, suite as suite_lib, tasks


@dataclasses.dataclass(frozen=True)
class GenerateArgs:
  out: Path = Path("data/tabletop")
  """dataset root directory"""
  episodes_per_task: int = 10
  tasks: tuple[str, ...] = ()
  """task names (default: all 12)"""
  perturbations: tuple[str, ...] = ("none",)
  """perturbation mix, cycled over rollout ids: none or any of envs.perturb.FAMILIES"""
  level: str = "train"
  """train, hard (the top third of train) or heldout ranges"""
  proprio_frame: str = "believed"
  """believed (proprio = achieved pose minus the bias) or achieved (the achieved pose,
  start placed in the achieved frame: no single frame shows the bias); see envs.suite"""
  suite: str = "tabletop"
  """suite name; part of every episode's random key"""
  blind_chunks: int = 0
  """> 0: in each episode the expert plans bias-blind for its first U{0..blind_chunks}
  chunks of 10 steps, then compensates: demonstrations of correcting a calibration bias
  after seeing the consequences of uncorrected commands (the regime a policy meets after
  its first, context-free chunk)"""
  action_noise: float = 0.0
  """> 0: std (m) of a position offset added to the executed commands, drawn once per
  10-step chunk (``expert.rollout``); the episodes store the executed commands as actions
  and the expert's own as targets, so continuing the context's commands cannot predict
  a target while consequence minus command still measures the bias"""
  bias_redraw: float = 0.0
  """> 0: at each 10-step chunk boundary of a calibration episode, the probability that
  its bias is redrawn from the family's band at ``level`` (``perturb.bias_schedule``); the
  expert then compensates one chunk late (``expert.late_estimate``; chunk 0 uncorrected),
  so each change is a window where continuing the last command misses by the change and
  the consequence O' - A of the chunk before gives the correction. Excludes
  ``blind_chunks``"""
  blind_mix: float = 0.0
  """> 0: the probability that a 10-step chunk of an episode executes bias-blind commands
  where the expert moves through free space, while the stored targets stay the
  compensating expert's (``expert.rollout``'s ``blind_executed``): after each such chunk
  continuing the context's commands misses the target by the bias, and the consequence
  O' - A of any chunk gives it. Excludes ``blind_chunks`` and ``bias_redraw``"""
  rollout_offset: int = 0
  """first rollout id (use a different one for evaluation seeds)"""
  image_size: int = 64
  max_steps: int = 160
  post_success_steps: int = 10
  batch_size: int = 16
  """episodes per jitted call, and per shard"""
  overwrite: bool = False


def _plan(args: GenerateArgs) -> list[tuple[int, int, str]]:
  """(task id, rollout id, family) of every attempted episode, in shard order."""
  for fam in args.perturbations:
    perturb.check_name(fam, args.level)
  ids = [tasks.TASK_NAMES.index(tasks.get_task(n).name) for n in args.tasks] or range(len(tasks.TASKS))
  mix = args.perturbations
  return [(t, r, mix[(r - args.rollout_offset) % len(mix)]) for t in ids
          for r in range(args.rollout_offset, args.rollout_offset + args.episodes_per_task)]


def _perturbation(args, task_id, rollout_id, family):
  if family == "none":
    return perturb.nominal()
  return perturb.for_episode(args.suite, task_id, rollout_id, family, args.level)


def blind_steps(args: GenerateArgs, task_id: int, rollout_id: int) -> int:
  """Steps episode (task, rollout) plans bias-blind: ``expert.CHUNK_STEPS`` x
  U{0..blind_chunks}, from its key."""
  if args.blind_chunks <= 0:
    return 0
  key = jax.random.fold_in(perturb.episode_key(args.suite, task_id, rollout_id), 7)
  return expert.CHUNK_STEPS * int(jax.random.randint(key, (), 0, args.blind_chunks + 1))


def schedule_key(args: GenerateArgs, task_id: int, rollout_id: int) -> at.Key[at.Array, ""]:
  """The key of episode (task, rollout)'s bias schedule (``--bias-redraw``)."""
  return jax.random.fold_in(perturb.episode_key(args.suite, task_id, rollout_id), 11)


def blind_mix_key(args: GenerateArgs, task_id: int, rollout_id: int) -> at.Key[at.Array, ""]:
  """The key of episode (task, rollout)'s bias-blind chunks (``--blind-mix``)."""
  return jax.random.fold_in(perturb.episode_key(args.suite, task_id, rollout_id), 13)


def _episodes(args, plan, obs, actions, targets, success, schedules, executed_blind) -> list[Episode]:
  out = []
  obs = jax.tree.map(np.asarray, obs)
  actions, targets, success = np.asarray(actions), np.asarray(targets), np.asarray(success)
  executed_blind = np.asarray(executed_blind)
  for b, (t, r, fam) in enumerate(plan):
    if not success[b].any():
      continue
    n = min(int(success[b].argmax()) + 1 + args.post_success_steps, args.max_steps)
    if not success[b, n - 1]:
      continue
    p = _perturbation(args, t, r, fam)
    task = tasks.get_task(t)
    late = {"bias_redraw": args.bias_redraw, "chunk_steps": expert.CHUNK_STEPS, "bias_schedule":
            schedules[b, :-(-n // expert.CHUNK_STEPS)].tolist()} if args.bias_redraw > 0 else {}
    mix = {"blind_mix": args.blind_mix, "executed_blind": np.flatnonzero(executed_blind[b, :n]).tolist()
           } if args.blind_mix > 0 else {}
    out.append(Episode(
        images={c: obs[c][b, :n] for c in CAMERAS},
        proprio=obs["proprio"][b, :n].astype(np.float32), actions=actions[b, :n].astype(np.float32),
        instruction=task.instruction(int(p.paraphrase)), task_id=t, task_name=task.name,
        perturbation=perturb.to_dict(p, fam, args.level) | {"rollout_id": r,
                                                             "proprio_frame": args.proprio_frame,
                                                             "blind_steps": blind_steps(args, t, r),
                                                             "action_noise": args.action_noise} | late | mix,
        success=True, targets=targets[b, :n].astype(np.float32)
        if args.action_noise > 0 or args.blind_mix > 0 else None))
  return out


def generate(args: GenerateArgs) -> Path:
  """Writes the dataset and returns its root."""
  if args.level not in perturb.LEVELS:
    raise ValueError(f"unknown level {args.level!r}; valid: {perturb.LEVELS}")
  if args.action_noise < 0:
    raise ValueError(f"--action-noise must be >= 0 (a std in m), got {args.action_noise}")
  if not 0 <= args.bias_redraw <= 1:
    raise ValueError(f"--bias-redraw must be a probability in [0, 1], got {args.bias_redraw}")
  if args.bias_redraw > 0 and args.blind_chunks > 0:
    raise ValueError("--bias-redraw and --blind-chunks exclude each other: with redraws the "
                     "expert is already uncorrected in chunk 0 and after every change; drop one")
  if not 0 <= args.blind_mix <= 1:
    raise ValueError(f"--blind-mix must be a probability in [0, 1], got {args.blind_mix}")
  if args.blind_mix > 0 and (args.bias_redraw > 0 or args.blind_chunks > 0):
    raise ValueError("--blind-mix excludes --bias-redraw and --blind-chunks: its targets always "
                     "compensate a constant bias; drop one")
  plan = _plan(args)
  writer = store.DatasetWriter(str(args.out), overwrite=args.overwrite)
  shards = [plan[i:i + args.batch_size] for i in range(0, len(plan), args.batch_size)]
  su = suite_lib.make(args.image_size, max_steps=args.max_steps, proprio_frame=args.proprio_frame)
  # Physics first (frames recorded), pixels after: two small programs compile faster
  # than one scan with the renderer inside.
  late, mixed = args.bias_redraw > 0, args.blind_mix > 0
  run = jax.jit(jax.vmap(lambda k, t, p, b, s, m: expert.rollout(
      su, k, t, p, args.max_steps, render=False, blind_steps=b, action_noise=args.action_noise,
      bias_schedule=s if late else None, blind_executed=m if mixed else None)))
  num_chunks = -(-args.max_steps // expert.CHUNK_STEPS)
  schedule = jax.jit(perturb.bias_schedule, static_argnums=(1, 2, 4, 5))
  draw = jax.jit(jax.vmap(lambda frames, p, k: jax.lax.map(lambda f: su.render(f, p, k), frames)))
  kept = attempted = skipped = 0
  t0 = time.time()
  for i, shard in enumerate(tqdm.tqdm(shards, desc="generate", unit="shard")):
    if writer.has_shard(i):
      skipped += 1
      continue
    padded = shard + [shard[-1]] * (args.batch_size - len(shard))  # one compiled shape
    keys = jnp.stack([jax.random.fold_in(perturb.episode_key(args.suite, t, r), 0)
                      for t, r, _ in padded])
    specs = tasks.stack_specs([tasks.get_task(t) for t, _, _ in padded])
    perts_list = [_perturbation(args, *x) for x in padded]
    perts = jax.tree.map(lambda *a: jnp.stack(a), *perts_list)
    blind = jnp.asarray([blind_steps(args, t, r) for t, r, _ in padded], jnp.int32)
    schedules = (jnp.stack([schedule(schedule_key(args, t, r), fam, args.level, p.bias_pos, num_chunks,
                                     args.bias_redraw) for (t, r, fam), p in zip(padded, perts_list)])
                 if late else jnp.zeros((len(padded), num_chunks, 3), jnp.float32))   # unused
    mix = (jnp.stack([expert.blind_mix_chunks(blind_mix_key(args, t, r), args.max_steps, args.blind_mix)
                      for t, r, _ in padded])
           if mixed else jnp.zeros((len(padded), num_chunks), bool))                  # unused
    r = run(keys, specs, perts, blind, schedules, mix)
    obs = dict(r.obs)
    obs["third_person"], obs["wrist"] = draw(obs.pop("frame"), perts, r.state.noise_key)
    episodes = _episodes(args, shard, obs, r.actions, r.targets, r.success, np.asarray(schedules),
                         r.executed_blind)
    attempted += len(shard)
    kept += len(episodes)
    if not episodes:
      raise RuntimeError(f"shard {i}: the expert failed all {len(shard)} episodes {shard}")
    writer.write_shard(i, episodes)
  print(f"generate: kept {kept} of {attempted} episodes run now, dropped {attempted - kept} "
        f"failed ones; {skipped} shards already present; {time.time() - t0:.1f} s")
  dataset = writer.finalize({"generator": "reflective_jax.generate", "num_shards": len(shards),
                             "args": {k: (str(v) if isinstance(v, Path) else v)
                                      for k, v in dataclasses.asdict(args).items()},
                             "attempted_episodes": len(plan), "action": "absolute EE: pos(3, m), "
                             "axis-angle(3, rad), gripper(1, 0 closed..1 open)"})
  print(f"generate: {len(dataset)} episodes of {len(plan)} attempted in {args.out} "
        f"(dropped {len(plan) - len(dataset)} in all)")
  return Path(args.out)


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(GenerateArgs, args=argv, description=__doc__)
  generate(args)
