"""TPU attention for the block-causal mask: splash attention with a static mask built from
the layout (``jax.experimental.pallas.ops.tpu.splash_attention``).

The rule table (``masks.block_causal_mask``) evaluated on the *static* layout — every frame
valid and every instruction token present, as ``model.layout`` builds it — gives one numpy
``[Lq, Lk]`` mask shared by the batch and the heads; splash attention skips its all-zero
blocks when the kernel is built (at trace time). What varies per example is which tokens
are PAD (invalid frames, padded instruction tokens). It enters as segment ids: valid tokens
are segment 0 and PAD tokens segment 1, so a valid token never sees a PAD one. PAD rows are
then set to zero, as every backend of ``model.attention`` returns. Static and dynamic parts
together give exactly the rule table on the dynamic roles, because PAD only ever replaces
a token's role.

Sequences are padded to a multiple of ``block``. Padded query rows see every valid key,
so no row is empty (an empty row would give NaN), and they are cut off afterwards. Padded
keys are in a segment of their own, which no query matches. Grouped-query attention runs
the MQA kernel once per KV head (vmapped). Off TPU the kernel runs in Pallas interpret
mode, which is what the CPU tests use.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as sk
from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sm

from reflective_jax import array_typing as at
from reflective_jax.model import masks
from reflective_jax.model.masks import Role

StaticLayout = tuple[np.ndarray, np.ndarray]   # (frame ids [L], roles [L]), numpy


def static_mask(q_layout: StaticLayout, k_layout: StaticLayout, lq_pad: int, lk_pad: int) -> np.ndarray:
  """bool [lq_pad, lk_pad]: the rule table on the static layouts, padded (see module doc)."""
  lq, lk = len(q_layout[0]), len(k_layout[0])
  out = np.zeros((lq_pad, lk_pad), bool)
  with jax.ensure_compile_time_eval():   # concrete even while a caller is being traced
    out[:lq, :lk] = np.asarray(masks.block_causal_mask(*map(np.asarray, q_layout),
                                                       *map(np.asarray, k_layout)))
  out[lq:, :lk] = True
  return out


@functools.lru_cache(maxsize=32)
def _kernel(mask_bytes: bytes, shape: tuple[int, int], group: int, block: int, interpret: bool):
  mask = np.frombuffer(mask_bytes, bool).reshape(shape)
  heads = sm.MultiHeadMask([sm.NumpyMask(mask) for _ in range(group)])
  bq = bk = block
  sizes = sk.BlockSizes(block_q=bq, block_kv=bk, block_kv_compute=bk, block_q_dkv=bq,
                        block_kv_dkv=bk, block_kv_dkv_compute=bk, block_q_dq=bq, block_kv_dq=bk)
  with jax.ensure_compile_time_eval():   # its block tables are concrete: safe to cache
    kernel = sk.make_splash_mqa(heads, head_shards=1, q_seq_shards=1, block_sizes=sizes,
                                interpret=interpret)
  return kernel, sk.SegmentIds


def attend(
    q: at.Float[at.Array, "B Lq Hq E"],
    k: at.Float[at.Array, "B Lk Hkv E"],
    v: at.Float[at.Array, "B Lk Hkv E"],
    static_q_layout: StaticLayout,
    static_k_layout: StaticLayout,
    q_role: at.Int[at.Array, "B Lq"],
    k_role: at.Int[at.Array, "B Lk"],
    *,
    block: int = 128,
    interpret: bool | None = None,
) -> at.Float[at.Array, "B Lq Hq E"]:
  """Block-causal GQA attention. ``static_*_layout``: numpy (frame ids, roles) of one
  sequence with nothing padded; ``q_role``/``k_role``: the per-example roles (the static
  ones with PAD where a token is absent). Rows of PAD queries are zero."""
  b, lq, hq, e = q.shape
  lk, hkv = k.shape[1], k.shape[2]
  for name, lay, n in (("static_q_layout", static_q_layout, lq), ("static_k_layout", static_k_layout, lk)):
    if len(lay[0]) != n or len(lay[1]) != n:
      raise ValueError(f"splash.attend: {name} has {len(lay[0])} tokens, the sequence {n}")
  if any((np.asarray(lay[1]) == Role.PAD).any() for lay in (static_q_layout, static_k_layout)):
    raise ValueError("splash.attend: the static layouts must hold no PAD role (PAD is dynamic: "
                     "pass it through q_role/k_role)")
  if block % 128:
    raise ValueError(f"splash.attend: block={block} must be a multiple of 128 (TPU lanes)")
  interpret = jax.default_backend() != "tpu" if interpret is None else interpret
  lq_pad, lk_pad = -(-lq // block) * block, -(-lk // block) * block
  mask = static_mask(static_q_layout, static_k_layout, lq_pad, lk_pad)
  kernel, segment_ids = _kernel(mask.tobytes(), mask.shape, hq // hkv, block, interpret)

  q_seg = jnp.pad(jnp.where(q_role == Role.PAD, 1, 0), ((0, 0), (0, lq_pad - lq)))
  k_seg = jnp.pad(jnp.where(k_role == Role.PAD, 1, 0), ((0, 0), (0, lk_pad - lk)),
                  constant_values=2)
  qs = jnp.pad(q * jnp.asarray(e ** -0.5, q.dtype), ((0, 0), (0, lq_pad - lq), (0, 0), (0, 0)))
  ks = jnp.pad(k, ((0, 0), (0, lk_pad - lk), (0, 0), (0, 0)))
  vs = jnp.pad(v, ((0, 0), (0, lk_pad - lk), (0, 0), (0, 0)))
  qg = qs.reshape(b, lq_pad, hkv, hq // hkv, e).transpose(0, 2, 3, 1, 4)   # [B, Hkv, G, Lq, E]
  kg, vg = ks.transpose(0, 2, 1, 3), vs.transpose(0, 2, 1, 3)              # [B, Hkv, Lk, E]

  def one(qh, kh, vh, qseg, kseg):
    return kernel(qh, kh, vh, segment_ids=segment_ids(q=qseg, kv=kseg))

  per_kv_head = jax.vmap(one, in_axes=(0, 0, 0, None, None))
  out = jax.vmap(per_kv_head)(qg, kg, vg, q_seg.astype(jnp.int32), k_seg.astype(jnp.int32))
  out = out.transpose(0, 3, 1, 2, 4).reshape(b, lq_pad, hq, e)[:, :lq]
  return jnp.where((q_role != Role.PAD)[..., None, None], out, 0).astype(q.dtype)
