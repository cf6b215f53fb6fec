"""What the block-sparse kernels derive from the layouts alone: the range order, the
padded range form and the per-tile work lists (``Plan``, built once per model call).

1. **Range order and ranges** (``masks.range_form``): tokens sorted by (frame, group);
   in sorted order the mask is ``k < k_end[q] and q_start[k] <= q < q_end[k]``.
2. **Tile lists.** The ranges reduced per tile to a small ``[B, n_row_tiles,
   2 + n_col_tiles]`` int32 table: counts, then the active tile indices, partially
   masked tiles first (a conservative test: a listed partial tile may still be empty, an
   unlisted one surely is), then fully allowed ones. Kernels loop over their list only,
   and compute the mask only on the partial tiles.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from reflective_jax import array_typing as at
from reflective_jax.kernels import common
from reflective_jax.kernels.block_sizes import BlockSizes
from reflective_jax.model import masks

Layout = tuple[at.Int[at.Array, "B L"], at.Int[at.Array, "B L"]]


def _tile_lists(k_end, q_start, q_end, bq: int, bk: int):
  """Active tiles of a (bq x bk) tiling: ``(rows [B, nq, 2+nk], cols [B, nk, 2+nq])``.

  ``rows[b, i] = [n_active, n_partial, j_0, j_1, ...]`` lists the k tiles that q tile i
  must visit, partially masked ones first (ascending), then fully allowed ones, which
  the kernels process without computing a mask; ``cols`` is the same for k tiles (the
  dK/dV loop). Conservative: a pair of tiles is listed if some row of the q tile may see
  past the k tile's start and the union of the k tile's query ranges meets the q tile.
  """
  b, lq = k_end.shape
  lk = q_start.shape[1]
  nq, nk = lq // bq, lk // bk
  kmax = k_end.reshape(b, nq, bq).max(-1)[:, :, None]                      # [B, nq, 1]
  kmin = k_end.reshape(b, nq, bq).min(-1)[:, :, None]
  valid = q_end > q_start
  qmin = jnp.where(valid, q_start, lq).reshape(b, nk, bk).min(-1)[:, None]  # [B, 1, nk]
  qmax = jnp.where(valid, q_end, 0).reshape(b, nk, bk).max(-1)[:, None]
  start_max = q_start.reshape(b, nk, bk).max(-1)[:, None]
  end_min = q_end.reshape(b, nk, bk).min(-1)[:, None]
  i0 = (jnp.arange(nq) * bq)[:, None]
  j0 = (jnp.arange(nk) * bk)[None, :]
  active = (kmax > j0) & (qmin < i0 + bq) & (qmax > i0)                    # [B, nq, nk]
  full = (kmin >= j0 + bk) & (start_max <= i0) & (end_min >= i0 + bq)       # all allowed

  def compact(a, f):
    rank = jnp.where(a, jnp.where(f, 1, 0), 2)       # partial, then full, then inactive
    order = jnp.argsort(rank, axis=-1, stable=True)
    counts = [a.sum(-1, keepdims=True), (a & ~f).sum(-1, keepdims=True)]
    return jnp.concatenate(counts + [order], -1).astype(jnp.int32)

  t = lambda x: jnp.swapaxes(x, 1, 2)
  return compact(active, full), compact(t(active), t(full))


class Plan(NamedTuple):
  """What ``attend`` derives from the layouts alone, for one block-size choice: the
  permutations into range order and back (``*_id``: the permutation is the identity),
  the padded ranges, and the tile lists of the forward, dQ and dK/dV kernels. The same
  for every layer of a model call: ``transformer.decode`` builds it once (``make_plan``)."""
  q_perm: at.Int[at.Array, "B Lq"]
  q_inv: at.Int[at.Array, "B Lq"]
  q_id: at.Bool[at.Array, ""]
  k_perm: at.Int[at.Array, "B Lk"]
  k_inv: at.Int[at.Array, "B Lk"]
  k_id: at.Bool[at.Array, ""]
  k_end: at.Int[at.Array, "B Lqp"]
  q_start: at.Int[at.Array, "B Lkp"]
  q_end: at.Int[at.Array, "B Lkp"]
  fwd_rows: at.Int[at.Array, "B nq n"]
  dq_rows: at.Int[at.Array, "B nq2 n2"]
  dkv_cols: at.Int[at.Array, "B nk3 n3"]


def make_plan(q_layout: Layout, k_layout: Layout, blocks: BlockSizes) -> Plan:
  """``Plan`` of ``attend`` for these layouts (int arrays [B, Lq], [B, Lk]) and blocks."""
  q_layout = tuple(jnp.asarray(a) for a in q_layout)
  k_layout = tuple(jnp.asarray(a) for a in k_layout)
  lq, lk = q_layout[1].shape[1], k_layout[1].shape[1]
  q_perm, k_perm, k_end, q_start, q_end = masks.range_form(q_layout, k_layout)
  iota = lambda n: jnp.arange(n, dtype=jnp.int32)[None]
  # Pad lengths to whole tiles; padded tokens have empty ranges.
  m = blocks.multiple
  lq_p, lk_p = -(-lq // m) * m, -(-lk // m) * m
  k_end = common.pad_to(k_end, 1, lq_p)
  q_start, q_end = common.pad_to(q_start, 1, lk_p), common.pad_to(q_end, 1, lk_p)
  fwd_rows, _ = _tile_lists(k_end, q_start, q_end, blocks.block_q, blocks.block_k)
  dq_rows, _ = _tile_lists(k_end, q_start, q_end, blocks.block_q_dq, blocks.block_k_dq)
  _, dkv_cols = _tile_lists(k_end, q_start, q_end, blocks.block_q_dkv, blocks.block_k_dkv)
  return Plan(q_perm, jnp.argsort(q_perm, axis=1).astype(jnp.int32), jnp.all(q_perm == iota(lq)),
              k_perm, jnp.argsort(k_perm, axis=1).astype(jnp.int32), jnp.all(k_perm == iota(lk)),
              k_end, q_start, q_end, fwd_rows, dq_rows, dkv_cols)
