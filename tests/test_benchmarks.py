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


def _load_script(name):
  import sys
  sys.path.insert(0, str(_PATH.parent))
  spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", _PATH.parent / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_packed_vs_separate_times_every_truncated_context_and_checks_the_backend(capsys):
  import pytest
  script = _load_script("packed_vs_separate")
  with pytest.raises(SystemExit):
    script.main(["--attention", "dense"])
  assert "invalid choice" in capsys.readouterr().err
  times = script.main(["--model", "tiny", "--ks", "2", "--batch", "2", "--iters", "1",
                       "--attention", "xla"])
  assert sorted(times) == [1, 2] and all(0 < t < float("inf") for t in times.values())
  printed = capsys.readouterr().out
  assert "attention `xla`" in printed
  assert f"| 2 | {times[2]:.2f} | {times[1] + times[2]:.2f} |" in printed
