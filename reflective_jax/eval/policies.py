"""The policy plug-in point of the evaluator, the Reflective VLA adapter, and the
scripted expert as a policy.

A policy is a pytree (``flax.struct`` dataclass: parameters are leaves, settings are
static fields) with four methods. All but ``prepare`` are pure and written for *one*
episode; the rollout ``vmap``s them over episodes, so no two episodes can share state
and finished episodes are frozen with one ``jnp.where`` over batch-leading leaves.

  prepare(instructions)              host side, before jit: per-episode inputs (e.g.
                                     token ids) as numpy arrays with a leading [B] axis.
  init_state(prepared, obs, env)     the state at the episode's start (empty context).
  act(state, obs, env, rng)          -> (actions f32[C, 7] absolute EE commands, state);
                                     for the VLA this is ``cache.advance`` (the previous
                                     chunk's A, O' and this frame's L, tau, O in one
                                     decoder pass) then ``cache.act``.
  commit(state, actions, next_obs)   -> state after the chunk was executed (the VLA
                                     keeps A_t and encodes O_{t+C}).

``obs`` is ``Suite.observe(env)`` plus ``"step"`` (int32, the episode step, tau):
{"third_person": uint8[H, W, 3], "wrist": uint8[H, W, 3], "proprio": f32[7], "step": int32}.
``env`` is the privileged environment ``State``; learned policies must ignore it, the
scripted expert reads it (that is the expert hook).
"""

from __future__ import annotations

import functools
from typing import Any, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.cameras import CAMERAS
from reflective_jax.data import relative
from reflective_jax.data import stats as stats_lib
from reflective_jax.envs import expert as expert_lib
from reflective_jax.envs import suite as suite_lib
from reflective_jax.model import cache as cache_lib
from reflective_jax.model import policy as policy_lib
from reflective_jax.model.configs import EVICTION_MODES, ModelConfig
from reflective_jax.model.tokenizer import get_tokenizer

ENV_CAMERAS = CAMERAS
Obs = dict[str, at.Array]


class Policy(Protocol):
  """What ``rollout.rollout`` needs from a policy (see the module docstring)."""
  chunk: int

  def prepare(self, instructions: Sequence[str]) -> Any: ...

  def init_state(self, prepared: Any, obs: Obs, env: suite_lib.State) -> Any: ...

  def act(self, state: Any, obs: Obs, env: suite_lib.State,
          rng: at.Key[at.Array, ""]) -> tuple[at.Float[at.Array, "C 7"], Any]: ...

  def commit(self, state: Any, actions: at.Float[at.Array, "C 7"], next_obs: Obs) -> Any: ...


# ----------------------------------------------------------------------------- compatibility
def check_compatible(cfg: ModelConfig, image_size: int, cameras: Sequence[str] = ENV_CAMERAS,
                     action_dim: int = suite_lib.ACTION_DIM, proprio_dim: int = 7) -> None:
  """Refuses a model config the environment suite cannot feed, naming the mismatch."""
  problems = []
  missing = [c for c in cfg.cameras if c not in cameras]
  if missing:
    problems.append(f"cameras {list(cfg.cameras)} include {missing}, which the suite does not "
                    f"render (it has {list(cameras)})")
  if cfg.image_size != image_size:
    problems.append(f"image_size={cfg.image_size} but the suite renders {image_size}x{image_size} "
                    f"(pass --image-size {cfg.image_size} or retrain)")
  if cfg.action_dim != action_dim:
    problems.append(f"action_dim={cfg.action_dim} but the suite takes {action_dim}-dim absolute "
                    "EE commands")
  if cfg.proprio_dim != proprio_dim:
    problems.append(f"proprio_dim={cfg.proprio_dim} but the suite reports {proprio_dim}")
  if problems:
    raise ValueError(f"checkpoint config {cfg.name!r} does not match the evaluation suite: "
                     + "; ".join(problems))


# ----------------------------------------------------------------------------- VLA adapter
@struct.dataclass
class NormArrays:
  """One field's normalisation statistics as pytree leaves (duck-types ``stats.DimStats``)."""
  mean: at.Float[at.Array, "D"]
  std: at.Float[at.Array, "D"]
  q01: at.Float[at.Array, "D"]
  q99: at.Float[at.Array, "D"]

  @classmethod
  def from_stats(cls, s: stats_lib.DimStats) -> "NormArrays":
    return cls(*(jnp.asarray(getattr(s, k), jnp.float32) for k in ("mean", "std", "q01", "q99")))

  @property
  def dim(self) -> int:
    return int(self.mean.shape[0])


@struct.dataclass
class VLAState:
  """Per episode. cache: a batch-1 ``KVCache``; obs_tokens: the current observation's
  tokens (encoded once: by ``init_state`` or, as the consequence, by ``commit``);
  prev_actions: the last executed chunk (normalised), which ``act`` encodes into the
  cache together with the new observation (``cache.advance``); has_prev: False until
  the first ``commit``; chunk_origin: the raw proprio of the frame the last chunk was decided
  at (what relative actions are relative to)."""
  cache: cache_lib.KVCache
  obs_tokens: Any
  tokens: at.Int[at.Array, "T"]
  token_mask: at.Bool[at.Array, "T"]
  prev_actions: at.Float[at.Array, "1 C A"]
  has_prev: at.Bool[at.Array, "1"]
  chunk_origin: at.Float[at.Array, "P"]


@functools.lru_cache(maxsize=8)
def _tokenizer(spec: str, vocab_size: int):
  return get_tokenizer(spec, vocab_size)


@struct.dataclass
class VLAPolicy:
  """Reflective VLA (any K, any context ablation) behind the ``Policy`` interface.

  Proprio is normalised and actions unnormalised with the training statistics and
  mode; with ``relative_action_dims`` (the run's ``data.relative_action_dims``) the model's
  chunks are relative to the proprio of the frame they are decided at, and are made
  absolute before they leave ``act`` (and relative again when ``commit`` keeps them). The
  instruction is tokenised on the host by ``prepare``. ``from_train_config`` reads these
  settings from a run's config.
  """
  params: Any
  proprio_stats: NormArrays
  action_stats: NormArrays
  cfg: ModelConfig = struct.field(pytree_node=False)
  normalization: str = struct.field(pytree_node=False, default="quantile")
  tokenizer: str = struct.field(pytree_node=False, default="builtin")
  eviction: str = struct.field(pytree_node=False, default="fast")
  num_steps: int | None = struct.field(pytree_node=False, default=None)
  blind_context: bool = struct.field(pytree_node=False, default=False)
  relative_action_dims: tuple[int, ...] = struct.field(pytree_node=False, default=())
  """True: the context window (and the pending chunk) is emptied before every chunk, so
  each decision sees only the current frame, as at an episode's first step except that
  the step index tau is the real one (a test of whether a K>1 model reads its context)."""

  @classmethod
  def create(cls, cfg: ModelConfig, params, norm: stats_lib.NormStats, *,
             normalization: str = "quantile", tokenizer: str = "builtin",
             eviction: str = "fast", num_steps: int | None = None,
             blind_context: bool = False,
             relative_action_dims: Sequence[int] = (),
             serving_weights: bool = False) -> "VLAPolicy":
    """``serving_weights``: hold ``params`` in ``cache.serving_params``' layout (the same
    values; no weight copied inside the cached step's loops, which the latency of one
    robot's step is dominated by at batch 1; benchmarks/RESULTS.md, KV cache)."""
    if eviction not in EVICTION_MODES:
      raise ValueError(f"unknown eviction mode {eviction!r}; valid: {EVICTION_MODES}")
    if normalization not in stats_lib.MODES:
      raise ValueError(f"unknown normalisation mode {normalization!r}; valid: {stats_lib.MODES}")
    for name, s, dim in (("proprio", norm.proprio, cfg.proprio_dim),
                         ("actions", norm.actions, cfg.action_dim)):
      if s.dim != dim:
        raise ValueError(f"normalisation statistics of {name} have {s.dim} dims, the model "
                         f"config {cfg.name!r} has {dim}")
    relative.check_dims(relative_action_dims, cfg.proprio_dim, cfg.action_dim, "VLAPolicy")
    if serving_weights:
      params = jax.jit(lambda p: cache_lib.serving_params(cfg, p))(params)
    return cls(params=params, proprio_stats=NormArrays.from_stats(norm.proprio),
               action_stats=NormArrays.from_stats(norm.actions), cfg=cfg,
               normalization=normalization, tokenizer=tokenizer, eviction=eviction,
               num_steps=num_steps, blind_context=blind_context,
               relative_action_dims=tuple(relative_action_dims))

  @classmethod
  def from_train_config(cls, tcfg, params, norm: stats_lib.NormStats, **kw) -> "VLAPolicy":
    """``create`` with the normalisation, tokenizer and action space of the run whose
    ``TrainConfig`` is ``tcfg``; ``kw``: eviction, num_steps, blind_context, serving_weights."""
    return cls.create(tcfg.model, params, norm, normalization=tcfg.data.normalization,
                      tokenizer=tcfg.data.tokenizer,
                      relative_action_dims=tcfg.data.relative_action_dims, **kw)

  @property
  def chunk(self) -> int:
    return self.cfg.chunk

  def prepare(self, instructions: Sequence[str]) -> dict[str, np.ndarray]:
    """{"tokens": int32[B, T], "token_mask": bool[B, T], "truncated": bool[B]}; instructions
    longer than ``max_lang_tokens`` are truncated (and flagged), not refused."""
    tok = _tokenizer(self.tokenizer, self.cfg.vocab_size)
    t = self.cfg.max_lang_tokens
    ids, masks, cut = [], [], []
    for text in instructions:
      i, m = tok.encode(text, 4096)
      ids.append(i[:t])
      masks.append(m[:t])
      cut.append(bool(m[t:].any()))
    return {"tokens": np.stack(ids).astype(np.int32), "token_mask": np.stack(masks),
            "truncated": np.array(cut)}

  def _encode(self, obs: Obs):
    """Observation tokens of one episode's obs, with a batch axis of 1."""
    images = jnp.stack([obs[c] for c in self.cfg.cameras])[None]          # [1, N, H, W, 3]
    proprio = stats_lib.normalize(obs["proprio"].astype(jnp.float32), self.proprio_stats,
                                  self.normalization)[None]
    return policy_lib.encode_observation(self.cfg, self.params, images, proprio)

  def actions_to_model(self, actions: at.Float[at.Array, "... C A"],
                       origin: at.Float[at.Array, "... P"]) -> at.Float[at.Array, "... C A"]:
    """Absolute commands -> the model's space (relative to ``origin`` if the run's are, then
    normalised)."""
    rel = relative.to_relative(actions.astype(jnp.float32), origin, self.relative_action_dims)
    return stats_lib.normalize(rel, self.action_stats, self.normalization)

  def actions_from_model(self, actions: at.Float[at.Array, "... C A"],
                         origin: at.Float[at.Array, "... P"]) -> at.Float[at.Array, "... C A"]:
    """Inverse of ``actions_to_model``: a predicted chunk as absolute commands."""
    raw = stats_lib.unnormalize(actions, self.action_stats, self.normalization)
    return relative.to_absolute(raw, origin, self.relative_action_dims).astype(jnp.float32)

  def init_state(self, prepared, obs: Obs, env=None) -> VLAState:
    return VLAState(cache=cache_lib.reset(self.cfg, 1), obs_tokens=self._encode(obs),
                    tokens=jnp.asarray(prepared["tokens"]),
                    token_mask=jnp.asarray(prepared["token_mask"]),
                    prev_actions=jnp.zeros((1, self.cfg.chunk, self.cfg.action_dim), jnp.float32),
                    has_prev=jnp.zeros((1,), bool),
                    chunk_origin=obs["proprio"].astype(jnp.float32))

  def act(self, state: VLAState, obs: Obs, env, rng) -> tuple[at.Float[at.Array, "C 7"], VLAState]:
    """commit the previous chunk and its consequence and observe (L, tau_t, O_t) in one
    decoder pass (``cache.advance``), then denoise the chunk."""
    del env  # a learned policy sees only obs
    step = jnp.reshape(obs["step"], (1,)).astype(jnp.int32)
    cache, has_prev = state.cache, state.has_prev
    if self.blind_context:
      cache, has_prev = cache_lib.reset(self.cfg, 1), jnp.zeros_like(has_prev)
    cache = cache_lib.advance(self.cfg, self.params, cache, state.prev_actions, has_prev,
                              state.obs_tokens, state.tokens[None], state.token_mask[None], step,
                              self.eviction)
    noise = jax.random.normal(rng, (1, self.cfg.chunk, self.cfg.action_dim), jnp.float32)
    a = cache_lib.act(self.cfg, self.params, cache, noise, self.num_steps)[0]
    origin = obs["proprio"].astype(jnp.float32)
    return self.actions_from_model(a, origin), state.replace(cache=cache, chunk_origin=origin)

  def commit(self, state: VLAState, actions, next_obs: Obs) -> VLAState:
    """Keeps the executed chunk and encodes its consequence O_{t+C}, whose tokens are also
    the next observation's (gap 0: encoded once); the next ``act`` writes the triplet's
    tail into the cache."""
    nxt = self._encode(next_obs)
    a = self.actions_to_model(actions, state.chunk_origin)
    return state.replace(obs_tokens=nxt, prev_actions=a[None], has_prev=jnp.ones((1,), bool))


# ----------------------------------------------------------------------------- scripted expert
@struct.dataclass
class ExpertPolicy:
  """The privileged scripted expert, chunked: ``act`` plans C closed-loop steps by
  simulating them on a copy of the (deterministic) environment, so executing the chunk
  reproduces ``expert.rollout`` step for step. Costs a second physics pass per chunk.
  ``compensate=False``: the bias-blind expert (plans in the commanded frame, never
  compensates the calibration bias): the floor of a calibration suite, where the
  compensating expert is the ceiling. ``blind_steps`` > 0: bias-blind for the episode's
  first ``blind_steps`` steps, then compensating (``expert.rollout``'s ``blind_steps``);
  with one chunk, the best a policy that infers the bias from its context's consequences
  can do, since its first chunk is decided with an empty context. ``compensate`` and
  ``blind_steps`` are leaves, so every expert runs one compiled rollout."""
  suite: suite_lib.Suite = struct.field(pytree_node=False)
  chunk: int = struct.field(pytree_node=False, default=10)
  compensate: at.Bool[at.Array, ""] = True
  blind_steps: at.Int[at.Array, ""] = 0

  def prepare(self, instructions: Sequence[str]) -> dict[str, np.ndarray]:
    return {"dummy": np.zeros((len(instructions),), np.int32)}

  @classmethod
  def create(cls, su: suite_lib.Suite, chunk: int = 10, compensate: bool = True,
             blind_steps: int = 0) -> "ExpertPolicy":
    return cls(suite=su, chunk=chunk, compensate=jnp.asarray(compensate),
               blind_steps=jnp.asarray(blind_steps, jnp.int32))

  def _compensating(self, env: suite_lib.State) -> at.Bool[at.Array, ""]:
    return expert_lib.compensating_at(env.step, self.compensate, self.blind_steps)

  def init_state(self, prepared, obs, env: suite_lib.State) -> expert_lib.ExpertState:
    del prepared, obs
    return expert_lib.init(self.suite, env, self._compensating(env))

  def act(self, state, obs, env: suite_lib.State, rng):
    del obs, rng

    def one(carry, _):
      s, es = carry
      a, es = expert_lib.act(self.suite, s, es, self._compensating(s))
      return (self.suite.step(s, a), es), a

    (_, es), actions = jax.lax.scan(one, (env, state), None, length=self.chunk)
    return actions, es

  def commit(self, state, actions, next_obs):
    del actions, next_obs
    return state
