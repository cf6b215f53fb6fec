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

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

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


def _with_ds_slots(rows, cols):
  """``(rows, cols)`` of one tiling (``_tile_lists``), each list followed by the dS slot of
  every entry: ``cols[b, j, 2 + nq + t]`` = the t-th tile pair of k tile j, numbered k tile
  by k tile (the dK/dV kernel stores that pair's dS there), and ``rows[b, i, 2 + nk + t]``
  = the slot of the pair (i, ``rows[b, i, 2 + t]``) (where the dQ kernel reads it). Slots
  are < nq * nk; entries past a list's count hold unused slots."""
  b, nk, width = cols.shape
  nq = width - 2
  counts = cols[:, :, 0]
  col_slots = (jnp.cumsum(counts, axis=1) - counts)[:, :, None] + jnp.arange(nq)  # [B, nk, nq]
  # table[b, j, i]: slot of pair (i, j); each list row is a permutation of the q tiles.
  bi, ji = jnp.arange(b)[:, None, None], jnp.arange(nk)[None, :, None]
  table = jnp.zeros((b, nk, nq), jnp.int32).at[bi, ji, cols[:, :, 2:]].set(col_slots)
  row_slots = table[bi, rows[:, :, 2:], jnp.arange(rows.shape[1])[None, :, None]]
  cat = lambda lists, slots: jnp.concatenate([lists, slots.astype(jnp.int32)], -1)
  return cat(rows, row_slots), cat(cols, col_slots)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plan:
  """What ``attend`` derives from the layouts alone, for one block-size choice: the
  permutations into range order and back, the padded ranges, and the tile lists of the
  forward, dQ and dK/dV kernels. The same for every layer of a model call:
  ``transformer.decode`` builds it once (``make_plan``). ``q_id`` / ``k_id`` (static, part
  of the pytree's structure): the layout is known at trace time to be in range order
  already, so ``attend`` skips that side's permutations; False: it gathers (the identity
  permutation too, when only the run tells)."""
  q_perm: at.Int[at.Array, "B Lq"]
  q_inv: at.Int[at.Array, "B Lq"]
  q_id: bool = dataclasses.field(metadata=dict(static=True))
  k_perm: at.Int[at.Array, "B Lk"]
  k_inv: at.Int[at.Array, "B Lk"]
  k_id: bool = dataclasses.field(metadata=dict(static=True))
  k_end: at.Int[at.Array, "B Lqp"]
  q_start: at.Int[at.Array, "B Lkp"]
  q_end: at.Int[at.Array, "B Lkp"]
  fwd_rows: at.Int[at.Array, "B nq n"]
  dq_rows: at.Int[at.Array, "B nq2 n2"]
  dkv_cols: at.Int[at.Array, "B nk3 n3"]


def _known_at_trace_time(arrays) -> bool:
  """No tracer among ``arrays``: their values are known while tracing."""
  return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def plan_fits(plan: Plan, blocks: BlockSizes) -> bool:
  """Whether ``plan`` was made for ``blocks``' tiling: the forward's query tiles cover the
  padded queries, and the dK/dV lists have the width ``blocks.takes_dq_from_ds`` gives
  them (their dS slots appended, or not)."""
  nq_dkv = plan.k_end.shape[1] // blocks.block_q_dkv
  dkv_width = 2 + (2 if blocks.takes_dq_from_ds else 1) * nq_dkv
  return (plan.fwd_rows.shape[1] * blocks.block_q == plan.k_end.shape[1]
          and plan.dkv_cols.shape[-1] == dkv_width)


def known_range_order(layout: Layout, static: Layout | None = None) -> bool:
  """True when ``layout`` is in range order for certain at trace time: its arrays are
  concrete and are, or ``static`` (numpy frame ids and roles of the same tokens before
  PAD is applied, which is all that may differ at run time) is; False otherwise."""
  if _known_at_trace_time(layout):
    return masks.is_range_ordered(*(np.asarray(a) for a in layout))
  return static is not None and masks.is_range_ordered(*static)


def make_plan(q_layout: Layout, k_layout: Layout, blocks: BlockSizes,
              static_q_layout: Layout | None = None,
              static_k_layout: Layout | None = None) -> Plan:
  """``Plan`` of ``attend`` for these layouts (int arrays [B, Lq], [B, Lk]) and blocks.
  ``static_*_layout``: numpy (frame ids, roles) [Lq] / [Lk] of the same tokens before PAD
  (the layouts differ from them only by PAD), which let a traced layout's range order be
  known here (``known_range_order``). Layouts known at trace time (no tracer among them,
  e.g. numpy arrays closed over by a jitted function) give a plan computed then, which
  enters the compiled call as constants: the call runs no sort and no tile-list pass."""
  concrete = _known_at_trace_time((*q_layout, *k_layout))
  with jax.ensure_compile_time_eval() if concrete else contextlib.nullcontext():
    return _make_plan(q_layout, k_layout, blocks, static_q_layout, static_k_layout)


def _make_plan(q_layout, k_layout, blocks, static_q_layout, static_k_layout) -> Plan:
  q_id = known_range_order(q_layout, static_q_layout)
  k_id = known_range_order(k_layout, static_k_layout)
  q_layout = tuple(jnp.asarray(a) for a in q_layout)
  k_layout = tuple(jnp.asarray(a) for a in k_layout)
  q_perm, k_perm, k_end, q_start, q_end = masks.range_form(q_layout, k_layout)
  # Pad each side to whole tiles of every kernel; padded tokens have empty ranges, so a
  # tile of PAD alone is on no list (its programs only write zeros).
  mq, mk = blocks.q_multiple, blocks.k_multiple
  lq_p, lk_p = -(-q_layout[1].shape[1] // mq) * mq, -(-k_layout[1].shape[1] // mk) * mk
  k_end = common.pad_to(k_end, 1, lq_p)
  q_start, q_end = common.pad_to(q_start, 1, lk_p), common.pad_to(q_end, 1, lk_p)
  fwd_rows, _ = _tile_lists(k_end, q_start, q_end, blocks.block_q, blocks.block_k)
  if blocks.takes_dq_from_ds:   # dQ reads the dK/dV kernel's dS tiles: its tiling, with slots
    dq_rows, dkv_cols = _with_ds_slots(*_tile_lists(k_end, q_start, q_end, blocks.block_q_dkv,
                                                    blocks.block_k_dkv))
  else:
    dq_rows, _ = _tile_lists(k_end, q_start, q_end, blocks.block_q_dq, blocks.block_k_dq)
    _, dkv_cols = _tile_lists(k_end, q_start, q_end, blocks.block_q_dkv, blocks.block_k_dkv)
  inverse = lambda p: jnp.argsort(p, axis=1).astype(jnp.int32)
  return Plan(q_perm, inverse(q_perm), q_id, k_perm, inverse(k_perm), k_id,
              k_end, q_start, q_end, fwd_rows, dq_rows, dkv_cols)
