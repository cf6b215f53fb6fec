"""Training throughput: step time, examples/s, tokens/s and MFU of the real train step.

For each experiment (default ``reflective_k8`` = the ``small`` model at K=8, and
``base_pi05``), with remat on, synthetic ``fake_batch`` batches, and FSDP over all
devices when there are several (``--mesh``). FLOPs and MFU as ``train.flops`` counts
them (MaxText's convention; attention counts only the mask's allowed pairs). Prints a
table and replaces the "Training throughput" section of benchmarks/RESULTS.md
(``--no-write`` to skip).

  python benchmarks/train_throughput.py                        # on the GPU machine
  python benchmarks/train_throughput.py --smoke --no-write     # CPU check, tiny shapes
  python benchmarks/train_throughput.py --profile-dir /tmp/prof # + where each row's step time goes

With ``--profile-dir``, each row also traces ``--profile-steps`` steps after the timed ones
(``jax.profiler``, into PROFILE_DIR/<experiment>-b<batch>-<remat>) and prints device time
per kind of op and the top ops (``profile_summary.py``); the tables go to
PROFILE_DIR/summary.md and, with the results, to benchmarks/RESULTS.md. With
``--hlo-dir DIR`` as well, XLA dumps each row's optimized train step under DIR and the
summary lists the top ops' HLO instructions (shapes, JAX op, source line).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import sys
import time
import traceback

import reflective_jax  # noqa: F401  (XLA flags before jax)
import flax
import jax
import numpy as np
import optax
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
import profile_summary  # noqa: E402  (benchmarks/profile_summary.py)
from experiments import get_experiment  # noqa: E402
from reflective_jax.kernels import block_sizes, block_sparse  # noqa: E402
from reflective_jax.model import configs, policy  # noqa: E402
from reflective_jax.model.batch import fake_batch  # noqa: E402
from reflective_jax.model.configs import get_config  # noqa: E402
from reflective_jax.train import flops, inputs  # noqa: E402
from reflective_jax.train import mesh as mesh_lib  # noqa: E402
from reflective_jax.train import step as step_lib  # noqa: E402



@dataclasses.dataclass(frozen=True)
class Args:
  experiments: tuple[str, ...] = ("reflective_k8", "base_pi05")
  batch_sizes: tuple[int, ...] = (32, 4)  # global, one per experiment (paper: 4/GPU at K=8)
  mesh: tuple[int, int] = (1, -1)         # (data, fsdp): FSDP over every device
  steps: int = 10                         # timed steps after `warmup`
  warmup: int = 2
  remat: bool = True
  remat_policies: tuple[str, ...] = ()    # one per experiment (model.configs.REMAT_POLICIES); () = config's
  attention: str = ""                     # "" = the experiment's ModelConfig.attention
  vit_attention: str = ""                 # "" = the experiment's ModelConfig.vit_attention
  pad_prefix_to: int = 0                  # ModelConfig.pad_prefix_to (0 = the experiment's)
  unroll_layers: bool = False             # decoder layers unrolled (ModelConfig.scan_layers=False)
  layer_loop: str = ""                    # ModelConfig.layer_loop ("" = the experiment's; "scan" where other flags rule it out)
  keep_mlp_layers: int = -1               # ModelConfig.keep_mlp_layers (-1 = the experiment's)
  mu_dtype: str = ""                      # OptimConfig.mu_dtype ("" = the experiment's)
  smoke: bool = False                     # tiny shapes (CPU check of this script)
  profile_dir: str = ""                   # trace each row's step here and summarise it ("" = no)
  profile_steps: int = 3
  profile_top: int = 20                   # ops listed in each profile summary
  hlo_dir: str = ""                       # with profile_dir: dump the optimized HLO here ("" = no)
  blocks_from: str = ""                   # a mask_kernels.py --json file: its tuned blocks for pallas
  blocks: str = ""                        # BlockSizes fields over the row's (e.g. "delta_kernel=True")
  write: bool = True


def _config(name: str, batch: int, args: Args, remat_policy: str = ""):
  cfg = get_experiment(name)()
  overrides = {"attention": args.attention} if args.attention else {}  # with the policy: it may need it
  if args.vit_attention:
    overrides["vit_attention"] = args.vit_attention
  if args.unroll_layers:
    overrides["scan_layers"] = False
  if args.pad_prefix_to:
    overrides["pad_prefix_to"] = args.pad_prefix_to
  if args.layer_loop:
    overrides["layer_loop"] = args.layer_loop
  if args.keep_mlp_layers >= 0:
    overrides["keep_mlp_layers"] = args.keep_mlp_layers
  remat_policy = remat_policy or cfg.model.remat_policy
  if not args.layer_loop and args.keep_mlp_layers <= 0 and not configs.explicit_layer_loop_runs(
      remat=args.remat, remat_policy=remat_policy, attention=overrides.get("attention", cfg.model.attention),
      scan_layers=overrides.get("scan_layers", cfg.model.scan_layers)):
    overrides.update(layer_loop="scan", keep_mlp_layers=0)   # the experiment's explicit loop cannot run
  model = cfg.model.replace(remat=args.remat, remat_policy=remat_policy, **overrides)
  if args.smoke:
    model = get_config("tiny", image_size=32, patch_size=16, context_frames=2, max_lang_tokens=6,
                       remat=args.remat, remat_policy=model.remat_policy, **overrides)
  if args.blocks_from:
    tuned = tuned_blocks(args.blocks_from).get(block_sizes.padded_head_dim(model.head_dim))
    if tuned is not None:
      model = model.replace(attention_blocks=repr(tuned))
  if args.blocks:
    try:
      model = model.replace(attention_blocks=repr(block_sparse.BlockSizes.parse(
          args.blocks, defaults=model.blocks())))
    except ValueError as e:
      raise SystemExit(f"--blocks: {e}") from None
  try:
    optim = cfg.optim.replace(mu_dtype=args.mu_dtype) if args.mu_dtype else cfg.optim
  except ValueError as e:
    raise SystemExit(f"--mu-dtype: {e}") from None
  return cfg.replace(model=model, optim=optim, data=cfg.data.replace(path="", batch_size=batch), mesh=args.mesh,
                     grad_accum=1, ema_decay=0.0, fsdp_min_bytes=0 if args.smoke else cfg.fsdp_min_bytes)


def tuned_blocks(path: str) -> dict[int, "block_sparse.BlockSizes"]:
  """The blocks a ``mask_kernels.py --json`` run chose (its ``"blocks"``: padded head dim
  -> ``repr(BlockSizes)``; untuned dims are skipped), for ``ModelConfig.attention_blocks``."""
  try:
    with open(path) as f:
      chosen = json.load(f).get("blocks") or {}
  except FileNotFoundError:
    raise SystemExit(f"--blocks-from {path}: no such file; pass the --json file that "
                     "benchmarks/mask_kernels.py --tune wrote") from None
  tuned = {int(e): block_sparse.BlockSizes.parse(text) for e, text in chosen.items()
           if text not in ("", "None")}
  if not tuned:
    raise SystemExit(f"--blocks-from {path}: it holds no tuned block sizes ('blocks': {chosen}); "
                     "run benchmarks/mask_kernels.py with --tune")
  return tuned


def _label(name: str, cfg) -> str:
  """The row's experiment cell: its name and what it sets apart from the plain model
  (prefix padding, the ViT's attention where it is not "xla", the layer loop, kept layers,
  Adam's first-moment dtype where it is not float32)."""
  notes = [f"prefix to x{cfg.model.pad_prefix_to}"] if cfg.model.pad_prefix_to > 1 else []
  if cfg.model.vit_attention != "xla":
    notes.append(f"ViT attention {cfg.model.vit_attention}")
  if not cfg.model.scan_layers:
    notes.append("layers unrolled")
  if cfg.model.layer_loop != "scan":
    notes.append(f"{cfg.model.layer_loop} layer loop")
  if cfg.model.keep_mlp_layers:
    notes.append(f"{cfg.model.keep_mlp_layers} layers keep gate/up")
  if cfg.optim.mu_dtype != "float32":
    notes.append(f"Adam mu {cfg.optim.mu_dtype}")
  return f"{name} ({', '.join(notes)})" if notes else name


def _remat(cfg) -> str:
  return cfg.model.remat_policy if cfg.model.remat else "off"


def run_one(name: str, batch: int, cfg, args: Args) -> dict:
  """Times experiment ``name``'s train step with ``cfg`` (``_config``) at global ``batch``."""
  mesh = mesh_lib.make_mesh(cfg.mesh)
  inputs.check_batch_size(batch, mesh)
  tx = step_lib.make_optimizer(cfg)
  dumped_before = profile_summary.hlo_dumps(args.hlo_dir)
  t = time.perf_counter()
  state = step_lib.init_state(cfg, mesh, tx)
  train_step = step_lib.make_train_step(cfg, mesh, tx, norms=False)   # as between logged steps
  local = fake_batch(cfg.model, batch // jax.process_count(), seed=0)
  device_batch = inputs.to_device(local, mesh)
  state, m = train_step(state, device_batch)
  jax.block_until_ready(m)
  compile_s = time.perf_counter() - t
  for _ in range(args.warmup - 1):
    state, m = train_step(state, device_batch)
  jax.block_until_ready(m)
  times = []
  for _ in range(args.steps):
    t = time.perf_counter()
    state, m = train_step(state, device_batch)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
  dt = float(np.median(times))
  profile = _profile(train_step, state, device_batch, args, f"{name}-b{batch}-{_remat(cfg)}",
                     profile_summary.newest_hlo_dump(args.hlo_dir, dumped_before)
                     ) if args.profile_dir else None
  rates = flops.throughput(cfg.model, batch, dt, mesh.devices.flatten().tolist())
  per_example = flops.train_flops_per_example(cfg.model)
  return {"experiment": _label(name, cfg), "model": cfg.model.name, "K": cfg.model.context_frames,
          "params_M": policy.param_count(cfg.model) / 1e6, "batch": batch,
          "mesh": f"{mesh.shape['data']}x{mesh.shape['fsdp']}", "remat": _remat(cfg),
          "tokens_per_example": flops.tokens_per_example(cfg.model),
          "gflops_per_example": per_example["total"] / 1e9,
          "attn_share": per_example["attention"] / per_example["total"],
          "step_ms": 1e3 * dt, "step_ms_min": 1e3 * min(times), "compile_s": compile_s,
          "peak_mem_gib": common.peak_memory_gib(mesh.devices.flatten().tolist()),
          "loss": float(m["loss"]), "profile": profile, **rates}


def _profile(train_step, state, device_batch, args: Args, tag: str, hlo: str | None) -> str:
  """Traces ``args.profile_steps`` steps into PROFILE_DIR/tag; returns the Markdown summary
  (with the top ops' instructions from ``hlo``, the row's optimized HLO, where given)."""
  out = os.path.join(args.profile_dir, tag)
  with jax.profiler.trace(out, create_perfetto_trace=True):
    for _ in range(args.profile_steps):
      state, m = train_step(state, device_batch)
    jax.block_until_ready(m)
  return profile_summary.summarize(out, steps=args.profile_steps, top=args.profile_top,
                                   hlo_path=hlo)


def _fmt(x, spec):
  return "n/a" if x is None else format(x, spec)


def _percent(x) -> str:
  return "n/a" if x is None else f"{100 * x:.1f}%"


def table(rows: list[dict]) -> str:
  head = ("| experiment | model | K | params (M) | batch | mesh | remat | tokens/ex | GFLOP/ex (attn %) | "
          "step (ms, median / min) | examples/s | tokens/s | TFLOP/s/dev | MFU | MFU of read work | "
          "peak mem (GiB) |")
  lines = [head, "|" + "---|" * 16]
  for r in rows:
    if "error" in r:
      lines.append(f"| {r['experiment']} | {r['model']} | {r['K']} | {r['params_M']:.1f} | {r['batch']} | "
                   f"{r['mesh']} | {r['remat']} | {r['error']} |" + " |" * 8)   # 16 columns
      continue
    lines.append(
        f"| {r['experiment']} | {r['model']} | {r['K']} | {r['params_M']:.1f} | {r['batch']} | "
        f"{r['mesh']} | {r['remat']} | {r['tokens_per_example']} | {r['gflops_per_example']:.4g} "
        f"({100 * r['attn_share']:.0f}%) | {r['step_ms']:.1f} / {r['step_ms_min']:.1f} | "
        f"{r['examples_per_s']:.1f} | {r['tokens_per_s']:.0f} | {r['tflops_per_device']:.2f} | "
        f"{_percent(r['mfu'])} | {_percent(r['mfu_read'])} | {_fmt(r['peak_mem_gib'], '.1f')} |")
  return "\n".join(lines)


def section(rows: list[dict], args: Args, argv: list[str]) -> str:
  dev = jax.devices()[0]
  versions = (f"python {platform.python_version()}, jax {jax.__version__}, flax {flax.__version__}, "
              f"optax {optax.__version__}")
  cmd = " ".join(["python benchmarks/train_throughput.py", *argv])
  note = (" **CPU smoke run with tiny shapes: checks the script, not a performance figure.**"
          if args.smoke else "")
  return "\n".join([
      "## Training throughput (`benchmarks/train_throughput.py`)", "",
      f"- date: {datetime.date.today().isoformat()}",
      f"- device: {jax.device_count()} x {dev.device_kind} ({dev.platform}), "
      f"{jax.process_count()} process(es){note}",
      f"- versions: {versions}",
      f"- command: `{cmd}`",
      f"- setup: real train step (AdamW, bf16 compute per config, f32 master weights, remat="
      f"{args.remat}, policy per row), synthetic batches, {args.steps} timed steps after {args.warmup} warm-up; "
      "MFU = MaxText-style FLOPs (6 x matmul params x tokens + attention over allowed mask pairs, "
      "no remat recompute) / (devices x dense bf16 peak: H100/H200 989 TFLOP/s); n/a on CPU; "
      "MFU of read work: the same without the last decoder layer's prefix outputs, which no "
      "loss reads (`flops.unread_flops_per_example`)",
      *([f"- pallas attention blocks (`--blocks-from`): {tuned_blocks(args.blocks_from)}"]
        if args.blocks_from else []),
      *([f"- pallas attention block fields (`--blocks`): {args.blocks}"] if args.blocks else []),
      "", table(rows)])


def main(argv: list[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else argv
  args = tyro.cli(Args, args=argv)
  if args.hlo_dir:   # before the first compile: XLA reads its flags when the backend starts
    if not args.profile_dir:
      raise SystemExit("--hlo-dir annotates the profile: pass --profile-dir as well")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " "
                               + profile_summary.hlo_dump_flags(args.hlo_dir))
  if args.blocks_from:
    print(f"pallas attention blocks from {args.blocks_from}: {tuned_blocks(args.blocks_from)}",
          flush=True)
  if len(args.batch_sizes) != len(args.experiments):
    raise SystemExit(f"--batch-sizes {args.batch_sizes} needs one entry per experiment "
                     f"{args.experiments}")
  policies = args.remat_policies or ("",) * len(args.experiments)
  if len(policies) != len(args.experiments):
    raise SystemExit(f"--remat-policies {args.remat_policies} needs one entry per experiment "
                     f"{args.experiments} (or none: each config's own)")
  jobs = list(zip(args.experiments, args.batch_sizes, policies))
  cfgs = [_config(*job[:2], args, job[2]) for job in jobs]   # bad input fails here, before any row
  for (_, batch, _), cfg in zip(jobs, cfgs):
    inputs.check_batch_size(batch, mesh_lib.make_mesh(cfg.mesh))
  rows = []
  for (name, batch, _), cfg in zip(jobs, cfgs):
    mesh = mesh_lib.make_mesh(cfg.mesh)
    try:
      r = run_one(name, batch, cfg, args)
    except Exception as e:  # pylint: disable=broad-except
      # A configuration that fails on the device (out of memory, a kernel that does not
      # lower) becomes a row and its traceback goes to the log, so a sweep such as
      # --experiments base_pi05 base_pi05 --batch-sizes 4 2 still measures the rest.
      traceback.print_exc()
      r = {"experiment": _label(name, cfg), "model": cfg.model.name, "K": cfg.model.context_frames,
           "params_M": policy.param_count(cfg.model) / 1e6, "batch": batch,
           "mesh": f"{mesh.shape['data']}x{mesh.shape['fsdp']}", "remat": _remat(cfg),
           "error": common.failure_text(e)}
    print(r, flush=True)
    rows.append(r)
  print(table(rows))
  profiles = _profiles_text(rows, args)
  if profiles:
    print(profiles)
    with open(os.path.join(args.profile_dir, "summary.md"), "w") as f:
      f.write(profiles + "\n")
  if args.write and jax.process_index() == 0:
    text = section(rows, args, argv) + ("\n\n" + profiles if profiles else "")
    common.update_results("train_throughput", text)  # re-reads the file


def _profiles_text(rows: list[dict], args: Args) -> str:
  """The profile section of every row that was traced ('' when none was)."""
  parts = [f"### Profile: {r['experiment']}, batch {r['batch']}, remat {r['remat']}\n\n{r['profile']}"
           for r in rows if r.get("profile")]
  return "\n\n".join(parts)


if __name__ == "__main__":
  main()
