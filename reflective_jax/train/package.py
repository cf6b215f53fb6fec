"""Packaged checkpoints: a run's inference weights in one small folder that can live in
a repository and be loaded like a run directory.

  PACKAGE/config.json       the TrainConfig the weights were trained with
  PACKAGE/norm_stats.json   the normalisation statistics
  PACKAGE/params.npz        every parameter leaf, keyed by its tree path ("a/b/c"),
                            stored in ``dtype`` (bfloat16 leaves as uint16 bit patterns,
                            named in the ``__dtypes__`` entry); loaded back as float32
  PACKAGE/PROVENANCE.md     how it was made (written by the caller)

``checkpoint.load_for_inference`` accepts a package wherever it accepts a run directory,
so ``reflective-jax eval/probe/serve --run-dir PACKAGE`` work unchanged. A package is
written into a temporary folder and renamed into place, so an interrupted export never
leaves one that loads.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from reflective_jax.data import stats as stats_lib
from reflective_jax.model import params as P
from reflective_jax.model import policy
from reflective_jax.train import config as config_lib

PARAMS_FILE = "params.npz"
DTYPES = ("bfloat16", "float32")
_DTYPES_KEY = "__dtypes__"


def is_package(path: str) -> bool:
  return os.path.isfile(os.path.join(path, PARAMS_FILE))


def _key(path) -> str:
  return "/".join(str(getattr(p, "key", getattr(p, "idx", p))) for p in path)


def export(cfg: config_lib.TrainConfig, params, norm: stats_lib.NormStats, out_dir: str, *,
           dtype: str = "bfloat16", overwrite: bool = False) -> str:
  """Writes a package of ``params`` (a tree like ``policy.policy_spec(cfg.model)``'s) to
  ``out_dir``; returns it. Refuses an existing ``out_dir`` unless ``overwrite``."""
  if dtype not in DTYPES:
    raise ValueError(f"unknown package dtype {dtype!r}; valid: {DTYPES}")
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"{out_dir} exists; pass overwrite=True (--overwrite) to replace it")
  arrays, dtypes = {}, {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(params))[0]:
    x = np.asarray(leaf, np.float32)
    if dtype == "bfloat16":
      x = x.astype(jnp.bfloat16).view(np.uint16)
    arrays[_key(path)] = x
    dtypes[_key(path)] = dtype
  parent = os.path.dirname(os.path.abspath(out_dir))
  os.makedirs(parent, exist_ok=True)
  tmp = tempfile.mkdtemp(prefix=".package-", dir=parent)
  np.savez(os.path.join(tmp, PARAMS_FILE), **arrays,
           **{_DTYPES_KEY: np.frombuffer(json.dumps(dtypes).encode(), np.uint8)})
  with open(os.path.join(tmp, "config.json"), "w") as f:
    json.dump(config_lib.to_dict(cfg), f, indent=1)
  norm.save(os.path.join(tmp, "norm_stats.json"))
  if os.path.exists(out_dir):
    shutil.rmtree(out_dir)
  os.replace(tmp, out_dir)
  return out_dir


def load(path: str):
  """(TrainConfig, float32 params, NormStats) of a package, every leaf checked against the
  config's parameter shapes (a missing, extra or misshapen leaf is named)."""
  for name in ("config.json", "norm_stats.json", PARAMS_FILE):
    if not os.path.isfile(os.path.join(path, name)):
      raise FileNotFoundError(f"{path} is not a packaged checkpoint: {name} is missing (re-export "
                              "it, or pass a training run directory)")
  with open(os.path.join(path, "config.json")) as f:
    cfg = config_lib.from_dict(config_lib.TrainConfig, json.load(f))
  norm = stats_lib.NormStats.load(os.path.join(path, "norm_stats.json"))
  shapes = P.shapes(policy.policy_spec(cfg.model))
  try:
    with np.load(os.path.join(path, PARAMS_FILE)) as z:
      stored = {k: z[k] for k in z.files}
  except (OSError, ValueError, zipfile.BadZipFile) as e:
    raise ValueError(f"{os.path.join(path, PARAMS_FILE)} is not a readable .npz ({e}); re-export "
                     "the package") from None
  dtypes = json.loads(stored.pop(_DTYPES_KEY, np.zeros(0, np.uint8)).tobytes() or b"{}")
  flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
  want = {_key(p) for p, _ in flat}
  extra = sorted(set(stored) - want)
  if extra:
    raise ValueError(f"{path}: parameters {extra[:3]} are not in config {cfg.model.name!r}'s tree "
                     "(the package belongs to another model)")
  leaves = []
  for p, s in flat:
    k = _key(p)
    if k not in stored:
      raise ValueError(f"{path}: parameter {k} {tuple(s.shape)} is missing from {PARAMS_FILE}")
    x = stored[k]
    if dtypes.get(k) == "bfloat16":
      x = x.view(jnp.bfloat16)
    if tuple(x.shape) != tuple(s.shape):
      raise ValueError(f"{path}: parameter {k} has shape {tuple(x.shape)}, config "
                       f"{cfg.model.name!r} expects {tuple(s.shape)}")
    leaves.append(jnp.asarray(x, jnp.float32))
  return cfg, jax.tree_util.tree_unflatten(treedef, leaves), norm
