"""The packed K-frame training example: the contract between the data pipeline and
``policy.loss``.

Frame k of an example is the triplet (L, tau_k, O_k, A_k, O'_k) with O'_k = O_{t_k + C}.
Shapes (legend in ``reflective_jax.array_typing``):

  images          uint8[B, K, N, H, W, 3]   O_k, cameras in ``ModelConfig.cameras`` order
  proprio         float32[B, K, P]          normalised proprio of O_k (padded dims zero)
  actions         float32[B, K, C, A]       normalised action chunk A_k as executed (the
                                            context's A; padded dims zero)
  targets         float32[B, K, C, A]       normalised chunk the loss supervises at frame k:
                                            ``actions`` unless the data holds other targets
                                            (exploration noise on the executed commands)
  conseq_images   uint8[B, K, N, H, W, 3]   O'_k
  conseq_proprio  float32[B, K, P]          normalised proprio of O'_k
  frame_valid     bool[B, K]                False for padding frames (short episodes)
  frame_step      int32[B, K]               t_k, the episode step of frame k (tau_k)
  tokens          int32[B, T]               instruction token ids (0 = padding)
  token_mask      bool[B, T]                True for real instruction tokens
  action_dim_mask bool[B, A]                True for real (unpadded) action dims

Images stay uint8 so that host-to-device traffic is small; the model maps them to
[-1, 1]. Valid frames are a suffix of the K slots: the last sampled frame is always
slot K-1 and missing early context (an episode too short for K frames) occupies slots
0..K-1-n_valid with ``frame_valid`` False; their tokens become PAD.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at


@struct.dataclass
class Batch:
  images: at.UInt8[at.Array, "B K N H W 3"]
  proprio: at.Float[at.Array, "B K P"]
  actions: at.Float[at.Array, "B K C A"]
  targets: at.Float[at.Array, "B K C A"]
  conseq_images: at.UInt8[at.Array, "B K N H W 3"]
  conseq_proprio: at.Float[at.Array, "B K P"]
  frame_valid: at.Bool[at.Array, "B K"]
  frame_step: at.Int[at.Array, "B K"]
  tokens: at.Int[at.Array, "B T"]
  token_mask: at.Bool[at.Array, "B T"]
  action_dim_mask: at.Bool[at.Array, "B A"]

  @property
  def batch_size(self) -> int:
    return int(self.frame_valid.shape[0])


def batch_spec(cfg, batch_size: int) -> Batch:
  """``jax.ShapeDtypeStruct`` of every field for ``cfg`` (a ``ModelConfig``)."""
  b, k, n, s = batch_size, cfg.context_frames, len(cfg.cameras), cfg.image_size
  c, a, p, t = cfg.chunk, cfg.action_dim, cfg.proprio_dim, cfg.max_lang_tokens
  sds = jax.ShapeDtypeStruct
  return Batch(
      images=sds((b, k, n, s, s, 3), jnp.uint8),
      proprio=sds((b, k, p), jnp.float32),
      actions=sds((b, k, c, a), jnp.float32),
      targets=sds((b, k, c, a), jnp.float32),
      conseq_images=sds((b, k, n, s, s, 3), jnp.uint8),
      conseq_proprio=sds((b, k, p), jnp.float32),
      frame_valid=sds((b, k), jnp.bool_),
      frame_step=sds((b, k), jnp.int32),
      tokens=sds((b, t), jnp.int32),
      token_mask=sds((b, t), jnp.bool_),
      action_dim_mask=sds((b, a), jnp.bool_),
  )


def fake_batch(cfg, batch_size: int, seed: int = 0) -> Batch:
  """A random, valid batch with the shapes of ``batch_spec`` (for tests and benchmarks)."""
  spec = batch_spec(cfg, batch_size)
  rng = np.random.default_rng(seed)
  b, k = batch_size, cfg.context_frames
  tokens = rng.integers(1, cfg.vocab_size, size=spec.tokens.shape).astype(np.int32)
  n_tok = rng.integers(1, cfg.max_lang_tokens + 1, size=(b,))
  token_mask = np.arange(cfg.max_lang_tokens)[None] < n_tok[:, None]
  return Batch(
      images=rng.integers(0, 256, size=spec.images.shape, dtype=np.uint8),
      proprio=rng.normal(size=spec.proprio.shape).astype(np.float32),
      actions=(actions := rng.normal(size=spec.actions.shape).astype(np.float32)),
      targets=actions.copy(),
      conseq_images=rng.integers(0, 256, size=spec.conseq_images.shape, dtype=np.uint8),
      conseq_proprio=rng.normal(size=spec.conseq_proprio.shape).astype(np.float32),
      frame_valid=np.ones((b, k), bool),
      frame_step=np.broadcast_to(np.arange(k, dtype=np.int32) * cfg.chunk, (b, k)).copy(),
      tokens=np.where(token_mask, tokens, 0).astype(np.int32),
      token_mask=token_mask,
      action_dim_mask=np.ones((b, cfg.action_dim), bool),
  )


def check_batch(cfg, batch: Batch) -> None:
  """Raises ValueError naming the field, the expected and the received shape/dtype."""
  spec = batch_spec(cfg, batch.batch_size)
  for name in spec.__dataclass_fields__:
    want, got = getattr(spec, name), getattr(batch, name)
    if tuple(got.shape) != tuple(want.shape):
      raise ValueError(f"batch.{name}: expected shape {tuple(want.shape)} for config "
                       f"{cfg.name!r}, got {tuple(got.shape)}")
    if jnp.dtype(got.dtype) != jnp.dtype(want.dtype):
      raise ValueError(f"batch.{name}: expected dtype {jnp.dtype(want.dtype).name}, "
                       f"got {jnp.dtype(got.dtype).name}")
