"""MJX suite episodes through a running ``reflective-jax serve``: the environment runs
here, the policy behind the server, one session per episode (openpi-client's
``WebsocketClientPolicy`` if installed, else the project's client). ``--check`` also runs
the same episodes in-process from the same run directory (``rollout.rollout``, what
``reflective-jax eval`` runs) and compares actions and outcomes.

  reflective-jax serve --run-dir runs/demo/train --port 8000 &
  python examples/suite_client.py --uri ws://localhost:8000 --suite nominal --tasks put_red_cube_in_bowl --episodes-per-task 2 --check runs/demo/train
"""

import argparse

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

from reflective_jax.envs import suite as suite_lib
from reflective_jax.eval import rollout, suites
from reflective_jax.serve import server, suite_client


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--uri", default="ws://localhost:8000")
  p.add_argument("--suite", default="nominal")
  p.add_argument("--categories", nargs="*", default=None)
  p.add_argument("--tasks", nargs="*", default=None, help="task names (default: all)")
  p.add_argument("--episodes-per-task", type=int, default=1)
  p.add_argument("--horizon", type=int, default=None)
  p.add_argument("--check", default="", help="run dir of the served checkpoint: compare in-process")
  args = p.parse_args()

  ev = suites.get_suite(args.suite, args.categories, horizon=args.horizon)
  batch = suites.instances(ev, suites.resolve_tasks(args.tasks), args.episodes_per_task)
  from reflective_jax.serve import client  # noqa: E402
  with client.Client(args.uri) as c:
    size = c.metadata["image_size"][0]
  su = suite_lib.make(size)
  served = suite_client.run(args.uri, su, ev, batch)
  for inst, ok, steps in zip(batch, served.success, served.steps):
    print(f"{inst.category:>20} {inst.instruction!r:45} {'success' if ok else 'fail':8} {steps} steps")
  print(f"served: {served.success.mean():.0%} success over {len(batch)} episodes; round trip "
        f"p50 {np.percentile(served.latency_ms, 50):.1f} ms, p99 {np.percentile(served.latency_ms, 99):.1f} ms")
  if args.check:
    policy = server.load_policy(args.check)
    local = jax.device_get(rollout.rollout(su, policy, suites.make_episodes(ev, batch, policy), ev.horizon))
    same = (np.array_equal(local.success, served.success) and np.array_equal(local.steps, served.steps))
    diff = float(np.abs(local.actions[:, 0] - served.actions[:, 0]).max())
    print(f"in-process: {np.mean(local.success):.0%} success; outcomes {'equal' if same else 'DIFFER'}; "
          f"first-chunk actions differ by at most {diff:.2g}")


if __name__ == "__main__":
  main()
