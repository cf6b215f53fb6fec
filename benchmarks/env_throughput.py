"""MJX tabletop suite throughput: physics steps/s and two-camera rendered frames/s.

  python benchmarks/env_throughput.py --batches 1 64 1024 4096 --out benchmarks/RESULTS.md

Physics: a jitted ``vmap(step_chunk)`` of C = 10 control steps; each control step is
``substeps`` (5) MJX physics steps, so physics steps/s = B * C * substeps / time.
Rendering: a jitted ``vmap(observe)`` (third-person + wrist, ``--image-size``),
evaluated in sub-batches of ``--render-batch`` with ``lax.map`` to bound memory;
frames/s counts two-camera frames (one per environment). Compile time is excluded
(one warm-up call), then the best of ``--repeats`` timed calls is reported.
Goal (docs/DESIGN.md §7, H100, B = 4096): >= 500k physics steps/s, >= 100k frames/s at 64x64.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (benchmarks/common.py)
import reflective_jax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import tyro  # noqa: E402

from reflective_jax.envs import perturb, suite as suite_lib, tasks  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
  batches: tuple[int, ...] = ()
  """batch sizes (default: 1 64 on CPU, 1 64 1024 4096 on accelerators)"""
  image_size: int = 64
  chunk: int = 10
  repeats: int = 3
  render_batch: int = 1024
  out: Path | None = None
  """RESULTS.md to append/update (a section per device)"""


def _setup(su, b):
  keys = jax.random.split(jax.random.key(0), b)
  specs = tasks.stack_specs([tasks.TASKS[i % len(tasks.TASKS)] for i in range(b)])
  perts = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), perturb.nominal())
  return jax.jit(jax.vmap(su.reset))(keys, specs, perts)


def _time(fn, *xs, repeats):
  jax.block_until_ready(fn(*xs))  # compile + warm
  best = float("inf")
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*xs))
    best = min(best, time.perf_counter() - t)
  return best


def run(args: Args) -> list[dict]:
  dev = jax.devices()[0]
  batches = args.batches or ((1, 64) if dev.platform == "cpu" else (1, 64, 1024, 4096))
  su = suite_lib.make(args.image_size)
  chunk_fn = jax.jit(jax.vmap(su.step_chunk))

  def observe_all(state):
    b = jax.tree.leaves(state)[0].shape[0]
    f = lambda s: {k: v for k, v in su.observe(s).items() if k != "proprio"}
    return jax.lax.map(f, state, batch_size=min(b, args.render_batch))

  render_fn = jax.jit(observe_all)
  rows = []
  for b in batches:
    state = _setup(su, b)
    actions = jnp.broadcast_to(state.command[:, None], (b, args.chunk, 7))
    t_phys = _time(chunk_fn, state, actions, repeats=args.repeats)
    t_rend = _time(render_fn, state, repeats=args.repeats)
    phys = b * args.chunk * su.config.substeps / t_phys
    rows.append({"batch": b, "physics_steps_s": phys, "control_steps_s": phys / su.config.substeps,
                 "frames_s": b / t_rend})
    print(f"B={b:5d}  physics {phys:12,.0f} steps/s  control {phys / su.config.substeps:10,.0f}/s  "
          f"two-camera {args.image_size}x{args.image_size} frames {b / t_rend:10,.0f}/s", flush=True)
  return rows


def _section(args: Args, rows: list[dict]) -> tuple[str, str]:
  dev = jax.devices()[0]
  name = f"{dev.platform}: {dev.device_kind}"
  cmd = "python benchmarks/env_throughput.py " + " ".join(sys.argv[1:])
  lines = [f"### Environment throughput — {name}", "",
           f"- date: {datetime.date.today().isoformat()}; host: {platform.processor() or platform.machine()}"
           f", {len(jax.devices())} device(s); 1-min load average {os.getloadavg()[0]:.1f} at the end",
           f"- jax {jax.__version__}, mujoco {mujoco.__version__}, mujoco-mjx {_mjx_version()}",
           f"- command: `{cmd}`",
           f"- scene: gripper (weld to mocap, 2 slide fingers) + 3 free cubes, 14 contact pairs; "
           f"control step = 5 x 10 ms physics steps; renderer: struct-of-arrays ray caster, "
           f"{args.image_size}x{args.image_size}, two cameras", "",
           "| batch | physics steps/s | control steps/s | two-camera frames/s |",
           "|---:|---:|---:|---:|"]
  lines += [f"| {r['batch']} | {r['physics_steps_s']:,.0f} | {r['control_steps_s']:,.0f} | "
            f"{r['frames_s']:,.0f} |" for r in rows]
  return name, "\n".join(lines) + "\n"


def _mjx_version() -> str:
  try:
    from importlib.metadata import version
    return version("mujoco-mjx")
  except Exception:  # noqa: BLE001
    return "?"


def write_results(path: Path, args: Args, rows: list[dict]) -> None:
  """Replaces this device's section of ``path`` (or appends it)."""
  name, text = _section(args, rows)
  common.update_results("env_throughput " + name, text, str(path))
  print(f"wrote {path}")


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(Args, args=argv, description=__doc__)
  rows = run(args)
  if args.out is not None:
    write_results(args.out, args, rows)


if __name__ == "__main__":
  main()
