"""Converting a source checkpoint into this project's policy params, and loading the result.

``convert(kind, source, cfg)`` applies the mapping table (``mapping.rules``) to a flat
source dict and returns the destination leaves (float32 numpy, '/'-joined names) with a
``Report``: every destination leaf is ``mapped`` (from named source tensors), or
``fresh`` (left to this project's initialiser, "init"; those in ``mapping.FRESH_ZEROS``
are stored as zeros), and every source tensor no rule reads is ``unused``. Missing tensors,
shape and dtype mismatches raise ``ValueError`` naming the first one.

``import_weights`` writes the mapped and zero leaves as an orbax PyTree at
``OUT/params`` and the report at ``OUT/import_report.json``, building everything in
``OUT.tmp-*`` and renaming it into place at the end (nothing partial at ``OUT``).
``load_into(out_dir, params)`` overlays them onto freshly initialised params (``train
--init-from``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from reflective_jax.model import policy
from reflective_jax.model.configs import ModelConfig
from reflective_jax.weights import mapping, sources

REPORT = "import_report.json"
_FLOATS = (np.dtype(np.float32), np.dtype(np.float16), np.dtype(np.float64))


@dataclasses.dataclass
class Report:
  kind: str
  source: str
  model: str
  variant: str                      # "pi05", "pi0" or "paligemma"
  mapped: list[dict]                # {dst, srcs, shape, note}
  fresh: list[dict]                 # {dst, shape, init: "zeros" | "init" (this project's)}
  unused: list[dict]                # {src, shape}

  def counts(self) -> dict[str, int]:
    return {"mapped": len(self.mapped), "fresh": len(self.fresh), "unused": len(self.unused),
            "source_tensors_read": sum(len(m["srcs"]) for m in self.mapped)}

  def summary(self) -> str:
    c = self.counts()
    lines = [f"{self.kind} ({self.variant}) -> {self.model}: {c['mapped']} params mapped from "
             f"{c['source_tensors_read']} source tensors, {c['fresh']} fresh, "
             f"{c['unused']} source tensors unused"]
    lines += [f"  fresh  {f['dst']} {tuple(f['shape'])} ({f['init']})" for f in self.fresh]
    lines += [f"  unused {u['src']} {tuple(u['shape'])}" for u in self.unused]
    return "\n".join(lines)

  def to_json(self) -> dict:
    return {**dataclasses.asdict(self), "counts": self.counts()}


def destination_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
  """'/'-joined name -> shape of every leaf of ``cfg``'s policy params (no allocation)."""
  shapes = jax.eval_shape(lambda: policy.init(cfg, jax.random.key(0)))
  return {_path(p): tuple(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(shapes)[0]}


def _path(path) -> str:
  return "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path)


def _shape_dtype(source: Mapping, name: str):
  if hasattr(source, "shape_dtype"):
    return source.shape_dtype(name)
  x = source[name]
  return tuple(x.shape), np.dtype(x.dtype)


def _check_source(shapes: Mapping, name: str, expected, cfg: ModelConfig, kind: str) -> None:
  if name not in shapes:
    raise ValueError(f"{kind} checkpoint is missing tensor {name!r} (expected shape "
                     f"{_fmt(expected)} for model {cfg.name!r}); is it a {kind} checkpoint of "
                     "this architecture?")
  shape, dtype = shapes[name]
  if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
    raise ValueError(f"{kind} tensor {name!r} has shape {shape}, expected {_fmt(expected)} for "
                     f"model {cfg.name!r}: the checkpoint is of another size or architecture "
                     "(pick the matching --model, or override its dimensions)")
  if dtype not in _FLOATS and str(dtype) != "bfloat16":
    raise ValueError(f"{kind} tensor {name!r} has dtype {dtype}, expected a float "
                     "(float32, bfloat16 or float16)")


def _fmt(shape) -> str:
  return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def plan(kind: str, shapes: Mapping[str, tuple[tuple[int, ...], np.dtype]], cfg: ModelConfig,
         source_name: str = "") -> tuple[list[mapping.Rule], Report]:
  """Checks a source from its tensors' (shape, dtype) alone and returns the mapping table
  that applies and the report; raises ``ValueError`` naming the first problem."""
  names = set(shapes)
  if kind == mapping.OPENPI and not any(n.startswith("PaliGemma/") for n in names):
    raise ValueError(f"{source_name or 'source'} is not an openpi Pi0 params tree: no "
                     f"PaliGemma/... tensors (found e.g. {sorted(names)[:3]})")
  if kind == mapping.OPENPI and mapping.is_pi05(names) and not (cfg.ada_bias and cfg.openpi_time):
    raise ValueError(f"a pi0.5 checkpoint needs a model with ada_bias and openpi_time (as "
                     f"'base'); model {cfg.name!r} has ada_bias={cfg.ada_bias}, "
                     f"openpi_time={cfg.openpi_time}")
  if kind == mapping.OPENPI and not cfg.ada_bias:
    raise ValueError(f"an openpi checkpoint needs a model with ada_bias (as 'base'); model "
                     f"{cfg.name!r} has ada_bias=False")
  if not cfg.vit_bias:
    raise ValueError(f"PaliGemma's SigLIP has biases; import into a model with vit_bias (as "
                     f"'base'), not {cfg.name!r} (vit_bias=False)")
  dst_shapes = destination_shapes(cfg)
  table = mapping.rules(kind, cfg, names)
  mapped, used = [], set()
  for rule in table:
    if rule.dst not in dst_shapes:
      raise ValueError(f"mapping names {rule.dst!r}, which model {cfg.name!r} does not have")
    for src, shape in zip(rule.srcs, rule.shapes):
      _check_source(shapes, src, shape, cfg, kind)
    out = jax.eval_shape(rule.build, *(jax.ShapeDtypeStruct(shapes[s][0], jnp.float32)
                                       for s in rule.srcs))
    if tuple(out.shape) != dst_shapes[rule.dst]:
      raise ValueError(f"{kind} tensor(s) {', '.join(rule.srcs)} give {rule.dst} of shape "
                       f"{tuple(out.shape)}, expected {dst_shapes[rule.dst]} for model {cfg.name!r}")
    used.update(rule.srcs)
    mapped.append({"dst": rule.dst, "srcs": list(rule.srcs), "shape": list(out.shape),
                   "note": rule.note})
  done = {m["dst"] for m in mapped}
  zeros = mapping.FRESH_ZEROS[kind]
  fresh = [{"dst": d, "shape": list(s), "init": "zeros" if d in zeros else "init"}
           for d, s in dst_shapes.items() if d not in done]
  unused = [{"src": n, "shape": list(shapes[n][0])} for n in sorted(names - used)]
  variant = mapping.PALIGEMMA if kind == mapping.PALIGEMMA else (
      "pi05" if mapping.is_pi05(names) else "pi0")
  return table, Report(kind, source_name, cfg.name, variant, mapped, fresh, unused)


def convert(kind: str, source: Mapping[str, np.ndarray], cfg: ModelConfig,
            source_name: str = "") -> tuple[dict[str, np.ndarray], Report]:
  """Checks everything first (``plan``), then builds ({dst: float32 array}, report):
  mapped leaves and the fresh leaves that are zeros."""
  table, report = plan(kind, {n: _shape_dtype(source, n) for n in source}, cfg, source_name)
  out = {}
  for rule in table:
    value = rule.build(*(np.asarray(source[s], np.float32) for s in rule.srcs))
    out[rule.dst] = np.ascontiguousarray(np.asarray(value, np.float32))
  for f in report.fresh:
    if f["init"] == "zeros":
      out[f["dst"]] = np.zeros(f["shape"], np.float32)
  return out, report


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict:
  tree: dict = {}
  for name, value in flat.items():
    *parents, leaf = name.split("/")
    node = tree
    for p in parents:
      node = node.setdefault(p, {})
    node[leaf] = value
  return tree


def import_weights(kind: str, src: str, out: str, cfg: ModelConfig,
                   overwrite: bool = False) -> Report:
  """Converts checkpoint ``src`` of format ``kind`` for ``cfg`` into directory ``out``."""
  if kind not in mapping.KINDS:
    raise ValueError(f"unknown source format {kind!r}; valid: {mapping.KINDS}")
  out = os.path.abspath(out)
  if os.path.exists(out) and not overwrite:
    raise FileExistsError(f"{out} exists; choose another --out or pass --overwrite")
  source = sources.read(kind, src)
  arrays, report = convert(kind, source, cfg, source_name=src)
  parent = os.path.dirname(out)
  os.makedirs(parent, exist_ok=True)
  tmp = tempfile.mkdtemp(prefix=os.path.basename(out) + ".tmp-", dir=parent)
  try:
    import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
    with ocp.PyTreeCheckpointer() as ckptr:
      ckptr.save(os.path.join(tmp, "params"), _unflatten(arrays))
    info = {**report.to_json(), "model_config": dataclasses.asdict(cfg),
            "stored": sorted(arrays)}
    with open(os.path.join(tmp, REPORT), "w") as f:
      json.dump(info, f, indent=1)
    if os.path.exists(out):
      shutil.rmtree(out)
    os.rename(tmp, out)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return report


def read_report(out_dir: str) -> dict:
  path = os.path.join(out_dir, REPORT)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{out_dir} is not an imported-weights directory (no {REPORT}); "
                            "create one with `reflective-jax import-weights`")
  with open(path) as f:
    return json.load(f)


def load_into(out_dir: str, params, cfg: ModelConfig):
  """``params`` (a policy params tree for ``cfg``, e.g. freshly initialised) with every
  leaf stored in ``out_dir`` replaced by the stored value (cast to the leaf's dtype,
  placed in its sharding); the others (the fresh ones) stay as they are."""
  info = read_report(out_dir)
  dst_shapes = destination_shapes(cfg)
  for m in info["mapped"] + [f for f in info["fresh"] if f["init"] == "zeros"]:
    want = dst_shapes.get(m["dst"])
    if want is None or tuple(m["shape"]) != want:
      raise ValueError(f"--init-from {out_dir}: {m['dst']} was imported with shape "
                       f"{tuple(m['shape'])}, but model {cfg.name!r} has "
                       f"{'no such parameter' if want is None else want}; import again for "
                       "this model configuration")
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  with ocp.PyTreeCheckpointer() as ckptr:
    meta = ckptr.metadata(os.path.join(out_dir, "params"))
    tree = getattr(meta, "item_metadata", meta)
    tree = getattr(tree, "tree", tree)
    stored = ckptr.restore(os.path.join(out_dir, "params"), args=ocp.args.PyTreeRestore(
        item=tree, restore_args=sources._np_restore_args(tree, ocp)))  # pylint: disable=protected-access
  flat = {_path(p): x for p, x in jax.tree_util.tree_flatten_with_path(stored)[0]}

  def replace(path, leaf):
    name = _path(path)
    if name not in flat:
      return leaf
    value = np.asarray(flat[name]).astype(leaf.dtype)
    sharding = getattr(leaf, "sharding", None)
    return jax.device_put(value, sharding) if sharding is not None else jax.numpy.asarray(value)

  return jax.tree_util.tree_map_with_path(replace, params)
