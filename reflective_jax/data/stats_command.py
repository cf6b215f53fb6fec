"""``reflective-jax stats ROOT``: recompute a finalized dataset's ``stats.json``.

The command layer over ``data.store`` (the dataset) and ``data.stats`` (the statistics),
which import nothing from each other in this direction.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import tyro

from reflective_jax.data import stats as stats_lib
from reflective_jax.data import store


@dataclasses.dataclass(frozen=True)
class StatsArgs:
  """Recompute ROOT/stats.json for a finalized dataset."""
  dataset: tyro.conf.Positional[str]
  max_quantile_rows: int = 2_000_000


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(StatsArgs, args=sys.argv[1:] if argv is None else argv)
  ds = store.Dataset(args.dataset)
  s = stats_lib.compute_stats(ds, args.max_quantile_rows)
  path = os.path.join(ds.root, store.STATS_FILE)
  s.save(path)
  print(f"wrote {path} ({len(ds)} episodes, {s.num_steps} steps)")
  np.set_printoptions(precision=4, suppress=True)
  for name in ("proprio", "actions"):
    d = getattr(s, name)
    print(f"{name:8s} mean {d.mean}\n{'':8s} std  {d.std}\n{'':8s} q01  {d.q01}\n"
          f"{'':8s} q99  {d.q99}")
