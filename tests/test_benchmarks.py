"""Benchmark plumbing that decides what a table row says (benchmarks/common.py)."""

import dataclasses
import importlib.util
import json
import os
import pathlib

import pytest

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
  sys.modules[spec.name] = module          # dataclasses resolve annotations through it
  spec.loader.exec_module(module)
  return module


@pytest.mark.slow
def test_packed_vs_separate_times_every_truncated_context_and_checks_the_backend(capsys):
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


def test_profile_summary_counts_self_time_on_device_lanes_once(tmp_path):
  import gzip
  import json
  ps = _load_script("profile_summary")
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7(Compute)"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 8, "args": {"name": "XLA Ops"}},
          {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
          {"ph": "M", "name": "thread_name", "pid": 2, "tid": 9, "args": {"name": "python"}}]
  x = lambda tid, pid, name, ts, dur: {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": ts, "dur": dur}
  events = meta + [
      x(7, 1, "sm90_xmma_gemm_bf16", 0, 300), x(7, 1, "block_sparse_fwd", 300, 100),
      x(7, 1, "loop_fusion_3", 400, 50), x(7, 1, "sm90_xmma_gemm_bf16", 450, 300),
      x(7, 1, "ncclKernel_AllGather", 800, 50),
      x(8, 1, "dot.5", 0, 750),                       # a derived lane: the same work again
      x(9, 2, "PjitFunction(step)", 0, 5000)]         # host Python: not device time
  path = tmp_path / "plugins" / "profile" / "run" / "perfetto_trace.json.gz"
  path.parent.mkdir(parents=True)
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)
  lanes, label = ps.device_lanes(ps.load_events(str(tmp_path)))
  assert (lanes, label) == ({(1, 7)}, "device")
  ops = {o.name: o for o in ps.op_times(ps.load_events(str(tmp_path)), lanes)}
  assert ops["sm90_xmma_gemm_bf16"].total_us == 600 and ops["sm90_xmma_gemm_bf16"].count == 2
  assert [ops[n].kind for n in ("sm90_xmma_gemm_bf16", "block_sparse_fwd", "loop_fusion_3",
                                "ncclKernel_AllGather")] == ["matmul", "attention", "fusion", "collective"]
  md = ps.summarize(str(tmp_path), steps=2)
  assert "0.40 ms per step" in md                   # 800 us of stream time over 2 steps
  assert "2.5 kernels per step" in md               # 5 kernels on the device lane
  assert "| matmul | 0.300 | 75.0% |" in md
  idle = ps.idle_gaps(ps.load_events(str(tmp_path)), lanes)
  assert (idle.span_us, idle.busy_us) == (850, 800)   # one 50 us gap, after the second GEMM
  assert idle.largest == ((50, "sm90_xmma_gemm_bf16", "ncclKernel_AllGather"),)
  assert idle.by_size["10-100 us"] == (1, 50) and "0.03 ms idle" in md
  ms = ps.kind_ms(list(ops.values()), steps=2)
  assert ms == pytest.approx({"matmul": 0.3, "attention": 0.05, "fusion": 0.025, "collective": 0.025,
                              "total": 0.4})
  # On a device stream a kernel that starts before the previous one ends (programmatic
  # dependent launch) does not nest: both keep their whole duration.
  pdl = [x(7, 1, "gemm_a", 0, 100), x(7, 1, "gemm_b", 90, 100)]
  assert {o.name: o.total_us for o in ps.op_times(pdl, {(1, 7)}, nested=False)} == {
      "gemm_a": 100, "gemm_b": 100}
  # Nested events (a CPU while op holding its body) count their self time only.
  host = [{"ph": "M", "name": "process_name", "pid": 3, "args": {"name": "/host:CPU"}},
          {"ph": "M", "name": "thread_name", "pid": 3, "tid": 1, "args": {"name": "tf_XLAPjRtCpuClient/1"}},
          x(1, 3, "while.2", 0, 100), x(1, 3, "dot.1", 10, 30), x(1, 3, "fusion.4", 50, 20),
          x(1, 3, "ThreadpoolListener::Record", 60, 1)]
  lanes, label = ps.device_lanes(host)
  assert label == "host XLA"
  ops = {o.name: o.total_us for o in ps.op_times(host, lanes)}
  assert ops == {"while.2": 50, "dot.1": 30, "fusion.4": 20}


def test_profile_summary_traces_a_kernel_back_to_its_hlo_shapes(tmp_path):
  ps = _load_script("profile_summary")
  hlo = "\n".join([
      "ENTRY %main {",
      "  %p.1 = bf16[32716,2048]{1,0} parameter(0)",
      "  %w.2 = bf16[2048,32768]{1,0} parameter(1)",
      '  ROOT %custom-call.7 = (bf16[32716,32768]{1,0}, s8[4]{0}) custom-call(%p.1, %w.2), '
      'custom_call_target="__cublas$gemm", metadata={op_name="jit(step)/jvp()/dot_general" '
      'source_file="/x/transformer.py" source_line=100}, backend_config={"gemm_backend_config":{}}',
      "}"])
  (tmp_path / "module_0001.jit_step.sm_9.0_gpu_after_optimizations.txt").write_text(hlo)
  described = ps.hlo_instructions(hlo)["custom_call_7"]
  assert described.startswith("(bf16[32716,32768], s8[4]) custom-call(bf16[32716,2048] %p.1, "
                              "bf16[2048,32768] %w.2)")
  assert "__cublas$gemm" in described and "transformer.py:100" in described
  ops = [ps.OpTime("sm80_gemm_kernel", "matmul", 10.0, 1, ("custom-call.7",)),
         ps.OpTime("loop_fusion", "fusion", 5.0, 1), ps.OpTime("Transpose::Execute", "other", 4.0, 1)]
  md = ps.markdown(ops, hlo=ps.hlo_instructions(open(ps.find_hlo(str(tmp_path))).read()))
  assert "| `sm80_gemm_kernel` | (bf16[32716,32768], s8[4]) custom-call(" in md
  assert "| `loop_fusion` | (not in the dump) |" in md
  assert "| `Transpose::Execute` | (runtime event, no HLO instruction) |" in md


def test_profile_summary_places_copy_kernels_by_their_neighbours(tmp_path):
  """``--copies``: copy kernels inside one command buffer are told apart by the kernels
  around them; the dump's copy instructions are counted by shape."""
  import gzip
  import json
  ps = _load_script("profile_summary")
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7"}}]
  x = lambda name, ts, dur, op="command_buffer_3": {"ph": "X", "pid": 1, "tid": 7, "name": name,
                                                     "ts": ts, "dur": dur, "args": {"hlo_op": op}}
  events = meta + [x("block_sparse_fwd", 0, 100), x("memcpy128", 100, 30), x("gemm_a", 130, 50),
                   x("memcpy128", 180, 10), x("block_sparse_fwd", 190, 100),
                   x("memcpy128", 290, 30), x("gemm_a", 320, 50)]
  path = tmp_path / "perfetto_trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)
  lanes, _ = ps.device_lanes(events)
  places = ps.copy_places(events, lanes)
  place = lambda before, after: ps.CopyPlace("memcpy128", "command_buffer_3", before, after)
  assert places[0] == (place("block_sparse_fwd", "gemm_a"), 2, 60.0)
  assert places[1] == (place("gemm_a", "block_sparse_fwd"), 1, 10.0)
  hlo = "\n".join(["ENTRY %main {", "  %p = bf16[18,4,8]{2,1,0} parameter(0)",
                   "  %copy.1 = bf16[18,4,8]{2,1,0} copy(%p)",
                   "  ROOT %copy.2 = bf16[18,4,8]{2,1,0} copy(%copy.1)", "}"])
  (tmp_path / "m.jit_step.sm_9.0_gpu_after_optimizations.txt").write_text(hlo)
  assert ps.hlo_copies(hlo) == [("bf16[18,4,8]{2,1,0}", 2)]
  md = ps.summarize(str(path), steps=2, hlo_path=str(tmp_path), copies=5)
  assert ("| `memcpy128` | `command_buffer_3` | `block_sparse_fwd` | `gemm_a` | 1.0 | 0.030 |"
          in md)
  assert "| `bf16[18,4,8]{2,1,0}` | 2 |" in md
  assert "copy kernel" not in ps.summarize(str(path), steps=2)


def test_peak_memory_gib_takes_the_largest_device_peak_and_none_without_statistics():
  class Dev:
    def __init__(self, stats):
      self.stats = stats

    def memory_stats(self):
      if isinstance(self.stats, Exception):
        raise self.stats
      return self.stats

  assert common.peak_memory_gib([Dev({"peak_bytes_in_use": 2 ** 30}), Dev({"peak_bytes_in_use": 3 * 2 ** 30})]) == 3.0
  assert common.peak_memory_gib([Dev(None), Dev({})]) is None                  # CPU: no statistics
  assert common.peak_memory_gib([Dev(RuntimeError("unsupported"))]) is None


def test_profile_summary_prints_the_slowest_fusions_hlo():
  """``--fusions``: the slowest fusion kernels' instructions and the computations they call,
  matched to the kernels' spelling of their names ("." as "_"); others are left out."""
  ps = _load_script("profile_summary")
  hlo = "\n".join([
      "%fused_reduce (param_0: bf16[4,8,256]) -> f32[4,8] {",
      "  %param_0 = bf16[4,8,256]{2,1,0} parameter(0)",
      "  ROOT %reduce.1 = f32[4,8]{0,1} reduce(%param_0, %c), dimensions={2}",
      "}",
      "%fused_add (param_0.1: f32[8]) -> f32[8] {",
      "  ROOT %add.3 = f32[8]{0} add(%param_0.1, %param_0.1)",
      "}",
      "ENTRY %main (p: bf16[4,8,256]) -> f32[4,8] {",
      "  %p = bf16[4,8,256]{2,1,0} parameter(0)",
      "  %input_reduce_fusion.2 = f32[4,8]{0,1} fusion(%p), kind=kInput, calls=%fused_reduce",
      "  ROOT %loop_add_fusion = f32[8]{0} fusion(%x), kind=kLoop, calls=%fused_add",
      "}"])
  assert set(ps.hlo_computations(hlo)) == {"fused_reduce", "fused_add", "main"}
  ops = [ps.OpTime("input_reduce_fusion_2", "fusion", 9000.0, 6),
         ps.OpTime("gemm", "matmul", 8000.0, 3), ps.OpTime("loop_add_fusion", "fusion", 10.0, 3),
         ps.OpTime("gone_fusion", "fusion", 5.0, 3)]
  md = ps.fusions_markdown(ops, hlo, top=1, steps=3)
  assert md.startswith("### `input_reduce_fusion_2`: 3.000 ms / step, 2.0 calls / step")
  assert "calls=%fused_reduce" in md and "reduce(%param_0, %c), dimensions={2}" in md
  assert "fused_add" not in md and "gemm" not in md
  md = ps.fusions_markdown(ops, hlo, top=5)
  assert "ROOT %add.3" in md and "### `gone_fusion`" in md and "(not in the dump)" in md
  with pytest.raises(SystemExit):
    ps.main(["/nowhere", "--fusions", "2"])


def test_profile_summary_finds_the_dump_of_the_latest_compile(tmp_path):
  ps = _load_script("profile_summary")
  assert ps.hlo_dumps("") == set() and ps.newest_hlo_dump("", set()) is None
  (tmp_path / "module_1.jit_step.cpu_after_optimizations.txt").write_text("old")
  (tmp_path / "module_1.jit_step.cpu_after_optimizations-memory-usage-report.txt").write_text("x" * 99)
  before = ps.hlo_dumps(str(tmp_path))
  assert [os.path.basename(p) for p in before] == ["module_1.jit_step.cpu_after_optimizations.txt"]
  assert ps.newest_hlo_dump(str(tmp_path), before) is None        # nothing compiled since
  for name, text in (("module_2.jit_step.cpu_after_optimizations.txt", "a" * 50),
                     ("module_3.jit_step.cpu_after_optimizations.txt", "b" * 10)):
    (tmp_path / name).write_text(text)
  assert os.path.basename(ps.newest_hlo_dump(str(tmp_path), before)) == (
      "module_2.jit_step.cpu_after_optimizations.txt")            # the largest new one
  assert ps.hlo_dump_flags("/d") == "--xla_dump_to=/d --xla_dump_hlo_module_re=jit_step"


def test_profile_summary_names_a_missing_trace(tmp_path):
  ps = _load_script("profile_summary")
  with pytest.raises(FileNotFoundError, match="create_perfetto_trace=True"):
    ps.find_trace(str(tmp_path))
  with pytest.raises(FileNotFoundError, match="XLA_FLAGS=--xla_dump_to="):
    ps.find_hlo(str(tmp_path))


def test_eval_throughput_rows_keep_throughput_when_only_the_latency_failed():
  script = _load_script("eval_throughput")
  args = script.Args(configs=("small",), batches=(2048,), policy_batch=1024)
  base = {"config": "small", "params_M": 38.08, "batch": 2048, "first_call_s": 70.0,
          "episodes_per_s": 400.0, "policy_steps_per_s": 1600.0, "env_steps_per_s": 16000.0,
          "peak_mem_gib": 60.0}
  text = script.section(args, [{**base, "latency_ms": None, "latency_error": "out of device memory"},
                               {**base, "latency_ms": 12.34, "latency_error": None},
                               {**{k: base[k] for k in ("config", "params_M", "batch")},
                                "error": "out of device memory"}], 0.5)
  rows = [line for line in text.splitlines() if line.startswith("| small")]
  assert rows[0] == "| small | 38.08 | 2048 | 400.00 | 1600.0 | 16000 | out of device memory | 70 | 60.0 |"
  assert rows[1] == "| small | 38.08 | 2048 | 400.00 | 1600.0 | 16000 | 12.3 | 70 | 60.0 |"
  assert rows[2].startswith("| small | 38.08 | 2048 | out of device memory |")
  assert "policy on 1024 episodes at a time" in text


@pytest.mark.slow
def test_kv_cache_times_every_cached_mode(tmp_path, capsys):
  script = _load_script("kv_cache")
  modes = ("fast", "fast, unrolled", "fast, pallas", "fast, pallas advance", "fast, decode",
           "fast, unrolled, decode", "fast, split", "fast, ring", "fast, ring, split",
           "fast, layers unrolled", "fast, ring, decode advance, layers unrolled", "fast, serving weights")
  gpu_only = "fast, cudnn advance"    # on the CPU: a failed row, and the other rows still run
  script.main(["--models", "tiny", "--ks", "1", "--modes", gpu_only, *modes,
               "--advance-blocks", "fwd_key_splits=2", "--iters", "1", "--plot", str(tmp_path / "kv.png")])
  printed = capsys.readouterr().out
  # --advance-blocks adds a row to each mode whose advance runs the block-sparse kernel.
  assert "| tiny | fast, pallas advance [fwd_key_splits=2] | " in printed
  assert "| tiny | fast, pallas [fwd_key_splits=2] | " in printed
  assert printed.count("[fwd_key_splits=2] | ") == 2
  assert f"tiny K=1 {gpu_only}: FAILED ValueError: attention backend 'cudnn' needs a GPU" in printed
  assert f"| tiny | {gpu_only} | failed |" in printed
  assert printed.count("FAILED") == 1
  for mode in modes:
    assert f"tiny K=1 {mode}: " in printed and f"| tiny | {mode} | " in printed
  assert (tmp_path / "kv.png").is_file()
  # XLA reads its flags when jax creates its backends: too late here, and said so.
  with pytest.raises(RuntimeError, match="--cuda-graphs must be set before jax initialises"):
    script.main(["--models", "tiny", "--ks", "1", "--cuda-graphs", "--plot", str(tmp_path / "g.png")])
  with pytest.raises(SystemExit):
    script.main(["--models", "tiny", "--hlo-dir", str(tmp_path / "hlo")])
  assert "--hlo-dir annotates the profile: pass --profile-dir as well" in capsys.readouterr().err


def test_kv_cache_override_rows_only_where_the_call_site_runs_the_kernel():
  script = _load_script("kv_cache")
  cfg = script.configs.get_config("tiny")
  pallas, decode = ("fast, decode, pallas advance, serving weights",
                    "fast, decode, decode advance, serving weights")
  rows = script.mode_rows(cfg, ["fast", pallas, decode, "full"],
                          ["fwd_key_splits=2", "fwd_key_splits=4"], ["64,128,16,4"], ["64,512"])
  assert rows == [("fast", "fast", {}),
                  (pallas, pallas, {}),
                  (f"{pallas} [fwd_key_splits=2]", pallas, {"advance_attention_blocks": "fwd_key_splits=2"}),
                  (f"{pallas} [fwd_key_splits=4]", pallas, {"advance_attention_blocks": "fwd_key_splits=4"}),
                  (f"{pallas} [act 64,128,16,4]", pallas, {"act_decode_tiles": "64,128,16,4"}),
                  (decode, decode, {}),
                  (f"{decode} [act 64,128,16,4]", decode, {"act_decode_tiles": "64,128,16,4"}),
                  (f"{decode} [advance 64,512]", decode, {"advance_decode_tiles": "64,512"}),
                  ("full", "full", {})]


def test_kv_cache_refuses_bad_override_values(tmp_path, capsys):
  script = _load_script("kv_cache")
  for flag, value, message in (("--act-decode-tiles", "64,x", "act_decode_tiles='64,x': give 1 to 4"),
                               ("--advance-blocks", "splits=2", "unknown field 'splits'")):
    with pytest.raises(SystemExit):
      script.main(["--models", "tiny", "--ks", "1", flag, value, "--plot", str(tmp_path / "kv.png")])
    assert message in capsys.readouterr().err


def test_kv_cache_times_every_row_in_the_same_rounds():
  """``interleaved_medians`` takes one sample of every timer per round, rotating the
  order, and returns each timer's median: a drift over the run reaches every row alike."""
  script = _load_script("kv_cache")
  order, clock = [], iter(range(100))

  def timer(name):
    def sample():
      order.append(name)
      return float(next(clock))
    return sample

  out = script.interleaved_medians({n: timer(n) for n in "abc"}, iters=3)
  assert order == list("abc" "bca" "cab")
  assert out == {"a": 5.0, "b": 3.0, "c": 4.0}   # a: 0, 5, 7; b: 1, 3, 8; c: 2, 4, 6


@pytest.mark.slow
def test_kv_cache_profile_names_the_top_ops_hlo_instructions(tmp_path):
  """``--profile-dir`` with ``--hlo-dir`` (a fresh process: XLA reads the dump flag when jax
  starts): the top ops of the traced step come with their instructions from XLA's dump."""
  import os  # pylint: disable=import-outside-toplevel
  import subprocess  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  done = subprocess.run(
      [sys.executable, str(_PATH.parent / "kv_cache.py"), "--models", "tiny", "--ks", "1",
       "--modes", "fast", "--iters", "2", "--plot", str(tmp_path / "kv.png"),
       "--profile-dir", str(tmp_path / "prof"), "--hlo-dir", str(tmp_path / "hlo")],
      capture_output=True, text=True, env=env, timeout=600, check=True)
  table = done.stdout.split("| op | HLO instruction (shapes · target · JAX op · source) |")[1]
  rows = [line for line in table.splitlines() if line.startswith("| `")]
  # every top op found in the dump, with its operands' shapes
  assert len(rows) == 12 and not any("(not in the dump)" in row for row in rows), table
  assert sum(" fusion(" in row for row in rows) >= 6, table


@pytest.mark.slow
def test_mask_kernels_model_shape_times_that_models_training_layout(tmp_path, capsys):
  from reflective_jax.model import configs, layout as layout_lib  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  with pytest.raises(SystemExit):
    script.main(["--model", "nope"])
  assert "unknown model config 'nope'" in capsys.readouterr().err
  out = tmp_path / "rows.json"
  assert script.main(["--model", "tiny", "--batch", "1", "--backends", "xla",
                      "--no-tune", "--matmul-n", "64", "--json", str(out),
                      "--profile-dir", str(tmp_path / "prof")]) == 0
  import json  # pylint: disable=import-outside-toplevel
  data = json.loads(out.read_text())
  (row,) = data["rows"]
  # --profile-dir: the row's fwd+bwd traced and its ops tabulated, in the JSON and the section
  (title, text), = data["profiles"]
  assert title.startswith("xla, K=") and "| op (top 12) |" in text
  cfg = configs.get_config("tiny")
  length = layout_lib.make_layout(cfg).training_sequence[0].size
  assert (row["backend"], row["L"], row["Hq"], row["Hkv"], row["E"]) == (
      "xla (tiny layout)", length, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim)
  printed = capsys.readouterr().out
  assert row["fwdbwd_ms"] > 0 and "the `tiny` model's training layout" in printed
  assert f"Where fwd+bwd goes, {title}" in printed


def test_mask_kernels_prepared_rows_time_the_same_attention(monkeypatch, capsys):
  """--prepared: each backend again with its layout-only inputs (plan, dense mask) built
  outside the timed call; the prepared functions compute what the plain ones do, and the
  speed-ups compare prepared rows with prepared rows."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  lay = script.layout(1, 1, multiple=64)
  q, k, v, do = script.inputs(1, lay[0].shape[1], 2, 2, 32)
  tiles = script.block_sparse.BlockSizes(32, 32, 32, 32, 32, 32)
  for name in ("pallas", "xla"):
    fn = script.backend_fn(name, 1, tiles)
    extra = script.prepare(name, lay, lay, tiles, 32)
    assert set(extra) == ({"plan"} if name == "pallas" else {"mask"})
    plain, prepared = script.make_fns(fn, lay, lay), script.make_fns(fn, lay, lay, extra)
    np.testing.assert_allclose(prepared[0](q, k, v), plain[0](q, k, v), atol=1e-6)
    for got, want in zip(jax.tree.leaves(prepared[1](q, k, v, do)),
                         jax.tree.leaves(plain[1](q, k, v, do))):
      np.testing.assert_allclose(got, want, atol=1e-5)
  calls = []
  monkeypatch.setattr(script, "timeit", lambda fn, *a, **kw: calls.append(fn) or 1.0 + len(calls))
  assert script.main(["--ks", "1", "--head-dims", "32", "--heads", "2", "--kv-heads", "0",
                      "--batch", "1", "--backends", "pallas,xla", "--no-tune", "--prepared",
                      "--matmul-n", "64"]) == 0
  printed = capsys.readouterr().out
  for name in ("pallas", "pallas (prepared)", "xla", "xla (prepared)"):
    assert f"| 1 | 256 | 32 | 2 | {name} |" in printed, printed
  assert "- K=1, E=32: vs xla" in printed and "- K=1, E=32, each (prepared): vs xla" in printed


def test_mask_kernels_given_blocks_time_beside_the_defaults(monkeypatch, capsys):
  """--blocks FIELDS --no-tune: the pallas rows run those fields over the head dim's
  defaults (the dK/dV launch kept), a default-tiles row beside them; a bad field or
  --blocks with tuning is refused in one line."""
  script = _load_script("mask_kernels")
  given = script.given_blocks("block_q_dq=32,num_warps_bwd=2", 32)
  default = script.block_sparse.BlockSizes.for_head_dim(32)
  assert (given.block_q_dq, given.num_warps_bwd) == (32, 2)
  assert given.dkv_launch == default.dkv_launch and given.block_q == default.block_q
  used = []
  real = script.backend_fn
  monkeypatch.setattr(script, "backend_fn", lambda name, kf, tiles: used.append(tiles) or real(name, kf, tiles))
  monkeypatch.setattr(script, "timeit", lambda fn, *a, **kw: 1.0)
  assert script.main(["--ks", "1", "--head-dims", "32", "--heads", "2", "--kv-heads", "0",
                      "--batch", "1", "--backends", "pallas", "--no-tune", "--matmul-n", "64",
                      "--blocks", "block_q_dq=32,num_warps_bwd=2"]) == 0
  printed = capsys.readouterr().out
  assert "| pallas |" in printed and f"| {script.DEFAULT_BLOCKS} |" in printed
  assert given in used and None in used
  for argv, message in ((["--blocks", "block_q_dq=32"], "add --no-tune"),
                        (["--no-tune", "--blocks", "nope=1"], "unknown field 'nope'")):
    with pytest.raises(SystemExit):
      script.main(["--head-dims", "32", *argv])
    assert message in capsys.readouterr().err


def test_gemm_shapes_counts_each_stream_of_a_training_example():
  from reflective_jax.model.configs import get_config
  gs = _load_script("gemm_shapes")
  rows = {name: (m, d, f) for name, m, d, f in gs.layer_shapes(get_config("base"), batch=4)}
  # base at K=8: 7 past frames of 1088 prefix tokens + 563 of the query frame's level 0;
  # 8 x 10 query tokens; 15 images x 2 cameras x 256 patches.
  assert rows["vlm gate_up"] == (4 * (7 * 1088 + 563), 2048, 2 * 16384)
  assert rows["expert down"] == (4 * 80, 4096, 1024)
  assert rows["vit mlp_in"] == (4 * 15 * 2 * 256, 1152, 4304)
  assert rows["vlm kv"][2] == 2 * 1 * 256


def test_mask_kernels_tune_takes_each_kernel_from_its_own_sweep(monkeypatch):
  """With sweeps, the forward's, dQ's, dK/dV's and the dS readers' fields each come from
  their sweep's fastest (the default competing in each), on top of the default; timings
  here are fakes keyed by the fields."""
  import argparse  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  sweeps = script.SWEEPS[256]
  best = {"fwd": sweeps["fwd"][-1], "dq": sweeps["dq"][2], "dkv": sweeps["dkv"][3],
          "dq_ds": sweeps["dq_ds"][1], "dk_ds": sweeps["dk_ds"][2]}
  matches = lambda c, fields: all(getattr(c, f) == v for f, v in fields.items())
  cost = lambda c, kind, fast, slow: fast if matches(c, best[kind]) else slow

  def fake_timeit(fn, *args, samples=5):
    del samples
    kind, c = fn
    fwd = cost(c, "fwd", 0.5, 1.0)
    return fwd if kind == "fwd" else (fwd + cost(c, "dq", 1.0, 3.0) + cost(c, "dkv", 1.0, 5.0)
                                      + cost(c, "dq_ds", 0.1, 0.3) + cost(c, "dk_ds", 0.1, 0.2))

  monkeypatch.setattr(script, "make_fns", lambda fn, *_: (("fwd", fn.keywords["block_sizes"]),
                                                          ("fb", fn.keywords["block_sizes"])))
  monkeypatch.setattr(script, "timeit", fake_timeit)
  monkeypatch.setattr(script, "shape_layout", lambda *_: (jnp.zeros((1, 8)),) * 2)
  monkeypatch.setattr(script, "inputs", lambda *_: (None,) * 4)
  logged = []
  chosen = script.tune(256, argparse.Namespace(batch=1, heads=8), logged.append)
  assert all(matches(chosen, fields) for fields in best.values()), chosen
  # Each sweep left the other kernels as the default has them, the dK/dV launch included
  # (pinned, so a dq sweep's warps do not reach it through num_warps_dkv=0).
  for head_dim in script.SWEEPS:
    default = script.candidates(head_dim)[0][1]
    for kind, c in script.candidates(head_dim)[1:]:
      others = [f for k, f in script.KERNEL_FIELDS.items() if k != kind]
      assert all(getattr(c, f) == getattr(default, f) for names in others for f in names)
      assert c != default, (head_dim, kind, c)       # every member changes something
  assert sum("E=256 [dkv]" in line for line in logged) == len(sweeps["dkv"])


def test_mask_kernels_tune_keeps_a_single_candidate_that_beats_the_combination(monkeypatch):
  """When the per-kernel combination is slower as a whole than one measured candidate (the
  kernels' times do not add), the final round re-times both and returns the candidate."""
  import argparse  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  default = script.candidates(256)[0][1]
  winner = script.candidates(256)[1][1]          # the first dK/dV member
  # Every member is faster than the default in its own sweep, but any set of block sizes
  # that changes more than one kernel is slow: the combination loses.
  changed = lambda c: sum(any(getattr(c, f) != getattr(default, f) for f in names)
                          for names in script.KERNEL_FIELDS.values())
  fake = lambda c: 9.0 if changed(c) > 1 else (1.0 if c == winner else 2.0 if changed(c) else 3.0)
  monkeypatch.setattr(script, "make_fns", lambda fn, *_: (fn.keywords["block_sizes"],) * 2)
  monkeypatch.setattr(script, "timeit", lambda c, *args, samples=5: fake(c))
  monkeypatch.setattr(script, "shape_layout", lambda *_: (jnp.zeros((1, 8)),) * 2)
  monkeypatch.setattr(script, "inputs", lambda *_: (None,) * 4)
  logged = []
  chosen = script.tune(256, argparse.Namespace(batch=1, heads=8), logged.append)
  assert chosen == winner, chosen
  final = [line for line in logged if " final [" in line]
  # the combination, the FINALISTS fastest others and the default, each timed once more
  assert len(final) == 2 + script.FINALISTS and "final [combined]" in final[0]
  assert "final [default]" in final[-1]


def test_mask_kernels_tune_keeps_the_default_when_a_sweep_win_does_not_repeat(monkeypatch):
  """A member that led its sweep by chance (slower when timed again) loses the final round
  to the default, which is timed again there too."""
  import argparse  # pylint: disable=import-outside-toplevel
  import collections  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  default = script.candidates(256)[0][1]
  lucky = script.candidates(256)[1][1]
  calls = collections.Counter()

  def fake(c):
    calls[c] += 1
    if c == lucky:
      return 1.0 if calls[c] == 1 else 3.0       # fast in its sweep, slow when timed again
    return 2.0 if c == default else 2.5
  monkeypatch.setattr(script, "make_fns", lambda fn, *_: (fn.keywords["block_sizes"],) * 2)
  monkeypatch.setattr(script, "timeit", lambda c, *args, samples=5: fake(c))
  monkeypatch.setattr(script, "shape_layout", lambda *_: (jnp.zeros((1, 8)),) * 2)
  monkeypatch.setattr(script, "inputs", lambda *_: (None,) * 4)
  assert script.tune(256, argparse.Namespace(batch=1, heads=8), lambda _: None) == default


def test_mask_kernels_sweeps_option_times_only_the_named_kernels(monkeypatch, capsys):
  """``--sweeps dkv`` times the default and the dK/dV sweep only; an unknown name is refused."""
  import argparse  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  script = _load_script("mask_kernels")
  monkeypatch.setattr(script, "make_fns", lambda fn, *_: (None, None))
  monkeypatch.setattr(script, "timeit", lambda fn, *args, samples=5: 1.0)
  monkeypatch.setattr(script, "shape_layout", lambda *_: (jnp.zeros((1, 8)),) * 2)
  monkeypatch.setattr(script, "inputs", lambda *_: (None,) * 4)
  logged = []
  script.tune(256, argparse.Namespace(batch=1, heads=8, sweeps=["dkv"]), logged.append)
  timed = [line.split("[")[1].split("]")[0] for line in logged if line.startswith("tune E=256 [")]
  assert timed == ["default"] + ["dkv"] * len(script.SWEEPS[256]["dkv"])
  with pytest.raises(SystemExit):
    script.main(["--sweeps", "dkv,bwd"])
  assert ("--sweeps dkv,bwd: valid names are fwd, dq, dkv, dq_ds, dk_ds"
          in capsys.readouterr().err)


def test_train_throughput_model_overrides_and_labels():
  """base_pi05 runs the ViT's attention through cuDNN unless --vit-attention says
  otherwise, and its layers through the explicit loop unless another flag rules that out
  (--unroll-layers, another remat policy) or --layer-loop says otherwise; the row's label
  names each; --blocks sets BlockSizes fields over the row's blocks and --mu-dtype Adam's
  first-moment dtype, and a bad field or dtype is one line."""
  script = _load_script("train_throughput")
  plain = script._config("base_pi05", 4, script.Args())
  assert plain.model.vit_attention == "cudnn" and plain.model.scan_layers
  assert plain.model.layer_loop == "explicit" and plain.model.keep_mlp_layers == 9
  assert script._label("base_pi05", plain) == ("base_pi05 (ViT attention cudnn, explicit layer "
                                               "loop, 9 layers keep gate/up, Adam mu bfloat16)")
  scan = script._config("base_pi05", 4, script.Args(layer_loop="scan", keep_mlp_layers=0,
                                                     mu_dtype="float32"))
  assert script._label("base_pi05", scan) == "base_pi05 (ViT attention cudnn)"
  args = script.Args(vit_attention="xla", unroll_layers=True)
  cfg = script._config("base_pi05", 4, args)
  assert cfg.model.vit_attention == "xla" and not cfg.model.scan_layers
  assert script._label("base_pi05", cfg) == "base_pi05 (layers unrolled, Adam mu bfloat16)"
  other = script._config("base_pi05", 4, script.Args(), remat_policy="attention_saveable")
  assert other.model.layer_loop == "scan" and other.model.keep_mlp_layers == 0
  with pytest.raises(ValueError, match="layer_loop='explicit' keeps what remat policy"):
    script._config("base_pi05", 4, script.Args(keep_mlp_layers=2), remat_policy="attention_saveable")
  assert plain.model.blocks().delta_kernel and plain.model.blocks().dk_ds_head_splits != 2
  fields = script._config("base_pi05", 4,
                          script.Args(blocks="delta_kernel=False, dk_ds_head_splits=2"))
  assert fields.model.blocks() == dataclasses.replace(plain.model.blocks(), delta_kernel=False,
                                                      dk_ds_head_splits=2)
  with pytest.raises(SystemExit, match="--blocks: BlockSizes.parse: unknown field 'delta'"):
    script._config("base_pi05", 4, script.Args(blocks="delta=True"))
  assert plain.optim.mu_dtype == "bfloat16"
  mu = script._config("base_pi05", 4, script.Args(mu_dtype="float32", keep_mlp_layers=6))
  assert mu.optim.mu_dtype == "float32" and mu.optim.replace(mu_dtype="bfloat16") == plain.optim
  assert script._label("base_pi05", mu) == (
      "base_pi05 (ViT attention cudnn, explicit layer loop, 6 layers keep gate/up)")
  with pytest.raises(SystemExit, match="--mu-dtype: OptimConfig.mu_dtype='fp16'; valid"):
    script._config("base_pi05", 4, script.Args(mu_dtype="fp16"))


def test_train_throughput_blocks_from_a_tuner_json(tmp_path):
  from reflective_jax.kernels import block_sparse  # pylint: disable=import-outside-toplevel
  script = _load_script("train_throughput")
  chosen = block_sparse.BlockSizes(block_q_dkv=16, block_k_dkv=64, dkv_key_major=True,
                                   num_warps_dkv=4)
  path = tmp_path / "mask.json"
  path.write_text(json.dumps({"blocks": {"256": repr(chosen), "128": "None"}}))
  assert script.tuned_blocks(str(path)) == {256: chosen}
  args = script.Args(experiments=("base_pi05",), batch_sizes=(4,), blocks_from=str(path))
  assert script._config("base_pi05", 4, args).model.blocks() == chosen   # head dim 256
  small = script._config("reflective_k8", 32, args).model
  assert small.attention_blocks == "" and small.blocks() == block_sparse.BlockSizes.for_head_dim(
      small.head_dim) != chosen
  with pytest.raises(SystemExit, match="no such file"):
    script.tuned_blocks(str(tmp_path / "missing.json"))
  path.write_text(json.dumps({"blocks": {"128": "None"}}))
  with pytest.raises(SystemExit, match="no tuned block sizes"):
    script.tuned_blocks(str(path))
  with pytest.raises(ValueError, match="unknown field 'block_z'.*valid"):
    block_sparse.BlockSizes.parse("BlockSizes(block_z=3)")
  with pytest.raises(ValueError, match="block_q='1.5'.*not an int or True/False"):
    block_sparse.BlockSizes.parse("BlockSizes(block_q=1.5)")


@pytest.fixture
def without_persistent_cache():
  """Compiles afresh, neither reading nor writing the persistent compilation cache, and
  restores it after. On jaxlib 0.10 with 8 fake CPU devices, the sharded train step
  reloaded from that cache can deadlock in its collectives (device threads wait in an
  all-gather and an all-reduce at once) until XLA's rendezvous aborts the process; the
  same step compiled in the process runs."""
  import jax  # pylint: disable=import-outside-toplevel
  from jax.experimental.compilation_cache import compilation_cache  # pylint: disable=import-outside-toplevel
  enabled = jax.config.jax_enable_compilation_cache
  jax.config.update("jax_enable_compilation_cache", False)
  compilation_cache.reset_cache()
  yield
  jax.config.update("jax_enable_compilation_cache", enabled)
  compilation_cache.reset_cache()


@pytest.mark.slow
def test_train_throughput_smoke_row_has_every_figure(capsys, without_persistent_cache):
  """A row that ran carries its FLOP accounting, timings and memory, not a failure."""
  script = _load_script("train_throughput")
  script.main(["--smoke", "--experiments", "reflective_k8", "--batch-sizes", "8", "--steps", "1",
               "--warmup", "1", "--no-write"])
  printed = capsys.readouterr().out
  row = next(line for line in printed.splitlines() if line.startswith("| reflective_k8"))
  assert "failed" not in printed and "Error" not in printed
  cells = [c.strip() for c in row.strip("|").split("|")]
  assert len(cells) == 16 and all(cells[7:12]), row


def test_decode_kernel_write_fastest_says_why_it_wrote_nothing(tmp_path, capsys):
  script = _load_script("decode_kernel")
  path = tmp_path / "best"
  script.write_fastest("", "--best", "no row", "64 256")              # not asked for
  script.write_fastest(str(path), "--best", "no row ran at K=8", None)
  assert not path.exists()
  assert capsys.readouterr().out == f"--best: no row ran at K=8; {path} not written\n"
  script.write_fastest(str(path), "--best-pallas", "no row", "")      # the unsplit kernel won
  assert path.read_text() == "\n"


@pytest.mark.slow
def test_decode_kernel_times_each_call_and_writes_the_fastest_advance_tiles(tmp_path, capsys):
  script = _load_script("decode_kernel")
  best = tmp_path / "best"
  script.main(["--model", "tiny", "--ks", "2", "--candidates", "16,32,16,4", "32,64,32,4",
               "--pallas-blocks", "", "fwd_key_splits=2", "--iters", "1", "--reps", "2", "--best", str(best),
               "--best-pallas", str(tmp_path / "best_pallas")])
  printed = capsys.readouterr().out
  for row in ("| 2 | advance | xla |", "| 2 | advance | pallas |", "| 2 | act | xla |",
              "| 2 | advance | pallas fwd_key_splits=2 |",
              "| 2 | advance | decode 16,32,16,4 |", "| 2 | act | decode 32,64,32,4 |"):
    assert row in printed
  assert "| 2 | act | pallas |" not in printed           # act runs xla or the decode kernel
  assert "FAILED" not in printed
  bk, split, rows, warps = (int(x) for x in best.read_text().split())
  assert (bk, split, rows, warps) in ((16, 32, 16, 4), (32, 64, 32, 4))
  assert f"fastest decode tiles, K=2 advance: decode {bk},{split},{rows},{warps}" in printed
  fields = (tmp_path / "best_pallas").read_text().strip()
  assert fields in ("", "fwd_key_splits=2")
  assert f"fastest block-sparse row, K=2 advance: {('pallas ' + fields).strip()} (" in printed
  with pytest.raises(SystemExit):
    script.main(["--model", "tiny", "--candidates", "16,32,16"])
  assert "candidate '16,32,16' is not BLOCK_K,SPLIT,ROWS,WARPS" in capsys.readouterr().err
