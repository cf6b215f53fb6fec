"""Block-sparse flash attention for the block-causal mask, driven by its range form.

``attend(q, k, v, q_layout, k_layout)`` is the ``pallas`` backend of
``reflective_jax.model.attention.attend`` (shapes: q [B,Lq,Hq,E], k/v [B,Lk,Hkv,E]).
Any memory order and any Lq, Lk: ``kernels.plan`` sorts the tokens into range order
(skipped where a layout is known at trace time to be in that order already:
``plan.known_range_order``), builds the range form
(``masks.range_form``) and the per-tile work lists; this module holds the kernels.

**Kernels** (Triton via ``pl.pallas_call``; ``interpret=True`` on CPU), FlashAttention-2
style (https://arxiv.org/abs/2307.08691), softmax in float32 and base 2:
``block_sparse_fwd`` grid (q tiles, B, Hq) loops over active k tiles and writes o and
the log-sum-exp (with ``BlockSizes.fwd_key_splits`` = S, grid (q tiles, B, Hq * S): each
program a share of the k tiles, merged by one softmax in XLA). The backward, by default
(``BlockSizes.dq_from_ds``): delta = rowsum(o * dO) in XLA (with ``BlockSizes.delta_kernel``,
base's E=256, ``block_sparse_delta``, grid over q tiles), ``block_sparse_dkv`` (grid over k tiles,
transposed lists, one q head per program; GQA partials are summed by XLA),
which also stores each tile pair's dS^T, then ``block_sparse_dq_from_ds`` (grid over q
tiles; dQ = dS K, one matmul per tile); with ``BlockSizes.dk_from_ds`` (base's E=256) dK,
too, comes from those tiles (``block_sparse_dk_from_ds``, grid over k tiles and KV heads,
dK = sum of dS^T Q over its list and query heads; with ``BlockSizes.dk_ds_head_splits`` = S,
S programs a KV head, each over a share of its query heads, partials summed by XLA) and
the dK/dV kernel computes dV alone.
Otherwise ``block_sparse_dq`` (grid over q tiles, same lists as the forward; it recomputes
scores and dP and also writes delta) runs before ``block_sparse_dkv``. Inside a tile the
exact mask is recomputed from the ranges (``bq + 2*bk`` ints), never read from a dense
L x L array. Tile shapes: ``kernels.block_sizes.BlockSizes``.

Rows with no allowed key (PAD) get exact zeros and zero gradients. Not for TPU: the
``splash`` backend (``kernels.splash``) or ``xla``/``chunked`` run there.

Checkpoint names (remat policies ``attention_saveable`` / ``attention_q_saveable`` keep
them): ``ATTENTION_RESIDUAL`` (k, v, output, log-sum-exp) and ``ATTENTION_QUERY`` (q).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from reflective_jax import array_typing as at
from reflective_jax.kernels import common, reference
from reflective_jax.kernels.block_sizes import BlockSizes, padded_head_dim  # noqa: F401
from reflective_jax.kernels.plan import Layout, Plan, make_plan, plan_fits
from reflective_jax.model.masks import range_form  # noqa: F401  (re-exported)

__all__ = ["ATTENTION_QUERY", "ATTENTION_RESIDUAL", "BlockSizes", "Plan", "Saved", "attend",
           "attend_from_saved", "attend_saving", "make_plan", "range_form"]

ATTENTION_RESIDUAL = "attention_residual"   # checkpoint_name of the kernel's residuals
ATTENTION_QUERY = "attention_query"         # checkpoint_name of the kernel's queries
_NEG = -1e30              # finite "minus infinity" for masked logits
_LOG2E = math.log2(math.e)


@dataclasses.dataclass(frozen=True)
class _Config:
  blocks: BlockSizes
  scale: float
  groups: int          # Hq // Hkv
  interpret: bool
  backward: str        # "pallas" or "xla" (differentiate the dense range reference)


# ----------------------------------------------------------------------------- kernels

def _tile_mask(rows, cols, k_end, q_start, q_end, transposed: bool = False):
  """[len(rows), len(cols)] allowed pairs of a tile (``transposed``: [len(cols), len(rows)],
  built as such rather than transposed in registers)."""
  if transposed:
    return ((cols[:, None] < k_end[None, :]) & (q_start[:, None] <= rows[None, :])
            & (rows[None, :] < q_end[:, None]))
  return ((cols[None, :] < k_end[:, None]) & (q_start[None, :] <= rows[:, None])
          & (rows[:, None] < q_end[None, :]))


def _dot(a, b, contract):
  dims = {"nt": ((1,), (1,)), "nn": ((1,), (0,)), "tn": ((0,), (0,))}[contract]
  return lax.dot_general(a, b, (dims, ((), ())), preferred_element_type=jnp.float32)


def _fwd_kernel(list_ref, k_end_ref, q_start_ref, q_end_ref, q_ref, k_ref, v_ref,
                o_ref, lse_ref, *, scale: float, bq: int, bk: int, splits: int):
  # q/o tiles [bq, E]; k/v the whole [Lk, E] of this (batch, kv head); lse [bq].
  # ``splits`` > 1: this program takes part ``program_id(2) % splits`` of the q tile's list
  # (an even share of its active k tiles) and writes that part's normalised output and
  # log-sum-exp, _NEG where the part saw no allowed key (``_combine_parts`` merges them).
  # Scores stay unscaled (masked ones _NEG); the scale enters the exponent as one FMA per
  # score, exp2(s * c - m), with the running max m in scaled units (c > 0, so the max of
  # the unscaled scores times c is the max of the scaled ones).
  i = pl.program_id(0)
  q = q_ref[...]
  k_end = k_end_ref[...]
  rows = i * bq + jnp.arange(bq)
  qk_scale = scale * _LOG2E

  def body(t, carry, masked: bool):
    o, m, l = carry
    j = list_ref[t + 2]
    start = pl.multiple_of(j * bk, bk)
    cols = pl.ds(start, bk)
    s = _dot(q, k_ref[cols, :], "nt")                             # [bq, bk], unscaled
    if masked:
      mask = _tile_mask(rows, start + jnp.arange(bk), k_end, q_start_ref[cols],
                        q_end_ref[cols])
      s = jnp.where(mask, s, _NEG)
    m_new = jnp.maximum(m, s.max(axis=1) * qk_scale)
    alpha = jnp.exp2(m - m_new)
    p = jnp.exp2(s * qk_scale - m_new[:, None])
    l = alpha * l + p.sum(axis=1)
    o = alpha[:, None] * o + _dot(p.astype(v_ref.dtype), v_ref[cols, :], "nn")
    return o, m_new, l

  init = (jnp.zeros(q.shape, jnp.float32), jnp.full((bq,), -jnp.inf, jnp.float32),
          jnp.zeros((bq,), jnp.float32))
  n_partial, count = list_ref[1], list_ref[0]
  lo, hi = 0, count
  if splits > 1:
    part = lax.rem(pl.program_id(2), splits)
    lo, hi = lax.div(count * part, splits), lax.div(count * (part + 1), splits)
  # The list holds the masked tiles first: [lo, hi) meets them, then the full ones.
  carry = lax.fori_loop(lo, jnp.minimum(hi, n_partial), functools.partial(body, masked=True),
                        init)
  o, m, l = lax.fori_loop(jnp.maximum(lo, n_partial), hi, functools.partial(body, masked=False),
                          carry)
  # A row that saw no allowed key keeps m <= _NEG * c: zero output, lse 0 (so p = 0 in
  # bwd); in a part of a split list, lse _NEG (no weight when the parts are merged).
  empty = m <= 0.5 * _NEG * qk_scale
  l = jnp.where(empty, 1.0, l)
  o_ref[...] = jnp.where(empty[:, None], 0.0, o / l[:, None]).astype(o_ref.dtype)
  lse_ref[...] = jnp.where(empty, 0.0 if splits == 1 else _NEG, m + jnp.log2(l))


def _row_delta(o, do):
  # delta = rowsum(o * dO) of a tile's query rows, in float32 (FlashAttention-2, Alg. 2 line 4).
  return jnp.sum(o.astype(jnp.float32) * do.astype(jnp.float32), axis=1)


def _dq_kernel(list_ref, k_end_ref, q_start_ref, q_end_ref, q_ref, k_ref, v_ref, do_ref,
               lse_ref, o_ref, dq_ref, delta_ref, *, scale: float, bq: int, bk: int):
  # Also writes delta = rowsum(o * dO) of its tile, which the dK/dV kernel reads for every
  # query tile.
  i = pl.program_id(0)
  q, do = q_ref[...], do_ref[...]
  delta = _row_delta(o_ref[...], do)
  delta_ref[...] = delta
  lse, k_end = lse_ref[...], k_end_ref[...]
  rows = i * bq + jnp.arange(bq)
  qk_scale = scale * _LOG2E

  def body(t, dq, masked: bool):
    j = list_ref[t + 2]
    start = pl.multiple_of(j * bk, bk)
    cols = pl.ds(start, bk)
    k = k_ref[cols, :]
    s = _dot(q, k, "nt")
    if masked:
      mask = _tile_mask(rows, start + jnp.arange(bk), k_end, q_start_ref[cols],
                        q_end_ref[cols])
      s = jnp.where(mask, s, _NEG)
    p = jnp.exp2(s * qk_scale - lse[:, None])          # the scale as one FMA per score
    ds = p * (_dot(do, v_ref[cols, :], "nt") - delta[:, None])
    return dq + _dot(ds.astype(k.dtype), k, "nn")

  n_partial = list_ref[1]
  dq = lax.fori_loop(0, n_partial, functools.partial(body, masked=True),
                     jnp.zeros(q.shape, jnp.float32))
  dq = lax.fori_loop(n_partial, list_ref[0], functools.partial(body, masked=False), dq)
  dq_ref[...] = (dq * scale).astype(dq_ref.dtype)


def _delta_kernel(o_ref, do_ref, delta_ref):
  # delta of one query head's rows, for the dK/dV kernel.
  delta_ref[...] = _row_delta(o_ref[...], do_ref[...])


def _dq_from_ds_kernel(list_ref, k_ref, ds_ref, dq_ref, *, scale: float, bk: int):
  # dQ of a [bq] query tile as the sum over its list of dS_ij K_j, with each dS^T tile
  # [bk, bq] read from the slot the dK/dV kernel stored it in (the list's second half):
  # one matmul per tile, no recomputed scores.
  n_tiles = (list_ref.shape[0] - 2) // 2

  def body(t, dq):
    start = pl.multiple_of(list_ref[t + 2] * bk, bk)
    ds_t = ds_ref[list_ref[t + 2 + n_tiles]]                              # [bk, bq]
    k = k_ref[pl.ds(start, bk), :]
    return dq + _dot(ds_t.astype(k.dtype), k, "tn")

  dq = lax.fori_loop(0, list_ref[0], body, jnp.zeros(dq_ref.shape, jnp.float32))
  dq_ref[...] = (dq * scale).astype(dq_ref.dtype)


def _dkv_kernel(list_ref, k_end_ref, q_start_ref, q_end_ref, q_ref, k_ref, v_ref, do_ref,
                lse_ref, delta_ref, *refs, scale: float, bq: int, bk: int, split: bool,
                key_major: bool, group: int, store_ds: bool, dk_from_ds: bool):
  # With ``split``, refs = (q part, dO part, dK part, dV part): this program's slice of E.
  # ``store_ds`` (key-major, no split): refs end with ds_ref [n_slots, bk, bq] ([group,
  # n_slots, bk, bq] with ``group`` > 1), and each tile's dS^T goes to the slot the list
  # holds after its tiles (``plan._with_ds_slots``), for ``_dq_from_ds_kernel``.
  # ``key_major``: scores and dP as [bk, bq] (k q^T, v dO^T), so every matmul has the key
  # tile as its M dimension and P^T, dS^T need no transpose; else [bq, bk] (q k^T).
  # ``group`` > 1: the query-side refs hold the ``group`` query heads of this program's KV
  # head (q/dO [Lq, group, E], lse/delta [group, Lq]), looped over here, so dK/dV are
  # summed over the group in registers; 1: one query head (q/dO [Lq, E], lse/delta [Lq]).
  # ``dk_from_ds`` (with ``store_ds``): refs = (dV, dS slots); dK is left to
  # ``_dk_from_ds_kernel``, which reads the stored dS tiles, so this program holds one
  # float32 accumulator (dV) instead of two.
  ds_ref = refs[-1] if store_ds else None
  refs = refs[:-1] if store_ds else refs
  if dk_from_ds:
    (dv_ref,), dk_ref = refs, None
    qp_ref, dop_ref = q_ref, do_ref
  else:
    qp_ref, dop_ref, dk_ref, dv_ref = refs if split else (q_ref, do_ref, *refs)
  n_tiles = (list_ref.shape[0] - 2) // 2 if store_ds else 0       # list, then its slots
  j = pl.program_id(0)
  k, v = k_ref[...], v_ref[...]
  q_start, q_end = q_start_ref[...], q_end_ref[...]
  cols = j * bk + jnp.arange(bk)
  qk_scale = scale * _LOG2E
  # Tiles are [bk, bq] key-major, [bq, bk] else: per-query vectors (lse, delta) broadcast
  # along the query axis, and P^T dO, dS^T Q contract the tile's query axis with dO's, Q's.
  per_query = (lambda x: x[None, :]) if key_major else (lambda x: x[:, None])
  acc = "nn" if key_major else "tn"
  rows_of = (lambda ref, h, r: ref[r, h, :]) if group > 1 else (lambda ref, h, r: ref[r, :])
  vec_of = (lambda ref, h, r: ref[h, r]) if group > 1 else (lambda ref, h, r: ref[r])

  def body(t, carry, h, masked: bool):
    dk, dv = carry
    i = list_ref[t + 2]
    start = pl.multiple_of(i * bq, bq)
    rows = pl.ds(start, bq)
    q, do = rows_of(q_ref, h, rows), rows_of(do_ref, h, rows)
    qp, dop = (rows_of(qp_ref, h, rows), rows_of(dop_ref, h, rows)) if split else (q, do)
    lse, delta = vec_of(lse_ref, h, rows), vec_of(delta_ref, h, rows)
    s = _dot(k, q, "nt") if key_major else _dot(q, k, "nt")
    if masked:
      mask = _tile_mask(start + jnp.arange(bq), cols, k_end_ref[rows], q_start, q_end,
                        transposed=key_major)
      s = jnp.where(mask, s, _NEG)
    p = jnp.exp2(s * qk_scale - per_query(lse))
    dv = dv + _dot(p.astype(do.dtype), dop, acc)
    dp = _dot(v, do, "nt") if key_major else _dot(do, v, "nt")
    ds = (p * (dp - per_query(delta))).astype(q.dtype)
    if store_ds and group > 1:
      ds_ref[h, list_ref[t + 2 + n_tiles]] = ds
    elif store_ds:
      ds_ref[list_ref[t + 2 + n_tiles]] = ds
    if not dk_from_ds:
      dk = dk + _dot(ds, qp, acc)
    return dk, dv

  n_partial = list_ref[1]

  def head(h, carry):
    carry = lax.fori_loop(0, n_partial, functools.partial(body, h=h, masked=True), carry)
    return lax.fori_loop(n_partial, list_ref[0], functools.partial(body, h=h, masked=False),
                         carry)

  zeros = jnp.zeros(dv_ref.shape, jnp.float32)                      # [bk, E / splits]
  init = (None if dk_from_ds else zeros, zeros)
  dk, dv = lax.fori_loop(0, group, head, init) if group > 1 else head(0, init)
  if not dk_from_ds:
    dk_ref[...] = (dk * scale).astype(dk_ref.dtype)
  dv_ref[...] = dv.astype(dv_ref.dtype)


def _dk_from_ds_kernel(list_ref, q_ref, ds_ref, dk_ref, *, scale: float, bq: int, group: int):
  # dK of a [bk] key tile as the sum over its list (the dK/dV kernel's, with its dS slots)
  # and over the ``group`` query heads of its KV head (or of its share of them, with
  # ``dk_ds_head_splits``) of dS^T_ij Q_i: one matmul per tile pair and head, the dS^T
  # tile [bk, bq] read from the slot the dK/dV kernel stored it in.
  # group > 1: q [Lq, group, E], dS slots [group, n_slots, bk, bq]; 1: [Lq, E], [n_slots, bk, bq].
  n_tiles = (list_ref.shape[0] - 2) // 2
  q_of = (lambda h, r: q_ref[r, h, :]) if group > 1 else (lambda h, r: q_ref[r, :])
  ds_of = (lambda h, s: ds_ref[h, s]) if group > 1 else (lambda h, s: ds_ref[s])

  def body(t, dk, h):
    rows = pl.ds(pl.multiple_of(list_ref[t + 2] * bq, bq), bq)
    return dk + _dot(ds_of(h, list_ref[t + 2 + n_tiles]), q_of(h, rows), "nn")

  def head(h, dk):
    return lax.fori_loop(0, list_ref[0], functools.partial(body, h=h), dk)

  zeros = jnp.zeros(dk_ref.shape, jnp.float32)
  dk = lax.fori_loop(0, group, head, zeros) if group > 1 else head(0, zeros)
  dk_ref[...] = (dk * scale).astype(dk_ref.dtype)


def _sum_head_partials(x: at.Float[at.Array, "B L H E"], kv_heads: int, dtype
                       ) -> at.Float[at.Array, "B L Hkv E"]:
  """Partials of ``kv_heads`` KV heads, H / kv_heads consecutive ones each, summed per KV
  head (in float32) and cast to ``dtype``."""
  b, length, h, e = x.shape
  return x.reshape(b, length, kv_heads, h // kv_heads, e).sum(3).astype(dtype)


def _params(num_warps, num_stages):
  cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")
  return cls(num_warps=num_warps, num_stages=num_stages)


def _fwd_call(cfg: _Config, q, k, v, k_end, q_start, q_end, rows):
  """(o [B, Lq, Hq, E] in q's dtype, lse [B, Hq, Lq] float32, base 2). With
  ``fwd_key_splits`` = S > 1, S programs share each (q tile, head)'s k tiles and
  ``_combine_parts`` merges their outputs."""
  bs = cfg.blocks
  b, lq, hq, e = q.shape
  lk = k.shape[1]
  bq, bk, g, ns = bs.block_q, bs.block_k, cfg.groups, bs.fwd_key_splits
  nk1 = rows.shape[-1]
  # Grid axis 2 counts (head, part) pairs: head = h // ns, part = h % ns.
  head = lambda h: lax.div(h, ns)
  if ns == 1:
    out_specs = [pl.BlockSpec((None, bq, None, e), lambda i, z, h: (z, i, h, 0)),
                 pl.BlockSpec((None, None, bq), lambda i, z, h: (z, h, i))]
    out_shape = [jax.ShapeDtypeStruct(q.shape, q.dtype),
                 jax.ShapeDtypeStruct((b, hq, lq), jnp.float32)]
  else:
    out_specs = [pl.BlockSpec((None, None, bq, None, e),
                              lambda i, z, h: (z, lax.rem(h, ns), i, head(h), 0)),
                 pl.BlockSpec((None, None, None, bq),
                              lambda i, z, h: (z, lax.rem(h, ns), head(h), i))]
    out_shape = [jax.ShapeDtypeStruct((b, ns, lq, hq, e), jnp.float32),
                 jax.ShapeDtypeStruct((b, ns, hq, lq), jnp.float32)]
  o, lse = pl.pallas_call(
      functools.partial(_fwd_kernel, scale=cfg.scale, bq=bq, bk=bk, splits=ns),
      grid=(lq // bq, b, hq * ns),
      in_specs=[
          pl.BlockSpec((None, None, nk1), lambda i, z, h: (z, i, 0)),
          pl.BlockSpec((None, bq), lambda i, z, h: (z, i)),
          pl.BlockSpec((None, lk), lambda i, z, h: (z, 0)),
          pl.BlockSpec((None, lk), lambda i, z, h: (z, 0)),
          pl.BlockSpec((None, bq, None, e), lambda i, z, h: (z, i, head(h), 0)),
          pl.BlockSpec((None, lk, None, e), lambda i, z, h: (z, 0, lax.div(head(h), g), 0)),
          pl.BlockSpec((None, lk, None, e), lambda i, z, h: (z, 0, lax.div(head(h), g), 0)),
      ],
      out_specs=out_specs,
      out_shape=out_shape,
      compiler_params=_params(bs.num_warps, bs.num_stages),
      interpret=cfg.interpret,
      name="block_sparse_fwd",
  )(rows, k_end, q_start, q_end, q, k, v)
  return (o, lse) if ns == 1 else _combine_parts(o, lse, q.dtype)


def _delta_call(cfg: _Config, o, do) -> at.Float[at.Array, "B Hq Lq"]:
  """delta = rowsum(o * dO) [B, Hq, Lq] (float32, like lse) for the dK/dV kernel
  (``BlockSizes.delta_kernel``): one program per (q tile, batch, head) reads its rows
  once and writes them in the kernels' [B, Hq, Lq] order."""
  b, lq, hq, e = o.shape
  bq = cfg.blocks.block_q_dkv
  rows = pl.BlockSpec((None, bq, None, e), lambda i, z, h: (z, i, h, 0))
  return pl.pallas_call(
      _delta_kernel,
      grid=(lq // bq, b, hq),
      in_specs=[rows, rows],
      out_specs=pl.BlockSpec((None, None, bq), lambda i, z, h: (z, h, i)),
      out_shape=jax.ShapeDtypeStruct((b, hq, lq), jnp.float32),
      name="block_sparse_delta",
      compiler_params=_params(4, 1),
      interpret=cfg.interpret,
  )(o, do)


def _combine_parts(o_parts: at.Float[at.Array, "B S Lq Hq E"], lse_parts: at.Float[at.Array, "B S Hq Lq"],
                   dtype) -> tuple[at.Float[at.Array, "B Lq Hq E"], at.Float[at.Array, "B Hq Lq"]]:
  """One softmax from S parts over disjoint key sets: each part's output weighted by
  2^(lse_part - lse), lse = log2 sum_parts 2^lse_part. Rows no part saw: zeros, lse 0."""
  m = lse_parts.max(axis=1)                                          # [B, Hq, Lq]
  empty = m <= 0.5 * _NEG
  w = jnp.exp2(lse_parts - m[:, None])
  total = w.sum(axis=1)
  o = jnp.einsum("BSHQ,BSQHE->BQHE", w / total[:, None], o_parts)
  return o.astype(dtype), jnp.where(empty, 0.0, m + jnp.log2(total))


def _bwd_call(cfg: _Config, q, k, v, k_end, q_start, q_end, dq_rows, dkv_cols, o, lse, do):
  bs = cfg.blocks
  b, lq, hq, e = q.shape
  lk, hkv = k.shape[1], k.shape[2]
  g = cfg.groups
  launch = dict(interpret=cfg.interpret)
  # A dQ program's whole K (and V) sequence of its query head's KV head.
  kv_whole = pl.BlockSpec((None, lk, None, e), lambda i, z, h: (z, 0, lax.div(h, g), 0))

  if bs.takes_dq_from_ds:   # dq comes after dK/dV, from its dS tiles; delta first
    delta = (_delta_call(cfg, o, do) if bs.delta_kernel else
             jnp.einsum("blhe,blhe->bhl", o.astype(jnp.float32), do.astype(jnp.float32)))
  else:
    bq, bk = bs.block_q_dq, bs.block_k_dq
    rows = dq_rows
    q_rows = pl.BlockSpec((None, bq, None, e), lambda i, z, h: (z, i, h, 0))
    q_vec = pl.BlockSpec((None, None, bq), lambda i, z, h: (z, h, i))
    # dq, and delta [B, Hq, Lq] (float32, like lse) for the dK/dV kernel.
    dq, delta = pl.pallas_call(
        functools.partial(_dq_kernel, scale=cfg.scale, bq=bq, bk=bk),
        grid=(lq // bq, b, hq),
        in_specs=[
            pl.BlockSpec((None, None, rows.shape[-1]), lambda i, z, h: (z, i, 0)),
            pl.BlockSpec((None, bq), lambda i, z, h: (z, i)),
            pl.BlockSpec((None, lk), lambda i, z, h: (z, 0)),
            pl.BlockSpec((None, lk), lambda i, z, h: (z, 0)),
            q_rows,
            kv_whole, kv_whole,
            q_rows, q_vec, q_rows,
        ],
        out_specs=[q_rows, q_vec],
        out_shape=[jax.ShapeDtypeStruct(q.shape, q.dtype),
                   jax.ShapeDtypeStruct((b, hq, lq), jnp.float32)],
        name="block_sparse_dq",
        # 4-byte inputs: one stage (3 stages of 128x64 tiles at E=128 in float32 asked for
        # 289 KB of shared memory against an H100's 227 KB).
        compiler_params=_params(bs.num_warps_bwd, bs.num_stages_bwd if q.dtype.itemsize < 4 else 1),
        **launch,
    )(rows, k_end, q_start, q_end, q, k, v, do, lse, o)

  bq, bk, ns = bs.block_q_dkv, bs.block_k_dkv, bs.dkv_splits
  cols = dkv_cols
  # One program per (k tile, batch, head, part of E); grid axis 2 counts (head, part)
  # pairs: head = h // ns, part = h % ns. With ``dkv_group_loop`` the head is a KV head
  # whose g query heads the program loops over; else a query head, and with GQA each
  # program writes its own partial sum, summed by XLA below.
  grouped = bs.dkv_group_loop and g > 1
  head = lambda h: lax.div(h, ns)
  kv_head = head if grouped else (lambda h: lax.div(head(h), g))
  ep = e // ns
  qh = g if grouped else None                        # query heads in a program's blocks
  q_spec = lambda width: pl.BlockSpec((None, lq, qh, width),
                                      lambda j, z, h: (z, 0, head(h), lax.rem(h, ns) if width < e else 0))
  vec_spec = pl.BlockSpec((None, qh, lq) if grouped else (None, None, lq),
                          lambda j, z, h: (z, head(h), 0))
  kv_spec = pl.BlockSpec((None, bk, None, e), lambda j, z, h: (z, j, kv_head(h), 0))
  out_heads = hkv if grouped else hq
  part = jnp.float32 if g > 1 and not grouped else k.dtype
  n_slots = (lq // bq) * (lk // bk)            # one per tile pair: a bound on the active ones
  ds_out = ([], [])
  if bs.takes_dq_from_ds:                      # dS^T slots of each query head (of the group)
    ds_out = ([pl.BlockSpec((None, qh, n_slots, bk, bq), lambda j, z, h: (z, h, 0, 0, 0))],
              [jax.ShapeDtypeStruct((b, hq, n_slots, bk, bq), q.dtype)])
  dk_from_ds = bs.takes_dk_from_ds
  n_grads = 1 if dk_from_ds else 2             # (dV) or (dK, dV)
  outs = pl.pallas_call(
      functools.partial(_dkv_kernel, scale=cfg.scale, bq=bq, bk=bk, split=ns > 1,
                        key_major=bs.dkv_key_major, group=g if grouped else 1,
                        store_ds=bs.takes_dq_from_ds, dk_from_ds=dk_from_ds),
      grid=(lk // bk, b, out_heads * ns),
      in_specs=[
          pl.BlockSpec((None, None, cols.shape[-1]), lambda j, z, h: (z, j, 0)),
          pl.BlockSpec((None, lq), lambda j, z, h: (z, 0)),
          pl.BlockSpec((None, bk), lambda j, z, h: (z, j)),
          pl.BlockSpec((None, bk), lambda j, z, h: (z, j)),
          q_spec(e), kv_spec, kv_spec, q_spec(e), vec_spec, vec_spec,
      ] + ([q_spec(ep)] * 2 if ns > 1 else []),
      out_specs=[pl.BlockSpec((None, bk, None, ep),
                              lambda j, z, h: (z, j, head(h), lax.rem(h, ns)))] * n_grads
                + ds_out[0],
      out_shape=[jax.ShapeDtypeStruct((b, lk, out_heads, e), part)] * n_grads + ds_out[1],
      name="block_sparse_dkv",
      compiler_params=_params(*bs.dkv_launch),
      **launch,
  )(cols, k_end, q_start, q_end, q, k, v, do, lse, delta, *((q, do) if ns > 1 else ()))
  dv, ds = outs[n_grads - 1], (outs[n_grads] if bs.takes_dq_from_ds else None)
  partials = g > 1 and not grouped             # dK/dV: a float32 partial per query head
  if dk_from_ds:
    # One program per (k tile, batch, KV head, share of its query heads), summing over its
    # query heads' dS tiles; grid axis 2 counts (KV head, share) pairs, h = kv * S + share,
    # so share h's query heads are the h-th block of g / S along q's head axis.
    splits = bs.dk_ds_splits(g)
    gp = g // splits
    gs = gp if gp > 1 else None
    dk = pl.pallas_call(
        functools.partial(_dk_from_ds_kernel, scale=cfg.scale, bq=bq, group=gp),
        grid=(lk // bk, b, hkv * splits),
        in_specs=[
            pl.BlockSpec((None, None, cols.shape[-1]), lambda j, z, h: (z, j, 0)),
            pl.BlockSpec((None, lq, gs, e), lambda j, z, h: (z, 0, h, 0)),
            pl.BlockSpec((None, gs, n_slots, bk, bq), lambda j, z, h: (z, h, 0, 0, 0)),
        ],
        out_specs=pl.BlockSpec((None, bk, None, e), lambda j, z, h: (z, j, h, 0)),
        out_shape=jax.ShapeDtypeStruct((b, lk, hkv * splits, e),
                                       jnp.float32 if splits > 1 else k.dtype),
        name="block_sparse_dk_from_ds",
        compiler_params=_params(*bs.dk_ds_launch),
        **launch,
    )(cols, q, ds)
    if splits > 1:
      dk = _sum_head_partials(dk, hkv, k.dtype)
  else:
    dk = _sum_head_partials(outs[0], hkv, k.dtype) if partials else outs[0]
  if partials:
    dv = _sum_head_partials(dv, hkv, v.dtype)
  if bs.takes_dq_from_ds:
    # The dK/dV tiling's rows, each with its tiles' dS slots (``plan._with_ds_slots``).
    dq = pl.pallas_call(
        functools.partial(_dq_from_ds_kernel, scale=cfg.scale, bk=bk),
        grid=(lq // bq, b, hq),
        in_specs=[
            pl.BlockSpec((None, None, dq_rows.shape[-1]), lambda i, z, h: (z, i, 0)),
            kv_whole,
            pl.BlockSpec((None, None, n_slots, bk, bq), lambda i, z, h: (z, h, 0, 0, 0)),
        ],
        out_specs=pl.BlockSpec((None, bq, None, e), lambda i, z, h: (z, i, h, 0)),
        out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
        name="block_sparse_dq_from_ds",
        compiler_params=_params(*bs.dq_ds_launch),
        **launch,
    )(dq_rows, k, ds)
  return dq, dk, dv


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _flash(cfg: _Config, q, k, v, k_end, q_start, q_end, fwd_rows, dq_rows, dkv_cols):
  return _fwd_call(cfg, q, k, v, k_end, q_start, q_end, fwd_rows)[0]


def _flash_fwd(cfg, q, k, v, k_end, q_start, q_end, fwd_rows, dq_rows, dkv_cols):
  """The output and the backward's residuals. The output, the logsumexp, k and v carry
  ``ATTENTION_RESIDUAL``, which remat policy ``attention_saveable`` keeps, so no backward
  re-runs this forward (the output is named too: the layer's recomputed out-projection
  reads it). q carries ``ATTENTION_QUERY``, kept only by ``attention_q_saveable``: with
  grouped KV heads it is the largest residual, and its projection a small part of the
  layer."""
  o, lse = _fwd_call(cfg, q, k, v, k_end, q_start, q_end, fwd_rows)
  k, v, o, lse = (checkpoint_name(a, ATTENTION_RESIDUAL) for a in (k, v, o, lse))
  q = checkpoint_name(q, ATTENTION_QUERY)
  return o, (q, k, v, k_end, q_start, q_end, dq_rows, dkv_cols, o, lse)


def _flash_bwd(cfg, res, do):
  q, k, v, k_end, q_start, q_end, dq_rows, dkv_cols, o, lse = res
  if cfg.backward == "xla":
    ref = functools.partial(reference.ranges_reference, scale=cfg.scale)
    dq, dk, dv = jax.vjp(lambda a, b_, c: ref(a, b_, c, k_end, q_start, q_end),
                         q, k, v)[1](do)
  else:
    dq, dk, dv = _bwd_call(cfg, q, k, v, k_end, q_start, q_end, dq_rows, dkv_cols, o, lse, do)
  return dq, dk, dv, None, None, None, None, None, None


_flash.defvjp(_flash_fwd, _flash_bwd)


# ----------------------------------------------------------------------------- wrapper

@jax.custom_vjp
def _gather_rows(x, perm, inv):
  """x[b, perm[b, i]] along axis 1; its transpose is the gather by ``inv`` (no scatter)."""
  return jnp.take_along_axis(x, perm[:, :, None, None], axis=1)


def _gather_rows_fwd(x, perm, inv):
  return _gather_rows(x, perm, inv), (perm, inv)


def _gather_rows_bwd(res, g):
  perm, inv = res
  return _gather_rows(g, inv, perm), None, None


_gather_rows.defvjp(_gather_rows_fwd, _gather_rows_bwd)


def _permute(x, perm, inv, identity: bool):
  # No lax.cond on a run-time flag: on a GPU its identity branch copies x whole and each
  # cond adds a predicate kernel and a gap (2026-12-24, RESULTS.md).
  return x if identity else _gather_rows(x, perm, inv)


def _check_inputs(q, k, v, q_layout, k_layout, blocks, scale):
  common.check_shapes("block_sparse.attend", q, k, v, q_layout, k_layout)
  if not q.dtype == k.dtype == v.dtype or q.dtype not in (jnp.bfloat16, jnp.float16,
                                                          jnp.float32):
    raise ValueError(f"block_sparse.attend: q/k/v dtypes {q.dtype}/{k.dtype}/{v.dtype} must "
                     "be one of bfloat16, float16, float32 and all equal")
  sizes = dataclasses.astuple(blocks)[:6]
  if any(s < 16 or s & (s - 1) for s in sizes):
    raise ValueError(f"block_sparse.attend: block sizes {sizes} must be powers of two >= 16")
  e_p = padded_head_dim(q.shape[-1])
  ns = blocks.dkv_splits
  if ns < 1 or ns & (ns - 1) or e_p // ns < 16:
    raise ValueError(f"block_sparse.attend: dkv_splits={ns} must be a power of two that "
                     f"leaves parts of >= 16 of the padded head dim {e_p}")
  if not scale > 0:
    raise ValueError(f"block_sparse.attend: scale={scale} must be > 0 (the kernels take the "
                     "row max of unscaled scores)")
  if blocks.fwd_key_splits < 1:
    raise ValueError(f"block_sparse.attend: fwd_key_splits={blocks.fwd_key_splits} must be >= 1 "
                     "(1 = one program per query tile and head)")


class Saved(NamedTuple):
  """What one ``attend`` call's backward reads, in the kernels' order (range order, lengths
  padded to whole tiles, E to a power of two): q [B, Lq_p, Hq, E_p], k and v [B, Lk_p,
  Hkv, E_p], the output o [B, Lq_p, Hq, E_p] and the log-sum-exp lse [B, Hq, Lq_p]
  (float32, base 2). ``attend_saving`` returns it, ``attend_from_saved`` reads it."""
  q: at.Float[at.Array, "B Lqp Hq Ep"]
  k: at.Float[at.Array, "B Lkp Hkv Ep"]
  v: at.Float[at.Array, "B Lkp Hkv Ep"]
  o: at.Float[at.Array, "B Lqp Hq Ep"]
  lse: at.Float[at.Array, "B Hq Lqp"]


def _setup(q, k, v, q_layout, k_layout, block_sizes, scale, interpret, backward, plan
           ) -> tuple[_Config, Plan]:
  """The kernels' static configuration and the plan (made here unless given) of one call,
  after checking the inputs."""
  platform = jax.default_backend()
  if platform == "tpu":
    raise NotImplementedError(
        "block_sparse.attend runs Triton kernels, not on TPU; use attention backend "
        "'splash', 'xla' or 'chunked' there")
  if backward not in ("pallas", "xla"):
    raise ValueError(f"block_sparse.attend: backward={backward!r}, valid: 'pallas', 'xla'")
  layouts = q_layout, k_layout      # as given: numpy ones tell make_plan their order
  q_layout = tuple(jnp.asarray(a) for a in q_layout)
  k_layout = tuple(jnp.asarray(a) for a in k_layout)
  e = q.shape[-1]
  blocks = block_sizes or BlockSizes.for_head_dim(e)
  scale = float(e ** -0.5 if scale is None else scale)
  _check_inputs(q, k, v, q_layout, k_layout, blocks, scale)
  interpret = platform != "gpu" if interpret is None else interpret
  cfg = _Config(blocks=blocks, scale=scale, groups=q.shape[2] // k.shape[2],
                interpret=bool(interpret), backward=backward)
  plan = make_plan(*layouts, blocks) if plan is None else plan
  if not plan_fits(plan, blocks):
    raise ValueError(f"block_sparse.attend: the plan (tile lists {plan.fwd_rows.shape}, "
                     f"{plan.dkv_cols.shape} over {plan.k_end.shape[1]} padded queries) was "
                     f"made for other blocks than {blocks}; pass the block_sizes the plan "
                     "was made with")
  return cfg, plan


def _kernel_operands(q, k, v, plan: Plan):
  """q, k, v sorted into range order and padded to the plan's whole tiles and E to a
  power of two (the kernels' operands)."""
  qs = _permute(q, plan.q_perm, plan.q_inv, plan.q_id)
  ks = _permute(k, plan.k_perm, plan.k_inv, plan.k_id)
  vs = _permute(v, plan.k_perm, plan.k_inv, plan.k_id)
  lq_p, lk_p = plan.k_end.shape[1], plan.q_start.shape[1]
  e_p = padded_head_dim(q.shape[-1])
  qs = common.pad_to(common.pad_to(qs, 1, lq_p), 3, e_p)
  ks = common.pad_to(common.pad_to(ks, 1, lk_p), 3, e_p)
  vs = common.pad_to(common.pad_to(vs, 1, lk_p), 3, e_p)
  return qs, ks, vs


def _output(o, plan: Plan, lq: int, e: int):
  """The kernels' padded, range-ordered output back in the queries' order and shape."""
  return _permute(o[:, :lq, :, :e], plan.q_inv, plan.q_perm, plan.q_id)


def attend(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    q_layout: Layout,
    k_layout: Layout,
    *,
    block_sizes: BlockSizes | None = None,
    scale: float | None = None,
    interpret: bool | None = None,
    backward: str = "pallas",
    plan: Plan | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Block-causal GQA attention of ``q`` over ``k, v`` with the block-sparse kernel.

  Any memory order and any Lq, Lk (the tokens are sorted into range order and back).
  ``interpret`` defaults to True off GPU; ``backward="xla"`` differentiates the dense
  range reference instead of the Pallas backward kernels (a debugging oracle);
  ``plan``: ``make_plan`` of the same layouts and blocks, when the caller reuses it
  across calls (built here otherwise).
  """
  cfg, plan = _setup(q, k, v, q_layout, k_layout, block_sizes, scale, interpret, backward, plan)
  qs, ks, vs = _kernel_operands(q, k, v, plan)
  o = _flash(cfg, qs, ks, vs, plan.k_end, plan.q_start, plan.q_end, plan.fwd_rows,
             plan.dq_rows, plan.dkv_cols)
  return _output(o, plan, q.shape[1], q.shape[-1])


def attend_saving(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    q_layout: Layout,
    k_layout: Layout,
    *,
    block_sizes: BlockSizes | None = None,
    scale: float | None = None,
    interpret: bool | None = None,
    backward: str = "pallas",
    plan: Plan | None = None,
) -> tuple[at.Float[at.Array, "B Lq Hq E"], Saved]:
  """``attend``'s output and the ``Saved`` arrays its backward reads, for a caller that
  runs that backward later through ``attend_from_saved`` (a layer loop with a backward
  of its own). A forward only: it is not differentiated. Arguments as ``attend``'s."""
  cfg, plan = _setup(q, k, v, q_layout, k_layout, block_sizes, scale, interpret, backward, plan)
  qs, ks, vs = _kernel_operands(q, k, v, plan)
  o, lse = _fwd_call(cfg, qs, ks, vs, plan.k_end, plan.q_start, plan.q_end, plan.fwd_rows)
  return _output(o, plan, q.shape[1], q.shape[-1]), Saved(qs, ks, vs, o, lse)


def attend_from_saved(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    saved: Saved,
    q_layout: Layout,
    k_layout: Layout,
    *,
    block_sizes: BlockSizes | None = None,
    scale: float | None = None,
    interpret: bool | None = None,
    backward: str = "pallas",
    plan: Plan | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """``attend(q, k, v, ...)`` read from ``saved`` (``attend_saving`` of the same q, k, v,
  layouts and blocks) without running the forward kernel: the output is ``saved``'s,
  and the gradients with respect to q, k and v are the backward kernels' on ``saved``,
  as ``attend``'s are. The values of q, k and v are not read, so whatever computes them
  only for this call is dead code. ``saved`` gets no gradient."""
  cfg, plan = _setup(q, k, v, q_layout, k_layout, block_sizes, scale, interpret, backward, plan)
  qs, ks, vs = _kernel_operands(q, k, v, plan)
  o = _replay(cfg, qs, ks, vs, saved, plan.k_end, plan.q_start, plan.q_end, plan.dq_rows,
              plan.dkv_cols)
  return _output(o, plan, q.shape[1], q.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _replay(cfg: _Config, q, k, v, saved: Saved, k_end, q_start, q_end, dq_rows, dkv_cols):
  del cfg, q, k, v, k_end, q_start, q_end, dq_rows, dkv_cols
  return saved.o


def _replay_fwd(cfg, q, k, v, saved, k_end, q_start, q_end, dq_rows, dkv_cols):
  del cfg, q, k, v
  return saved.o, (saved, k_end, q_start, q_end, dq_rows, dkv_cols)


def _replay_bwd(cfg, res, do):
  saved, k_end, q_start, q_end, dq_rows, dkv_cols = res
  dq, dk, dv = _flash_bwd(cfg, (saved.q, saved.k, saved.v, k_end, q_start, q_end, dq_rows,
                                dkv_cols, saved.o, saved.lse), do)[:3]
  return dq, dk, dv, None, None, None, None, None, None


_replay.defvjp(_replay_fwd, _replay_bwd)
