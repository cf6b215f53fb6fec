"""Packaged checkpoints: export -> load round trip (bf16 rounding only), loading through
``load_for_inference`` like a run directory, and every bad input named."""

import os

import reflective_jax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax.data import stats as stats_lib
from reflective_jax.model import configs, policy
from reflective_jax.train import checkpoint, package
from reflective_jax.train.config import TrainConfig


def _norm():
  d = stats_lib.DimStats(np.zeros(7, np.float32), np.ones(7, np.float32), -np.ones(7, np.float32),
                         np.ones(7, np.float32))
  return stats_lib.NormStats(d, d)


@pytest.fixture(scope="module")
def tiny():
  cfg = TrainConfig(name="tiny_pkg", model=configs.get_config("tiny", context_frames=2))
  return cfg, policy.init(cfg.model, jax.random.key(0))


@pytest.mark.parametrize("dtype", package.DTYPES)
def test_round_trip(tmp_path, tiny, dtype):
  cfg, params = tiny
  out = package.export(cfg, params, _norm(), str(tmp_path / "pkg"), dtype=dtype)
  assert package.is_package(out) and not package.is_package(str(tmp_path))
  got_cfg, got, norm = checkpoint.load_for_inference(out)
  assert got_cfg == cfg and norm.to_dict() == _norm().to_dict()
  cast = (lambda x: np.asarray(jnp.asarray(x, jnp.bfloat16), np.float32)) if dtype == "bfloat16" else np.asarray
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(cast(a), np.asarray(b)), params, got)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(got))
  if dtype == "bfloat16":   # half the bytes of float32, give or take the npz framing
    n = sum(x.size for x in jax.tree.leaves(params))
    assert os.path.getsize(os.path.join(out, package.PARAMS_FILE)) < 2 * n + 200_000
  with pytest.raises(ValueError, match="drop --step"):
    checkpoint.load_for_inference(out, 5)


def test_bad_packages(tmp_path, tiny):
  cfg, params = tiny
  out = package.export(cfg, params, _norm(), str(tmp_path / "pkg"))
  with pytest.raises(FileExistsError, match="overwrite"):
    package.export(cfg, params, _norm(), out)
  package.export(cfg, params, _norm(), out, overwrite=True)
  with pytest.raises(ValueError, match="dtype"):
    package.export(cfg, params, _norm(), str(tmp_path / "x"), dtype="int8")
  # Another model's config: the stored leaves do not fit.
  other = cfg.replace(model=configs.get_config("tiny", context_frames=2, width=96))
  bad = package.export(other, policy.init(other.model, jax.random.key(1)), _norm(), str(tmp_path / "o"))
  os.replace(os.path.join(bad, "config.json"), os.path.join(tmp_path, "o_config.json"))
  os.replace(os.path.join(out, "config.json"), os.path.join(bad, "config.json"))
  with pytest.raises(ValueError, match="has shape"):
    package.load(bad)
  with pytest.raises(FileNotFoundError, match="config.json is missing"):
    package.load(out)
  # A truncated parameter file.
  good = package.export(cfg, params, _norm(), str(tmp_path / "g"))
  path = os.path.join(good, package.PARAMS_FILE)
  with open(path, "r+b") as f:
    f.truncate(100)
  with pytest.raises(ValueError, match="not a readable .npz"):
    package.load(good)
  # A leaf removed.
  keep = package.export(cfg, params, _norm(), str(tmp_path / "m"))
  path = os.path.join(keep, package.PARAMS_FILE)
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  arrays.pop(sorted(k for k in arrays if not k.startswith("__"))[0])
  np.savez(path, **arrays)
  with pytest.raises(ValueError, match="is missing from"):
    package.load(keep)
