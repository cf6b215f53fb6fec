"""Inference with the KV cache carried as explicit state (DESIGN.md §4).

One episode: ``reset`` -> repeat { ``observe`` (encode L, tau_t, O_t into the current
slot) -> ``act`` (denoise the chunk against the cache; only the action expert runs per
step) -> execute -> ``commit`` (encode A_t and O_{t+C} into the same slot, making a
triplet) }. ``advance`` is a commit and the next observe in one decoder pass (what the
evaluation policy runs). The cache has K slots with the past-frame layout; the current frame is
slot K-1. ``observe`` first shifts the window left by one slot (FIFO): slot 0 is
evicted. Eviction ``exact`` recomputes the remaining window from the stored input
embeddings (equals full recomputation); ``fast`` keeps the cached keys/values, whose
RoPE rotation follows the new positions because keys are stored before RoPE.

With ``cfg.ring_cache`` the K slots are a ring: ``head`` is the physical slot of the
oldest frame, the shift moves it by one and frees the slot it leaves (roles PAD) instead
of copying the window, and every frame id the mask and RoPE see is the logical one,
(physical slot - head) mod K. Attention does not depend on where a token is stored,
only on its frame id, role and position, so the ring computes what the FIFO computes.
Each row has its own head, so the rows of one batch may be at different points of
their episodes (the server's pool gathers sessions that started at different times);
a batch of one writes with one dynamic slice, larger batches with one per row.

Attention backends: the passes that write the cache (``advance``, ``commit``,
``observe``, ``recompute``) run ``cfg.advance_backend``, ``act``'s denoising steps
``cfg.act_backend``; both default to ``cfg.attention``.

Every function is pure and jittable with static shapes; the cache goes in and out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.model import layout as layout_lib
from reflective_jax.model import masks, policy, transformer, vision
from reflective_jax.model.configs import EVICTION_MODES, ModelConfig
from reflective_jax.model.masks import Role


@struct.dataclass
class KVCache:
  """k, v: [X, B, K*F, Hkv, E] (keys before RoPE); roles int32[B, K*F] (PAD = empty);
  embeds [B, K*F, D]: the layer-0 inputs, kept for exact eviction; head int32[B]: each
  row's physical slot of logical slot 0 (0 unless ``cfg.ring_cache``)."""
  k: at.Float[at.Array, "X B S Hkv E"]
  v: at.Float[at.Array, "X B S Hkv E"]
  roles: at.Int[at.Array, "B S"]
  embeds: at.Float[at.Array, "B S D"]
  head: at.Int[at.Array, "B"]


def reset(cfg: ModelConfig, batch_size: int) -> KVCache:
  """An empty cache for ``batch_size`` episodes."""
  lay = layout_lib.make_layout(cfg)
  s = lay.K * lay.F
  dtype = jnp.dtype(cfg.dtype)
  shape = (cfg.depth, batch_size, s, cfg.num_kv_heads, cfg.head_dim)
  return KVCache(k=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype), roles=jnp.zeros((batch_size, s), jnp.int32),
                 embeds=jnp.zeros((batch_size, s, cfg.width), dtype),
                 head=jnp.zeros((batch_size,), jnp.int32))


def _frame_ids(cfg: ModelConfig, cache: KVCache) -> at.Int[at.Array, "B S"]:
  """The logical frame id of every cache position: its slot, or with ``ring_cache`` its
  slot counted from ``head``."""
  lay = layout_lib.make_layout(cfg)
  slot = jnp.broadcast_to(jnp.asarray(lay.cache[0]), cache.roles.shape)
  return (slot - cache.head[:, None]) % lay.K if cfg.ring_cache else slot


def _cache_tokens(cfg: ModelConfig, cache: KVCache, roles=None) -> transformer.Tokens:
  """The cache's tokens (its roles, or ``roles``) with their frame ids and positions."""
  roles = cache.roles if roles is None else roles
  frame = _frame_ids(cfg, cache)
  return transformer.Tokens(frame, roles, masks.positions(frame, roles, layout_lib.make_layout(cfg).K))


def _pieces(cfg: ModelConfig, cache: KVCache, start: int, n: int) -> list[tuple[int, int, jax.Array | int]]:
  """(offset in the written tokens, length, physical start) of logical positions
  [start, start + n): one piece, or with ``ring_cache`` one per logical slot the range
  touches (the slots of a ring need not be adjacent), its physical start int32[B], one
  per row."""
  if not cfg.ring_cache:
    return [(0, n, start)]
  f, k = layout_lib.make_layout(cfg).F, cfg.context_frames
  out, pos = [], start
  while pos < start + n:
    length = min(start + n, (pos // f + 1) * f) - pos
    out.append((pos - start, length, ((pos // f + cache.head) % k) * f + pos % f))
    pos += length
  return out


def _at_rows(op, at_, axis: int, batch_axis: int, *arrays):
  """``op(*arrays, start, axis)`` from position ``at_`` along ``axis``: an int (every
  row), or int32[B], one start per row along ``batch_axis`` (one op at B = 1, one per
  row, vmapped, otherwise)."""
  if isinstance(at_, int):
    return op(*arrays, at_, axis)
  if arrays[0].shape[batch_axis] == 1:
    return op(*arrays, at_[0], axis)
  row_axis = axis - (batch_axis < axis)
  return jax.vmap(lambda *a: op(*a[:-1], a[-1], row_axis), in_axes=(batch_axis,) * len(arrays) + (0,),
                  out_axes=batch_axis)(*arrays, at_)


def _write(cfg, params, cache: KVCache, embeds, roles_new, start: int) -> KVCache:
  """Encodes tokens ``embeds [B, n, D]`` into logical cache positions [start, start + n)."""
  n = embeds.shape[1]
  pieces = _pieces(cfg, cache, start, n)

  def put(a, new, axis, batch_axis=0):   # the written tokens' values into their physical positions
    for offset, length, at_ in pieces:
      a = _at_rows(lambda a_, n_, i, ax: jax.lax.dynamic_update_slice_in_dim(a_, n_, i, axis=ax), at_,
                   axis, batch_axis, a, jax.lax.slice_in_dim(new, offset, offset + length, axis=axis))
    return a

  take = lambda a: jnp.concatenate(
      [_at_rows(lambda a_, i, ax, n=length: jax.lax.dynamic_slice_in_dim(a_, i, n, axis=ax), at_, 1, 0, a)
       for _, length, at_ in pieces], axis=1)
  roles_after = put(cache.roles, roles_new, 1)
  full = _cache_tokens(cfg, cache, roles_after)
  # The cache part still shows the new positions as PAD, so nothing is seen twice.
  ext = transformer.Tokens(full.frame, cache.roles, full.pos)
  new = transformer.Tokens(*(take(a) for a in full))
  tokens = transformer.concat_tokens(ext, new)
  lay = layout_lib.make_layout(cfg)
  static = None if cfg.ring_cache else tuple(np.concatenate([a, a[start:start + n]]) for a in lay.cache[:2])
  _, _, kv = transformer.decode(cfg, params["decoder"], embeds, None, None, tokens,
                                ext_kv=(cache.k, cache.v), static=static,
                                backend=cfg.advance_backend, site="advance")
  return cache.replace(k=put(cache.k, kv[0].astype(cache.k.dtype), 2, 1),
                       v=put(cache.v, kv[1].astype(cache.v.dtype), 2, 1), roles=roles_after,
                       embeds=put(cache.embeds, embeds.astype(cache.embeds.dtype), 1))


def recompute(cfg: ModelConfig, params, cache: KVCache) -> KVCache:
  """Recomputes every key/value of the window from the stored embeddings."""
  tokens = _cache_tokens(cfg, cache)
  static = None if cfg.ring_cache else layout_lib.make_layout(cfg).cache[:2]
  _, _, kv = transformer.decode(cfg, params["decoder"], cache.embeds, None, None, tokens,
                                static=static, backend=cfg.advance_backend, site="advance")
  return cache.replace(k=kv[0].astype(cache.k.dtype), v=kv[1].astype(cache.v.dtype))


def prefill(cfg: ModelConfig, params, batch) -> KVCache:
  """The cache after observing a packed history in one prefix pass: slots 0..K-2 hold
  the batch's first K-1 frames as triplets, slot K-1 its last frame's (L, tau, O)
  (``batch`` as for training; invalid frames stay empty). Equals the incremental
  observe/commit sequence with exact eviction."""
  lay = layout_lib.make_layout(cfg)
  b = batch.frame_valid.shape[0]
  past, current = policy.prefix_embeddings(cfg, params, batch)
  tail = jnp.zeros((b, lay.F - lay.F0, cfg.width), current.dtype)
  embeds = jnp.concatenate(([] if past is None else [past.reshape(b, -1, cfg.width)])
                           + [current, tail], axis=1)
  frame, role, lang = lay.cache
  roles = layout_lib.dynamic_roles(role, frame, lang, batch.token_mask, batch.frame_valid)
  roles = roles.at[:, (lay.K - 1) * lay.F + lay.F0:].set(int(Role.PAD))
  empty = reset(cfg, b)
  return recompute(cfg, params, empty.replace(roles=roles, embeds=embeds.astype(empty.embeds.dtype)))


def _shift(cfg: ModelConfig, params, cache: KVCache, eviction: str) -> KVCache:
  """Drops slot 0 and frees slot K-1 (FIFO); ``exact`` re-encodes the window if a real
  triplet was evicted."""
  if eviction not in EVICTION_MODES:
    raise ValueError(f"unknown eviction mode {eviction!r}; valid: {EVICTION_MODES}")
  lay = layout_lib.make_layout(cfg)
  f = lay.F
  if cfg.ring_cache:        # each row's oldest slot becomes its newest: free its roles, move head
    oldest = jnp.asarray(lay.cache[0])[None, :] == cache.head[:, None]   # [B, S]
    evicted = jnp.any(oldest & (cache.roles != Role.PAD))
    shifted = cache.replace(roles=jnp.where(oldest, int(Role.PAD), cache.roles),
                            head=(cache.head + 1) % cfg.context_frames)
  else:
    evicted = jnp.any(cache.roles[:, :f] != Role.PAD)
    roll = lambda a, axis: jnp.concatenate(
        [jax.lax.slice_in_dim(a, f, a.shape[axis], axis=axis),
         jnp.zeros_like(jax.lax.slice_in_dim(a, 0, f, axis=axis))], axis=axis)
    shifted = cache.replace(k=roll(cache.k, 2), v=roll(cache.v, 2), roles=roll(cache.roles, 1),
                            embeds=roll(cache.embeds, 1))
  if eviction == "exact" and cfg.context_frames > 1:
    shifted = jax.lax.cond(evicted, lambda c: recompute(cfg, params, c), lambda c: c, shifted)
  return shifted


def observe(cfg: ModelConfig, params, cache: KVCache, obs_tokens, tokens: at.Int[at.Array, "B T"],
            token_mask: at.Bool[at.Array, "B T"], frame_step: at.Int[at.Array, "B"],
            eviction: str = "fast") -> KVCache:
  """Shifts the window, then encodes (L, tau_t, O_t) into slot K-1.

  obs_tokens: ``policy.encode_observation`` of the current images and proprio.
  """
  lay = layout_lib.make_layout(cfg)
  cache = _shift(cfg, params, cache, eviction)
  embeds, roles_new = _observe_parts(cfg, params, obs_tokens, tokens, token_mask, frame_step)
  return _write(cfg, params, cache, embeds, roles_new, (lay.K - 1) * lay.F)


def _observe_parts(cfg: ModelConfig, params, obs_tokens, tokens, token_mask, frame_step):
  """Embeddings [B, F0, D] and roles [B, F0] of a frame's (L, tau_t, O_t)."""
  lay = layout_lib.make_layout(cfg)
  parts = policy.level0_parts(cfg, params, obs_tokens, tokens, frame_step)
  embeds = layout_lib.assemble(lay, parts, past=False)
  role0, lang0 = lay.frame_arrays(lay.level0)
  roles = layout_lib.dynamic_roles(role0, np.zeros_like(role0), lang0, token_mask,
                                   jnp.ones((tokens.shape[0], 1), bool))
  return embeds, roles


def commit(cfg: ModelConfig, params, cache: KVCache, actions: at.Float[at.Array, "B C A"],
           conseq_tokens) -> KVCache:
  """Encodes the executed chunk A_t (normalised) and its consequence O_{t+C} into slot
  K-1, completing the triplet. A no-op for contexts that keep only O (and for K=1)."""
  if not _has_tail(cfg):
    return cache
  lay = layout_lib.make_layout(cfg)
  embeds, roles_new = _commit_parts(cfg, params, actions, conseq_tokens)
  return _write(cfg, params, cache, embeds, roles_new, (lay.K - 1) * lay.F + lay.F0)


def _has_tail(cfg: ModelConfig) -> bool:
  """Whether past frames hold more than (L, tau, O), i.e. whether ``commit`` writes anything."""
  lay = layout_lib.make_layout(cfg)
  return lay.F != lay.F0 and cfg.context_frames > 1


def _commit_parts(cfg: ModelConfig, params, actions, conseq_tokens):
  """Embeddings [B, F - F0, D] and roles [B, F - F0] of a triplet's tail (A_t, O'_t)."""
  lay = layout_lib.make_layout(cfg)
  parts = policy.triplet_parts(cfg, params, actions,
                               conseq_tokens if cfg.context == "OAO'" else None)
  segs = lay.past[len(lay.level0):]
  embeds = jnp.concatenate([parts[s.name] for s in segs], axis=1)
  roles = jnp.broadcast_to(
      np.concatenate([np.full(s.length, int(s.role), np.int32) for s in segs]), embeds.shape[:2])
  return embeds, roles


def advance(cfg: ModelConfig, params, cache: KVCache, prev_actions: at.Float[at.Array, "B C A"],
            has_prev: at.Bool[at.Array, "B"], obs_tokens, tokens: at.Int[at.Array, "B T"],
            token_mask: at.Bool[at.Array, "B T"], frame_step: at.Int[at.Array, "B"],
            eviction: str = "fast") -> KVCache:
  """``commit(prev_actions, obs_tokens)`` then ``observe(obs_tokens, ...)`` in one decoder
  pass instead of two. With ``exact`` eviction the cache is theirs up to float rounding;
  with ``fast`` eviction it is too until the window first evicts, after which the tail is
  encoded in the shifted window (it no longer sees the evicted frame, where ``commit``
  encoded it before the shift).

  After the shift the previous frame's tail (A_{t-1}, O'_t) ends slot K-2 and the new
  frame's (L, tau_t, O_t) starts slot K-1: one contiguous range, written by one
  ``_write``. Valid because a frame's level-0 tokens never attend to its tail (the rule
  table), so shifting (and, ``exact``, re-encoding) before the tail is written changes
  no other key. ``has_prev`` False (an episode's first step) leaves the tail empty (PAD),
  which is ``observe`` alone.
  """
  if not _has_tail(cfg):                            # commit is a no-op
    return observe(cfg, params, cache, obs_tokens, tokens, token_mask, frame_step, eviction)
  lay = layout_lib.make_layout(cfg)
  cache = _shift(cfg, params, cache, eviction)
  tail, tail_roles = _commit_parts(cfg, params, prev_actions, obs_tokens)
  tail_roles = jnp.where(jnp.asarray(has_prev)[:, None], tail_roles, int(Role.PAD))
  head, head_roles = _observe_parts(cfg, params, obs_tokens, tokens, token_mask, frame_step)
  return _write(cfg, params, cache, jnp.concatenate([tail, head.astype(tail.dtype)], axis=1),
                jnp.concatenate([tail_roles, head_roles], axis=1), (lay.K - 2) * lay.F + lay.F0)


def _query_layout(cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
  """Static (frame ids, roles) of [cache slots | the current slot's C query tokens]."""
  lay = layout_lib.make_layout(cfg)
  return (np.concatenate([lay.cache[0], np.full(cfg.chunk, lay.K - 1, np.int32)]),
          np.concatenate([lay.cache[1], np.full(cfg.chunk, int(Role.QUERY), np.int32)]))


def _query_tokens(cfg: ModelConfig, cache: KVCache) -> transformer.Tokens:
  """``_query_layout`` with the cache part's roles as the cache holds them (PAD if empty)
  and its logical frame ids."""
  static_frame, static_role = _query_layout(cfg)
  b = cache.roles.shape[0]
  frame = jnp.concatenate([_frame_ids(cfg, cache),
                           jnp.broadcast_to(static_frame[-cfg.chunk:], (b, cfg.chunk))], 1)
  role = jnp.concatenate([cache.roles, jnp.broadcast_to(static_role[-cfg.chunk:], (b, cfg.chunk))], 1)
  return transformer.Tokens(frame, role, masks.positions(frame, role, layout_lib.make_layout(cfg).K))


def velocity(cfg: ModelConfig, params, cache: KVCache, x: at.Float[at.Array, "B C A"],
             t: at.Float[at.Array, "B"]) -> at.Float[at.Array, "B C A"]:
  """One action-expert evaluation of the current slot's query against the cache."""
  return _query_velocity(cfg, params, _QueryContext.of(cfg, cache), x, t)


@struct.dataclass
class _QueryContext:
  """What every denoising step of one ``act`` shares: the query layout, the cache's keys
  already rotated to their positions, and what the attention backend derives from the
  layouts (``transformer.prepare``: the dense mask, or the kernel's plan). All depend on
  the cache only."""
  tokens: transformer.Tokens
  k_rotated: at.Float[at.Array, "X B S Hkv E"]
  v: at.Float[at.Array, "X B S Hkv E"]
  prepared: dict

  @classmethod
  def of(cls, cfg: ModelConfig, cache: KVCache) -> "_QueryContext":
    tokens = _query_tokens(cfg, cache)
    s = cache.k.shape[2]
    return cls(tokens, transformer.rotate_cache_keys(cache.k, tokens.pos[:, :s]), cache.v,
               transformer.prepare(cfg, tokens, s, cfg.act_backend, site="act"))


def _query_velocity(cfg: ModelConfig, params, ctx: _QueryContext, x, t, modulation=None):
  xq, cond = policy.query_stream(cfg, params, x, t)
  _, yq, _ = transformer.decode(cfg, params["decoder"], None, xq, cond, ctx.tokens,
                                ext_kv=(ctx.k_rotated, ctx.v), static=_query_layout(cfg),
                                ext_rotated=True, backend=cfg.act_backend,
                                prepared=ctx.prepared, modulation=modulation)
  return policy.velocity_head(params, yq)


def act(cfg: ModelConfig, params, cache: KVCache, noise: at.Float[at.Array, "B C A"],
        num_steps: int | None = None, unroll: bool = False) -> at.Float[at.Array, "B C A"]:
  """Denoises the current frame's chunk from ``noise`` (t=1) to actions (t=0) in
  ``num_steps`` Euler steps (default ``cfg.num_denoise_steps``); normalised actions.
  What does not change between the steps is computed once, before them: the query
  layout, the rotated cache keys, the attention mask (or plan), and every step's
  adaRMSNorm modulations (``transformer.modulations``: they depend on the step's time
  alone, and computed inside the loop XLA re-reads, even re-converts, all of the expert's
  modulation weights at every step).
  ``unroll``: the Euler steps as straight-line code instead of a loop (same values; a
  longer compile, no loop control between steps; with ``cfg.scan_layers`` False there
  is no loop left in the step)."""
  num_steps = num_steps or cfg.num_denoise_steps
  b = noise.shape[0]
  ctx = _QueryContext.of(cfg, cache)
  times = jnp.broadcast_to((1.0 - jnp.arange(num_steps) / num_steps)[:, None], (num_steps, b))
  cond = policy.time_condition(cfg, params, times.astype(jnp.float32))           # [S, B, Dq]
  mods = transformer.modulations(params["decoder"], cond[:, :, None, :])

  def step(i, x):
    mod_i = {"layers": jax.tree.map(lambda a: a[:, i], mods["layers"]), "final": mods["final"][i]}
    return x - _query_velocity(cfg, params, ctx, x, times[i], mod_i) / num_steps

  return jax.lax.fori_loop(0, num_steps, step, noise.astype(jnp.float32), unroll=bool(unroll))


def serving_params(cfg: ModelConfig, params):
  """``params`` with the image encoder and the decoder in their ``serving_layers`` form
  (``vision``, ``transformer``): the same values,
  laid out so that the cached step (``advance``, ``act``) copies no weight inside its
  layer and denoising loops. Run once, outside the jitted step; the result serves every
  function here and runs its layers one by one whatever ``cfg.scan_layers`` says. It is
  for inference only: the trainer's sharding rules and optimizer state follow the stacked
  spec (``params.logical_axes``)."""
  return {**params, "vit": vision.serving_layers(cfg, params["vit"]),
          "decoder": transformer.serving_layers(cfg, params["decoder"])}
