"""Batched evaluation rollouts as one compiled program (DESIGN.md §4, paper App. C).

``rollout`` is a ``lax.scan`` over action chunks of a ``vmap`` over episodes. The carry
is (environment state, policy state incl. the KV cache, current observation, done);
each scan step does observe -> act -> execute C steps -> commit, at the fixed
evaluation stride (gap 0: the consequence of chunk t is the observation of chunk t+1).
Every episode starts from an empty context. An episode is done once the
environment's own success test holds or its horizon is reached; from then on the
environment steps inside the chunk are masked and the carry stops changing
(``jnp.where`` over the state pytree). Per-episode randomness (policy noise) is
``fold_in(episode.policy_key, chunk index)``, so results do not depend on the batch.

Latency cannot be timed inside a scan; ``measure_latency`` times the same vmapped
policy step (act + commit at the rollout's batch size), jitted on its own.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.cameras import CAMERAS
from reflective_jax.envs import perturb, tasks
from reflective_jax.envs.suite import State, Suite


@struct.dataclass
class Episodes:
  """A batch of episode instances (every leaf has a leading [B] axis)."""
  task: tasks.TaskSpec
  perturbation: perturb.Perturbation
  reset_key: at.Key[at.Array, "B"]
  policy_key: at.Key[at.Array, "B"]
  prepared: Any                       # ``policy.prepare(instructions)``


@struct.dataclass
class Carry:
  env: State
  policy: Any
  obs: dict
  done: at.Bool[at.Array, "B"]
  diverged: at.Bool[at.Array, "B"]    # the physics went non-finite (episode failed)


@struct.dataclass
class RolloutResult:
  """success bool[B]; steps int32[B]: environment steps executed (to success or the
  horizon); diverged bool[B]: stopped because the physics went non-finite (a failure);
  actions f32[B, n_chunks, C, 7]: the policy's chunks (steps after done are not
  executed); frames: camera -> uint8[R, n_chunks + 1, H, W, 3] at chunk boundaries
  for the episodes in ``record`` (empty dict if none)."""
  success: at.Bool[at.Array, "B"]
  steps: at.Int[at.Array, "B"]
  diverged: at.Bool[at.Array, "B"]
  actions: at.Float[at.Array, "B n C 7"]
  frames: dict


def observation(suite: Suite, env: State) -> dict:
  """What a policy sees of one episode: the suite's observation plus the step (tau)."""
  return {**suite.observe(env), "step": env.step}


def _where(mask, new, old):
  """Per-episode select over batch-leading pytrees: mask bool[B]."""
  def sel(n, o):
    return jnp.where(jnp.reshape(mask, mask.shape + (1,) * (n.ndim - 1)), n, o)
  return jax.tree.map(sel, new, old)


def execute_chunk(suite: Suite, env: State, actions: at.Float[at.Array, "C 7"],
                  done: at.Bool[at.Array, ""], horizon: int):
  """Runs the chunk's C steps of one episode, freezing it at success, at the horizon, or
  before a step whose physics turned non-finite (then ``diverged``; it counts as a
  failure). Returns (state, done, diverged)."""

  def one(carry, a):
    s, d, bad = carry
    new = suite.step(s, a)
    blew = ~(jnp.all(jnp.isfinite(new.data.qpos)) & jnp.all(jnp.isfinite(new.data.qvel)))
    s = jax.tree.map(lambda n, o: jnp.where(d | blew, o, n), new, s)
    bad = bad | (blew & ~d)
    return (s, d | bad | s.success | (s.step >= horizon), bad), None

  return jax.lax.scan(one, (env, done, jnp.bool_(False)), actions)[0]


def init_carry(suite: Suite, policy, episodes: Episodes, horizon: int) -> Carry:
  """Resets every environment and gives every episode an empty policy context."""
  env = jax.vmap(suite.reset)(episodes.reset_key, episodes.task, episodes.perturbation)
  obs = jax.vmap(lambda e: observation(suite, e))(env)
  pstate = jax.vmap(policy.init_state)(episodes.prepared, obs, env)
  b = env.step.shape[0]
  return Carry(env=env, policy=pstate, obs=obs, done=env.success | (horizon <= 0),
               diverged=jnp.zeros((b,), bool))


def over_episodes(fn, *args, group: int | None = None):
  """``jax.vmap(fn)(*args)`` over the leading (episode) axis, or with ``group``, in
  sequential groups of ``group`` episodes (``lax.map``): the same values, with the
  memory of ``group`` episodes at a time."""
  if group is None or group >= jax.tree.leaves(args)[0].shape[0]:
    return jax.vmap(fn)(*args)
  return jax.lax.map(lambda a: fn(*a), args, batch_size=group)


def chunk_step(suite: Suite, policy, carry: Carry, policy_key, t, horizon: int,
               policy_batch: int | None = None):
  """One scan step for the whole batch: observe -> act -> execute C steps -> commit.
  ``policy_batch``: episodes per policy call (act, commit); None = all at once."""
  rng = jax.vmap(lambda k: jax.random.fold_in(k, t))(policy_key)
  actions, pstate = over_episodes(policy.act, carry.policy, carry.obs, carry.env, rng,
                                  group=policy_batch)
  env, done, bad = jax.vmap(lambda e, a, d: execute_chunk(suite, e, a, d, horizon))(
      carry.env, actions, carry.done)
  obs = jax.vmap(lambda e: observation(suite, e))(env)
  pstate = over_episodes(policy.commit, pstate, actions, obs, group=policy_batch)
  new = Carry(env=env, policy=pstate, obs=obs, done=done, diverged=carry.diverged | bad)
  return _where(carry.done, carry, new), actions


def num_chunks(horizon: int, chunk: int) -> int:
  return -(-horizon // chunk)


def _rollout(suite: Suite, policy, episodes: Episodes, record: at.Int[at.Array, "R"],
             horizon: int, policy_batch: int | None = None) -> RolloutResult:
  carry = init_carry(suite, policy, episodes, horizon)
  frame = lambda o: {c: o[c][record] for c in CAMERAS}

  def body(c, t):
    c, actions = chunk_step(suite, policy, c, episodes.policy_key, t, horizon, policy_batch)
    return c, (actions, frame(c.obs))

  n = num_chunks(horizon, policy.chunk)
  carry_out, (actions, frames) = jax.lax.scan(body, carry, jnp.arange(n))
  first = frame(carry.obs)
  frames = {k: jnp.concatenate([first[k][None], frames[k]], 0).swapaxes(0, 1) for k in first}
  return RolloutResult(success=carry_out.env.success & ~carry_out.diverged,
                       steps=carry_out.env.step, diverged=carry_out.diverged,
                       actions=actions.swapaxes(0, 1), frames=frames)


_rollout_jit = jax.jit(_rollout, static_argnames=("suite", "horizon", "policy_batch"))


def _check_policy_batch(policy_batch: int | None) -> None:
  if policy_batch is not None and policy_batch < 1:
    raise ValueError(f"policy_batch must be >= 1 episode (or None: all at once), got {policy_batch}")


def rollout(suite: Suite, policy, episodes: Episodes, horizon: int,
            record: at.Int[at.ArrayLike, "R"] | None = None,
            policy_batch: int | None = None) -> RolloutResult:
  """Evaluates ``policy`` (a pytree, see ``policies.Policy``) on a batch of episodes for
  ``horizon`` environment steps, as one jitted program (recompiled per suite object,
  policy settings, batch size, horizon and number of recorded episodes).

  record: indices of episodes whose frames to return (at chunk boundaries), or None.
  policy_batch: run the policy (act, commit) on this many episodes at a time, in sequence
    inside the compiled step; None = the whole batch at once. Same results; caps the
    policy's memory (``small`` at 2048 episodes asked 119 GiB of an 80 GB H100 at once).
  """
  if horizon < 1:
    raise ValueError(f"horizon must be >= 1 environment step, got {horizon}")
  _check_policy_batch(policy_batch)
  b = int(episodes.reset_key.shape[0])
  record = np.zeros((0,), np.int32) if record is None else np.asarray(record, np.int32)
  if record.size and (record.min() < 0 or record.max() >= b):
    raise ValueError(f"record indices {record.tolist()} out of range for a batch of {b}")
  return _rollout_jit(suite, policy, episodes, jnp.asarray(record), horizon, policy_batch)


# ----------------------------------------------------------------------------- latency
def _policy_step(policy, pstate, obs, env, rng):
  actions, pstate = jax.vmap(policy.act)(pstate, obs, env, rng)
  return jax.vmap(policy.commit)(pstate, actions, obs), actions


_policy_step_jit = jax.jit(_policy_step)


def measure_latency(suite: Suite, policy, episodes: Episodes, context_frames: int = 1,
                    repeats: int = 5, policy_batch: int | None = None) -> dict[str, float]:
  """Wall time of one policy step (act + commit, jitted alone, vmapped over the batch one
  policy call of the rollout sees: all episodes, or the first ``policy_batch`` of them as
  in ``rollout(..., policy_batch=)``), median of ``repeats`` after a compile/warm-up call,
  at the first chunk (empty context) and once the K-slot window is full (every later chunk
  evicts). Environment steps and rendering are excluded. Returns milliseconds; ``batch``
  is the batch timed."""
  _check_policy_batch(policy_batch)
  if policy_batch is not None and policy_batch < int(episodes.reset_key.shape[0]):
    episodes = jax.tree.map(lambda x: x[:policy_batch], episodes)
  carry = jax.jit(init_carry, static_argnames=("suite", "horizon"))(suite, policy, episodes, 1)
  jax.block_until_ready(carry)
  rng = jax.vmap(lambda k: jax.random.fold_in(k, 0))(episodes.policy_key)
  args = (carry.obs, carry.env, rng)

  def timed(pstate):
    out = _policy_step_jit(policy, pstate, *args)
    jax.block_until_ready(out)                       # compile + warm-up
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(_policy_step_jit(policy, pstate, *args))
      times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3, out[0]

  first_ms, pstate = timed(carry.policy)
  for _ in range(max(context_frames - 1, 0)):        # fill the window
    pstate = _policy_step_jit(policy, pstate, *args)[0]
  full_ms, _ = timed(pstate)
  b = int(episodes.reset_key.shape[0])
  return {"batch": b, "context_frames": context_frames, "first_chunk_ms": first_ms,
          "full_window_ms": full_ms, "per_episode_full_window_ms": full_ms / b,
          "repeats": repeats}
