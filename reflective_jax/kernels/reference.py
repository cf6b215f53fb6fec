"""The attention oracle: dense masked grouped-query attention in plain jnp.

What every kernel is tested against, and the ``xla`` backend itself. Softmax in float32;
rows with no allowed key give exact zeros. Imports no model code beyond the mask rule
table (``model.masks``), so kernels and the model can both use it.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from reflective_jax import array_typing as at
from reflective_jax.model import masks

Layout = tuple[at.Int[at.Array, "B L"], at.Int[at.Array, "B L"]]  # (frame ids, roles)
_NEG = -1e30


def dense_attention(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    mask: at.Bool[at.Array, "B Lq Lk"],
    scale: float | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Masked GQA attention with a dense mask, f32 softmax; rows with no allowed key
  give zeros. ``Hq`` must be a multiple of ``Hkv``; ``scale`` defaults to E^-1/2."""
  return dense_attention_parts(q, [(k, v, mask)], scale)


def dense_attention_parts(q: at.Float[at.Array, "B Lq Hq E"], parts, scale: float | None = None
                          ) -> at.Float[at.Array, "B Lq Hq E"]:
  """``dense_attention`` over key/value parts ``[(k_i, v_i, mask_i), ...]`` (k/v [B, S_i,
  Hkv, E], mask bool[B, Lq, S_i]) with one joint f32 softmax: the values of attending to
  their concatenation, without building it (a cache and the new tokens' keys). The
  probabilities stay unnormalised through the value matmul; the sum divides after."""
  b, lq, hq, e = q.shape
  scale = e ** -0.5 if scale is None else scale
  hkv = parts[0][0].shape[2]
  qg = q.reshape(b, lq, hkv, hq // hkv, e)
  logits = [jnp.where(m[:, None, None], jnp.einsum("BQKGE,BSKE->BKGQS", qg, k,
                                                    preferred_element_type=jnp.float32) * scale,
                      _NEG) for k, _, m in parts]
  top = functools.reduce(jnp.maximum, [jnp.max(x, axis=-1, keepdims=True) for x in logits])
  probs = [jnp.where(m[:, None, None], jnp.exp(x - top), 0.0)
           for x, (_, _, m) in zip(logits, parts)]
  total = sum(jnp.sum(p, axis=-1, keepdims=True) for p in probs)          # [B,K,G,Q,1]
  out = sum(jnp.einsum("BKGQS,BSKE->BKGQE", p.astype(v.dtype), v, preferred_element_type=jnp.float32)
            for p, (_, v, _) in zip(probs, parts))
  out = out / jnp.where(total > 0, total, 1.0)          # rows with no keys stay zeros
  return jnp.transpose(out, (0, 3, 1, 2, 4)).reshape(b, lq, hq, e).astype(q.dtype)


def ranges_reference(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    k_end: at.Int[at.Array, "B Lq"],
    q_start: at.Int[at.Array, "B Lk"],
    q_end: at.Int[at.Array, "B Lk"],
    *,
    scale: float,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Dense attention under a range-form mask (``masks.range_form``; tokens in range
  order)."""
  return dense_attention(q, k, v, masks.ranges_to_mask(k_end, q_start, q_end), scale)


def attend_reference(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    q_layout: Layout,
    k_layout: Layout,
    *,
    scale: float | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Block-causal attention with the dense mask from the rule table (any memory order)."""
  mask = masks.block_causal_mask(*q_layout, *k_layout)
  return dense_attention(q, k, v, mask, scale)
