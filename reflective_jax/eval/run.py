"""``reflective-jax eval``: evaluate a checkpoint (or the scripted expert) on a suite.

  reflective-jax eval --run-dir runs/reflective_k8 --suite plus-hard --episodes-per-task 50
  reflective-jax eval --policy expert --suite nominal --episodes-per-task 5 --out runs/expert
  reflective-jax eval --policy blind_expert --suite calib --episodes-per-task 34 --out runs/blind

Episodes of all categories run in fixed-size batches (one compiled rollout; the last
batch is padded), then the report (``results.json``, ``results.md``, GIFs) goes to
``--out`` (default ``RUN_DIR/eval/SUITE``). Policy latency is measured after the
rollouts by timing the same policy step jitted alone (``rollout.measure_latency``).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import sys
import time

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np
import tqdm

from reflective_jax.envs import suite as suite_lib
from reflective_jax.envs import tasks as tasks_lib
from reflective_jax.eval import policies, report, rollout, suites


@dataclasses.dataclass(frozen=True)
class EvalArgs:
  run_dir: str = ""
  """training run directory (RUN/checkpoints); not needed for --policy expert"""
  suite: str = "nominal"
  """nominal, plus, plus-hard or calib (eval.suites)"""
  episodes_per_task: int = 10
  categories: tuple[str, ...] = ()
  """restrict to these categories of the suite (default: all)"""
  tasks: tuple[str, ...] = ()
  """task names (default: the suite's task set; all 12 but for calib)"""
  level: str | None = None
  """override every category's perturbation level (train, hard or heldout)"""
  horizon: int | None = None
  """environment steps per episode (default: the suite's)"""
  first_rollout: int = 0
  """first rollout id; instances are a function of (task, rollout id)"""
  policy: str = "vla"
  """vla (the checkpoint), expert (the privileged scripted expert, which compensates the
  calibration bias: the ceiling), blind_expert (the same expert planning in the
  commanded frame, never compensating: the floor) or late_expert (bias-blind for the
  first chunk, compensating from the second: what reading the context can reach)"""
  step: int | None = None
  """checkpoint step (default: the latest)"""
  eviction: str = "fast"
  """KV-cache eviction: fast or exact"""
  num_denoise_steps: int | None = None
  """Euler steps (default: the model config's)"""
  blind_context: bool = False
  """empty the context window before every chunk: each decision sees only the current
  frame (tests whether a K>1 model reads its context); default --out RUN/eval/SUITE-blind"""
  image_size: int = 64
  """the suite's render size; must equal the checkpoint's"""
  batch_size: int = 128
  """episodes per compiled rollout call"""
  policy_batch: int = 0
  """episodes per policy call inside the rollout, run in sequence (0 = the whole batch):
  same results, less memory for a large model at a large --batch-size"""
  gifs_per_category: int = 2
  latency_repeats: int = 5
  """timed repeats of one policy step after the rollouts (0: no latency measurement)"""
  out: str = ""
  label: str = ""
  """row label in tables (default: from the checkpoint's config)"""
  progress: bool = True


def load_policy(args: EvalArgs, su: suite_lib.Suite):
  """(policy, description dict) for ``args.policy``."""
  if args.policy not in POLICIES:
    raise ValueError(f"unknown --policy {args.policy!r}; valid: {POLICIES}")
  if args.policy != "vla" and args.blind_context:
    raise ValueError("--blind-context empties a VLA's context window; the expert has none "
                     "(drop the flag or pass --policy vla)")
  if args.policy in EXPERTS:
    return (policies.ExpertPolicy.create(su, chunk=10, **EXPERTS[args.policy]),
            {"kind": args.policy, "chunk": 10, "context_frames": 1})
  if not args.run_dir:
    raise ValueError("--run-dir is required for --policy vla (or pass --policy expert)")
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import config as config_lib  # pylint: disable=import-outside-toplevel
  run_cfg = os.path.join(args.run_dir, "config.json")
  if os.path.exists(run_cfg):               # refuse a mismatch before restoring parameters
    with open(run_cfg) as f:
      policies.check_compatible(config_lib.from_dict(config_lib.TrainConfig, json.load(f)).model,
                                su.config.image_size)
  tcfg, params, norm = checkpoint.load_for_inference(args.run_dir, args.step)
  cfg = tcfg.model
  policies.check_compatible(cfg, su.config.image_size)
  pol = policies.VLAPolicy.from_train_config(tcfg, params, norm, eviction=args.eviction,
                                             num_steps=args.num_denoise_steps,
                                             blind_context=args.blind_context)
  desc = {"kind": "vla", "experiment": tcfg.name, "model": cfg.name, "context": cfg.context,
          "context_frames": cfg.context_frames, "chunk": cfg.chunk, "eviction": args.eviction,
          "num_denoise_steps": args.num_denoise_steps or cfg.num_denoise_steps,
          "checkpoint_step": checkpoint.loaded_step(args.run_dir, args.step),
          "blind_context": args.blind_context}
  return pol, desc


EXPERTS = {"expert": {"compensate": True}, "blind_expert": {"compensate": False},
           "late_expert": {"compensate": True, "blind_steps": 10}}   # ExpertPolicy.create's arguments
POLICIES = ("vla", *EXPERTS)


def _label(desc: dict) -> str:
  if desc["kind"] == "expert":
    return "Scripted expert (privileged, compensates the bias)"
  if desc["kind"] == "blind_expert":
    return "Bias-blind expert (privileged, never compensates)"
  if desc["kind"] == "late_expert":
    return "One-chunk-late expert (privileged, compensates from the second chunk)"
  blind = ", context emptied every chunk" if desc.get("blind_context") else ""
  return f"{desc['experiment']} ({desc['context']}, K={desc['context_frames']}{blind})"


def _record(batch: list, wanted: set, r: int) -> np.ndarray:
  idx = [i for i, inst in enumerate(batch) if (inst.category, inst.task_id, inst.rollout_id) in wanted]
  return np.array((idx + [0] * r)[:r], np.int32)


def evaluate(args: EvalArgs, su: suite_lib.Suite | None = None) -> dict:
  """Runs the evaluation and writes the report; returns the results dict. Pass the same
  ``su`` to several calls to reuse the compiled rollout."""
  t_start = time.time()
  ev = suites.get_suite(args.suite, args.categories or None, args.level, args.horizon)
  task_ids = suites.resolve_tasks(args.tasks, ev)
  su = su or suites.environment(ev, args.image_size)
  suites.check_environment(ev, su)
  if su.config.image_size != args.image_size:
    raise ValueError(f"the suite renders {su.config.image_size}x{su.config.image_size}, "
                     f"--image-size is {args.image_size}")
  pol, desc = load_policy(args, su)
  insts = suites.instances(ev, task_ids, args.episodes_per_task, args.first_rollout)
  bsz = min(args.batch_size, len(insts))
  batches = [insts[i:i + bsz] for i in range(0, len(insts), bsz)]
  # GIFs: the first episodes of each category (spread over tasks).
  wanted = set()
  for c in ev.categories:
    ce = [i for i in insts if i.category == c.name]
    step = max(1, len(ce) // max(args.gifs_per_category, 1))
    wanted |= {(i.category, i.task_id, i.rollout_id) for i in ce[::step][:args.gifs_per_category]}
  r = min(len(wanted), bsz)
  out_dir = args.out or os.path.join(args.run_dir or f"runs/{args.policy}", "eval",
                                     ev.name + ("-blind" if args.blind_context else ""))
  print(f"eval: {desc['kind']} on {ev.name} ({', '.join(ev.category_names)}): {len(insts)} "
        f"episodes in {len(batches)} batch(es) of {bsz}, horizon {ev.horizon} -> {out_dir}")

  episodes, gifs, walls, drawn = [], [], [], set()
  bar = tqdm.tqdm(batches, desc=f"eval {ev.name}", unit="batch", disable=not args.progress)
  for batch in bar:
    padded = batch + [batch[-1]] * (bsz - len(batch))
    eps = suites.make_episodes(ev, padded, pol)
    record = _record(batch, wanted, r)
    t0 = time.time()
    res = jax.device_get(rollout.rollout(su, pol, eps, ev.horizon, record=record,
                                         policy_batch=args.policy_batch or None))
    walls.append(time.time() - t0)
    cut = np.asarray(eps.prepared.get("truncated", np.zeros(bsz, bool)))
    bias = np.asarray(eps.perturbation.bias_pos)
    for j, inst in enumerate(batch):
      episodes.append({"category": inst.category, "task": tasks_lib.TASKS[inst.task_id].name,
                       "task_id": inst.task_id, "rollout": inst.rollout_id,
                       "instruction": inst.instruction, "success": bool(res.success[j]),
                       "steps": int(res.steps[j]), "instruction_truncated": bool(cut[j]),
                       "physics_diverged": bool(res.diverged[j]),
                       "bias_pos_mm": np.round(1e3 * bias[j], 2).tolist()})
    for k, j in enumerate(record.tolist()):
      key = (batch[j].category, batch[j].task_id, batch[j].rollout_id)
      if key in wanted and key not in drawn:
        drawn.add(key)
        gifs.append((batch[j], res.frames["third_person"][k], res.frames["wrist"][k],
                     bool(res.success[j]), int(res.steps[j])))
    done = sum(e["success"] for e in episodes)
    bar.set_postfix(success=f"{done}/{len(episodes)}")
  bar.close()

  latency = (rollout.measure_latency(su, pol, eps, desc["context_frames"], args.latency_repeats,
                                     policy_batch=args.policy_batch or None)
             if args.latency_repeats > 0 else None)
  results = {
      "format": 1, "label": args.label or _label(desc), "suite": ev.name, "title": ev.title,
      "horizon": ev.horizon, "episodes_per_task": args.episodes_per_task,
      "first_rollout": args.first_rollout, "tasks": [tasks_lib.TASKS[t].name for t in task_ids],
      "run_dir": args.run_dir, "policy": desc, **report.summarize(ev, episodes),
      "latency": latency,
      "timing": {"batch_size": bsz, "batch_wall_s": walls, "total_s": time.time() - t_start,
                 "episodes_per_s_steady": (bsz / float(np.median(walls[1:])) if len(walls) > 1
                                           else None),
                 "note": "the first batch's wall time includes compilation"},
      "device": {"platform": jax.devices()[0].platform, "kind": jax.devices()[0].device_kind,
                 "count": jax.device_count()},
      "versions": {"python": platform.python_version(), "jax": jax.__version__},
      "date": datetime.date.today().isoformat(),
      "episodes": episodes,
  }
  js, md = report.write(results, out_dir)
  for inst, third, wrist, ok, steps in gifs:
    c = pol.chunk
    n = min(third.shape[0], -(-steps // c) + 1)
    status = [f"t={min(i * c, steps)}  {inst.category}  "
              + (("success" if ok else "fail") if i == n - 1 else "") for i in range(n)]
    frames = report.gif_frames(third[:n], wrist[:n], inst.instruction, status)
    name = f"{inst.category}_{tasks_lib.TASKS[inst.task_id].name}_r{inst.rollout_id}.gif"
    report.write_gif(os.path.join(out_dir, "gifs", name), frames)
  print(report.markdown(results))
  print(f"eval: wrote {js}, {md} and {len(gifs)} GIFs in {time.time() - t_start:.1f} s")
  return results


def main(argv: list[str] | None = None) -> None:
  import tyro  # pylint: disable=import-outside-toplevel
  args = tyro.cli(EvalArgs, args=sys.argv[1:] if argv is None else argv, prog="reflective-jax eval",
                  description=__doc__)
  evaluate(args)
