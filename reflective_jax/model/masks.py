"""Token roles, the block-causal rule table, its range form, and RoPE positions.

Every token carries a frame id (0..K-1) and a ``Role``. Token q may attend to k iff
neither is PAD and (DESIGN.md §2):

* q is a prefix token: k is a prefix token and (frame(k) < frame(q), or
  frame(k) == frame(q) and level(k) <= level(q));
* q is a QUERY token: k is a prefix token with frame(k) < frame(q), or a level-0
  prefix token of q's frame, or a QUERY token of q's frame.

Levels: LANG/TIME/OBS 0, ACTION 1, CONSEQ 2. Examples with K=2 frames, one token per
role (rows attend to columns; O=OBS level 0, A=ACTION, C=CONSEQ, Q=QUERY)::

          O0 Q0 A0 C0 O1 Q1
      O0   1  .  .  .  .  .
      Q0   1  1  .  .  .  .
      A0   1  .  1  .  .  .
      C0   1  .  1  1  .  .
      O1   1  .  1  1  1  .
      Q1   1  .  1  1  1  1

Everything here is vectorised over any leading batch dims; nothing loops over tokens.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp
import numpy as np

from reflective_jax import array_typing as at


class Role(enum.IntEnum):
  PAD = 0
  LANG = 1
  TIME = 2
  OBS = 3
  ACTION = 4
  CONSEQ = 5
  QUERY = 6


# level[role]; -1 for PAD and QUERY, which have no level.
LEVEL = np.array([-1, 0, 0, 0, 1, 2, -1], np.int32)
# Range-order group of a role: 0 = level-0 prefix, 1 = QUERY, 2 = ACTION, 3 = CONSEQ.
_GROUP = np.array([-1, 0, 0, 0, 2, 3, 1], np.int32)


def _is_prefix(roles):
  return (roles != Role.PAD) & (roles != Role.QUERY)


def _level(roles):
  """``LEVEL[roles]`` without a gather (so kernels can evaluate the rule table too)."""
  return jnp.where(roles == Role.ACTION, 1, jnp.where(roles == Role.CONSEQ, 2, jnp.where(
      (roles == Role.PAD) | (roles == Role.QUERY), -1, 0)))


def block_causal_mask(
    q_frame: at.Int[at.ArrayLike, "*b Lq"],
    q_role: at.Int[at.ArrayLike, "*b Lq"],
    k_frame: at.Int[at.ArrayLike, "*b Lk"] | None = None,
    k_role: at.Int[at.ArrayLike, "*b Lk"] | None = None,
) -> at.Bool[at.Array, "*b Lq Lk"]:
  """``mask[..., i, j]``: may query token i attend to key token j (the rule table).

  With only ``(q_frame, q_role)`` the mask is the square self-attention mask of one
  sequence; with keys given it is the rectangular mask of new tokens against a cache.
  """
  if k_frame is None:
    k_frame, k_role = q_frame, q_role
  fq, rq = jnp.asarray(q_frame)[..., :, None], jnp.asarray(q_role)[..., :, None]
  fk, rk = jnp.asarray(k_frame)[..., None, :], jnp.asarray(k_role)[..., None, :]
  lq, lk = _level(rq), _level(rk)
  k_prefix = _is_prefix(rk)
  same = fk == fq
  prefix_row = _is_prefix(rq) & k_prefix & ((fk < fq) | (same & (lk <= lq)))
  query_row = (rq == Role.QUERY) & (
      (k_prefix & ((fk < fq) | (same & (lk == 0)))) | ((rk == Role.QUERY) & same))
  return prefix_row | query_row


def mask_ranges(
    frame_ids: at.Int[at.ArrayLike, "*b L"],
    roles: at.Int[at.ArrayLike, "*b L"],
    num_frames: int,
) -> tuple[at.Int[at.Array, "*b L"], at.Int[at.Array, "*b L"], at.Int[at.Array, "*b L"]]:
  """The range form ``(k_end, q_start, q_end)``: ``mask[q, k] = k < k_end[q] and
  q_start[k] <= q < q_end[k]``.

  Exact when each frame's tokens are ordered ``[LANG TIME OBS | QUERY | ACTION | CONSEQ]``
  (PAD anywhere) and frames are in increasing id order; ``ranges_to_mask`` of the result
  then equals ``block_causal_mask`` (tested on random layouts).
  """
  frame_ids, roles = jnp.asarray(frame_ids), jnp.asarray(roles)
  n = roles.shape[-1]
  idx = jnp.arange(n, dtype=jnp.int32)
  group = jnp.asarray(_GROUP)[roles]
  # member[..., t, f, g]: token t is in group g of frame f.
  member = ((frame_ids[..., :, None, None] == jnp.arange(num_frames)[:, None])
            & (group[..., :, None, None] == jnp.arange(4)))
  start = jnp.min(jnp.where(member, idx[:, None, None], n), axis=-3)      # [..., F, G]
  end = jnp.max(jnp.where(member, idx[:, None, None] + 1, 0), axis=-3)    # [..., F, G]
  f = jnp.clip(frame_ids, 0, num_frames - 1)
  g = jnp.clip(group, 0, 3)
  take = lambda table: jnp.take_along_axis(
      table.reshape(*table.shape[:-2], -1), (f * 4 + g), axis=-1)
  pad = roles == Role.PAD
  is_query = roles == Role.QUERY
  k_end = jnp.where(pad, 0, take(end))
  q_start = jnp.where(pad, 0, take(start))
  q_end = jnp.where(pad, 0, jnp.where(is_query, take(end), n))
  return k_end.astype(jnp.int32), q_start.astype(jnp.int32), q_end.astype(jnp.int32)


def ranges_to_mask(k_end, q_start, q_end) -> at.Bool[at.Array, "*b L L"]:
  """Dense mask of a range form (a reference for kernels; kernels never build it)."""
  n = k_end.shape[-1]
  q = jnp.arange(n)[:, None]
  k = jnp.arange(n)[None, :]
  return ((k < k_end[..., :, None]) & (q_start[..., None, :] <= q)
          & (q < q_end[..., None, :]))


def positions(
    frame_ids: at.Int[at.ArrayLike, "*b L"],
    roles: at.Int[at.ArrayLike, "*b L"],
    num_frames: int,
) -> at.Int[at.Array, "*b L"]:
  """RoPE positions: those each token would have at inference (DESIGN.md §2).

  Prefix tokens count the non-PAD prefix tokens of earlier frames and, within their
  frame, those before them in memory order (frames' prefix tokens must be stored in
  level order). QUERY token i of frame f continues from the end of O_f, exactly as
  A_f does: base_f + (#level-0 tokens of f) + i. PAD does not advance positions
  (its own value is meaningless and it is masked everywhere).
  """
  frame_ids, roles = jnp.asarray(frame_ids), jnp.asarray(roles)
  onehot = frame_ids[..., :, None] == jnp.arange(num_frames)          # [..., L, F]
  prefix = _is_prefix(roles)[..., :, None] & onehot
  level0 = (jnp.asarray(LEVEL)[roles] == 0)[..., :, None] & onehot
  query = (roles == Role.QUERY)[..., :, None] & onehot
  per_frame = jnp.sum(prefix, axis=-2)                                 # [..., F]
  base = jnp.cumsum(per_frame, axis=-1) - per_frame                    # exclusive
  n_level0 = jnp.sum(level0, axis=-2)
  rank_prefix = jnp.sum(jnp.cumsum(prefix, axis=-2) * prefix, axis=-1) - 1
  rank_query = jnp.sum(jnp.cumsum(query, axis=-2) * query, axis=-1) - 1
  base_tok = jnp.sum(base[..., None, :] * onehot, axis=-1)
  n0_tok = jnp.sum(n_level0[..., None, :] * onehot, axis=-1)
  pos = jnp.where(roles == Role.QUERY, base_tok + n0_tok + rank_query, base_tok + rank_prefix)
  return jnp.where(roles == Role.PAD, 0, pos).astype(jnp.int32)


def allowed_pairs(frame_ids, roles) -> at.Int[at.Array, "*b"]:
  """Number of (q, k) pairs the mask allows (for FLOP accounting)."""
  return jnp.sum(block_causal_mask(frame_ids, roles), axis=(-1, -2))
