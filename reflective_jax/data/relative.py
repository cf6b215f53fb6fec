"""Actions relative to the state their chunk starts from (openpi's ``DeltaActions``).

With ``DataConfig.relative_action_dims = dims`` the model sees and predicts, for every
action dimension d in ``dims``, ``a[d] - p[d]`` where p is the raw proprio of the frame
whose chunk the action belongs to (the same p for all C actions of a chunk); the other
dimensions (e.g. the gripper) stay absolute. Proprio dimension d must measure the same
quantity as action dimension d (the tabletop suite: positions are dims 0..2 of both).

The transform acts on raw (robot-unit) values, before normalisation; the statistics of
relative actions come from ``relative_action_stats``. Evaluation, the probe and the
server convert back with ``to_absolute`` and the proprio of the frame the chunk was
decided at, so a chunk is executed as absolute commands whichever space the model uses.

Both functions take numpy or jax arrays and are exact inverses up to float rounding: the
offset is an elementwise product with a 0/1 mask, never a matmul (which TF32 would round).
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from reflective_jax import array_typing as at


def check_dims(dims: Sequence[int], proprio_dim: int, action_dim: int, where: str) -> None:
  """Raises naming the fix unless ``dims`` are distinct dims of both proprio and actions."""
  dims = list(dims)
  if len(set(dims)) != len(dims) or any(d < 0 for d in dims):
    raise ValueError(f"{where}: relative_action_dims={dims} must be distinct non-negative "
                     "action dimensions, e.g. 0 1 2 for positions")
  bad = [d for d in dims if d >= min(proprio_dim, action_dim)]
  if bad:
    raise ValueError(f"{where}: relative_action_dims {bad} are not dims of both proprio "
                     f"({proprio_dim}) and actions ({action_dim}); each relative action dim "
                     "is taken relative to the proprio dim of the same index")


def _offset(proprio, dims: Sequence[int], action_dim: int):
  """[..., A]: proprio[..., d] at each d in ``dims``, 0 elsewhere."""
  xp = np if isinstance(proprio, np.ndarray) else jnp
  n = max(dims) + 1
  mask = np.zeros(n, np.float32)
  mask[list(dims)] = 1.0
  head = proprio[..., :n] * mask.astype(proprio.dtype)
  return xp.concatenate([head, xp.zeros(head.shape[:-1] + (action_dim - n,), head.dtype)], -1)


def to_relative(actions: at.Float[at.ArrayLike, "... C A"], proprio: at.Float[at.ArrayLike, "... P"],
                dims: Sequence[int]):
  """Chunks of absolute actions -> relative to ``proprio`` (one per chunk) on ``dims``."""
  if not dims:
    return actions
  return actions - _offset(proprio, dims, actions.shape[-1])[..., None, :]


def to_absolute(actions: at.Float[at.ArrayLike, "... C A"], proprio: at.Float[at.ArrayLike, "... P"],
                dims: Sequence[int]):
  """Inverse of ``to_relative``."""
  if not dims:
    return actions
  return actions + _offset(proprio, dims, actions.shape[-1])[..., None, :]


def chunk_windows(actions: at.Float[np.ndarray, "T A"], proprio: at.Float[np.ndarray, "T P"],
                  chunk: int, steps: at.Int[np.ndarray, "N"], dims: Sequence[int]
                  ) -> at.Float[np.ndarray, "N C A"]:
  """The chunks of one episode that start at ``steps`` (each < T - chunk + 1), relative to
  the proprio at their start on ``dims`` (absolute if ``dims`` is empty): what the pipeline
  packs and what ``stats.relative_action_stats`` averages. ``actions`` may be memmaps:
  only the rows read are loaded."""
  steps = np.asarray(steps)
  rows = steps[:, None] + np.arange(chunk)
  return to_relative(np.asarray(actions[rows], np.float32),
                     np.asarray(proprio[steps], np.float32), dims)
