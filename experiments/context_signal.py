"""How much a dataset rewards reading the consequence: the residual O' - A, at chunk
boundaries, against copying the last executed command.

For every biased episode and every chunk boundary t = C, 2C, ... (C = ``--chunk``) with a
full chunk after it, with T the first target of the next chunk, A the last executed
command before it and O' the achieved position (proprio) at t, all positions in metres:

  fidelity  rms((O'_t - A_{t-1}) - t_b): how exactly the consequence shows the bias;
  copy      rms of T_t - A_{t-1} about its per-axis mean: the error of repeating the
            last command plus the average progress;
  read      the same error after a per-axis least-squares fit of T_t - A_{t-1} on
            [1, O'_t - A_{t-1}] (the copy plus a linear read of the consequence).

The windows are split at the switch from bias-blind to compensating commands
(t == the episode's ``blind_steps``: the situation of a biased evaluation episode after its
first chunk) and all others. Where read is no better than copy, a policy gains nothing
from the consequence in those windows.

  python -m experiments.context_signal --data runs/calib-cpu-noise/data [--out FILE.json]
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable

import numpy as np
import tyro

from reflective_jax.data import store
from reflective_jax.data.episode import Episode
from reflective_jax.envs import expert


@dataclasses.dataclass(frozen=True)
class SignalArgs:
  data: str
  """dataset folder (``generate`` output with achieved-pose proprio)"""
  chunk: int = expert.CHUNK_STEPS
  """steps per chunk (the policies' action chunk)"""
  out: str = ""
  """also write the table as JSON here"""


def _rms_mm(x: np.ndarray) -> float:
  return float(np.sqrt(np.mean(np.square(x))) * 1000) if x.size else float("nan")


def _linear_read_residual(y: np.ndarray, x: np.ndarray) -> np.ndarray:
  """y - the per-axis least-squares fit of y[:, a] on [1, x[:, a]]; [N, 3] -> [N, 3]."""
  out = np.empty_like(y)
  for a in range(y.shape[1]):
    design = np.stack([np.ones(len(y)), x[:, a]], 1)
    w = np.linalg.lstsq(design, y[:, a], rcond=None)[0]
    out[:, a] = y[:, a] - design @ w
  return out


def signal_table(episodes: Iterable[Episode], chunk: int) -> dict[str, dict[str, float]]:
  """{"switch" | "other": {"windows", "fidelity_mm", "copy_mm", "read_mm"}} over the
  biased episodes' chunk boundaries (module docstring). Episodes without targets use
  their actions as targets."""
  if chunk < 1:
    raise ValueError(f"--chunk must be >= 1, got {chunk}")
  rows = {"switch": [], "other": []}
  for ep in episodes:
    bias = np.asarray(ep.perturbation.get("bias_pos", (0.0, 0.0, 0.0)), np.float64)
    if not np.any(bias):
      continue
    targets = ep.actions if ep.targets is None else ep.targets
    blind = int(ep.perturbation.get("blind_steps", 0))
    for t in range(chunk, ep.num_steps - chunk + 1, chunk):
      last = ep.actions[t - 1, :3].astype(np.float64)
      row = (targets[t, :3] - last, ep.proprio[t, :3] - last, bias)
      rows["switch" if t == blind else "other"].append(row)
  table = {}
  for name, rs in rows.items():
    if not rs:
      table[name] = {"windows": 0, "fidelity_mm": float("nan"), "copy_mm": float("nan"),
                     "read_mm": float("nan")}
      continue
    y, consequence, bias = (np.stack(c) for c in zip(*rs))
    table[name] = {"windows": len(rs), "fidelity_mm": _rms_mm(consequence - bias),
                   "copy_mm": _rms_mm(y - y.mean(0)), "read_mm": _rms_mm(_linear_read_residual(y, consequence))}
  return table


def markdown(table: dict[str, dict[str, float]]) -> str:
  lines = ["| windows | N | rms((O'-A) - t_b) mm | copy A (+ mean step): rms error mm | and a linear read of O'-A: mm |",
           "|---|---:|---:|---:|---:|"]
  names = {"switch": "blind -> compensating switch", "other": "all other biased windows"}
  for key, row in table.items():
    lines.append(f"| {names[key]} | {row['windows']} | {row['fidelity_mm']:.1f} | "
                 f"{row['copy_mm']:.1f} | {row['read_mm']:.1f} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(SignalArgs, args=argv)
  ds = store.Dataset(args.data)
  table = signal_table((ds.episode(i) for i in range(len(ds))), args.chunk)
  print(markdown(table))
  if args.out:
    with open(args.out, "w") as f:
      json.dump({"data": args.data, "chunk": args.chunk, **table}, f, indent=1)


if __name__ == "__main__":
  main()
