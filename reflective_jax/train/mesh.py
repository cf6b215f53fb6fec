"""The device mesh, the logical-axis rules table, and parameter / optimizer-state shardings.

Mesh axes: ``data`` (pure data parallelism) x ``fsdp`` (data parallelism whose devices
also split the parameters and optimizer state, ZeRO-3 style). Both are ``Auto`` axes, so
XLA inserts the all-gathers and reduce-scatters. The batch is split over both.

Parameters carry logical axis names (``model.params``); ``RULES`` maps each name to the
mesh axis it may be split over. A parameter of at least ``min_bytes`` is split over
``fsdp`` along its largest dimension whose name has a rule and whose size ``fsdp``
divides (dims named ``layers`` never: the layer scan would gather every layer at once);
if no named dim fits, along its largest divisible unnamed dim. Smaller arrays stay
replicated (big_vision's 4 MiB default). ``assert_params_sufficiently_sharded`` fails a
run whose replicated bytes exceed 2% on an FSDP mesh (MaxText's check).
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from reflective_jax.model import params as P

DATA, FSDP = "data", "fsdp"
MESH_AXES = (DATA, FSDP)
BATCH_AXES = (DATA, FSDP)          # the mesh axes the batch (activations' B) is split over

# Logical name -> mesh axis it may be split over (None: never split). One table: swap it
# (e.g. a tensor-parallel preset) without touching the model.
RULES: tuple[tuple[str, str | None], ...] = (
    # weights
    (P.EMBED, FSDP),
    (P.MLP, FSDP),
    (P.VOCAB, FSDP),
    (P.HEADS, FSDP),
    (P.KV_HEADS, None),            # 1 KV head (multi-query) in every preset
    (P.HEAD_DIM, None),
    (P.LAYERS, None),              # scanned: splitting it would gather all layers per step
    # activations
    ("activation_batch", BATCH_AXES),
)
DEFAULT_MIN_BYTES = 4 * 2 ** 20


def make_mesh(shape: tuple[int, int] = (-1, 1), devices=None) -> jax.sharding.Mesh:
  """A (data, fsdp) mesh; one -1 entry is filled with the remaining devices."""
  devices = jax.devices() if devices is None else list(devices)
  n = len(devices)
  shape = tuple(int(s) for s in shape)
  if len(shape) != 2:
    raise ValueError(f"TrainConfig.mesh must have 2 entries (data, fsdp), got {shape}")
  if shape.count(-1) > 1 or any(s == 0 or s < -1 for s in shape):
    raise ValueError(f"TrainConfig.mesh={shape}: entries must be positive, at most one -1")
  if -1 in shape:
    known = math.prod(s for s in shape if s != -1)
    if n % known:
      raise ValueError(f"TrainConfig.mesh={shape}: {n} devices are not divisible by {known}; "
                       f"pick sizes whose product divides {n}")
    shape = tuple(n // known if s == -1 else s for s in shape)
  need = math.prod(shape)
  if need > n:
    raise ValueError(f"TrainConfig.mesh=(data={shape[0]}, fsdp={shape[1]}) needs {need} devices "
                     f"but {n} are available; use e.g. --mesh -1 1 (all devices data-parallel) "
                     f"or sizes whose product is at most {n}")
  auto = jax.sharding.AxisType.Auto
  return jax.sharding.Mesh(np.asarray(devices[:need]).reshape(shape), MESH_AXES,
                           axis_types=(auto, auto))


def batch_divisor(mesh: jax.sharding.Mesh) -> int:
  return math.prod(mesh.shape[a] for a in BATCH_AXES)


def _rule(name, rules):
  for key, axis in rules:
    if key == name:
      return axis
  return None


def spec_for(shape: tuple[int, ...], axes: tuple[str | None, ...], mesh: jax.sharding.Mesh,
             rules=RULES, min_bytes: int = DEFAULT_MIN_BYTES, itemsize: int = 4) -> PartitionSpec:
  """The PartitionSpec of one parameter (see the module docstring for the tactic)."""
  n = mesh.shape[FSDP]
  if n == 1 or math.prod(shape) * itemsize < min_bytes:
    return PartitionSpec()
  named = [i for i, a in enumerate(axes) if a is not None and _rule(a, rules) == FSDP]
  unnamed = [i for i, a in enumerate(axes) if a is None]
  for candidates in (named, unnamed):
    fits = [i for i in candidates if shape[i] % n == 0]
    if fits:
      best = max(fits, key=lambda i: (shape[i], -i))
      return PartitionSpec(*[FSDP if i == best else None for i in range(len(shape))])
  return PartitionSpec()


def param_shardings(spec_tree, mesh: jax.sharding.Mesh, rules=RULES,
                    min_bytes: int = DEFAULT_MIN_BYTES):
  """NamedSharding of every parameter of a ``ParamSpec`` tree (same structure)."""
  return jax.tree.map(
      lambda s: NamedSharding(mesh, spec_for(s.shape, s.axes, mesh, rules, min_bytes)),
      spec_tree, is_leaf=lambda x: isinstance(x, P.ParamSpec))


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
  """Leading (batch) axis over (data, fsdp); the rest replicated."""
  return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def constrain_batch(batch, mesh: jax.sharding.Mesh):
  """Activation sharding constraint where the batch enters the step."""
  return jax.lax.with_sharding_constraint(batch, jax.tree.map(lambda _: batch_sharding(mesh), batch))


def _key_path(path) -> tuple:
  return tuple(getattr(k, "key", getattr(k, "name", getattr(k, "idx", None))) for k in path)


def state_shardings(state_shapes, params_shapes, params_sh, mesh: jax.sharding.Mesh):
  """Shardings for an optimizer state (or any tree) that embeds params-shaped subtrees.

  A leaf whose key path ends with a parameter's key path and whose shape equals that
  parameter's gets the parameter's sharding (Adam's mu and nu, EMA); every other leaf
  (counts, scalars) is replicated. ``tx.init`` jitted with these as ``out_shardings``
  creates the moments already split like the parameters.
  """
  by_path = {}
  for (path, shp), sh in zip(jax.tree_util.tree_flatten_with_path(params_shapes)[0],
                             jax.tree.leaves(params_sh)):
    by_path[_key_path(path)] = (tuple(shp.shape), sh)

  def one(path, leaf):
    kp = _key_path(path)
    for start in range(len(kp)):
      hit = by_path.get(kp[start:])
      if hit is not None and hit[0] == tuple(leaf.shape):
        return hit[1]
    return replicated(mesh)

  return jax.tree_util.tree_map_with_path(one, state_shapes)


def sharding_report(shapes, shardings) -> tuple[float, list[tuple[str, int]]]:
  """(fraction of bytes replicated, [(path, bytes)] of replicated leaves, largest first)."""
  total, repl = 0, []
  for (path, shp), sh in zip(jax.tree_util.tree_flatten_with_path(shapes)[0],
                             jax.tree.leaves(shardings)):
    nbytes = math.prod(shp.shape) * np.dtype(shp.dtype).itemsize
    total += nbytes
    if sh.is_fully_replicated:
      repl.append((jax.tree_util.keystr(path), nbytes))
  repl.sort(key=lambda x: -x[1])
  return (sum(b for _, b in repl) / max(total, 1)), repl


def assert_params_sufficiently_sharded(shapes, shardings, mesh: jax.sharding.Mesh,
                                       tolerance: float = 0.02) -> None:
  """On an FSDP mesh, fails if more than ``tolerance`` of the parameter bytes are replicated."""
  if mesh.shape[FSDP] == 1:
    return
  frac, repl = sharding_report(shapes, shardings)
  if frac > tolerance:
    top = ", ".join(f"{p} ({b / 2 ** 20:.2f} MiB)" for p, b in repl[:5])
    raise ValueError(f"{100 * frac:.1f}% of parameter bytes are replicated on a mesh with "
                     f"fsdp={mesh.shape[FSDP]} (limit {100 * tolerance:.0f}%); largest: {top}. "
                     "Lower TrainConfig.fsdp_min_bytes, or use --mesh -1 1 (no FSDP) for a "
                     "model this small")
