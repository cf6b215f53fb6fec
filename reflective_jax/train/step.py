"""The train state, its sharded creation, and the jitted train step.

Parameters are float32 master weights; the model casts them to ``ModelConfig.dtype``
(bf16 for ``small``/``base``) inside its matmuls, so gradients and Adam's second moment
stay float32, and its first moment too unless ``OptimConfig.mu_dtype`` says bfloat16
(``base_pi05``). The state is born sharded: ``jax.eval_shape`` gives the shapes, and ``init``
and ``tx.init`` are jitted with ``out_shardings``, so no device ever holds a full
replica of an FSDP-split array. The step donates the state and folds the step number
into the run's key for the flow-matching noise and times.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from reflective_jax.model import policy
from reflective_jax.model.batch import Batch
from reflective_jax.train import mesh as mesh_lib
from reflective_jax.train import optim
from reflective_jax.train.config import TrainConfig


@struct.dataclass
class TrainState:
  step: jax.Array                  # int32[]: updates applied so far
  params: Any                      # float32 master weights (policy.policy_spec tree)
  opt_state: Any
  ema_params: Any = None           # float32, like params; None without EMA


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
  return optim.make_optimizer(cfg.optim, cfg.steps, policy_shapes(cfg))


def policy_shapes(cfg: TrainConfig):
  return jax.eval_shape(lambda: policy.init(cfg.model, jax.random.key(0)))


def state_shardings(cfg: TrainConfig, mesh: jax.sharding.Mesh, tx) -> TrainState:
  """The NamedSharding of every leaf of the train state."""
  spec = policy.policy_spec(cfg.model)
  params_sh = mesh_lib.param_shardings(spec, mesh, min_bytes=cfg.fsdp_min_bytes)
  p_shapes = policy_shapes(cfg)
  opt_shapes = jax.eval_shape(tx.init, p_shapes)
  return TrainState(step=mesh_lib.replicated(mesh), params=params_sh,
                    opt_state=mesh_lib.state_shardings(opt_shapes, p_shapes, params_sh, mesh),
                    ema_params=params_sh if cfg.ema_decay > 0 else None)


def abstract_state(cfg: TrainConfig, mesh: jax.sharding.Mesh, tx) -> TrainState:
  """ShapeDtypeStructs with shardings (the restore target of a checkpoint)."""
  sh = state_shardings(cfg, mesh, tx)
  p_shapes = policy_shapes(cfg)
  shapes = TrainState(step=jax.ShapeDtypeStruct((), jnp.int32), params=p_shapes,
                      opt_state=jax.eval_shape(tx.init, p_shapes),
                      ema_params=p_shapes if cfg.ema_decay > 0 else None)
  return jax.tree.map(lambda s, h: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=h), shapes, sh)


def init_state(cfg: TrainConfig, mesh: jax.sharding.Mesh, tx) -> TrainState:
  """A fresh state, every array created directly in its sharding."""
  sh = state_shardings(cfg, mesh, tx)
  key = jax.random.fold_in(jax.random.key(cfg.seed), 0)
  params = jax.jit(functools.partial(policy.init, cfg.model), out_shardings=sh.params)(key)
  return state_from_params(cfg, mesh, tx, params)


def state_from_params(cfg: TrainConfig, mesh: jax.sharding.Mesh, tx, params) -> TrainState:
  """A step-0 state around existing parameters (e.g. pretrained ones), moved to their
  shardings; the optimizer state (and EMA) is created in the parameters' shardings."""
  sh = state_shardings(cfg, mesh, tx)
  params = jax.device_put(params, sh.params)
  opt_state = jax.jit(tx.init, out_shardings=sh.opt_state)(params)
  ema = None
  if cfg.ema_decay > 0:
    ema = jax.jit(lambda p: jax.tree.map(jnp.copy, p), out_shardings=sh.ema_params)(params)
  step = jax.device_put(jnp.zeros([], jnp.int32), sh.step)
  return TrainState(step=step, params=params, opt_state=opt_state, ema_params=ema)


def _microbatches(batch: Batch, n: int) -> Batch:
  """[B, ...] -> [n, B/n, ...]; micro-batch i = examples i::n (keeps the B split intact)."""
  return jax.tree.map(lambda x: jnp.moveaxis(x.reshape(x.shape[0] // n, n, *x.shape[1:]), 1, 0),
                      batch)


def _grads(cfg: TrainConfig, mesh, params, batch: Batch, rng):
  def loss_fn(p, b, r):
    if cfg.gather_params:            # one all-gather per step; grads reduce-scatter back
      p = jax.lax.with_sharding_constraint(p, jax.tree.map(lambda _: mesh_lib.replicated(mesh), p))
    return policy.loss(cfg.model, p, b, r, keyframe_weight=cfg.keyframe_weight)

  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
  n = cfg.grad_accum
  if n == 1:
    (_, metrics), grads = grad_fn(params, batch, rng)
    return grads, metrics

  def body(carry, xs):
    i, mb = xs
    (_, m), g = grad_fn(params, mb, jax.random.fold_in(rng, i))
    return jax.tree.map(jnp.add, carry, (g, m)), None

  zeros = jax.tree.map(jnp.zeros_like, params)
  m_shape = jax.eval_shape(lambda: grad_fn(params, jax.tree.map(lambda x: x[0], _microbatches(batch, n)),
                                           rng)[0][1])
  m0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), m_shape)
  (grads, metrics), _ = jax.lax.scan(body, (zeros, m0), (jnp.arange(n), _microbatches(batch, n)))
  return jax.tree.map(lambda x: x / n, (grads, metrics))


def make_train_step(cfg: TrainConfig, mesh: jax.sharding.Mesh, tx, norms: bool = True):
  """The jitted ``step(state, batch) -> (state, metrics)``; ``state`` is donated.

  metrics (float32 scalars): ``loss``, ``loss_k{i}``, ``valid_frames``, ``grad_norm``
  (before clipping, all groups), ``lr/vlm``, ``lr/expert``, and with ``norms``
  ``param_norm`` and ``update_norm``. Those two reductions over the new parameters and the
  updates keep XLA from computing the Adam moments and the parameter update in one pass
  (base_pi05 on one H100, 2026-12-25: 1,358.9 ms a step with them, 1,337.9 ms without), so
  ``loop.train`` runs the program with them on logged steps only. The two programs
  compute the same update; XLA may fuse its arithmetic differently in each, so they can
  round it differently in the last bits."""
  sh = state_shardings(cfg, mesh, tx)
  batch_sh = mesh_lib.batch_sharding(mesh)

  def step(state: TrainState, batch: Batch):
    batch = mesh_lib.constrain_batch(batch, mesh)
    rng = jax.random.fold_in(jax.random.key(cfg.seed), state.step + 1)
    grads, metrics = _grads(cfg, mesh, state.params, batch, rng)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema_params
    if ema is not None:
      ema = optim.ema_update(ema, params, cfg.ema_decay)
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads),
                   **optim.learning_rates(cfg.optim, cfg.steps, state.step))
    if norms:
      metrics.update(param_norm=optax.tree.norm(params), update_norm=optax.tree.norm(updates))
    new = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema)
    return new, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)

  return jax.jit(step, in_shardings=(sh, batch_sh), out_shardings=(sh, mesh_lib.replicated(mesh)),
                 donate_argnums=(0,))
