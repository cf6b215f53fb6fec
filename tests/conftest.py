"""Test-wide JAX settings; must run before jax is imported anywhere.

* 8 fake CPU devices for the sharding tests;
* the CPU scheduler flag that avoids a jaxlib 0.10 deadlock (also set by the package);
* XLA's CPU backend without LLVM optimisation and (jaxlib < 0.11) with the classic loop emitters: the
  suite's time is mostly compilation (~80% of it at the default settings), and these two
  flags compile an MJX rollout ~2.5x and a training step ~3.5x faster while the tiny
  programs run 2-3x slower (measured on 2 cores, jaxlib 0.10: 19.5 -> 7.5 s and
  29.5 -> 7.5 s to compile, 0.15 -> 0.5 s and 0.07 -> 0.15 s to run);
* a persistent compilation cache, since MJX functions take 20-30 s to compile on CPU.
"""

import importlib.metadata
import os

_FLAGS = ["--xla_force_host_platform_device_count=8",
          "--xla_cpu_enable_concurrency_optimized_scheduler=false",
          "--xla_backend_optimization_level=0"]
# jaxlib 0.11 no longer knows the emitter flag and aborts on an unknown XLA flag.
if tuple(int(p) for p in importlib.metadata.version("jaxlib").split(".")[:2]) < (0, 11):
  _FLAGS.append("--xla_cpu_use_fusion_emitters=false")
_flags = os.environ.get("XLA_FLAGS", "")
for _flag in _FLAGS:
  if _flag.split("=")[0] not in _flags:
    _flags = f"{_flags} {_flag}".strip()
os.environ["XLA_FLAGS"] = _flags
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.environ.get("REFLECTIVE_JAX_TEST_CACHE",
                        os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
  """``gpu`` tests run only where jax's default backend is a GPU (on a GPU host, unset
  JAX_PLATFORMS, which this file otherwise defaults to cpu)."""
  del config
  if jax.default_backend() == "gpu":
    return
  skip = pytest.mark.skip(reason="needs a GPU (JAX_PLATFORMS= python -m pytest -m gpu)")
  for item in items:
    if "gpu" in item.keywords:
      item.add_marker(skip)
