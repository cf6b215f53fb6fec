"""The K-frame sampler (DESIGN.md §5, paper App. A.2): which steps of one episode form an
example. Pure numpy; randomness only from an explicit ``np.random.Generator`` (or seed).

For an episode of ``T`` steps, chunk ``C`` and maximum gap ``G``:

* the query step t_K (slot K-1) is uniform over ``0 .. T-1-C``, the steps whose
  consequence ``t_K + C`` is inside the episode (episodes with T <= C have none);
* earlier frames walk backward: ``t_{k-1} = t_k - C - g_k`` with ``g_k ~ U{0..G}``
  (inclusive), so adjacent frames are ``C .. C+G`` steps apart; ``G = 0`` is the
  evaluation-style fixed stride;
* frame k's action chunk is ``t_k .. t_k+C-1`` and its consequence is ``t_k + C``;
  since ``t_k + C <= t_{k+1}``, nothing read lies after the query's consequence step;
* frames that would fall before step 0 are padding: ``valid`` False, steps -1. Valid
  frames are therefore always a suffix of the K slots.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from reflective_jax import array_typing as at


@dataclasses.dataclass(frozen=True)
class FrameIndices:
  """Sampled steps of one example.

  Attributes:
    steps: int32[K] t_k, increasing over valid slots; -1 in padding slots.
    conseq: int32[K] t_k + C (the consequence observation); -1 in padding slots.
    valid: bool[K] False for padding (a suffix of the slots is True).
  """
  steps: at.Int[np.ndarray, "K"]
  conseq: at.Int[np.ndarray, "K"]
  valid: at.Bool[np.ndarray, "K"]

  @property
  def query_step(self) -> int:
    return int(self.steps[-1])

  @property
  def num_valid(self) -> int:
    return int(self.valid.sum())


def num_query_steps(num_steps: int, chunk: int) -> int:
  """How many query steps an episode of ``num_steps`` offers (``max(0, T - C)``)."""
  return max(0, int(num_steps) - int(chunk))


def max_span(context_frames: int, chunk: int, max_gap: int = 0) -> int:
  """Steps an episode needs for K valid frames at the *shortest* stride: (K-1)C + C + 1."""
  del max_gap  # the shortest stride does not depend on G
  return context_frames * chunk + 1


def sample_frames(num_steps: int, context_frames: int, chunk: int, max_gap: int,
                  rng: np.random.Generator | int | None = None,
                  query_step: int | None = None) -> FrameIndices:
  """Samples the K frames of one example from an episode of ``num_steps`` steps.

  Args:
    num_steps: T, the episode length.
    context_frames: K >= 1.
    chunk: C >= 1, the action-chunk horizon (and the minimum stride).
    max_gap: G >= 0; adjacent frames are C + U{0..G} apart.
    rng: a Generator or a seed; may be None only if ``max_gap == 0`` and ``query_step``
      is given (fully deterministic).
    query_step: t_K; drawn uniformly from ``0..T-1-C`` if None.

  Raises:
    ValueError: the episode has no query step (T <= C), or ``query_step`` is out of range.
  """
  k, c, g = int(context_frames), int(chunk), int(max_gap)
  if k < 1 or c < 1 or g < 0:
    raise ValueError(f"sample_frames: need K >= 1, C >= 1, G >= 0; got K={k}, C={c}, G={g}")
  n_query = num_query_steps(num_steps, c)
  if n_query == 0:
    raise ValueError(f"sample_frames: an episode of {num_steps} steps has no query step "
                     f"with its consequence inside it (needs more than C={c} steps)")
  if rng is not None and not isinstance(rng, np.random.Generator):
    rng = np.random.default_rng(rng)
  if query_step is None:
    if rng is None:
      raise ValueError("sample_frames: pass rng (or query_step) to draw the query step")
    query_step = int(rng.integers(0, n_query))
  if not 0 <= query_step < n_query:
    raise ValueError(f"sample_frames: query_step={query_step} outside 0..{n_query - 1} "
                     f"(T={num_steps}, C={c})")
  if g > 0:
    if rng is None:
      raise ValueError(f"sample_frames: max_gap={g} needs an rng")
    gaps = rng.integers(0, g + 1, size=k - 1)  # always K-1 draws: fixed RNG consumption
  else:
    gaps = np.zeros((k - 1,), np.int64)
  # steps[k] = t_K - sum_{j >= k} (C + gap_j), computed from the query backwards.
  back = np.concatenate([np.cumsum((c + gaps)[::-1])[::-1], [0]])
  steps = (query_step - back).astype(np.int32)
  valid = steps >= 0
  steps = np.where(valid, steps, -1).astype(np.int32)
  conseq = np.where(valid, steps + c, -1).astype(np.int32)
  return FrameIndices(steps=steps, conseq=conseq, valid=valid)


def drop_context(fr: FrameIndices) -> FrameIndices:
  """The same example with its context dropped: only the query frame (slot K-1) stays
  valid, at its own step, as at an episode's first decision but mid-episode. Training with
  some of these (``DataConfig.context_dropout``) makes an empty window a case the model
  has seen, e.g. for ``eval --blind-context``."""
  keep = np.zeros_like(fr.valid)
  keep[-1] = True
  return FrameIndices(steps=np.where(keep, fr.steps, -1).astype(np.int32),
                      conseq=np.where(keep, fr.conseq, -1).astype(np.int32), valid=keep)


def mean_valid_frames(episode_lengths: at.Int[np.ndarray, "N"], context_frames: int, chunk: int,
                      max_gap: int, context_dropout: float = 0.0, query_stride: int = 1) -> float:
  """E[valid frames per example] when examples are drawn as the pipeline draws them:
  uniform over (episode, query step) records (query steps the multiples of
  ``query_stride``), gaps U{0..G}, and with probability
  ``context_dropout`` only the query frame kept. Exact (the gap sum's distribution by
  convolution), no sampling. Frame K-1-m is valid iff m*C + (sum of m gaps) <= t_K.

  Raises:
    ValueError: K < 1, C < 1, G < 0 or query_stride < 1, or no episode has a query step (all
      have <= C steps).
  """
  k, c, g = int(context_frames), int(chunk), int(max_gap)
  if k < 1 or c < 1 or g < 0:
    raise ValueError(f"mean_valid_frames: need K >= 1, C >= 1, G >= 0; got K={k}, C={c}, G={g}")
  if not 0.0 <= context_dropout <= 1.0:
    raise ValueError(f"mean_valid_frames: context_dropout={context_dropout} is not a probability")
  if int(query_stride) < 1:
    raise ValueError(f"mean_valid_frames: query_stride={query_stride} must be >= 1 (1: every "
                     f"step; C={c}: the evaluation's phase)")
  n_query = np.maximum(np.asarray(episode_lengths, np.int64) - c, 0)
  if not n_query.any():
    raise ValueError(f"mean_valid_frames: no episode has more than C={c} steps; lower the chunk "
                     "or generate longer episodes")
  query = np.concatenate([np.arange(0, n, int(query_stride)) for n in n_query if n])
  expected = np.ones(query.shape, np.float64)             # the query frame itself
  pmf, uniform = np.ones(1), np.full(g + 1, 1.0 / (g + 1))
  for m in range(1, k):
    pmf = np.convolve(pmf, uniform)                       # sum of m gaps: 0..m*G
    cdf = np.cumsum(pmf)
    slack = query - m * c
    expected += np.where(slack >= 0, cdf[np.clip(slack, 0, cdf.size - 1)], 0.0)
  return float((1.0 - context_dropout) * expected.mean() + context_dropout)
