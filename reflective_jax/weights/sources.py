"""Readers of pretrained checkpoints into flat ``{'a/b/c': array}`` dicts.

* big_vision PaliGemma: one ``.npz`` (keys ``img/...``, ``llm/...``, optionally under
  ``params/``; nested dicts flattened with '/'), read lazily key by key.
* openpi: an orbax PyTree checkpoint whose item is ``{"params": tree}`` (openpi's
  ``params`` directory, or a step directory containing it); key paths that all end in
  ``value`` (saved from an ``nnx.State``) lose that suffix, as openpi's loader does.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping

import numpy as np


class LazyNpz(Mapping):
  """Read-only flat view of an ``.npz``: arrays load on access (one at a time)."""

  def __init__(self, path: str):
    self._npz = np.load(path, allow_pickle=False)
    self._keys = {k.removeprefix("params/"): k for k in self._npz.files}

  def __getitem__(self, name):
    return self._npz[self._keys[name]]

  def __iter__(self):
    return iter(self._keys)

  def __len__(self):
    return len(self._keys)

  def shape_dtype(self, name) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from the member's header, without reading the data."""
    with self._npz.zip.open(self._keys[name] + ".npy") as f:
      version = np.lib.format.read_magic(f)
      read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
              else np.lib.format.read_array_header_2_0)
      shape, _, dtype = read(f)
    return tuple(shape), np.dtype(dtype)


def read_paligemma(path: str) -> Mapping[str, np.ndarray]:
  if not os.path.exists(path):
    raise FileNotFoundError(f"PaliGemma checkpoint not found: {path}")
  if os.path.isdir(path):
    raise ValueError(f"{path} is a directory; a big_vision PaliGemma checkpoint is one .npz file "
                     "(for an openpi checkpoint directory use --from openpi)")
  try:
    flat = LazyNpz(path)
  except (zipfile.BadZipFile, ValueError, OSError) as e:
    raise ValueError(f"{path} is not a big_vision PaliGemma checkpoint (expected an .npz of "
                     f"img/... and llm/... arrays): {e}") from None
  if not any(k.startswith(("img/", "llm/")) for k in flat):
    raise ValueError(f"{path} is not a big_vision PaliGemma checkpoint: no img/... or llm/... "
                     f"arrays (found e.g. {sorted(flat)[:3]})")
  return flat


def _flatten(tree, prefix=()) -> dict[tuple[str, ...], np.ndarray]:
  out = {}
  for k, v in tree.items():
    if isinstance(v, Mapping):
      out.update(_flatten(v, (*prefix, str(k))))
    else:
      out[(*prefix, str(k))] = v
  return out


def _orbax_params_dir(path: str) -> str:
  for cand in (path, os.path.join(path, "params")):
    if os.path.isfile(os.path.join(cand, "_METADATA")) or os.path.isfile(
        os.path.join(cand, "_CHECKPOINT_METADATA")):
      return cand
  raise ValueError(f"{path} is not an openpi checkpoint: expected an orbax 'params' directory "
                   "(with _METADATA) at it or under it, e.g. .../pi05_base/params")


def read_openpi(path: str) -> dict[str, np.ndarray]:
  if not os.path.exists(path):
    raise FileNotFoundError(f"openpi checkpoint not found: {path}")
  if not os.path.isdir(path):
    raise ValueError(f"{path} is a file; an openpi checkpoint is an orbax directory "
                     "(for a big_vision .npz use --from paligemma)")
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  params_dir = _orbax_params_dir(path)
  with ocp.PyTreeCheckpointer() as ckptr:
    meta = ckptr.metadata(params_dir)
    tree = getattr(meta, "item_metadata", meta)
    tree = getattr(tree, "tree", tree)
    if not isinstance(tree, Mapping) or "params" not in tree:
      raise ValueError(f"{params_dir} is not an openpi params checkpoint: its item has no "
                       "'params' key")
    restore_args = {"params": {k: v for k, v in _np_restore_args(tree["params"], ocp).items()}}
    restored = ckptr.restore(params_dir, args=ocp.args.PyTreeRestore(
        item={"params": tree["params"]}, restore_args=restore_args))["params"]
  flat = _flatten(restored)
  if flat and all(k[-1] == "value" for k in flat):
    flat = {k[:-1]: v for k, v in flat.items()}
  return {"/".join(k): np.asarray(v) for k, v in flat.items()}


def _np_restore_args(meta_tree, ocp):
  out = {}
  for k, v in meta_tree.items():
    out[k] = _np_restore_args(v, ocp) if isinstance(v, Mapping) else ocp.RestoreArgs(
        restore_type=np.ndarray)
  return out


def write_openpi(path: str, flat: Mapping[str, np.ndarray]) -> None:
  """Writes ``flat`` as an openpi-style orbax params checkpoint at ``path`` (tests, tools)."""
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  tree: dict = {}
  for name, value in flat.items():
    *parents, leaf = name.split("/")
    node = tree
    for p in parents:
      node = node.setdefault(p, {})
    node[leaf] = np.asarray(value)
  with ocp.PyTreeCheckpointer() as ckptr:
    ckptr.save(os.path.abspath(path), {"params": tree})


def read(kind: str, path: str) -> Mapping[str, np.ndarray]:
  from reflective_jax.weights import mapping  # pylint: disable=import-outside-toplevel
  if kind == mapping.PALIGEMMA:
    return read_paligemma(path)
  if kind == mapping.OPENPI:
    return read_openpi(path)
  raise ValueError(f"unknown source format {kind!r}; valid: {mapping.KINDS}")
