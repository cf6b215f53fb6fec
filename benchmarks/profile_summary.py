"""Where a jitted step spends its device time: a table of the top ops from a JAX profiler trace.

``jax.profiler.trace(DIR, create_perfetto_trace=True)`` writes
``DIR/plugins/profile/<run>/perfetto_trace.json.gz`` (Chrome trace JSON). This reads it
without TensorBoard or xprof, keeps the complete ("X") events of the device lanes, sums
their durations per op name, and sorts ops into kinds (matmul, attention, collective,
copy, fusion, other) by name.

Device lanes: every thread of a process named ``/device:...`` (GPU streams, TPU cores).
A CPU run has none; its XLA ops run on the host's ``XLAPjRtCpuClient`` / ``XLAEigen``
threads, which are used instead (host Python and runtime bookkeeping are left out). On
GPU, derived lanes that re-list the same kernels ("XLA Ops", "XLA Modules", "Steps",
"TensorFlow Ops") are left out so no time is counted twice.

With ``--hlo`` (an XLA dump, ``XLA_FLAGS=--xla_dump_to=DIR``: the largest
``*after_optimizations.txt`` under DIR, or that file), each top op's HLO instruction is
listed too: a kernel event names its HLO op (``args.hlo_op``), so a cuBLAS kernel is traced
back to its shapes and to the JAX source line in the instruction's metadata.

With ``--copies N``, the N costliest places of the copy kernels (``kind_of`` "copy"): each
by (kernel, the HLO op its event names, the kernel before it and after it on its lane), so
a copy inside a command buffer (a CUDA graph, whose kernels all name the buffer) is still
told apart by its neighbours; and, with ``--hlo``, the dump's ``copy`` instructions by shape.

With ``--hlo`` and ``--fusions N``, the HLO of the N slowest fusions: each fusion
instruction and the computation it calls (what it reads, builds and writes, and the
layouts it writes them in).

  python benchmarks/profile_summary.py TRACE_DIR [--steps N] [--top 20] [--hlo DUMP_DIR] \\
      [--copies N] [--fusions N]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re

# Lanes of a device process that repeat the kernels of its stream lanes.
_DERIVED_LANES = ("XLA Ops", "XLA Modules", "Steps", "TensorFlow Ops", "Framework Ops",
                  "Source code", "TraceMe")
_HOST_XLA_THREADS = ("XLAPjRtCpuClient", "XLAEigen")
# First match wins; names are lower-cased. Kernel names of cuBLAS/cutlass/nvjet GEMMs,
# XLA's gemm fusions and dot ops; flash/fmha/pallas/mosaic kernels; NCCL collectives.
KINDS: tuple[tuple[str, str], ...] = (
    ("attention", r"flash|fmha|attention|attn|pallas|mosaic|triton_softmax|splash|block_sparse"),
    ("collective", r"nccl|all-gather|all_gather|allgather|reduce-scatter|reduce_scatter|all-reduce|allreduce|all_reduce|collective"),
    ("matmul", r"gemm|cublas|cutlass|nvjet|xmma|matmul|dot|conv|sm90_|sm80_|wgmma"),
    ("copy", r"memcpy|memset|copy|transpose|dynamic.update.slice|dynamic_update_slice"),
    ("fusion", r"fusion|loop_|input_|reduce|convert|broadcast|select|add|multiply"),
)


def kind_of(name: str) -> str:
  low = name.lower()
  for kind, pattern in KINDS:
    if re.search(pattern, low):
      return kind
  return "other"


@dataclasses.dataclass(frozen=True)
class OpTime:
  name: str
  kind: str
  total_us: float
  count: int
  hlo_ops: tuple[str, ...] = ()   # the HLO ops its events name (args.hlo_op), first seen first


def find_trace(path: str) -> str:
  """The newest perfetto_trace.json.gz under ``path`` (a file is returned as is)."""
  if os.path.isfile(path):
    return path
  found = sorted(glob.glob(os.path.join(path, "**", "perfetto_trace.json.gz"), recursive=True),
                 key=os.path.getmtime)
  if not found:
    raise FileNotFoundError(f"no perfetto_trace.json.gz under {path}: trace with "
                            "jax.profiler.trace(DIR, create_perfetto_trace=True)")
  return found[-1]


def load_events(path: str) -> list[dict]:
  """The trace's event list (``traceEvents``) of the trace file found by ``find_trace``."""
  with gzip.open(find_trace(path), "rt") as f:
    data = json.load(f)
  return data["traceEvents"] if isinstance(data, dict) else data


def device_lanes(events: list[dict]) -> tuple[set[tuple[int, int]], str]:
  """(pid, tid) lanes holding device work, and what they are ("device" or "host XLA")."""
  procs = {e["pid"]: e["args"]["name"] for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
  device_pids = {p for p, n in procs.items() if n.startswith("/device:")}
  busy = {(e["pid"], e.get("tid")) for e in events if e.get("ph") == "X"}
  if device_pids:
    lanes = {l for l in busy if l[0] in device_pids
             and not any(threads.get(l, "").startswith(d) for d in _DERIVED_LANES)}
    return lanes, "device"
  lanes = {l for l in busy if any(h in threads.get(l, "") for h in _HOST_XLA_THREADS)}
  return lanes, "host XLA"


def _skipped(name: str) -> bool:
  return name.startswith(("ThreadpoolListener", "end: ", "ThunkExecutor", "SlinkyThreadPool"))


def _lane_events(events: list[dict], lanes: set[tuple[int, int]]):
  """The complete ("X") events on ``lanes``, without runtime bookkeeping."""
  return (e for e in events if e.get("ph") == "X" and (e["pid"], e.get("tid")) in lanes
          and not _skipped(e["name"]))


def _by_lane(events: list[dict], lanes: set[tuple[int, int]]) -> list[list[dict]]:
  """``_lane_events`` of each lane, in start order (the longer of two that start together
  first, so a parent comes before its children)."""
  per_lane = collections.defaultdict(list)
  for e in _lane_events(events, lanes):
    per_lane[(e["pid"], e.get("tid"))].append(e)
  for lane_events in per_lane.values():
    lane_events.sort(key=lambda e: (float(e["ts"]), -float(e.get("dur", 0.0))))
  return list(per_lane.values())


def op_times(events: list[dict], lanes: set[tuple[int, int]], nested: bool = True) -> list[OpTime]:
  """Self time (duration minus nested events on the same lane) and count per op name over
  ``lanes``, longest first. Nesting happens on CPU, where a ``while`` op's event holds
  its body's ops. GPU kernels do not nest, but on one stream a kernel may start before
  the previous one ends (programmatic dependent launch): pass ``nested=False`` for device
  lanes, so each kernel keeps its whole duration. Runtime bookkeeping events
  (``ThreadpoolListener``, ``end: ...``, waits) are left out."""
  total, count = collections.Counter(), collections.Counter()
  hlo_ops = collections.defaultdict(dict)   # op name -> {hlo op: None}, an ordered set
  for lane_events in _by_lane(events, lanes):
    self_time = [float(e.get("dur", 0.0)) for e in lane_events]
    stack: list[tuple[float, int]] = []          # (end time, index) of the open parents
    for i, e in enumerate(lane_events):
      start = float(e["ts"])
      while stack and stack[-1][0] <= start:
        stack.pop()
      if stack and nested:
        self_time[stack[-1][1]] -= float(e.get("dur", 0.0))   # a direct child's full span
      stack.append((start + float(e.get("dur", 0.0)), i))
    for e, t in zip(lane_events, self_time):
      total[e["name"]] += max(t, 0.0)
      count[e["name"]] += 1
      if (e.get("args") or {}).get("hlo_op"):
        hlo_ops[e["name"]][e["args"]["hlo_op"]] = None
  return [OpTime(n, kind_of(n), t, count[n], tuple(hlo_ops[n])) for n, t in total.most_common()]


@dataclasses.dataclass(frozen=True)
class Idle:
  span_us: float                                 # first kernel start to last kernel end
  busy_us: float                                 # union of kernel intervals over the lanes
  by_size: dict[str, tuple[int, float]]          # gap size class -> (count, total us)
  largest: tuple[tuple[float, str, str], ...]    # (gap us, op before, op after), longest first


_GAP_CLASSES = ((1000.0, ">= 1 ms"), (100.0, "0.1-1 ms"), (10.0, "10-100 us"), (0.0, "< 10 us"))


def idle_gaps(events: list[dict], lanes: set[tuple[int, int]], top: int = 8) -> Idle:
  """Where no lane of ``lanes`` runs a kernel: the gaps between the merged kernel
  intervals, by size and the ``top`` longest with the ops either side."""
  iv = sorted((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0.0)), e["name"])
              for e in _lane_events(events, lanes))
  if not iv:
    return Idle(0.0, 0.0, {}, ())
  busy, gaps = 0.0, []
  start, end, last = iv[0]
  for s, e, name in iv[1:]:
    if s > end:
      busy += end - start
      gaps.append((s - end, last, name))
      start, end = s, e
    if e >= end:
      end, last = e, name
  busy += end - start
  by_size = {label: [0, 0.0] for _, label in _GAP_CLASSES}
  for g, _, _ in gaps:
    label = next(label for lo, label in _GAP_CLASSES if g >= lo)
    by_size[label][0] += 1
    by_size[label][1] += g
  return Idle(iv[-1][1] - iv[0][0], busy, {k: tuple(v) for k, v in by_size.items()},
              tuple(sorted(gaps, reverse=True)[:top]))


def idle_markdown(idle: Idle, steps: int = 1) -> str:
  """The idle time of ``idle_gaps`` per step: totals, gaps by size, the longest gaps."""
  if idle.span_us <= 0:
    return ""
  per = lambda us: f"{us / steps / 1e3:.2f}"
  lines = [f"Device timeline: {per(idle.span_us)} ms per step from the first kernel to the last, "
           f"{per(idle.busy_us)} ms with a kernel running, {per(idle.span_us - idle.busy_us)} ms idle.",
           "", "| gap | gaps / step | idle ms / step |", "|---|---:|---:|"]
  lines += [f"| {k} | {n / steps:.1f} | {per(t)} |" for k, (n, t) in idle.by_size.items() if n]
  lines += ["", "| longest gaps (ms) | after | before |", "|---:|---|---|"]
  lines += [f"| {g / 1e3:.3f} | `{a[:50]}` | `{b[:50]}` |" for g, a, b in idle.largest]
  return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class CopyPlace:
  """Where copy kernels ran: kernel name, its event's HLO op, the kernels before and after it."""
  name: str
  hlo_op: str
  before: str
  after: str


def copy_places(events: list[dict], lanes: set[tuple[int, int]]
                ) -> list[tuple[CopyPlace, int, float]]:
  """[(place, count, total us)] of the copy kernels on ``lanes``, costliest first."""
  count, total = collections.Counter(), collections.Counter()
  for lane_events in _by_lane(events, lanes):
    for i, e in enumerate(lane_events):
      if kind_of(e["name"]) != "copy":
        continue
      place = CopyPlace(e["name"], (e.get("args") or {}).get("hlo_op", "-"),
                        lane_events[i - 1]["name"] if i else "-",
                        lane_events[i + 1]["name"] if i + 1 < len(lane_events) else "-")
      count[place] += 1
      total[place] += float(e.get("dur", 0.0))
  return [(p, count[p], t) for p, t in total.most_common()]


def hlo_copies(text: str) -> list[tuple[str, int]]:
  """[(result shape, count)] of the ``copy`` instructions in an HLO dump, most first."""
  shapes = collections.Counter(
      m.group(1) for m in re.finditer(r"^\s*(?:ROOT )?%?\S+ = (\S+) copy\(", text, re.M))
  return shapes.most_common()


def copies_markdown(places: list[tuple[CopyPlace, int, float]], steps: int = 1, top: int = 20,
                    copies: list[tuple[str, int]] | None = None) -> str:
  """The ``top`` places of ``copy_places`` (times per step); with ``copies``
  (``hlo_copies``), the dump's copy instructions too."""
  cut = lambda n: f"`{n if len(n) <= 50 else n[:47] + '...'}`"
  lines = [f"| copy kernel (top {top} places) | HLO op | before | after | calls / step "
           "| ms / step |", "|---|---|---|---|---:|---:|"]
  lines += [f"| {cut(p.name)} | {cut(p.hlo_op)} | {cut(p.before)} | {cut(p.after)} | "
            f"{n / steps:.1f} | {t / steps / 1e3:.3f} |" for p, n, t in places[:top]]
  if copies is not None:
    lines += ["", "| `copy` instructions in the dump (result shape) | count |", "|---|---:|"]
    lines += [f"| `{shape}` | {n} |" for shape, n in copies] or ["| (none) | 0 |"]
  return "\n".join(lines)


def hlo_dump_flags(path: str) -> str:
  """XLA_FLAGS that dump, under ``path``, the optimized HLO of every jitted function named
  ``step`` (XLA module ``jit_step``): the files ``--hlo`` and ``newest_hlo_dump`` read. XLA
  reads them only when jax creates its backends."""
  return f"--xla_dump_to={path} --xla_dump_hlo_module_re=jit_step"


def hlo_dumps(path: str) -> set[str]:
  """The ``*after_optimizations.txt`` files XLA has dumped under ``path`` so far (none
  for ``""``, no dump asked for)."""
  return set(glob.glob(os.path.join(path, "*after_optimizations.txt"))) if path else set()


def newest_hlo_dump(path: str, before: set[str]) -> str | None:
  """The largest of ``hlo_dumps(path)`` not in ``before`` (taken before a compile): that
  compile's optimized HLO, or None if it dumped none."""
  new = hlo_dumps(path) - before
  return max(new, key=os.path.getsize) if new else None


def find_hlo(path: str) -> str:
  """The largest ``*after_optimizations.txt`` under ``path`` (a file is returned as is)."""
  if os.path.isfile(path):
    return path
  found = glob.glob(os.path.join(path, "**", "*after_optimizations.txt"), recursive=True)
  if not found:
    raise FileNotFoundError(f"no *after_optimizations.txt under {path}: run with "
                            f"XLA_FLAGS=--xla_dump_to={path}")
  return max(found, key=os.path.getsize)


def _hlo_key(name: str) -> str:
  return re.sub(r"[.\-]", "_", name.lstrip("%"))


_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = (.*)$")
_LAYOUT = re.compile(r"(?<=\])\{[^}]*\}")   # the {1,0} after a shape
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_SOURCE = re.compile(r'source_file="([^"]*)" source_line=(\d+)')


def hlo_instructions(text: str) -> dict[str, str]:
  """HLO instruction name (``.`` and ``-`` as ``_``, as kernel names spell them) -> a short
  description: result and operand shapes, the custom-call target, the JAX op name's last
  parts and the source line."""
  parsed = [(m.group(1), m.group(2)) for m in map(_INSTRUCTION.match, text.splitlines()) if m]
  # result shape of every instruction, to spell out operands (dumps print only their names)
  shape = {name: _LAYOUT.sub("", body.split(" ", 1)[0] if not body.startswith("(")
                             else body[:body.index(")") + 1]) for name, body in parsed}
  out = {}
  for name, body in parsed:
    head = re.split(r", (?:metadata|backend_config|calls|custom_call_target|frontend_attributes)=", body)[0]
    head = re.sub(r"%([\w.\-]+)", lambda m: f"{shape.get(m.group(1), '')} %{m.group(1)}".lstrip(), head)
    target = re.search(r'custom_call_target="([^"]*)"', body)
    op_name, source = _OP_NAME.search(body), _SOURCE.search(body)
    parts = [_LAYOUT.sub("", head)[:300]]
    if target:
      parts.append(target.group(1))
    if op_name:
      parts.append("/".join(op_name.group(1).split("/")[-3:])[:120])
    if source:
      parts.append(f"{os.path.basename(source.group(1))}:{source.group(2)}")
    out[_hlo_key(name)] = " · ".join(parts)
  return out


def hlo_computations(text: str) -> dict[str, list[str]]:
  """Computation name (as ``_hlo_key`` spells it) -> its lines, header to closing brace,
  of an HLO dump."""
  comps, name = {}, None
  for line in text.splitlines():
    head = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+) (?:\(.*\))?.*\{$", line)
    if name is None and head:
      name = _hlo_key(head.group(1))
      comps[name] = []
    if name is not None:
      comps[name].append(line)
      if line == "}":
        name = None
  return comps


def fusions_markdown(ops: list[OpTime], text: str, top: int = 3, width: int = 400,
                     steps: int = 1) -> str:
  """The ``top`` slowest fusion kernels of ``ops`` with their HLO from the dump ``text``:
  the fusion instruction and the computation it calls, each line cut to ``width``
  characters (what a fusion reads, builds and writes; e.g. a reduction into a transposed
  layout)."""
  lines_of = {_hlo_key(m.group(1)): line for line in text.splitlines()
              if (m := _INSTRUCTION.match(line))}
  comps = hlo_computations(text)
  out = []
  for op in [o for o in ops if o.kind == "fusion"][:top]:
    key = _hlo_key(op.name)
    line = lines_of.get(key)
    called = re.search(r"calls=%([\w.\-]+)", line) if line else None
    body = comps.get(_hlo_key(called.group(1)), []) if called else []
    out += [f"### `{op.name}`: {op.total_us / steps / 1e3:.3f} ms / step, "
            f"{op.count / steps:.1f} calls / step", "", "```"]
    out += [l[:width] for l in ([line] if line else ["(not in the dump)"]) + body] + ["```", ""]
  return "\n".join(out)


def kind_ms(ops: list[OpTime], steps: int = 1) -> dict[str, float]:
  """Milliseconds per step of each kind of op (``kind_of``), plus ``"total"``."""
  out = collections.Counter()
  for o in ops:
    out[o.kind] += o.total_us / steps / 1e3
  out["total"] = sum(o.total_us for o in ops) / steps / 1e3
  return dict(out)


def _lane_ops(events: list[dict]) -> tuple[list[OpTime], set[tuple[int, int]], str]:
  """``op_times`` of the events' device lanes (kernels do not nest there), the lanes,
  and what they are."""
  lanes, label = device_lanes(events)
  return op_times(events, lanes, nested=label != "device"), lanes, label


def trace_ops(path: str) -> tuple[list[OpTime], str]:
  """``op_times`` over the trace's device lanes, and what the lanes are."""
  ops, _, label = _lane_ops(load_events(path))
  return ops, label


def markdown(ops: list[OpTime], steps: int = 1, top: int = 20, lanes_label: str = "device",
             hlo: dict[str, str] | None = None) -> str:
  """Two tables: device time per kind of op, and the ``top`` ops; times per step. With
  ``hlo`` (``hlo_instructions``), a third: each top op's HLO instructions."""
  busy = sum(o.total_us for o in ops)
  if busy <= 0:
    return "(no device events in the trace)"
  by_kind = collections.Counter()
  for o in ops:
    by_kind[o.kind] += o.total_us
  lines = [f"Busy time on the {lanes_label} lanes (self time, summed over lanes): "
           f"{busy / steps / 1e3:.2f} ms per step ({steps} step(s) traced; work on parallel "
           "streams or threads, or overlapping on one stream, adds up); "
           f"{sum(o.count for o in ops) / steps:.1f} kernels per step.", "",
           "| kind | ms / step | share |", "|---|---:|---:|"]
  lines += [f"| {k} | {t / steps / 1e3:.3f} | {100 * t / busy:.1f}% |" for k, t in by_kind.most_common()]
  lines += ["", f"| op (top {top}) | kind | ms / step | calls / step | share |", "|---|---|---:|---:|---:|"]
  for o in ops[:top]:
    name = o.name if len(o.name) <= 80 else o.name[:77] + "..."
    lines.append(f"| `{name}` | {o.kind} | {o.total_us / steps / 1e3:.3f} | {o.count / steps:.1f} | "
                 f"{100 * o.total_us / busy:.1f}% |")
  if hlo is not None:
    lines += ["", "| op | HLO instruction (shapes · target · JAX op · source) |", "|---|---|"]
    for o in ops[:top]:
      # A kernel inside a command buffer names the buffer (``command_buffer_N``) as its
      # HLO op; XLA's own fusion kernels are named like their instruction.
      names = dict.fromkeys((*o.hlo_ops[:3], o.name))
      found = [hlo[_hlo_key(n)] for n in names if _hlo_key(n) in hlo]
      # A C++ scope of XLA:CPU's runtime (``Transpose::Execute`` on a worker thread) is
      # no HLO instruction; an HLO name has no "::".
      missing = "(runtime event, no HLO instruction)" if "::" in o.name else "(not in the dump)"
      cell = "<br>".join(f.replace("|", "\\|") for f in found) or missing
      lines.append(f"| `{o.name[:60]}` | {cell} |")
  return "\n".join(lines)


def summarize(path: str, steps: int = 1, top: int = 20, hlo_path: str | None = None,
              copies: int = 0, fusions: int = 0) -> str:
  """``markdown`` of the trace under ``path``; with ``hlo_path``, of its HLO dump too; with
  ``copies`` > 0, ``copies_markdown`` of that many places after it; with ``fusions`` > 0
  and ``hlo_path``, ``fusions_markdown`` of that many fusions."""
  events = load_events(path)
  ops, lanes, label = _lane_ops(events)
  hlo = text = None
  if hlo_path:
    with open(find_hlo(hlo_path)) as f:
      text = f.read()
    hlo = hlo_instructions(text)
  idle = idle_markdown(idle_gaps(events, lanes), steps) if label == "device" else ""
  out = markdown(ops, steps, top, label, hlo) + ("\n\n" + idle if idle else "")
  if copies > 0:
    out += "\n\n" + copies_markdown(copy_places(events, lanes), steps, copies,
                                     None if text is None else hlo_copies(text))
  if fusions > 0 and text is not None:
    out += "\n\n" + fusions_markdown(ops, text, fusions, steps=steps)
  return out


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("trace", help="the trace directory (or a perfetto_trace.json.gz)")
  ap.add_argument("--steps", type=int, default=1, help="steps inside the trace (times are per step)")
  ap.add_argument("--top", type=int, default=20)
  ap.add_argument("--hlo", default="", help="an XLA dump directory (or after_optimizations file)")
  ap.add_argument("--copies", type=int, default=0,
                  help="also list this many places of the copy kernels (0: none)")
  ap.add_argument("--fusions", type=int, default=0,
                  help="with --hlo: print the HLO of this many of the slowest fusions (0: none)")
  args = ap.parse_args(argv)
  if args.fusions and not args.hlo:
    ap.error("--fusions prints the dump's HLO: pass --hlo as well")
  print(summarize(args.trace, args.steps, args.top, args.hlo or None, args.copies, args.fusions))


if __name__ == "__main__":
  main()
