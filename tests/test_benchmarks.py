"""Benchmark plumbing that decides what a table row says (benchmarks/common.py)."""

import importlib.util
import pathlib

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "common.py"
_SPEC = importlib.util.spec_from_file_location("benchmarks_common", _PATH)
common = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(common)


def test_failure_text_names_out_of_memory_and_other_failures():
  oom = RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 119.31GiB\nmore")
  assert common.failure_text(oom) == "out of device memory"
  assert common.failure_text(MemoryError("CUDA out of memory")) == "out of device memory"
  long = ValueError("x" * 300 + "\nsecond line")
  assert common.failure_text(long) == "failed: ValueError: " + "x" * 120
  assert common.failure_text(KeyError()) == "failed: KeyError: "
