"""Split-key ("flash decoding") attention for queries against a long KV cache.

``attend(q, k, v, q_layout, k_layout)`` is the ``decode`` backend of
``reflective_jax.model.attention.attend``, made for inference over the K-frame cache:
the cached denoising step (C query tokens of one action chunk against the cache plus
the chunk's own keys) and the cache's advance (one frame's new tokens against the
cache). There the block-sparse kernel runs one program per (query tile, batch, query
head), each walking every key tile in turn: few programs for few queries, so the
latency grows with K. Here (shapes: q [B,Lq,Hq,E], k/v [B,Lk,Hkv,E], G = Hq/Hkv):

1. **Rows.** A tile is T query tokens (a power of two: Lq rounded up, at most
   ``rows_per_tile / G``, and G * T >= 16) times the G query heads sharing a key head,
   ``R = T * G`` rows read straight from q as [T, G, E] (token-major rows), so one
   program serves a whole GQA group and the matmuls are R x E by E x bk.
2. **Splits.** Keys are cut into splits of ``keys_per_split`` (a multiple of
   ``block_k``); the grid is (B, Hkv, query tiles, splits), so the programs of one step
   run side by side on the SMs and the time per program does not grow with K.
3. **Mask.** Each tile's mask is the rule table itself (``masks.block_causal_mask``,
   gather-free) on the rows' and keys' (frame id, role): exact for any layout, never a
   dense Lq x Lk array, PAD keys and rows masked.
4. **Merge.** Every split writes its unnormalised output, row max and row sum (base 2,
   float32); a second kernel, one program per (token, query head, slice of E), merges
   them into the output in q's layout and dtype. With a single split the first kernel
   writes the output itself: two kernels per call at most, whatever the number of
   splits, and no transpose around them. Rows that see no key give zeros.

Forward only (inference): differentiating it raises. On GPU the Triton lowering needs E
and G to be powers of two; off GPU it runs in Pallas interpret mode.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from reflective_jax import array_typing as at
from reflective_jax.kernels import common
from reflective_jax.model import masks

Layout = tuple[at.Int[at.Array, "B L"], at.Int[at.Array, "B L"]]
_NEG = -1e30
_LOG2E = math.log2(math.e)


@dataclasses.dataclass(frozen=True)
class DecodeBlocks:
  """block_k: keys per tile (a power of two >= 16); keys_per_split: keys per program (a
  multiple of block_k); rows_per_tile: the most query rows (query tokens x G heads) one
  program holds (a power of two >= 16); Triton launch parameters of the split kernel, and
  merge_warps of the merge kernel, whose programs each hold at most merge_elements
  float32 values of the splits' outputs (a power of two: [splits, E / n] blocks)."""
  block_k: int = 64
  keys_per_split: int = 256
  num_warps: int = 4
  num_stages: int = 2
  rows_per_tile: int = 128
  merge_warps: int = 4
  merge_elements: int = 4096

  # The tile fields in the order benchmarks read and write them (``kv_cache.py
  # --decode-blocks``, ``decode_kernel.py --candidates``).
  TILE_FIELDS: ClassVar[tuple[str, ...]] = ("block_k", "keys_per_split", "rows_per_tile", "num_warps")

  def tiles(self) -> tuple[int, ...]:
    """The ``TILE_FIELDS`` values."""
    return tuple(getattr(self, f) for f in self.TILE_FIELDS)

  def with_tiles(self, *values: int) -> "DecodeBlocks":
    """A copy with the first ``len(values)`` ``TILE_FIELDS`` set to ``values``."""
    if not 1 <= len(values) <= len(self.TILE_FIELDS):
      raise ValueError(f"DecodeBlocks.with_tiles takes 1 to {len(self.TILE_FIELDS)} values "
                       f"({', '.join(self.TILE_FIELDS)}), got {len(values)}")
    return dataclasses.replace(self, **dict(zip(self.TILE_FIELDS, values)))

  def queries_per_tile(self, lq: int, g: int) -> int:
    """T: query tokens per tile for ``lq`` queries in groups of ``g`` heads."""
    most = max(1, self.rows_per_tile // g)
    return max(min(_pow2(lq, 1), 1 << (most.bit_length() - 1)), _pow2(-(-16 // g), 1))


DEFAULT_BLOCKS = DecodeBlocks()   # what ``attend`` uses without ``blocks=`` (benchmarks tune it)


def _pow2(n: int, floor: int = 16) -> int:
  return max(floor, 1 << (n - 1).bit_length())


def _pad_layout(layout: Layout, n: int) -> Layout:
  """(frame ids, roles) [B, L] padded to [B, n]: frame 0, role PAD (seen by no rule)."""
  frame, role = layout
  return common.pad_to(frame, 1, n), common.pad_to(role, 1, n, int(masks.Role.PAD))


def _rows(x, g: int):
  """[T, ...] per query token -> [T * G, ...], token i's values in rows i*G .. i*G+G-1 (a
  query tile's rows: token-major, the G heads of a key head side by side)."""
  return jnp.broadcast_to(x[:, None], (x.shape[0], g, *x.shape[1:])).reshape(-1, *x.shape[1:])


def _split_kernel(qf_ref, qr_ref, kf_ref, kr_ref, q_ref, k_ref, v_ref, *out_refs,
                  scale: float, bk: int, tiles: int):
  # q [T, G, E] (one query tile, the G heads of one key head), k/v [tiles*bk, E] of this
  # split; the tokens' and keys' layouts [T], [tiles*bk]. Rows r = i * G + g. Out: with
  # one split the normalised output [T, G, E]; else (o [T, G, E], m [T, G], l [T, G]).
  t, g, e = q_ref.shape
  q = q_ref[...].reshape(t * g, e)
  qf, qr = _rows(qf_ref[...], g), _rows(qr_ref[...], g)
  qk_scale = scale * _LOG2E

  def body(i, carry):
    o, m, l = carry
    cols = pl.ds(pl.multiple_of(i * bk, bk), bk)
    s = lax.dot_general(q, k_ref[cols, :], (((1,), (1,)), ((), ())),
                        preferred_element_type=jnp.float32) * qk_scale      # [R, bk]
    allowed = masks.block_causal_mask(qf, qr, kf_ref[cols], kr_ref[cols])
    s = jnp.where(allowed, s, _NEG)
    m_new = jnp.maximum(m, s.max(axis=1))
    alpha = jnp.exp2(m - m_new)
    p = jnp.where(allowed, jnp.exp2(s - m_new[:, None]), 0.0)
    l = alpha * l + p.sum(axis=1)
    o = alpha[:, None] * o + lax.dot_general(p.astype(v_ref.dtype), v_ref[cols, :],
                                             (((1,), (0,)), ((), ())),
                                             preferred_element_type=jnp.float32)
    return o, m_new, l

  init = (jnp.zeros((t * g, e), jnp.float32), jnp.full((t * g,), _NEG, jnp.float32),
          jnp.zeros((t * g,), jnp.float32))
  o, m, l = lax.fori_loop(0, tiles, body, init)
  if len(out_refs) == 1:           # the only split: normalise here, nothing left to merge
    (out_ref,) = out_refs
    out = o / jnp.where(l > 0, l, 1.0)[:, None]
    out_ref[...] = out.astype(out_ref.dtype).reshape(t, g, e)
    return
  o_ref, m_ref, l_ref = out_refs
  o_ref[...] = o.reshape(t, g, e)
  m_ref[...] = m.reshape(t, g)
  l_ref[...] = l.reshape(t, g)


def _merge_kernel(o_ref, m_ref, l_ref, out_ref, *, n_splits: int):
  # One query head of one token: its splits' o [S2, E], m, l [S2] (S2 = n_splits rounded
  # up to a power of two; the rows past n_splits were never written and are masked out).
  # Weights 2^(m_s - max_s m_s); a row with no allowed key has l = 0 everywhere: zeros.
  valid = lax.broadcasted_iota(jnp.int32, m_ref.shape, 0) < n_splits
  m = jnp.where(valid, m_ref[...], _NEG)
  w = jnp.exp2(m - m.max())              # past n_splits it meets masked l and o only
  total = jnp.sum(w * jnp.where(valid, l_ref[...], 0.0))
  acc = jnp.sum(w[:, None] * jnp.where(valid[:, None], o_ref[...], 0.0), axis=0)
  out_ref[...] = (acc / jnp.where(total > 0, total, 1.0)).astype(out_ref.dtype)


def _check_inputs(q, k, v, q_layout, k_layout, blocks: DecodeBlocks, on_gpu: bool):
  common.check_shapes("decode.attend", q, k, v, q_layout, k_layout)
  hq, e = q.shape[2:]
  bk, split, rows = blocks.block_k, blocks.keys_per_split, blocks.rows_per_tile
  if bk < 16 or bk & (bk - 1) or split % bk:
    raise ValueError(f"decode.attend: block_k={bk} must be a power of two >= 16 and "
                     f"keys_per_split={split} a multiple of it")
  if rows < 16 or rows & (rows - 1):
    raise ValueError(f"decode.attend: rows_per_tile={rows} must be a power of two >= 16")
  if blocks.merge_elements < 1 or blocks.merge_elements & (blocks.merge_elements - 1):
    raise ValueError(f"decode.attend: merge_elements={blocks.merge_elements} must be a power of two")
  g = hq // k.shape[2]
  if on_gpu and (e & (e - 1) or e < 16 or g & (g - 1)):
    raise ValueError(f"decode.attend on GPU needs head dim E={e} and query heads per key "
                     f"head G={g} to be powers of two (E >= 16); use backend 'pallas'")


def attend(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    q_layout: Layout,
    k_layout: Layout,
    *,
    blocks: DecodeBlocks | None = None,
    scale: float | None = None,
    interpret: bool | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Block-causal GQA attention of queries over ``k, v``, tiled over the queries and
  split over the keys. Any memory order of either layout (the mask is the rule table,
  evaluated per tile). Forward only. ``interpret`` defaults to True off GPU."""
  platform = jax.default_backend()
  on_gpu = platform == "gpu" and not interpret
  blocks = blocks or DEFAULT_BLOCKS
  q_layout = tuple(jnp.asarray(a, jnp.int32) for a in q_layout)
  k_layout = tuple(jnp.asarray(a, jnp.int32) for a in k_layout)
  _check_inputs(q, k, v, q_layout, k_layout, blocks, on_gpu)
  interpret = platform != "gpu" if interpret is None else interpret
  b, lq, hq, e = q.shape
  lk, hkv = k.shape[1], k.shape[2]
  g = hq // hkv
  per_tile = blocks.queries_per_tile(lq, g)
  n_tiles = -(-lq // per_tile)
  lq_p = n_tiles * per_tile
  split = min(blocks.keys_per_split, -(-lk // blocks.block_k) * blocks.block_k)
  n_splits = -(-lk // split)
  lk_p = n_splits * split

  # q [B, Lq, Hq, E] read in place as [B, Lq, Hkv, G, E]: a tile is T tokens x G heads.
  qg = common.pad_to(q, 1, lq_p).reshape(b, lq_p, hkv, g, e)
  qf, qr = _pad_layout(q_layout, lq_p)                                       # [B, Lq_p]
  kp, vp = common.pad_to(k, 1, lk_p), common.pad_to(v, 1, lk_p)
  kf, kr = _pad_layout(k_layout, lk_p)
  scale = float(e ** -0.5 if scale is None else scale)
  cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")
  merged = n_splits == 1
  s2 = _pow2(n_splits, 1)
  tile_spec = lambda *block: pl.BlockSpec((None, None, per_tile, None, *block),
                                          lambda z, h, t, s: (z, s, t, h, *(0,) * len(block)))
  if merged:
    out_specs = [pl.BlockSpec((None, per_tile, None, g, e), lambda z, h, t, s: (z, t, h, 0, 0))]
    out_shape = [jax.ShapeDtypeStruct((b, lq_p, hkv, g, e), q.dtype)]
  else:   # the split axis padded to S2 for the merge's power-of-two blocks
    out_specs = [tile_spec(g, e), tile_spec(g), tile_spec(g)]
    out_shape = [jax.ShapeDtypeStruct((b, s2, lq_p, hkv, g, e), jnp.float32),
                 *[jax.ShapeDtypeStruct((b, s2, lq_p, hkv, g), jnp.float32)] * 2]
  parts = pl.pallas_call(
      functools.partial(_split_kernel, scale=scale, bk=blocks.block_k, tiles=split // blocks.block_k),
      grid=(b, hkv, n_tiles, n_splits),
      in_specs=[
          pl.BlockSpec((None, per_tile), lambda z, h, t, s: (z, t)),
          pl.BlockSpec((None, per_tile), lambda z, h, t, s: (z, t)),
          pl.BlockSpec((None, split), lambda z, h, t, s: (z, s)),
          pl.BlockSpec((None, split), lambda z, h, t, s: (z, s)),
          pl.BlockSpec((None, per_tile, None, g, e), lambda z, h, t, s: (z, t, h, 0, 0)),
          pl.BlockSpec((None, split, None, e), lambda z, h, t, s: (z, s, h, 0)),
          pl.BlockSpec((None, split, None, e), lambda z, h, t, s: (z, s, h, 0)),
      ],
      out_specs=out_specs,
      out_shape=out_shape,
      compiler_params=cls(num_warps=blocks.num_warps, num_stages=blocks.num_stages),
      interpret=bool(interpret),
      name="decode_split_attention",
  )(qf, qr, kf, kr, qg, kp, vp)
  if merged:
    out = parts[0]
  else:    # one program per (token, query head, slice of E) merges its splits
    o, m, l = (x.reshape(b, s2, lq_p, hq, *x.shape[5:]) for x in parts)
    # [S2, eb] f32 per program; eb a power of two dividing E (any E in interpret mode)
    eb = math.gcd(e, blocks.merge_elements // s2 or 1)
    out = pl.pallas_call(
        functools.partial(_merge_kernel, n_splits=n_splits),
        grid=(b, lq_p, hq, e // eb),
        in_specs=[pl.BlockSpec((None, s2, None, None, eb), lambda z, i, h, c: (z, 0, i, h, c)),
                  pl.BlockSpec((None, s2, None, None), lambda z, i, h, c: (z, 0, i, h)),
                  pl.BlockSpec((None, s2, None, None), lambda z, i, h, c: (z, 0, i, h))],
        out_specs=pl.BlockSpec((None, None, None, eb), lambda z, i, h, c: (z, i, h, c)),
        out_shape=jax.ShapeDtypeStruct((b, lq_p, hq, e), q.dtype),
        compiler_params=cls(num_warps=blocks.merge_warps, num_stages=1),
        interpret=bool(interpret),
        name="decode_merge_splits",
    )(o, m, l)
  return out.reshape(b, lq_p, hq, e)[:, :lq]
