"""MJX suite episodes driven through a policy server: the environment runs here, the
policy behind ``ws://...``, one connection (session) per episode.

Each chunk: every live episode sends its observation (this project's keys; the prompt
and the episode's noise key from ``suites.make_episodes`` with the first one), all
replies are read (the server batches the sessions), then every episode executes its
chunk with ``rollout.execute_chunk``, as ``rollout.rollout`` does in-process. With the
same episodes, served and in-process rollouts give the same actions up to float
rounding between differently batched programs.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from reflective_jax.envs import suite as suite_lib
from reflective_jax.eval import rollout, suites


@dataclasses.dataclass(frozen=True)
class ServedRollout:
  """success bool[B], steps int32[B], actions f32[B, n_chunks, C, A] (zeros after done),
  latency_ms: round trips of every chunk of every episode."""
  success: np.ndarray
  steps: np.ndarray
  actions: np.ndarray
  latency_ms: np.ndarray


def _openpi_client(uri: str):
  from openpi_client import websocket_client_policy  # pylint: disable=import-outside-toplevel
  return websocket_client_policy.WebsocketClientPolicy(uri)


def _own_client(uri: str):
  from reflective_jax.serve import client  # pylint: disable=import-outside-toplevel
  return client.Client(uri)


def connect(uri: str, prefer_openpi: bool = True) -> Callable[[], object]:
  """A factory of clients for ``uri``: openpi-client's ``WebsocketClientPolicy`` when it
  is installed (and preferred), else ``serve.client.Client`` (same protocol)."""
  if prefer_openpi:
    try:
      import openpi_client  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import
      return lambda: _openpi_client(uri)
    except ImportError:
      pass
  return lambda: _own_client(uri)


def run(uri: str, suite: suite_lib.Suite, ev: suites.EvalSuite,
        batch: Sequence[suites.Instance], prefer_openpi: bool = True) -> ServedRollout:
  """Runs ``batch`` for ``ev.horizon`` steps with the policy served at ``uri``: one
  connection per episode, the chunk's requests sent concurrently (one thread each)."""

  class _Prompts:                                   # make_episodes wants a policy.prepare
    @staticmethod
    def prepare(instructions):
      return {"n": np.zeros((len(instructions),), np.int32)}

  eps = suites.make_episodes(ev, batch, _Prompts())
  b, horizon = len(batch), ev.horizon
  env = jax.jit(jax.vmap(suite.reset))(eps.reset_key, eps.task, eps.perturbation)
  observe = jax.jit(jax.vmap(lambda e: rollout.observation(suite, e)))
  execute = jax.jit(jax.vmap(lambda e, a, d: rollout.execute_chunk(suite, e, a, d, horizon)))
  obs = jax.device_get(observe(env))
  done = np.asarray(env.success) | (horizon <= 0)
  diverged = np.zeros((b,), bool)
  keys = np.asarray(jax.random.key_data(eps.policy_key))
  make = connect(uri, prefer_openpi)
  clients = [make() for _ in range(b)]
  meta = clients[0].get_server_metadata()
  cameras, chunk, adim = meta["cameras"], meta["action_horizon"], meta["action_dim"]
  n = rollout.num_chunks(horizon, chunk)
  actions = np.zeros((b, n, chunk, adim), np.float32)
  latency = []

  def infer(i, t):
    o = {c: np.asarray(obs[c][i]) for c in cameras}
    o["proprio"] = np.asarray(obs["proprio"][i], np.float32)
    if t == 0:
      o.update(prompt=batch[i].instruction, seed=keys[i])
    t0 = time.perf_counter()
    reply = clients[i].infer(o)
    return reply["actions"], (time.perf_counter() - t0) * 1e3

  try:
    with concurrent.futures.ThreadPoolExecutor(b) as pool:
      for t in range(n):
        live = np.flatnonzero(~done)
        if live.size == 0:
          break
        for i, (a, ms) in zip(live, pool.map(lambda i: infer(i, t), live)):
          actions[i, t] = a
          latency.append(ms)
        env, new_done, bad = execute(env, jnp.asarray(actions[:, t]), jnp.asarray(done))
        done, diverged = np.asarray(new_done), diverged | np.asarray(bad)
        obs = jax.device_get(observe(env))
  finally:
    for c in clients:
      c._ws.close() if hasattr(c, "_ws") else c.close()   # openpi's client has no close()
  return ServedRollout(success=np.asarray(env.success) & ~diverged, steps=np.asarray(env.step),
                       actions=actions, latency_ms=np.asarray(latency))
