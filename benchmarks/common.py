"""Shared benchmark plumbing: timing, device/version description, RESULTS.md sections."""

from __future__ import annotations

import datetime
import importlib.metadata as md
import os
import platform
import re
import statistics
import time

import jax

RESULTS = os.path.join(os.path.dirname(__file__), "RESULTS.md")


def timeit_ms(fn, *args, warmup: int = 2, iters: int = 5, inner: int = 1) -> float:
  """Median wall time of ``fn(*args)`` in ms (compile excluded): ``iters`` samples, each
  ``inner`` back-to-back calls blocked on the last (dispatch overlaps within a sample)."""
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    for _ in range(inner):
      out = fn(*args)
    jax.block_until_ready(out)
    times.append((time.perf_counter() - t0) / inner * 1e3)
  return statistics.median(times)


def cpu_name() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      return next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
  except (OSError, StopIteration):
    return platform.processor() or "CPU"


def device_description() -> str:
  d = jax.devices()[0]
  if d.platform == "cpu":
    return f"{cpu_name()}, {os.cpu_count()} cores (CPU)"
  return f"{jax.device_count()} x {d.device_kind}"


def versions(*extra: str) -> str:
  names = ("jax", "jaxlib", "flax", *extra)
  out = [f"python {platform.python_version()}"]
  for n in names:
    try:
      out.append(f"{n} {md.version(n)}")
    except md.PackageNotFoundError:
      pass
  return ", ".join(out)


def header(command: str, *extra_versions: str) -> str:
  return (f"- date: {datetime.date.today().isoformat()}\n- device: {device_description()}\n"
          f"- versions: {versions(*extra_versions)}\n- command: `{command}`\n")


def peak_memory_gib(devices=None) -> float | None:
  """The largest ``peak_bytes_in_use`` of ``devices`` (default: all) in GiB: the process's
  peak so far, not one program's; None where devices keep no memory statistics (CPU)."""
  try:
    stats = [d.memory_stats() or {} for d in (devices or jax.devices())]
  except Exception:  # pylint: disable=broad-except  (backends without memory_stats)
    return None
  peaks = [s["peak_bytes_in_use"] for s in stats if s.get("peak_bytes_in_use")]
  return max(peaks) / 2 ** 30 if peaks else None


def failure_text(e: BaseException) -> str:
  """A measurement that failed on the device, as a table cell: "out of device memory" for
  an allocation failure, else "failed: Type: first line of the message"."""
  msg = str(e).splitlines()[0][:120] if str(e) else ""
  if "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower():
    return "out of device memory"
  return f"failed: {type(e).__name__}: {msg}"


def update_results(section: str, text: str, path: str = RESULTS) -> None:
  """Replaces (or appends) the block between ``<!-- section:begin/end -->`` markers."""
  begin, end = f"<!-- {section}:begin -->", f"<!-- {section}:end -->"
  block = f"{begin}\n{text.rstrip()}\n{end}"
  old = open(path).read() if os.path.exists(path) else "# Benchmark results\n"
  pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
  new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip() + "\n\n" + block + "\n"
  with open(path, "w") as f:
    f.write(new)
