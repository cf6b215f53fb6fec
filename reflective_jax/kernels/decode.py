"""Split-key ("flash decoding") attention for queries against a long KV cache.

``attend(q, k, v, q_layout, k_layout)`` is the ``decode`` backend of
``reflective_jax.model.attention.attend``, made for inference over the K-frame cache:
the cached denoising step (C query tokens of one action chunk against the cache plus
the chunk's own keys) and the cache's advance (one frame's new tokens against the
cache). There the block-sparse kernel runs one program per (query tile, batch, query
head), each walking every key tile in turn: few programs for few queries, so the
latency grows with K. Here (shapes: q [B,Lq,Hq,E], k/v [B,Lk,Hkv,E], G = Hq/Hkv):

1. **Rows.** The G query heads sharing a key head are stacked into tiles of
   ``R = G * T`` rows, T query tokens each (a power of two: Lq rounded up, at most
   ``rows_per_tile / G``, and R >= 16), so one program serves a whole GQA group and
   the matmuls are R x E by E x bk.
2. **Splits.** Keys are cut into splits of ``keys_per_split`` (a multiple of
   ``block_k``); the grid is (B, Hkv, query tiles, splits), so the programs of one step
   run side by side on the SMs and the time per program does not grow with K.
3. **Mask.** Each tile's mask is the rule table itself (``masks.block_causal_mask``,
   gather-free) on the rows' and keys' (frame id, role): exact for any layout, never a
   dense Lq x Lk array, PAD keys and rows masked.
4. **Merge.** Every split writes its unnormalised output, row max and row sum (base 2,
   float32); XLA merges the splits in one fusion. Rows that see no key give zeros.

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
  program holds (a power of two >= 16); Triton launch parameters."""
  block_k: int = 64
  keys_per_split: int = 256
  num_warps: int = 4
  num_stages: int = 2
  rows_per_tile: int = 128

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


def _kernel(qf_ref, qr_ref, kf_ref, kr_ref, q_ref, k_ref, v_ref, o_ref, m_ref, l_ref, *,
            scale: float, bk: int, tiles: int):
  # q [R, E], k/v [tiles*bk, E] of this split; rows' and keys' layouts [R], [tiles*bk].
  q = q_ref[...]
  qf, qr = qf_ref[...], qr_ref[...]
  qk_scale = scale * _LOG2E

  def body(t, carry):
    o, m, l = carry
    start = pl.multiple_of(t * bk, bk)
    cols = pl.ds(start, bk)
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

  rows = q.shape[0]
  init = (jnp.zeros(q.shape, jnp.float32), jnp.full((rows,), _NEG, jnp.float32),
          jnp.zeros((rows,), jnp.float32))
  o, m, l = lax.fori_loop(0, tiles, body, init)
  o_ref[...] = o
  m_ref[...] = m
  l_ref[...] = l


def _check_inputs(q, k, v, q_layout, k_layout, blocks: DecodeBlocks, on_gpu: bool):
  common.check_shapes("decode.attend", q, k, v, q_layout, k_layout)
  hq, e = q.shape[2:]
  bk, split, rows = blocks.block_k, blocks.keys_per_split, blocks.rows_per_tile
  if bk < 16 or bk & (bk - 1) or split % bk:
    raise ValueError(f"decode.attend: block_k={bk} must be a power of two >= 16 and "
                     f"keys_per_split={split} a multiple of it")
  if rows < 16 or rows & (rows - 1):
    raise ValueError(f"decode.attend: rows_per_tile={rows} must be a power of two >= 16")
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
  rows = g * per_tile
  split = min(blocks.keys_per_split, -(-lk // blocks.block_k) * blocks.block_k)
  n_splits = -(-lk // split)
  lk_p = n_splits * split

  # Row r = g * T + i of query tile t, key head h holds query head h * G + g, token t * T + i.
  qg = common.pad_to(q, 1, lq_p).reshape(b, n_tiles, per_tile, hkv, g, e)
  qg = qg.transpose(0, 3, 1, 4, 2, 5).reshape(b, hkv, n_tiles, rows, e)
  row_layout = [jnp.tile(common.pad_to(a, 1, lq_p, int(masks.Role.PAD) if i else 0)
                         .reshape(b, n_tiles, 1, per_tile), (1, 1, g, 1)).reshape(b, n_tiles, rows)
                for i, a in enumerate(q_layout)]                                # [B, tiles, R]
  kp, vp = common.pad_to(k, 1, lk_p), common.pad_to(v, 1, lk_p)
  kf, kr = (common.pad_to(a, 1, lk_p, int(masks.Role.PAD) if i else 0)
            for i, a in enumerate(k_layout))
  scale = float(e ** -0.5 if scale is None else scale)

  part = jax.ShapeDtypeStruct((b, hkv, n_tiles, n_splits, rows), jnp.float32)
  cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")
  o, m, l = pl.pallas_call(
      functools.partial(_kernel, scale=scale, bk=blocks.block_k, tiles=split // blocks.block_k),
      grid=(b, hkv, n_tiles, n_splits),
      in_specs=[
          pl.BlockSpec((None, None, rows), lambda z, h, t, s: (z, t, 0)),
          pl.BlockSpec((None, None, rows), lambda z, h, t, s: (z, t, 0)),
          pl.BlockSpec((None, split), lambda z, h, t, s: (z, s)),
          pl.BlockSpec((None, split), lambda z, h, t, s: (z, s)),
          pl.BlockSpec((None, None, None, rows, e), lambda z, h, t, s: (z, h, t, 0, 0)),
          pl.BlockSpec((None, split, None, e), lambda z, h, t, s: (z, s, h, 0)),
          pl.BlockSpec((None, split, None, e), lambda z, h, t, s: (z, s, h, 0)),
      ],
      out_specs=[
          pl.BlockSpec((None, None, None, None, rows, e), lambda z, h, t, s: (z, h, t, s, 0, 0)),
          pl.BlockSpec((None, None, None, None, rows), lambda z, h, t, s: (z, h, t, s, 0)),
          pl.BlockSpec((None, None, None, None, rows), lambda z, h, t, s: (z, h, t, s, 0)),
      ],
      out_shape=[jax.ShapeDtypeStruct((b, hkv, n_tiles, n_splits, rows, e), jnp.float32),
                 part, part],
      compiler_params=cls(num_warps=blocks.num_warps, num_stages=blocks.num_stages),
      interpret=bool(interpret),
      name="decode_split_attention",
  )(*row_layout, kf, kr, qg, kp, vp)

  # Merge the splits: weights 2^(m_s - max_s m_s); a row with no allowed key has l = 0.
  w = jnp.exp2(m - m.max(axis=3, keepdims=True))
  total = jnp.sum(w * l, axis=3)
  out = jnp.sum(w[..., None] * o, axis=3) / jnp.where(total > 0, total, 1.0)[..., None]
  out = out.reshape(b, hkv, n_tiles, g, per_tile, e).transpose(0, 2, 4, 1, 3, 5)
  out = out.reshape(b, lq_p, hq, e)
  return out[:, :lq].astype(q.dtype)
