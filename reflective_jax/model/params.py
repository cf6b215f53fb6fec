"""Parameters declared once as specs: shape, logical axes and initialiser together.

A spec tree (nested dicts of ``ParamSpec``) is the single source of truth for a
model's parameters: ``init_params`` materialises it, ``logical_axes`` gives the
sharding names the trainer maps onto the mesh, ``count`` the size.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np

# Logical axis names (weights). Activation names live with the sharding rules.
EMBED, MLP, HEADS, KV_HEADS, HEAD_DIM, VOCAB, LAYERS = (
    "embed", "mlp", "heads", "kv_heads", "head_dim", "vocab", "layers")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
  """``std`` > 0: normal(0, std); ``std`` == 0: zeros; ``ones``: ones."""
  shape: tuple[int, ...]
  axes: tuple[str | None, ...]
  std: float = 0.0
  ones: bool = False

  def __post_init__(self):
    if len(self.shape) != len(self.axes):
      raise ValueError(f"ParamSpec shape {self.shape} and axes {self.axes} differ in rank")


def dense(fan_in: int, shape: tuple[int, ...], axes) -> ParamSpec:
  """A weight with LeCun-normal initialisation over ``fan_in`` inputs."""
  return ParamSpec(tuple(shape), tuple(axes), std=1.0 / math.sqrt(fan_in))


def zeros(shape, axes) -> ParamSpec:
  return ParamSpec(tuple(shape), tuple(axes))


def ones(shape, axes) -> ParamSpec:
  return ParamSpec(tuple(shape), tuple(axes), ones=True)


def stacked(tree, n: int):
  """The spec of ``n`` copies of ``tree`` stacked on a leading ``layers`` axis (for scan)."""
  return jax.tree.map(lambda s: dataclasses.replace(s, shape=(n, *s.shape), axes=(LAYERS, *s.axes)),
                      tree, is_leaf=_is_spec)


def _is_spec(x) -> bool:
  return isinstance(x, ParamSpec)


def init_params(spec_tree, key: jax.Array, dtype=jnp.float32):
  """Materialises a spec tree. All normal leaves come from one flat draw (one RNG op
  compiles in a second; a draw per leaf takes tens of seconds on CPU)."""
  leaves, treedef = jax.tree_util.tree_flatten(spec_tree, is_leaf=_is_spec)
  sizes = [int(np.prod(s.shape)) if s.std > 0 and not s.ones else 0 for s in leaves]
  flat = jax.random.normal(key, (max(sum(sizes), 1),), jnp.float32)
  out, offset = [], 0
  for spec, size in zip(leaves, sizes):
    if spec.ones:
      out.append(jnp.ones(spec.shape, dtype))
    elif size == 0:
      out.append(jnp.zeros(spec.shape, dtype))
    else:
      out.append((spec.std * flat[offset:offset + size].reshape(spec.shape)).astype(dtype))
    offset += size
  return jax.tree_util.tree_unflatten(treedef, out)


def logical_axes(spec_tree):
  """The tree of logical axis-name tuples, same structure as the params."""
  return jax.tree.map(lambda s: s.axes, spec_tree, is_leaf=_is_spec)


def shapes(spec_tree, dtype=jnp.float32):
  return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, dtype), spec_tree, is_leaf=_is_spec)


def count(spec_tree) -> int:
  return int(sum(np.prod(s.shape) for s in jax.tree.leaves(spec_tree, is_leaf=_is_spec)))


def as_gemm(w: jax.Array, dtype) -> jax.Array:
  """A stacked weight ``w [S, D, *N]`` as the GEMM matrix ``[D, S * prod(N)]`` in ``dtype``
  that ``stacked_matmul`` multiplies by (it takes either form)."""
  s, d, *n = w.shape
  return jnp.moveaxis(w.astype(dtype), 0, 1).reshape(d, s * math.prod(n))


def inference_layer(p: dict, dtype, cast: tuple[str, ...], gemm: tuple[str, ...]) -> dict:
  """One layer's weights ``p`` (a dict) for inference: ``cast`` in ``dtype``, the stacked
  weights ``gemm`` as their GEMM matrices (``as_gemm``); the rest unchanged."""
  return {**p, **{name: p[name].astype(dtype) for name in cast},
          **{name: as_gemm(p[name], dtype) for name in gemm}}


def stacked_matmul(x: jax.Array, w: jax.Array, dtype, parts: tuple[int, ...] | None = None
                   ) -> tuple[jax.Array, ...]:
  """``x [..., D]`` times each of the ``S`` matrices of a stacked weight ``w [S, D, *N]``,
  as one GEMM ``[..., D] x [D, S * prod(N)]``; returns ``S`` arrays ``[..., *N]`` in ``dtype``.
  ``w`` may also be that GEMM matrix already (``as_gemm``, 2-D), with ``parts = (S, *N)``.

  Equals ``jnp.einsum("...D,SD...->S...", x, w)``. That einsum leaves ``S`` and ``N``
  apart around the contracted ``D`` in ``w``'s memory, so XLA cannot hand it to one
  contiguous GEMM (benchmarks/RESULTS.md, training profile); the transpose here fuses
  into the cast of ``w`` to ``dtype``. The outputs are slices of the GEMM's [..., S, *N]
  result (not a transpose of it), so the backward's cotangent is their concatenation,
  which XLA fuses into the ops that produce them instead of a separate transpose pass."""
  if w.ndim == 2:
    if parts is None or w.shape[1] != math.prod(parts):
      raise ValueError(f"stacked_matmul: a GEMM-form weight {w.shape} needs parts (S, *N) "
                       f"with S * prod(N) = {w.shape[1]}, got {parts}")
    (s, *n), d, w2 = parts, w.shape[0], w.astype(dtype)
  else:
    (s, d, *n), w2 = w.shape, as_gemm(w, dtype)
  if x.shape[-1] != d:
    raise ValueError(f"stacked_matmul: x {x.shape} ends in {x.shape[-1]} features but the "
                     f"stacked weight {w.shape} is [S, D, ...] with D={d}; pass x [..., {d}]")
  y = (x.astype(dtype) @ w2).reshape(*x.shape[:-1], s, *n)
  return tuple(lax.index_in_dim(y, i, axis=x.ndim - 1, keepdims=False) for i in range(s))
