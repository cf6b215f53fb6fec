"""The decoder's layer loop for training with a backward of its own.

``run(layer, last, layers, xp, xq, cond, aux, kept)`` computes what ``lax.scan`` of
``layer`` over the stacked ``layers`` with remat policy ``attention_q_saveable`` computes,
and the same gradients, with two differences the scan and its policy cannot express:

* the last ``kept`` layers also keep their prefix MLP's gate and up for the backward
  (2 x [B, Lp, M] each), which the other layers recompute from the prefix stream. A
  scan stacks one set of residuals for every iteration, so under a policy it would keep
  them in all layers or none, and a ``lax.cond`` in its body keeps both branches'.
  Here the plain layers and the kept ones are two forward scans, each stacking its own
  residuals, and the backward writes each layer's weight gradient into one stacked
  buffer in place, so no weights or gradients are sliced or concatenated.
* the last layer is ``last``, which may skip work whose result nothing reads (the prefix
  stream's queries, outputs and MLP in the last layer, when the caller reads only the
  query stream). It runs outside the scans, and its backward recomputes it from its
  inputs.

What each layer keeps is explicit: its two input streams and the block-sparse kernel's
``Saved`` arrays (q, k, v, output and log-sum-exp in the kernel's order), recorded by
the forward's taps (``layer``'s stand-ins for the attention call and the prefix gate/up
GEMMs). The backward re-runs ``layer`` under ``jax.vjp`` with taps that return the saved
values instead of recomputing them: the attention's output comes from ``Saved`` and its
gradient from the backward kernels on it (``block_sparse.attend_from_saved``), and the
kept gate and up come from their buffers (their gradient is the two GEMMs' transposes),
so XLA drops the recomputations nothing reads. Everything else (norms, projections, RoPE,
the out-projection, the GELU) is recomputed, as remat recomputes it.

``layer(p, xp, xq, cond, aux, taps) -> (xp, xq)`` and ``last`` alike: one layer with
weights ``p`` (one slice of ``layers``); ``aux`` is a pytree of integer arrays (the
token layout, the kernel's plans) that the layer reads and that gets no gradient.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from reflective_jax import array_typing as at
from reflective_jax.kernels import block_sparse

Layer = Callable  # (p, xp, xq, cond, aux, taps) -> (xp, xq)


class _RecordingTaps:
  """The forward's taps: the attention runs its kernel and records ``Saved``; the prefix
  gate/up GEMMs run and, with ``keep_gate_up``, are recorded."""

  def __init__(self, keep_gate_up: bool):
    self.keep_gate_up = keep_gate_up
    self.saved = {}

  def attend(self, q, k, v, q_layout, k_layout, **kw):
    out, self.saved["attention"] = block_sparse.attend_saving(q, k, v, q_layout, k_layout, **kw)
    return out

  def gate_up(self, x, w_gate, w_up):
    gate, up = x @ w_gate, x @ w_up
    if self.keep_gate_up:
      self.saved["gate_up"] = (gate, up)
    return gate, up


class _ReplayingTaps:
  """The backward's taps: the attention's output and gradient from ``saved["attention"]``,
  and the prefix gate and up from ``saved["gate_up"]`` where the layer kept them."""

  def __init__(self, saved: dict):
    self.saved = saved

  def attend(self, q, k, v, q_layout, k_layout, **kw):
    return block_sparse.attend_from_saved(q, k, v, self.saved["attention"], q_layout, k_layout,
                                          **kw)

  def gate_up(self, x, w_gate, w_up):
    if "gate_up" not in self.saved:
      return x @ w_gate, x @ w_up
    return _gate_up_from_saved(x, w_gate, w_up, *self.saved["gate_up"])


@jax.custom_vjp
def _gate_up_from_saved(x, w_gate, w_up, gate, up):
  """(gate, up) as given, differentiated as (x @ w_gate, x @ w_up); the saved values get
  no gradient."""
  del x, w_gate, w_up
  return gate, up


def _gate_up_from_saved_fwd(x, w_gate, w_up, gate, up):
  return (gate, up), (x, w_gate, w_up)


def _gate_up_from_saved_bwd(res, cts):
  x, w_gate, w_up = res
  _, vjp = jax.vjp(lambda a, b, c: (a @ b, a @ c), x, w_gate, w_up)
  return (*vjp(cts), None, None)


_gate_up_from_saved.defvjp(_gate_up_from_saved_fwd, _gate_up_from_saved_bwd)


def _at(layers, i):
  """Layer ``i``'s weights, sliced out of the stacked ``layers`` (``i`` may be traced)."""
  return jax.tree.map(lambda a: lax.dynamic_index_in_dim(a, i, 0, keepdims=False), layers)


def _depth(layers) -> int:
  return jax.tree.leaves(layers)[0].shape[0]


def run(layer: Layer, last: Layer, layers, xp: at.Float[at.Array, "B Lp D"],
        xq: at.Float[at.Array, "B Lq Dq"], cond: at.Float[at.Array, "B Lq Dq"], aux,
        kept: int = 0) -> tuple[at.Float[at.Array, "B Lp D"], at.Float[at.Array, "B Lq Dq"]]:
  """The streams after ``layer`` over ``layers[:-1]`` and ``last`` over ``layers[-1]``;
  the last ``kept`` of the scanned layers keep their prefix gate and up. ``layers``:
  stacked weights [X, ...] (X >= 2); ``kept`` in [0, X - 1]."""
  depth = _depth(layers)
  if depth < 2:
    raise ValueError(f"layer_loop.run needs at least 2 layers (a scan and the last), got {depth}")
  if not 0 <= kept <= depth - 1:
    raise ValueError(f"layer_loop.run: kept={kept} must be in [0, {depth - 1}] (the scanned "
                     "layers; the last layer recomputes everything)")
  return _make(layer, last, kept)(layers, xp, xq, cond, aux)


def _make(layer: Layer, last: Layer, kept: int):
  """The custom-VJP loop for ``layer``, ``last`` and ``kept`` (static)."""

  def forward_scan(layers, carry, cond, aux, start: int, stop: int, keep: bool):
    def body(c, i):
      taps = _RecordingTaps(keep)
      out = layer(_at(layers, i), *c, cond, aux, taps)
      return out, (c, taps.saved)
    if start == stop:
      return carry, None
    return lax.scan(body, carry, jnp.arange(start, stop))

  def backward_scan(layers, carry, cond, aux, ys, start: int, stop: int):
    def body(c, xs):
      d_xp, d_xq, d_cond, grads = c
      i, ((xp_i, xq_i), saved) = xs
      taps = _ReplayingTaps(saved)
      _, vjp = jax.vjp(lambda p, a, b, t: layer(p, a, b, t, aux, taps), _at(layers, i), xp_i,
                       xq_i, cond)
      d_p, d_xp, d_xq, d_c = vjp((d_xp, d_xq))
      grads = jax.tree.map(lambda g, d: lax.dynamic_update_index_in_dim(g, d.astype(g.dtype), i, 0),
                           grads, d_p)
      return (d_xp, d_xq, d_cond + d_c, grads), None
    if start == stop:
      return carry
    return lax.scan(body, carry, (jnp.arange(start, stop), ys), reverse=True)[0]

  def primal(layers, xp, xq, cond, aux):
    return fwd(layers, xp, xq, cond, aux)[0]

  def fwd(layers, xp, xq, cond, aux):
    depth = _depth(layers)
    split = depth - 1 - kept                  # layers [0, split) plain, [split, depth - 1) kept
    carry, ys_plain = forward_scan(layers, (xp, xq), cond, aux, 0, split, False)
    carry, ys_kept = forward_scan(layers, carry, cond, aux, split, depth - 1, True)
    out = last(_at(layers, depth - 1), *carry, cond, aux, None)
    return out, (layers, cond, aux, carry, ys_plain, ys_kept)

  def bwd(res, cts):
    layers, cond, aux, (xp_last, xq_last), ys_plain, ys_kept = res
    depth = _depth(layers)
    split = depth - 1 - kept
    _, vjp = jax.vjp(lambda p, a, b, t: last(p, a, b, t, aux, None), _at(layers, depth - 1),
                     xp_last, xq_last, cond)
    d_p, d_xp, d_xq, d_cond = vjp(cts)
    grads = jax.tree.map(
        lambda a, d: lax.dynamic_update_index_in_dim(jnp.zeros_like(a), d.astype(a.dtype),
                                                     depth - 1, 0), layers, d_p)
    carry = (d_xp, d_xq, d_cond, grads)
    carry = backward_scan(layers, carry, cond, aux, ys_kept, split, depth - 1)
    d_xp, d_xq, d_cond, grads = backward_scan(layers, carry, cond, aux, ys_plain, 0, split)
    d_aux = jax.tree.map(_no_gradient, aux)
    return grads, d_xp, d_xq, d_cond, d_aux

  loop = jax.custom_vjp(primal)
  loop.defvjp(fwd, bwd)
  return loop


def _no_gradient(a):
  """The cotangent of an input that gets no gradient: float0 zeros for integers."""
  if jnp.issubdtype(a.dtype, jnp.inexact):
    return jnp.zeros_like(a)
  return np.zeros(a.shape, jax.dtypes.float0)
