"""One attention entry point over token layouts, with backends chosen by config.

``attend(q, k, v, q_layout, k_layout, backend=...)``: grouped-query attention whose
mask is the block-causal rule table of ``masks.block_causal_mask`` evaluated on the
(frame id, role) layouts of the queries and keys. Backends:

  xla      dense [B, Lq, Lk] mask, f32 softmax (the oracle, ``kernels.reference``; its
           ``dense_attention`` and ``dense_attention_parts`` are re-exported here).
  cudnn    ``jax.nn.dot_product_attention(..., implementation="cudnn")`` with the dense
           mask (GPU, bf16/fp16 only).
  chunked  scans over query blocks and builds each block's [bq, Lk] mask tile from the
           layouts on the fly: never an Lq x Lk mask.
  pallas   the block-sparse kernel of ``reflective_jax.kernels`` (range form; GPU, or
           interpret mode elsewhere).
  decode   split-key attention of queries against a long cache, tiled over the
           queries (``kernels.decode``; the cache's inference passes, act and
           advance; forward only; GPU, or interpret mode elsewhere).
  splash   TPU splash attention with a static mask from the layout and PAD as segment
           ids (``kernels.splash``; interpret mode off TPU). Needs ``static_q_layout``
           and ``static_k_layout``, which ``transformer.decode`` passes.

Every backend returns exact zeros for rows that may attend to nothing (PAD rows).
Softmax always runs in float32; outputs have q's dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from reflective_jax import array_typing as at
from reflective_jax.kernels import block_sparse, decode, splash
from reflective_jax.kernels import common as kernel_common
from reflective_jax.kernels.reference import dense_attention, dense_attention_parts
from reflective_jax.model import masks
from reflective_jax.model.configs import VIT_ATTENTION_BACKENDS

__all__ = ["BACKENDS", "DENSE_MASK_BACKENDS", "Layout", "apply_rope", "attend",
           "dense_attention", "dense_attention_parts", "full_attention", "pad_to_even",
           "prepare"]

Layout = tuple[at.Int[at.Array, "B L"], at.Int[at.Array, "B L"]]  # (frame ids, roles)


def apply_rope(x: at.Float[at.Array, "B L H E"], pos: at.Int[at.Array, "B L"],
               max_wavelength: float = 10_000.0) -> at.Float[at.Array, "B L H E"]:
  """Rotary embedding (half-split convention, as Gemma), computed in float32."""
  half = x.shape[-1] // 2
  freq = max_wavelength ** (-jnp.arange(half, dtype=jnp.float32) / half)
  angle = pos[..., None, None].astype(jnp.float32) * freq              # [B, L, 1, half]
  sin, cos = jnp.sin(angle), jnp.cos(angle)
  x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
  return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1).astype(x.dtype)


def _dense_mask(q_layout, k_layout, mask):
  return masks.block_causal_mask(*q_layout, *k_layout) if mask is None else mask


def _xla(q, k, v, q_layout, k_layout, *, mask=None, **_):
  return dense_attention(q, k, v, _dense_mask(q_layout, k_layout, mask))


def _check_cudnn(q, what: str = "attention backend 'cudnn'", instead: str = "'xla' or 'chunked'"):
  if jax.default_backend() != "gpu":
    raise ValueError(f"{what} needs a GPU; use {instead} on {jax.default_backend()!r}")
  if q.dtype not in (jnp.bfloat16, jnp.float16):
    raise ValueError(f"{what} needs bf16/fp16 inputs, got {q.dtype}; "
                     "set ModelConfig.dtype='bfloat16'")


def _cudnn(q, k, v, q_layout, k_layout, *, mask=None, **_):
  _check_cudnn(q)
  mask = _dense_mask(q_layout, k_layout, mask)
  lq = q.shape[1]
  q, k, v, mask = pad_to_even(q, k, v, mask)
  out = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], implementation="cudnn")
  return jnp.where(jnp.any(mask, -1)[..., None, None], out, 0)[:, :lq].astype(q.dtype)


def full_attention(q: at.Float[at.Array, "B L H E"], k: at.Float[at.Array, "B L H E"],
                   v: at.Float[at.Array, "B L H E"], backend: str = "xla"
                   ) -> at.Float[at.Array, "B L H E"]:
  """Unmasked multi-head attention (the ViT's: every patch of an image attends to every
  patch), scaled by E^-0.5; returns [B, L, H, E] in q's dtype. ``backend`` (one of
  ``configs.VIT_ATTENTION_BACKENDS``): "xla" computes the float32 scores [B, H, L, L]
  and their softmax, then casts the probabilities to q's dtype for the second matmul;
  "cudnn" is cuDNN's fused kernel (GPU, bf16/fp16), the same values up to its rounding
  (float32 softmax inside, never the scores in memory)."""
  if backend == "cudnn":
    _check_cudnn(q, "ModelConfig.vit_attention='cudnn'", "'xla'")
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
  if backend != "xla":
    raise ValueError(f"full_attention: unknown backend {backend!r}; "
                     f"valid: {VIT_ATTENTION_BACKENDS}")
  logits = jnp.einsum("BQHE,BKHE->BHQK", q, k, preferred_element_type=jnp.float32)
  probs = jax.nn.softmax(logits * (q.shape[-1] ** -0.5), axis=-1).astype(q.dtype)
  return jnp.einsum("BHQK,BKHE->BQHE", probs, v)


def pad_to_even(q: at.Array, k: at.Array, v: at.Array, mask: at.Bool[at.Array, "B Lq Lk"]):
  """q [B, Lq, ...], k/v [B, Lk, ...] and the mask padded to even Lq and Lk (cuDNN's
  training kernels with a mask refuse odd lengths, e.g. base_pi05's 8,259 tokens). Padded
  keys are masked out and padded queries attend to nothing, so the first Lq output rows
  are unchanged."""
  lq, lk = q.shape[1] + q.shape[1] % 2, k.shape[1] + k.shape[1] % 2
  return (kernel_common.pad_to(q, 1, lq), kernel_common.pad_to(k, 1, lk),
          kernel_common.pad_to(v, 1, lk),
          kernel_common.pad_to(kernel_common.pad_to(mask, 1, lq), 2, lk))


def _chunked(q, k, v, q_layout, k_layout, *, block_q: int = 128, **_):
  b, lq = q.shape[:2]
  block_q = min(block_q, lq)
  n_blocks = -(-lq // block_q)
  pad = n_blocks * block_q - lq
  qf, qr = q_layout
  if pad:  # padded rows get role PAD: they attend to nothing and are cut off below.
    q = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0)))
    qf = jnp.pad(qf, ((0, 0), (0, pad)))
    qr = jnp.pad(qr, ((0, 0), (0, pad)))
  split = lambda x: jnp.moveaxis(x.reshape(b, n_blocks, block_q, *x.shape[2:]), 1, 0)

  def one_block(args):
    qb, fb, rb = args
    return dense_attention(qb, k, v, masks.block_causal_mask(fb, rb, *k_layout))

  out = jax.lax.map(one_block, (split(q), split(qf), split(qr)))
  return jnp.moveaxis(out, 0, 1).reshape(b, n_blocks * block_q, *q.shape[2:])[:, :lq]


def _pallas(q, k, v, q_layout, k_layout, **kw):
  return block_sparse.attend(q, k, v, q_layout, k_layout, **kw)


def _decode(q, k, v, q_layout, k_layout, **kw):
  return decode.attend(q, k, v, q_layout, k_layout, **kw)


def _splash(q, k, v, q_layout, k_layout, *, static_q_layout=None, static_k_layout=None, **kw):
  if static_q_layout is None or static_k_layout is None:
    raise ValueError("attention backend 'splash' needs static_q_layout and static_k_layout "
                     "(numpy frame ids and roles before PAD); the model passes them")
  return splash.attend(q, k, v, static_q_layout, static_k_layout, q_layout[1], k_layout[1], **kw)


DENSE_MASK_BACKENDS = ("xla", "cudnn")  # take ``mask=``: the layouts' dense mask, precomputed
BACKENDS = {"xla": _xla, "cudnn": _cudnn, "chunked": _chunked, "pallas": _pallas, "decode": _decode,
            "splash": _splash}


def prepare(backend: str, q_layout: Layout, k_layout: Layout,
            blocks: block_sparse.BlockSizes, static_q_layout=None, static_k_layout=None) -> dict:
  """Backend keyword arguments that depend on the layouts only, built once and passed to
  every ``attend`` call over the same layouts (all layers of a model call): the dense
  mask for ``DENSE_MASK_BACKENDS``, the block-sparse kernel's ``plan`` for ``pallas``
  (range order, ranges and tile lists over ``blocks``' tiles: sorts that would otherwise
  run in every layer). ``static_*_layout``: numpy (frame ids, roles) of the same tokens
  before PAD, from which the plan knows at trace time whether a side is in range order
  already (``kernels.plan.known_range_order``)."""
  if backend in DENSE_MASK_BACKENDS:
    return {"mask": masks.block_causal_mask(*q_layout, *k_layout)}
  if backend == "pallas":
    return {"plan": block_sparse.make_plan(q_layout, k_layout, blocks, static_q_layout,
                                           static_k_layout)}
  return {}


def attend(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    q_layout: Layout,
    k_layout: Layout,
    *,
    backend: str = "xla",
    **backend_kwargs,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Block-causal grouped-query attention; ``Hq`` must be a multiple of ``Hkv``.

  ``DENSE_MASK_BACKENDS`` also take ``mask=``, ``masks.block_causal_mask`` of the two
  layouts computed by the caller (``transformer.decode`` builds it once for all layers).
  """
  if backend not in BACKENDS:
    raise ValueError(f"unknown attention backend {backend!r}; valid: {tuple(BACKENDS)}")
  if q.shape[-1] != k.shape[-1] or k.shape != v.shape or q.shape[2] % k.shape[2]:
    raise ValueError(f"attend: q {q.shape}, k {k.shape}, v {v.shape} are not [B,Lq,Hq,E], "
                     "[B,Lk,Hkv,E], [B,Lk,Hkv,E] with Hq a multiple of Hkv")
  return BACKENDS[backend](q, k, v, q_layout, k_layout, **backend_kwargs)
