"""Normalisation statistics for proprio and actions, computed once per dataset.

``NormStats`` holds per-dimension mean, std, q01 and q99 of proprio (P dims) and actions
(A dims) over every step of every episode; ``DatasetWriter.finalize`` writes it to
``ROOT/stats.json`` and ``reflective-jax stats ROOT`` (``data.stats_command``) recomputes
it. The trainer saves
``to_dict()`` beside its checkpoints so that evaluation unnormalises actions with the
statistics the policy was trained on.

Modes (``normalize``/``unnormalize``), openpi's conventions:
  'quantile'  x' = 2 (x - q01) / (q99 - q01 + eps) - 1   (pi0.5; not clipped)
  'mean_std'  x' = (x - mean) / (std + eps)
  'none'      x' = x
Quantiles are exact for up to ``max_quantile_rows`` steps; above that they come from an
evenly strided subsample (deterministic, no RNG).

``relative_action_stats`` gives the action statistics of a run that trains on actions
relative to their chunk's proprio (``data.relative``); the trainer saves them as the run's.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from reflective_jax import array_typing as at
from reflective_jax.data import relative

EPS = 1e-6
MODES = ("quantile", "mean_std", "none")


@dataclasses.dataclass(frozen=True)
class DimStats:
  """Per-dimension statistics of one field: each float32[D]."""
  mean: np.ndarray
  std: np.ndarray
  q01: np.ndarray
  q99: np.ndarray

  def to_dict(self) -> dict:
    return {k: np.asarray(getattr(self, k)).astype(float).tolist()
            for k in ("mean", "std", "q01", "q99")}

  @classmethod
  def from_dict(cls, d: dict) -> "DimStats":
    return cls(**{k: np.asarray(d[k], np.float32) for k in ("mean", "std", "q01", "q99")})

  @property
  def dim(self) -> int:
    return int(self.mean.shape[0])


@dataclasses.dataclass(frozen=True)
class NormStats:
  proprio: DimStats
  actions: DimStats
  num_steps: int = 0

  def to_dict(self) -> dict:
    return {"proprio": self.proprio.to_dict(), "actions": self.actions.to_dict(),
            "num_steps": int(self.num_steps)}

  @classmethod
  def from_dict(cls, d: dict) -> "NormStats":
    return cls(proprio=DimStats.from_dict(d["proprio"]),
               actions=DimStats.from_dict(d["actions"]), num_steps=int(d.get("num_steps", 0)))

  def save(self, path: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
      json.dump(self.to_dict(), f, indent=1)
    os.replace(tmp, path)

  @classmethod
  def load(cls, path: str) -> "NormStats":
    with open(path) as f:
      return cls.from_dict(json.load(f))


def _check(x: np.ndarray, s: DimStats, mode: str) -> None:
  if mode not in MODES:
    raise ValueError(f"normalisation mode {mode!r}; valid: {MODES}")
  if x.shape[-1] != s.dim:
    raise ValueError(f"normalise: last dim {x.shape[-1]} does not match the statistics' {s.dim}")


def normalize(x: at.Float[at.ArrayLike, "... D"], s: DimStats, mode: str = "quantile"):
  """Maps raw values to the model's range; works on numpy and jax arrays alike."""
  _check(x, s, mode)
  if mode == "quantile":
    return 2.0 * (x - s.q01) / (s.q99 - s.q01 + EPS) - 1.0
  if mode == "mean_std":
    return (x - s.mean) / (s.std + EPS)
  return x


def unnormalize(x: at.Float[at.ArrayLike, "... D"], s: DimStats, mode: str = "quantile"):
  """Inverse of ``normalize`` (e.g. predicted actions back to EE commands)."""
  _check(x, s, mode)
  if mode == "quantile":
    return (x + 1.0) / 2.0 * (s.q99 - s.q01 + EPS) + s.q01
  if mode == "mean_std":
    return x * (s.std + EPS) + s.mean
  return x


def _field_stats(chunks, max_quantile_rows: int) -> tuple[DimStats, int]:
  n, total, total_sq, parts = 0, None, None, []
  chunks = list(chunks)
  rows = sum(c.shape[0] for c in chunks)
  stride = max(1, -(-rows // max_quantile_rows))
  for c in chunks:
    c64 = np.asarray(c, np.float64)
    total = c64.sum(0) if total is None else total + c64.sum(0)
    total_sq = (c64 ** 2).sum(0) if total_sq is None else total_sq + (c64 ** 2).sum(0)
    n += c.shape[0]
    parts.append(np.asarray(c[::stride], np.float64))
  mean = total / n
  std = np.sqrt(np.maximum(total_sq / n - mean ** 2, 0.0))
  q01, q99 = np.quantile(np.concatenate(parts), [0.01, 0.99], axis=0)
  f32 = lambda a: np.asarray(a, np.float32)
  return DimStats(f32(mean), f32(std), f32(q01), f32(q99)), n


def compute_stats(dataset, max_quantile_rows: int = 2_000_000) -> NormStats:
  """Statistics over every step of ``dataset`` (a ``store.Dataset``)."""
  proprio, n = _field_stats(dataset.iter_shard_arrays("proprio"), max_quantile_rows)
  actions, _ = _field_stats(dataset.iter_shard_arrays("actions"), max_quantile_rows)
  return NormStats(proprio=proprio, actions=actions, num_steps=n)


def relative_action_stats(dataset, chunk: int, dims, max_rows: int = 4_000_000) -> DimStats:
  """Action statistics over every chunk the pipeline can sample (query steps t with
  t + chunk < T, all ``chunk`` actions of each), relative to the chunk's first proprio on
  ``dims`` (``relative.to_relative``). Above ``max_rows`` (steps x chunk) the query steps
  are evenly strided, the same stride in every episode."""
  lengths = np.asarray(dataset.episode_lengths)
  n_query = np.maximum(lengths - chunk, 0)
  stride = max(1, -(-int(n_query.sum()) * chunk // max_rows))

  def chunks():
    for i in np.flatnonzero(n_query):
      ep = dataset.view(int(i))
      win = relative.chunk_windows(ep.actions, ep.proprio, chunk,
                                   np.arange(0, n_query[i], stride), dims)
      yield win.reshape(-1, win.shape[-1])

  if not n_query.any():
    raise ValueError(f"{dataset.root}: no episode has more than {chunk} steps, so no chunk "
                     "to take relative action statistics over")
  return _field_stats(chunks(), max_rows)[0]
