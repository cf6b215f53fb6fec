"""How much a dataset rewards reading the consequence: the residual O' - A, at chunk
boundaries, against copying the last executed command.

For every biased episode and every chunk boundary t = C, 2C, ... (C = ``--chunk``) with a
full chunk after it, with T the first target of the next chunk, A the last executed
command before it, O' the achieved position (proprio) at t and r_t = O'_t - A_{t-1} the
consequence's residual (r_0 = 0), all positions in metres:

  fidelity  rms(r_t - b): how exactly the consequence shows the bias b in force during
            the chunk before t;
  copy      rms of T_t - A_{t-1} about its per-axis mean: the error of repeating the
            last command plus the average progress;
  read      the same error after a per-axis least-squares fit of T_t - A_{t-1} on
            [1, r_t] (the copy plus a linear read of the last consequence);
  read2     the same on [1, r_t, r_{t-C}] (the last two consequences: what an expert
            that compensates one chunk late needs where its estimate changed).

The windows are split into switches, where the bias the target compensates differs from
the one the last executed command compensated (t == the episode's ``blind_steps``, the
switch from bias-blind to compensating commands: the situation of a biased evaluation
episode after its first chunk; in data made with ``generate --bias-redraw``, every
boundary whose estimate, the previous chunk's bias, differs from the one before; with
``generate --blind-mix``, every boundary after a chunk that ended bias-blind), and all
others. Where read is no better than copy, a
policy gains nothing from the consequence in those windows.

The training sampler draws its query step t from every step, not only the boundaries
(``DataConfig.query_stride`` 1), while a policy in evaluation acts at t = 0, C, 2C, ...
The second table (``phase_table``) scores the same copy and reads at every t with a
context frame (C <= t < T - C) that the sampler draws at a query stride S (t % S == 0;
S = C: the grid alone), split by phase: on the grid (t % C == 0, the windows of the
first table) or off it, and by where the bias the targets compensate first differs
from the one the last executed command compensated: at the first target (off the grid
only in data whose executed commands are bias-blind in some chunks, ``--blind-mix``),
later inside the target chunk, or nowhere in it.

The reads above are fitted within each row, so they know the row: which windows are
switches. A policy sees only its context. The pooled reads fit one read over all rows
of the phase table and score it per row: what the commands and consequences alone give.
Where a row's pooled read is near its copy, the switch is not visible in the context's
commands and consequences (with ``--blind-mix`` the consequence shows the bias after
every chunk, blind or not; only the plan, from the images, tells a blind chunk), and
the data rewards a read of the plan, not of the consequence.

  python -m experiments.context_signal --data runs/calib-cpu-noise/data [--out FILE.json]
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable

import numpy as np
import tyro

from experiments.read_check import rms_mm
from reflective_jax.data import store
from reflective_jax.data.episode import Episode
from reflective_jax.envs import expert


@dataclasses.dataclass(frozen=True)
class SignalArgs:
  data: str
  """dataset folder (``generate`` output with achieved-pose proprio)"""
  chunk: int = expert.CHUNK_STEPS
  """steps per chunk (the policies' action chunk)"""
  query_stride: tuple[int, ...] = (1, expert.CHUNK_STEPS)
  """the phase table once per query stride (the trainer's ``--data.query-stride``)"""
  out: str = ""
  """also write the tables as JSON here"""


def _linear_read_residual(y: np.ndarray, x: np.ndarray) -> np.ndarray:
  """y - the per-axis least-squares fit of y[:, a] on [1, x[:, a, :]]; y [N, 3], x [N, 3, R]
  (R regressors per axis) -> [N, 3]."""
  out = np.empty_like(y)
  for a in range(y.shape[1]):
    design = np.concatenate([np.ones((len(y), 1)), x[:, a]], 1)
    w = np.linalg.lstsq(design, y[:, a], rcond=None)[0]
    out[:, a] = y[:, a] - design @ w
  return out


def bias_per_step(perturbation: dict, num_steps: int,
                  chunk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(bias in force, bias the executed commands compensate, bias the targets compensate)
  per step, float64[T, 3] each, from an episode's perturbation record: a
  ``bias_schedule`` (chunk j's bias, compensated one chunk late, chunks past the
  schedule's end as in ``expert.late_estimate``), or a constant ``bias_pos`` compensated
  from ``blind_steps`` on; with ``executed_blind`` (``generate --blind-mix``) the
  executed commands at those steps compensate nothing while the targets do."""
  rec = perturbation
  if "bias_schedule" in rec:
    if int(rec.get("chunk_steps", chunk)) != chunk:
      raise ValueError(f"--chunk {chunk} differs from the dataset's bias-schedule chunk "
                       f"{rec['chunk_steps']}: pass --chunk {rec['chunk_steps']}")
    schedule = np.asarray(rec["bias_schedule"], np.float64).reshape(-1, 3)
    j = np.minimum(np.arange(num_steps) // chunk, len(schedule) - 1)
    late = np.where((j > 0)[:, None], schedule[np.maximum(j - 1, 0)], 0.0)
    return schedule[j], late, late
  bias = np.broadcast_to(np.asarray(rec.get("bias_pos", (0.0, 0.0, 0.0)), np.float64), (num_steps, 3))
  targets = np.where((np.arange(num_steps) >= int(rec.get("blind_steps", 0)))[:, None], bias, 0.0)
  executed = targets.copy()
  executed[np.asarray(rec.get("executed_blind", []), np.int64)] = 0.0
  return bias, executed, targets


def signal_table(episodes: Iterable[Episode], chunk: int) -> dict[str, dict[str, float]]:
  """{"switch" | "other": {"windows", "fidelity_mm", "copy_mm", "read_mm", "read2_mm"}}
  over the biased episodes' chunk boundaries (module docstring). Episodes without targets
  use their actions as targets."""
  if chunk < 1:
    raise ValueError(f"--chunk must be >= 1, got {chunk}")
  rows = {"switch": [], "other": []}
  for ep in episodes:
    true, executed, compensated = bias_per_step(ep.perturbation, ep.num_steps, chunk)
    if not np.any(true):
      continue
    targets = ep.target_actions
    residual = lambda t: _residuals(ep, np.array([t]))[0]
    for t in range(chunk, ep.num_steps - chunk + 1, chunk):
      last = ep.actions[t - 1, :3].astype(np.float64)
      row = (targets[t, :3] - last, residual(t), residual(t - chunk), true[t - 1])
      rows["switch" if np.any(compensated[t] != executed[t - 1]) else "other"].append(row)
  table = {}
  for name, rs in rows.items():
    if not rs:
      table[name] = {"windows": 0, "fidelity_mm": float("nan"), **_copy_and_reads(None)}
      continue
    y, consequence, previous, bias = (np.stack(c).astype(np.float64) for c in zip(*rs))
    table[name] = {"windows": len(rs), "fidelity_mm": rms_mm(consequence - bias),
                   **_copy_and_reads(y, consequence, previous)}
  return table


def _residuals(ep: Episode, t: np.ndarray) -> np.ndarray:
  """r_t = O'_t - A_{t-1} at the steps ``t`` (int[N]), r_0 = 0 -> float[N, 3]."""
  r = ep.proprio[t, :3] - ep.actions[np.maximum(t - 1, 0), :3]
  return np.where((t > 0)[:, None], r, 0.0)


def _copy_and_reads(y: np.ndarray | None, consequence: np.ndarray | None = None,
                    previous: np.ndarray | None = None) -> dict[str, float]:
  """{"copy_mm", "read_mm", "read2_mm"} for the targets minus the last command ``y`` [N, 3]
  given the last and the previous residual ([N, 3] each); all NaN for ``y`` None."""
  if y is None:
    return {"copy_mm": float("nan"), "read_mm": float("nan"), "read2_mm": float("nan")}
  return {"copy_mm": rms_mm(y - y.mean(0)),
          "read_mm": rms_mm(_linear_read_residual(y, consequence[..., None])),
          "read2_mm": rms_mm(_linear_read_residual(y, np.stack([consequence, previous], -1)))}


PHASES = ("on the grid, switch at the first target", "on the grid, no switch",
          "off the grid, switch at the first target",
          "off the grid, switch later in the target chunk", "off the grid, no switch")


def phase_table(episodes: Iterable[Episode], chunk: int,
                query_stride: int = 1) -> dict[str, dict[str, float]]:
  """{PHASES[i]: {"windows", "share", "copy_mm", "read_mm", "read2_mm", "pooled_copy_mm",
  "pooled_read_mm", "pooled_read2_mm"}} over the query steps t % ``query_stride`` == 0 of
  the biased episodes that have a context frame (module docstring), for the first target
  command; ``share`` is the fraction of those windows, the pooled scores are those of one
  copy and one read fitted over all of them."""
  if chunk < 1:
    raise ValueError(f"--chunk must be >= 1, got {chunk}")
  if query_stride < 1:
    raise ValueError(f"--query-stride must be >= 1 (1: every step), got {query_stride}")
  parts: dict[str, list] = {"y": [], "residual": [], "previous": [], "kind": []}
  for ep in episodes:
    true, executed, compensated = bias_per_step(ep.perturbation, ep.num_steps, chunk)
    if not np.any(true):
      continue
    targets = ep.target_actions
    t = np.arange(chunk, ep.num_steps - chunk)
    t = t[t % query_stride == 0]
    if not len(t):
      continue
    differs = np.any(compensated[t[:, None] + np.arange(chunk)] != executed[t - 1][:, None], axis=2)
    first, later = differs[:, 0], differs[:, 1:].any(1) & ~differs[:, 0]
    on_grid = t % chunk == 0
    parts["kind"].append(np.where(on_grid, np.where(first, 0, 1),
                                  np.where(first, 2, np.where(later, 3, 4))))
    parts["residual"].append(_residuals(ep, t))
    parts["previous"].append(_residuals(ep, t - chunk))
    parts["y"].append(targets[t, :3] - ep.actions[t - 1, :3])
  if not parts["y"]:
    return {name: _empty_phase_row() for name in PHASES}
  y, consequence, previous = (np.concatenate(parts[k]).astype(np.float64)
                              for k in ("y", "residual", "previous"))
  kind = np.concatenate(parts["kind"])
  pooled = {"pooled_copy_mm": y - y.mean(0),
            "pooled_read_mm": _linear_read_residual(y, consequence[..., None]),
            "pooled_read2_mm": _linear_read_residual(y, np.stack([consequence, previous], -1))}
  table = {}
  for i, name in enumerate(PHASES):
    m = kind == i
    if not m.any():
      table[name] = _empty_phase_row()
      continue
    table[name] = {"windows": int(m.sum()), "share": float(m.mean()),
                   **_copy_and_reads(y[m], consequence[m], previous[m]),
                   **_pooled({k: v[m] for k, v in pooled.items()})}
  return table


def _empty_phase_row() -> dict[str, float]:
  return {"windows": 0, "share": 0.0, **_copy_and_reads(None), **_pooled(None)}


def _pooled(residuals: dict[str, np.ndarray] | None) -> dict[str, float]:
  keys = ("pooled_copy_mm", "pooled_read_mm", "pooled_read2_mm")
  if residuals is None:
    return dict.fromkeys(keys, float("nan"))
  return {k: rms_mm(residuals[k]) for k in keys}


def phase_markdown(table: dict[str, dict[str, float]]) -> str:
  lines = ["| query steps with a context frame | N | share | copy A (+ mean step): mm | "
           "and a linear read of O'-A: mm | of the last two O'-A: mm | "
           "pooled: copy | read | read of two |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for name, row in table.items():
    lines.append(f"| {name} | {row['windows']} | {row['share']:.1%} | {row['copy_mm']:.1f} | "
                 f"{row['read_mm']:.1f} | {row['read2_mm']:.1f} | {row['pooled_copy_mm']:.1f} | "
                 f"{row['pooled_read_mm']:.1f} | {row['pooled_read2_mm']:.1f} |")
  return "\n".join(lines)


def markdown(table: dict[str, dict[str, float]]) -> str:
  lines = ["| windows | N | rms((O'-A) - t_b) mm | copy A (+ mean step): rms error mm | "
           "and a linear read of O'-A: mm | of the last two O'-A: mm |",
           "|---|---:|---:|---:|---:|---:|"]
  names = {"switch": "switches of the compensated bias", "other": "all other biased windows"}
  for key, row in table.items():
    lines.append(f"| {names[key]} | {row['windows']} | {row['fidelity_mm']:.1f} | "
                 f"{row['copy_mm']:.1f} | {row['read_mm']:.1f} | {row['read2_mm']:.1f} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(SignalArgs, args=argv)
  ds = store.Dataset(args.data)
  episodes = [ds.episode(i) for i in range(len(ds))]
  table = signal_table(episodes, args.chunk)
  phases = {stride: phase_table(episodes, args.chunk, stride) for stride in args.query_stride}
  print(markdown(table))
  for stride, rows in phases.items():
    print(f"\nquery stride {stride}:\n" + phase_markdown(rows))
  if args.out:
    every_step = phases.get(1, next(iter(phases.values()), {}))    # stride 1, else the first
    saved = {"data": args.data, "chunk": args.chunk, **table, "phases": every_step,
             "phases_by_query_stride": {str(k): v for k, v in phases.items()}}
    with open(args.out, "w") as f:
      json.dump(saved, f, indent=1)


if __name__ == "__main__":
  main()
