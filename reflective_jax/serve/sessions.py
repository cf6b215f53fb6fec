"""Per-session episode state and the slot pool that batches sessions into one step.

A session (one websocket connection) owns one *slot* of the pool for its lifetime. The
pool holds every slot's policy state (``policies.VLAState``: the KV cache of the last
K-1 triplets, the current observation's tokens, the instruction) and the chunk it
returned last, as device arrays with a leading [S + 1] axis: S = ``max_sessions`` slots
plus one scratch slot that padding rows write to.

One pool step serves the requests of several sessions at once. Requests are gathered
into a fixed bucket of ``b`` rows (the smallest of 1, 2, 4, ..., max_batch that fits;
the rest padded with the scratch slot), each row runs, as ``rollout.chunk_step`` does
for one episode::

    start  ? policy.init_state(prompt, O_t)              (empty context)
           : policy.commit(state, A_{t-1}, O_t)          (A_{t-1}, O_t complete the triplet)
    A_t, state = policy.act(state, O_t, fold_in(episode key, chunk index))

and the rows are scattered back to their slots (both branches are computed and one is
selected; XLA merges their two encodings of O_t: the compiled step has as many matmuls as
the commit branch alone). Slots not in the step are not touched
(bit-identical), so sessions never see each other's context, and every shape is static:
one compiled program per bucket, all compiled by ``warmup``.

``EpisodeState`` is the host side of a session (prompt, key, chunks served); ``plan``
turns an observation into a ``SlotRequest`` and the episode state to adopt once the step
has succeeded, without changing anything, so a refused observation leaves the session as
it was.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.eval import policies
from reflective_jax.model.tokenizer import get_tokenizer
from reflective_jax.serve.protocol import Observation, ObservationError, ObservationSpec


class SessionLimitError(RuntimeError):
  """Every slot is taken."""


# ----------------------------------------------------------------------------- host side
@dataclasses.dataclass(frozen=True)
class SlotRequest:
  """One session's row of a pool step: images uint8[N, S, S, 3], proprio f32[P], tokens
  int32[T], token_mask bool[T], key_data uint32[2] (the episode's PRNG key)."""
  slot: int
  images: np.ndarray
  proprio: np.ndarray
  step: int
  start: bool
  tokens: np.ndarray
  token_mask: np.ndarray
  key_data: np.ndarray
  chunk_index: int


@dataclasses.dataclass(frozen=True)
class EpisodeState:
  """The host side of a session's episode; ``chunks`` = replies served in it. ``prompt``
  None: no episode started yet."""
  prompt: str | None = None
  tokens: np.ndarray | None = None
  token_mask: np.ndarray | None = None
  key_data: np.ndarray | None = None
  chunks: int = 0


class Tokenize:
  """prompt -> (tokens int32[T], mask bool[T]); refuses prompts longer than T tokens."""

  def __init__(self, spec: str, vocab_size: int, max_tokens: int):
    self.tok, self.spec, self.max_tokens = get_tokenizer(spec, vocab_size), spec, max_tokens

  @functools.lru_cache(maxsize=256)
  def __call__(self, prompt: str) -> tuple[np.ndarray, np.ndarray]:
    if not prompt.strip():
      raise ObservationError("prompt", "expected a non-empty instruction, got an empty string")
    ids, mask = self.tok.encode(prompt, 4096)
    n = int(mask.sum())
    if n > self.max_tokens:
      raise ObservationError("prompt", f"expected at most {self.max_tokens} tokens of the "
                                       f"model's tokenizer ({self.spec}), got {n}: shorten it")
    return ids[:self.max_tokens].astype(np.int32), mask[:self.max_tokens].astype(bool)


def key_data(seed) -> np.ndarray:
  """uint32 key data of ``jax.random.key(seed)`` (an int), or ``seed`` itself if it is
  already key data."""
  if isinstance(seed, np.ndarray):
    return seed
  return np.asarray(jax.random.key_data(jax.random.key(seed)))


def plan(episode: EpisodeState, obs: Observation, slot: int, spec: ObservationSpec,
         tokenize: Tokenize, default_key: np.ndarray) -> tuple[SlotRequest, EpisodeState]:
  """The pool request for ``obs`` and the episode state after it is served (pure)."""
  start = obs.episode_start or episode.prompt is None
  if start:
    if obs.prompt is None:
      raise ObservationError("prompt", "missing; an episode starts with this observation "
                                       "(new connection or episode_start: true), send its "
                                       "instruction as 'prompt'")
    tokens, mask = tokenize(obs.prompt)
    kd = default_key if obs.seed is None else key_data(obs.seed)
    if kd.shape != default_key.shape:
      raise ObservationError("seed", f"expected uint32{list(default_key.shape)} key data (or an "
                                     f"int), got uint32{list(kd.shape)}")
    episode = EpisodeState(obs.prompt, tokens, mask, kd, 0)
  elif obs.prompt is not None and obs.prompt != episode.prompt:
    raise ObservationError("prompt", f"expected {episode.prompt!r} (this episode's instruction) "
                                     "or none; send episode_start: true to start an episode "
                                     "with a new one")
  step = obs.step if obs.step is not None else episode.chunks * spec.action_horizon
  request = SlotRequest(slot=slot, images=obs.images, proprio=obs.proprio, step=step, start=start,
                        tokens=episode.tokens, token_mask=episode.token_mask,
                        key_data=episode.key_data, chunk_index=episode.chunks)
  return request, dataclasses.replace(episode, chunks=episode.chunks + 1)


# ----------------------------------------------------------------------------- device side
@struct.dataclass
class PoolState:
  """Every slot's state: policy ``VLAState`` leaves with a leading [S + 1] axis;
  last_actions f32[S + 1, C, A]: the chunk each slot returned last (robot units)."""
  policy: policies.VLAState
  last_actions: at.Float[at.Array, "B C A"]


def _slot_step(policy: policies.VLAPolicy, cameras, state, last_actions, images, proprio, step,
               start, tokens, token_mask, kd, chunk_index):
  """One session's row (unbatched; vmapped over rows)."""
  obs = {c: images[i] for i, c in enumerate(cameras)}
  obs.update(proprio=proprio, step=step)
  fresh = policy.init_state({"tokens": tokens, "token_mask": token_mask}, obs, None)
  cont = policy.commit(state, last_actions, obs)
  state = jax.tree.map(lambda f, c: jnp.where(start, f, c), fresh, cont)
  rng = jax.random.fold_in(jax.random.wrap_key_data(kd), chunk_index)
  return policy.act(state, obs, None, rng)


def _pool_step(policy, cameras, pool: PoolState, idx, images, proprio, step, start, tokens,
               token_mask, kd, chunk_index):
  gathered = jax.tree.map(lambda x: x[idx], pool.policy)
  row = functools.partial(_slot_step, policy, cameras)
  actions, new = jax.vmap(row)(gathered, pool.last_actions[idx], images, proprio, step, start,
                               tokens, token_mask, kd, chunk_index)
  scatter = lambda p, n: p.at[idx].set(n)
  return actions, PoolState(policy=jax.tree.map(scatter, pool.policy, new),
                            last_actions=scatter(pool.last_actions, actions))


def buckets(max_batch: int, sizes: tuple[int, ...] = ()) -> tuple[int, ...]:
  """Batch sizes compiled for a pool step: ``sizes`` and ``max_batch``, or by default the
  powers of two below ``max_batch``, and it."""
  if max_batch < 1:
    raise ValueError(f"max_batch must be >= 1, got {max_batch}")
  if any(not 1 <= b <= max_batch for b in sizes):
    raise ValueError(f"--batch-sizes {list(sizes)} must lie in [1, --max-batch={max_batch}]")
  if sizes:
    return tuple(sorted(set(sizes) | {max_batch}))
  out, b = [], 1
  while b < max_batch:
    out.append(b)
    b *= 2
  return tuple(out) + (max_batch,)


class SlotPool:
  """The device state of ``max_sessions`` sessions and the compiled pool steps.

  Not thread-safe: ``step`` and ``warmup`` run on one (inference) thread; ``acquire`` and
  ``release`` on the event loop.
  """

  def __init__(self, policy: policies.VLAPolicy, max_sessions: int, max_batch: int | None = None,
               batch_sizes: tuple[int, ...] = ()):
    """``batch_sizes``: the compiled buckets (default ``buckets(max_batch)``); each must be
    in [1, max_batch], and max_batch is always one (fewer buckets compile faster, more
    waste less padding)."""
    if max_sessions < 1:
      raise ValueError(f"--max-sessions must be >= 1, got {max_sessions}")
    max_batch = max_sessions if max_batch is None else max_batch
    if not 1 <= max_batch <= max_sessions:
      raise ValueError(f"--max-batch must be in [1, --max-sessions={max_sessions}], got {max_batch}")
    self.policy, self.cfg = policy, policy.cfg
    self.max_sessions, self.max_batch = max_sessions, max_batch
    self.buckets = buckets(max_batch, tuple(batch_sizes))
    self.scratch = max_sessions
    self._free = list(range(max_sessions))
    cfg = self.cfg
    self.key_shape = tuple(np.asarray(jax.random.key_data(jax.random.key(0))).shape)
    self._dummy = SlotRequest(
        slot=self.scratch, images=np.zeros((len(cfg.cameras), cfg.image_size, cfg.image_size, 3), np.uint8),
        proprio=np.zeros((cfg.proprio_dim,), np.float32), step=0, start=True,
        tokens=np.zeros((cfg.max_lang_tokens,), np.int32),
        token_mask=np.zeros((cfg.max_lang_tokens,), bool),
        key_data=np.zeros(self.key_shape, np.uint32), chunk_index=0)
    donate = () if jax.default_backend() == "cpu" else (2,)   # CPU cannot donate
    self._step = jax.jit(_pool_step, static_argnums=(1,), donate_argnums=donate)
    self.state = self._initial_state()

  def _initial_state(self) -> PoolState:
    n = self.max_sessions + 1
    a = self._arrays([self._dummy] * n)
    obs = {c: a["images"][:, i] for i, c in enumerate(self.cfg.cameras)}
    obs.update(proprio=a["proprio"], step=a["step"])
    prepared = {"tokens": a["tokens"], "token_mask": a["token_mask"]}
    init = jax.jit(jax.vmap(lambda p, o: self.policy.init_state(p, o, None)))
    zeros = jnp.zeros((n, self.cfg.chunk, self.cfg.action_dim), jnp.float32)
    # Committed to the parameters' device, as every later step's output is: one compiled
    # program per bucket, whether warming up or serving.
    device = jax.tree.leaves(self.policy.params)[0].sharding
    return jax.device_put(PoolState(policy=init(prepared, obs), last_actions=zeros), device)

  @property
  def free_slots(self) -> int:
    return len(self._free)

  def acquire(self) -> int:
    if not self._free:
      raise SessionLimitError(f"server full: all {self.max_sessions} sessions (--max-sessions) "
                              "are in use; retry later")
    return self._free.pop(0)

  def release(self, slot: int) -> None:
    if slot not in self._free and 0 <= slot < self.max_sessions:
      self._free.append(slot)

  def bucket(self, n: int) -> int:
    for b in self.buckets:
      if b >= n:
        return b
    raise ValueError(f"{n} requests exceed max_batch={self.max_batch}")

  @staticmethod
  def _arrays(requests: list[SlotRequest]) -> dict[str, np.ndarray]:
    return {"idx": np.array([r.slot for r in requests], np.int32),
            "images": np.stack([r.images for r in requests]),
            "proprio": np.stack([r.proprio for r in requests]).astype(np.float32),
            "step": np.array([r.step for r in requests], np.int32),
            "start": np.array([r.start for r in requests], bool),
            "tokens": np.stack([r.tokens for r in requests]),
            "token_mask": np.stack([r.token_mask for r in requests]),
            "kd": np.stack([r.key_data for r in requests]).astype(np.uint32),
            "chunk_index": np.array([r.chunk_index for r in requests], np.int32)}

  def step(self, requests: list[SlotRequest]) -> np.ndarray:
    """Serves ``requests`` (distinct slots, at most ``max_batch``) in one compiled step;
    returns their actions f32[n, C, A] in robot units. Blocks until they are on the host."""
    n = len(requests)
    if len({r.slot for r in requests}) != n:
      raise ValueError("one pool step serves each slot at most once")
    b = self.bucket(n)
    return np.asarray(self._run(list(requests) + [self._dummy] * (b - n))[:n])

  def _run(self, requests: list[SlotRequest]):
    a = self._arrays(requests)
    actions, self.state = self._step(self.policy, self.cfg.cameras, self.state, a["idx"],
                                     a["images"], a["proprio"], a["step"], a["start"],
                                     a["tokens"], a["token_mask"], a["kd"], a["chunk_index"])
    return actions

  def warmup(self) -> dict[int, float]:
    """Compiles and runs every bucket once on the scratch slot (no session's slot is
    touched); returns seconds per bucket."""
    times = {}
    for b in self.buckets:
      t0 = time.perf_counter()
      jax.block_until_ready(self._run([self._dummy] * b))
      times[b] = time.perf_counter() - t0
    return times
