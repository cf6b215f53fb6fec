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
  """Materialises a spec tree; each leaf gets a key folded from its path (order-free)."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(spec_tree, is_leaf=_is_spec)

  def one(path, spec: ParamSpec):
    if spec.ones:
      return jnp.ones(spec.shape, dtype)
    if spec.std == 0.0:
      return jnp.zeros(spec.shape, dtype)
    leaf_key = jax.random.fold_in(key, _path_hash(path))
    return (spec.std * jax.random.normal(leaf_key, spec.shape, jnp.float32)).astype(dtype)

  return jax.tree_util.tree_unflatten(treedef, [one(p, s) for p, s in leaves])


def _path_hash(path) -> int:
  name = jax.tree_util.keystr(path)
  h = 2166136261
  for ch in name.encode():
    h = ((h ^ ch) * 16777619) % (1 << 31)
  return h


def logical_axes(spec_tree):
  """The tree of logical axis-name tuples, same structure as the params."""
  return jax.tree.map(lambda s: s.axes, spec_tree, is_leaf=_is_spec)


def shapes(spec_tree, dtype=jnp.float32):
  return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, dtype), spec_tree, is_leaf=_is_spec)


def count(spec_tree) -> int:
  return int(sum(np.prod(s.shape) for s in jax.tree.leaves(spec_tree, is_leaf=_is_spec)))
