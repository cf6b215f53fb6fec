"""Trainer: mesh and shardings, FSDP = single device, freeze and LR schedules, checkpoint
resume in a fresh process (bit-exact), metrics files, and bad-input errors.

Compiles are the cost on CPU, so the tests share one ``TrainConfig`` (``CFG``): the
FSDP step compiled in one test is the same executable (persistent compilation cache)
for the trainer run and the resumed subprocess of another.
"""

import json
import math
import os
import shutil
import struct
import subprocess
import sys

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from reflective_jax.data import store
from reflective_jax.data.episode import Episode
from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.batch import fake_batch
from reflective_jax.model.configs import get_config
from reflective_jax.train import checkpoint as ckpt_lib
from reflective_jax.train import config as config_lib
from reflective_jax.train import flops, inputs, loop, metrics, optim
from reflective_jax.train import mesh as mesh_lib
from reflective_jax.train import step as step_lib
from reflective_jax.train.config import TrainConfig

MODEL = get_config("tiny", image_size=32, patch_size=16, context_frames=2, max_lang_tokens=6)
# Adam's eps is 1e-4 (not the 1e-8 default) so that the FSDP test's parameter tolerance
# follows from the arithmetic; see ``test_fsdp_step_equals_single_device_freeze_and_lr``.
ADAM_EPS = 1e-4
CFG = TrainConfig(
    name="test", model=MODEL, data=DataConfig(path="", batch_size=16, max_gap=2),
    optim=optim.OptimConfig(lr=1e-3, freeze_vlm_steps=1, warmup_steps=2, eps=ADAM_EPS),
    steps=4, mesh=(2, 4), fsdp_min_bytes=0, grad_accum=2, ema_decay=0.9,
    log_every=1, ckpt_every=2, keep=5, progress=False)


def _leaves_with_paths(tree):
  return {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _host(tree):
  return jax.tree.map(np.asarray, jax.device_get(tree))


@pytest.fixture(scope="module")
def fsdp():
  mesh = mesh_lib.make_mesh(CFG.mesh)
  tx = step_lib.make_optimizer(CFG)
  return mesh, tx, step_lib.init_state(CFG, mesh, tx)


# ---------------------------------------------------------------------------- shardings
def test_born_sharded_and_optimizer_state_like_params(fsdp):
  mesh, tx, state = fsdp
  assert dict(mesh.shape) == {"data": 2, "fsdp": 4}
  params = _leaves_with_paths(state.params)
  big = params["['decoder']['layers']['vlm']['gate_up']"]          # [X, 2, D, M]
  assert big.sharding.spec == jax.sharding.PartitionSpec(None, None, None, "fsdp")
  assert big.addressable_shards[0].data.shape == (2, 2, 64, 32)    # born split: M / 4
  shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state.params)
  mesh_lib.assert_params_sufficiently_sharded(shapes, jax.tree.map(lambda x: x.sharding, state.params),
                                              mesh)
  # Adam's mu and nu (both groups) and the EMA are split exactly like their parameters.
  adam = [s for s in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(
      x, optax.ScaleByAdamState)) if isinstance(s, optax.ScaleByAdamState)]
  assert len(adam) == 2
  seen = 0
  for s in adam:
    for moments in (s.mu, s.nu):
      for path, x in _leaves_with_paths(moments).items():
        assert x.sharding == params[path].sharding, path
        seen += 1
  assert seen == 2 * len(params)
  for path, x in _leaves_with_paths(state.ema_params).items():
    assert x.sharding == params[path].sharding, path
  # With big_vision's 4 MiB threshold the tiny model stays replicated, and the check says so.
  repl = mesh_lib.param_shardings(step_lib.policy.policy_spec(MODEL), mesh)
  with pytest.raises(ValueError, match="replicated.*fsdp_min_bytes"):
    mesh_lib.assert_params_sufficiently_sharded(shapes, repl, mesh)


# ---------------------------------------------------------------------------- step
@pytest.mark.slow
def test_fsdp_step_equals_single_device_freeze_and_lr(fsdp):
  mesh8, tx, state8 = fsdp
  p0 = _host(state8.params)
  mesh1 = mesh_lib.make_mesh((1, 1))
  state1 = step_lib.state_from_params(CFG, mesh1, tx, p0)
  step8 = step_lib.make_train_step(CFG, mesh8, tx)
  step1 = step_lib.make_train_step(CFG, mesh1, tx)
  labels = _leaves_with_paths(optim.param_labels(p0))
  history = []
  for s in range(3):
    local = fake_batch(MODEL, CFG.data.batch_size, seed=s)
    state8, m8 = step8(state8, inputs.to_device(local, mesh8))
    state1, m1 = step1(state1, inputs.to_device(local, mesh1))
    m8, m1 = _host(m8), _host(m1)
    for k in ("loss", "loss_k0", "loss_k1", "grad_norm", "update_norm"):
      np.testing.assert_allclose(m8[k], m1[k], rtol=2e-5, err_msg=k)
    history.append((m8, _host(state8.params)))
  # The parameter tolerance, from the arithmetic. The two runs differ only in the order of
  # float32 reductions, so their clipped gradients agree to a few ulps of the largest
  # partial sum: |dg| <= RHO * clip_norm with RHO = 8 * 2^-23 (~1e-6; every element of a
  # clipped gradient is below clip_norm; measured on one CPU: 1.6e-8). AdamW's step
  # lr * m/(sqrt(v) + eps) moves by at most (1 + B) |dg| / eps for such a change (m and
  # sqrt(v) are weighted means of the gradients with weights summing to 1, and
  # |m| / sqrt(v) <= B = 1.01 for b1 = 0.9, b2 = 0.95 over 3 steps), so after the steps s:
  # |dp| <= sum_s lr_s * (1 + B) RHO clip / eps, i.e. 2% of the summed learning rates at
  # eps = 1e-4 (measured: 1.2e-7), plus the rounding of p itself.
  # With the default eps = 1e-8 no bound below 2 lr per step holds: an element whose
  # gradient is within rounding of zero may step +lr in one run and -lr in the other
  # (measured: one element of 286,752 off by 2.7% of lr after one step).
  rho, adam_ratio = 8 * 2.0 ** -23, 1.01
  lr_sum = sum(float(m["lr/expert"]) for m, _ in history)        # the larger group's LR
  atol = lr_sum * (1 + adam_ratio) * rho * CFG.optim.clip_norm / CFG.optim.eps
  p1 = _leaves_with_paths(state1.params)
  for path, x in _leaves_with_paths(_host(state8.params)).items():
    np.testing.assert_allclose(x, np.asarray(p1[path]), atol=atol, rtol=4 * 2.0 ** -23,
                               err_msg=path)

  # Freeze: after step 1 the VLM is bit-identical and the rest moved; after step 2 both moved.
  init = _leaves_with_paths(p0)
  after1, after2 = _leaves_with_paths(history[0][1]), _leaves_with_paths(history[1][1])
  vlm = [p for p, g in labels.items() if g == "vlm"]
  assert len(vlm) > 10 and any("['vit']" in p for p in vlm) and any("lang_embed" in p for p in vlm)
  for p in vlm:
    np.testing.assert_array_equal(after1[p], init[p], err_msg=p)
  moved = lambda a, b: {p for p in labels if not np.array_equal(a[p], b[p])}
  expert = {p for p, g in labels.items() if g == "expert"}
  # (Not all: zero-initialised adaRMSNorm makes the time MLP's biases see no gradient at
  # step 1.)
  assert moved(after1, init) <= expert and len(moved(after1, init)) >= 0.8 * len(expert)
  assert set(vlm) & set(moved(after2, after1))

  # Per-group LR metrics follow the schedule: expert warm-up over 2 steps then cosine to 4;
  # the VLM is 0 during the 1-step freeze, then warms up from the end of the freeze.
  def expected(s, peak, start, total):
    s -= start
    if s < 0:
      return 0.0
    if s < 2:
      return peak * (s + 1) / 2
    return peak * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - 2) / max(total - start - 2, 1))))
  for s, (m, _) in enumerate(history):
    np.testing.assert_allclose(m["lr/expert"], expected(s, 1e-3, 0, 4), rtol=1e-6)
    np.testing.assert_allclose(m["lr/vlm"], expected(s, 1e-4, 1, 4), rtol=1e-6, atol=1e-12)
  sched = optim.schedules(CFG.optim, 10)
  assert float(sched["vlm"](0)) == 0.0 and float(sched["expert"](0)) == pytest.approx(5e-4)


@pytest.mark.slow
def test_explicit_layer_loop_step_under_fsdp_equals_single_device_and_the_scan():
  """base_pi05's training layers (``layer_loop='explicit'``, a layer keeping its gate and
  up) sharded over a (data 2, fsdp 4) mesh: the step's loss and gradient norm are the
  single device's and the layer scan's, and the updated parameters match."""
  base = MODEL.replace(remat=True, attention="pallas", remat_policy="attention_q_saveable")
  batch = fake_batch(MODEL, 8, seed=0)
  out = {}
  for loop_name, over in [("scan", {}), ("explicit", dict(layer_loop="explicit", keep_mlp_layers=1))]:
    cfg = CFG.replace(model=base.replace(**over), data=CFG.data.replace(batch_size=8), grad_accum=1,
                      ema_decay=0.0)
    for shape in ((2, 4), (1, 1)):
      mesh = mesh_lib.make_mesh(shape)
      tx = step_lib.make_optimizer(cfg)
      state, m = step_lib.make_train_step(cfg, mesh, tx)(
          step_lib.init_state(cfg, mesh, tx), inputs.to_device(batch, mesh))
      out[loop_name, shape] = _host(m), _leaves_with_paths(_host(state.params))
  ref_m, ref_p = out["scan", (1, 1)]
  for key, (m, params) in out.items():
    for k in ("loss", "grad_norm"):
      np.testing.assert_allclose(m[k], ref_m[k], rtol=2e-5, err_msg=f"{key} {k}")
    for path, x in params.items():
      np.testing.assert_allclose(x, ref_p[path], atol=2e-6, rtol=1e-5, err_msg=f"{key} {path}")


# ---------------------------------------------------------------------------- resume
def _write_dataset(root):
  rng = np.random.default_rng(0)
  eps = []
  for e, t in enumerate((40, 35, 30)):
    eps.append(Episode(
        images={c: rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8) for c in MODEL.cameras},
        proprio=rng.normal(size=(t, 7)).astype(np.float32),
        actions=rng.normal(size=(t, 7)).astype(np.float32),
        instruction=f"pick the cube {e}", task_id=e, task_name=f"t{e}", perturbation={}))
  w = store.DatasetWriter(root)
  w.write_shard(0, eps)
  w.finalize({})


def _read_scalars(path):
  """[(step, {tag: value})] of the scalar events of a TensorBoard file (TFRecord framing:
  length u64, its crc u32, payload, payload crc u32)."""
  from tensorboardX.proto import event_pb2  # pylint: disable=import-outside-toplevel
  out, data, pos = {}, open(path, "rb").read(), 0
  while pos < len(data):
    (n,) = struct.unpack("<Q", data[pos:pos + 8])
    event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
    pos += 12 + n + 4
    for v in event.summary.value:
      out.setdefault(event.step, {})[v.tag] = v.simple_value
  return sorted(out.items())


def _jsonl(path):
  with open(path) as f:
    return {r["step"]: r for r in map(json.loads, f)}


_RESUME = """
import sys, json, jax
jax.config.update("jax_compilation_cache_dir", sys.argv[2])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from reflective_jax.train import config, loop
cfg = config.from_dict(config.TrainConfig, json.load(open(sys.argv[1] + "/config.json")))
loop.train(cfg.replace(resume=True, run_dir=sys.argv[1]))
"""


def test_adam_first_moment_dtype():
  """``OptimConfig.mu_dtype``: "bfloat16" stores only Adam's first moment in bfloat16 (the
  second moment stays float32) and moves the parameters as float32's moment does to
  bfloat16 rounding; "float32" is the optimizer as before, bit for bit; other names fail."""
  rng = np.random.default_rng(0)
  params = {"vit": {"w": jnp.asarray(rng.normal(size=(8, 4)), jnp.float32)},
            "expert": {"w": jnp.asarray(rng.normal(size=(4, 4)), jnp.float32),
                       "b": jnp.asarray(rng.normal(size=(4,)), jnp.float32)}}
  cfg = optim.OptimConfig(lr=1e-2, warmup_steps=1, clip_norm=0.0)
  labels = optim.param_labels(params)
  sched = optim.schedules(cfg, 3)
  plain = optax.multi_transform({g: optax.adamw(sched[g], b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                                                weight_decay=cfg.weight_decay, mask=optim._decay_mask)
                                 for g in optim.GROUPS}, labels)
  runs = {}
  for name, tx in (("float32", optim.make_optimizer(cfg, 3, params)),
                   ("bfloat16", optim.make_optimizer(cfg.replace(mu_dtype="bfloat16"), 3, params)),
                   ("optax", plain)):
    p, state = params, tx.init(params)
    for step in range(3):
      grads = jax.tree.map(lambda x, s=step: jnp.sin(x * (s + 1.0)), p)
      updates, state = tx.update(grads, state, p)
      p = optax.apply_updates(p, updates)
    runs[name] = (p, state)

  def dtypes(name, moment):
    found = optax.tree_utils.tree_get_all_with_path(runs[name][1], moment)
    return {x.dtype for _, tree in found for x in jax.tree.leaves(tree)}

  assert dtypes("bfloat16", "mu") == {jnp.dtype(jnp.bfloat16)}
  assert dtypes("bfloat16", "nu") == dtypes("float32", "mu") == {jnp.dtype(jnp.float32)}
  for a, b, c in zip(*(jax.tree.leaves(runs[n][0]) for n in ("float32", "bfloat16", "optax"))):
    np.testing.assert_array_equal(a, c)
    assert not np.array_equal(a, b)
    np.testing.assert_allclose(b, a, rtol=0, atol=3 * 1e-2 * 2 ** -8)
  with pytest.raises(ValueError, match="OptimConfig.mu_dtype='float16'; valid: "):
    optim.OptimConfig(mu_dtype="float16")


@pytest.mark.slow
def test_freeze_with_clip_equals_freeze_then_optax_clip():
  """``freeze_groups(..., clip_norm=)`` against the chain it replaces, freeze then
  ``optax.clip_by_global_norm``: the same updates while frozen (a NaN in a frozen gradient
  stays out of the norm) and after, clipping or not, and the same state tree as the
  optimizer with the clip as its own stage."""
  rng = np.random.default_rng(0)
  labels = {"a": "vlm", "b": "expert", "c": {"d": "vlm", "e": "expert"}}
  grads = {"a": rng.normal(size=(5, 7)), "b": rng.normal(size=(3,)),
           "c": {"d": rng.normal(size=(4, 2)), "e": rng.normal(size=(6,))}}
  grads = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), grads)
  nan_in_vlm = dict(grads, a=grads["a"].at[0, 0].set(jnp.nan))
  for clip in (0.5, 100.0):                        # clipping, and a norm below the limit
    fused = optim.freeze_groups(labels, ("vlm",), 2, clip_norm=clip)
    chain = optax.chain(optim.freeze_groups(labels, ("vlm",), 2), optax.clip_by_global_norm(clip))
    s_fused, s_chain = fused.init(grads), chain.init(grads)
    for step, g in enumerate((nan_in_vlm, grads, grads)):   # frozen, frozen, then not
      (u1, s_fused), (u2, s_chain) = fused.update(g, s_fused), chain.update(g, s_chain)
      for x, y in zip(jax.tree.leaves(u1), jax.tree.leaves(u2)):
        assert bool(jnp.all(jnp.isfinite(x))), (clip, step)
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=0, err_msg=f"clip {clip}, step {step}")
      frozen_out = [u1["a"], u1["c"]["d"]]
      assert all(bool(jnp.all(x == 0)) for x in frozen_out) == (step < 2)
  shapes = step_lib.policy_shapes(CFG)
  with_freeze = jax.eval_shape(step_lib.make_optimizer(CFG).init, shapes)
  no_freeze = jax.eval_shape(step_lib.make_optimizer(
      CFG.replace(optim=CFG.optim.replace(freeze_vlm_steps=0))).init, shapes)
  assert CFG.optim.freeze_vlm_steps > 0 and CFG.optim.clip_norm > 0
  assert jax.tree.structure(with_freeze[1:]) == jax.tree.structure(no_freeze)


@pytest.mark.slow
def test_norms_program_equals_the_other_and_runs_on_logged_steps(tmp_path):
  """``make_train_step(norms=False)`` updates the state as the program with the norms
  (to float32 rounding: XLA may fuse the update differently) and reports the same
  metrics less ``param_norm`` and ``update_norm``; ``loop.train`` runs it between logged
  steps, so every logged step (each ``log_every``-th and the last) carries both norms."""
  mesh = mesh_lib.make_mesh(CFG.mesh)
  tx = step_lib.make_optimizer(CFG)
  batch = inputs.to_device(fake_batch(MODEL, CFG.data.batch_size, seed=0), mesh)
  out = {}
  for norms in (True, False):
    state = step_lib.init_state(CFG, mesh, tx)
    out[norms] = _host(step_lib.make_train_step(CFG, mesh, tx, norms=norms)(state, batch))
  (s_norms, m_norms), (s_plain, m_plain) = out[True], out[False]
  assert set(m_norms) - set(m_plain) == {"param_norm", "update_norm"} and set(m_plain) <= set(m_norms)
  for k in m_plain:
    np.testing.assert_allclose(m_plain[k], m_norms[k], rtol=1e-6, err_msg=k)
  for a, b in zip(jax.tree.leaves(s_plain.params), jax.tree.leaves(s_norms.params)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

  data = str(tmp_path / "data")
  _write_dataset(data)
  cfg = CFG.replace(data=CFG.data.replace(path=data), run_dir=str(tmp_path / "run"),
                    steps=5, log_every=2, ckpt_every=5)
  loop.train(cfg)
  logged = _jsonl(os.path.join(cfg.run_dir, "metrics.jsonl"))
  assert sorted(logged) == [2, 4, 5]
  assert all(np.isfinite(logged[s][k]) for s in logged for k in ("param_norm", "update_norm"))


def _train_step_temp_bytes(cfg: TrainConfig) -> int:
  """Device temp memory of ``cfg``'s compiled train step (XLA's buffer assignment)."""
  mesh = mesh_lib.make_mesh(cfg.mesh)
  tx = step_lib.make_optimizer(cfg)
  state = jax.eval_shape(lambda: step_lib.init_state(cfg, mesh, tx))
  step = step_lib.make_train_step(cfg, mesh, tx)
  compiled = step.lower(state, fake_batch(cfg.model, cfg.data.batch_size, seed=0)).compile()
  return compiled.memory_analysis().temp_size_in_bytes


@pytest.mark.gpu
def test_gpu_freeze_keeps_no_zero_copy_of_the_frozen_layers():
  """With the VLM frozen, the train step needs about the temp memory it needs without a
  freeze: the zeros the freeze selects are not one value with the zero buffers the layer
  scan's stacked gradients start from, which XLA on a GPU then kept as a second,
  untouched copy through the backward (on an H100, 2026-12-25: 51.8 MB more than without
  a freeze at this shape, whose VLM layers hold 102 MB; with the opaque zeros 33.6 MB
  less)."""
  model = get_config("tiny", width=512, mlp_dim=4096, depth=4, remat=True, image_size=32,
                     patch_size=16, context_frames=2, max_lang_tokens=6)
  cfg = TrainConfig(name="freeze_memory", model=model, data=DataConfig(path="", batch_size=2),
                    optim=optim.OptimConfig(freeze_vlm_steps=10), steps=10, mesh=(1, 1),
                    grad_accum=1, ema_decay=0.0, progress=False)
  frozen = _train_step_temp_bytes(cfg)
  free = _train_step_temp_bytes(cfg.replace(optim=cfg.optim.replace(freeze_vlm_steps=0)))
  layers = step_lib.policy_shapes(cfg)["decoder"]["layers"]["vlm"]
  layer_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(layers))
  assert frozen - free < layer_bytes / 4, (frozen, free, layer_bytes)


def test_resume_in_fresh_process_is_bit_exact(tmp_path):
  data = str(tmp_path / "data")
  _write_dataset(data)
  run_a, run_b = str(tmp_path / "a"), str(tmp_path / "b")
  cfg = CFG.replace(data=CFG.data.replace(path=data), run_dir=run_a)
  last = loop.train(cfg)
  a = _jsonl(os.path.join(run_a, "metrics.jsonl"))
  assert sorted(a) == [1, 2, 3, 4] and last["loss"] == a[4]["loss"]
  assert ckpt_lib.existing_steps(run_a) == [2, 4]
  assert all(np.isfinite(a[s]["loss"]) for s in a) and a[2]["mfu"] is None and "mfu" not in a[1]  # step 1 compiles

  # An interrupted copy: only the step-2 checkpoint; resumed in a fresh process.
  shutil.copytree(run_a, run_b)
  shutil.rmtree(os.path.join(run_b, "checkpoints", "4"))
  os.remove(os.path.join(run_b, "metrics.jsonl"))
  cache = jax.config.jax_compilation_cache_dir
  proc = subprocess.run([sys.executable, "-c", _RESUME, run_b, cache], capture_output=True,
                        text=True, env=os.environ.copy(), timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  b = _jsonl(os.path.join(run_b, "metrics.jsonl"))
  assert sorted(b) == [3, 4]
  for s in (3, 4):
    for k in ("loss", "loss_k0", "loss_k1", "grad_norm", "param_norm", "update_norm"):
      assert a[s][k] == b[s][k], (s, k)                           # bit-exact
  cfg_a, params_a, stats_a = ckpt_lib.load_for_inference(run_a)
  cfg_b, params_b, _ = ckpt_lib.load_for_inference(run_b, step=4)
  assert cfg_a.model == MODEL and cfg_b.data.path == data
  jax.tree.map(np.testing.assert_array_equal, _host(params_a), _host(params_b))
  # CFG keeps an EMA: inference loads it by default; ema=False gives the raw parameters.
  _, raw_a, _ = ckpt_lib.load_for_inference(run_a, ema=False)
  assert any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(_host(raw_a)),
                                                       jax.tree.leaves(_host(params_a))))
  np.testing.assert_array_equal(stats_a.actions.q99, store.Dataset(data).stats.actions.q99)

  # TensorBoard events carry the same scalars.
  tb = os.path.join(run_a, "tb")
  events = _read_scalars(os.path.join(tb, os.listdir(tb)[0]))
  assert [s for s, _ in events] == [1, 2, 3, 4]
  assert events[-1][1]["loss"] == pytest.approx(a[4]["loss"], rel=1e-6)

  # A run dir holding a run is not reused by accident; a different config is refused.
  with pytest.raises(FileExistsError, match="--resume.*--overwrite"):
    loop.train(cfg)
  with pytest.raises(ValueError, match=r"optim\.lr: 0\.001 -> 0\.002"):
    loop.train(cfg.replace(resume=True, optim=cfg.optim.replace(lr=2e-3)))

  # A time limit stops at the step reached with a checkpoint there (its clock starts after
  # the compiling first step, so the run stops at step 2); resuming (the limit is a launch
  # knob, not part of the computation) lands on the uninterrupted losses.
  run_c = str(tmp_path / "c")
  loop.train(cfg.replace(run_dir=run_c, time_limit_s=1e-9))
  assert ckpt_lib.existing_steps(run_c) == [2]
  loop.train(cfg.replace(run_dir=run_c, resume=True))
  c = _jsonl(os.path.join(run_c, "metrics.jsonl"))
  assert sorted(c) == [1, 2, 3, 4] and c[4]["loss"] == a[4]["loss"]


# ---------------------------------------------------------------------------- multi-host
_PROCESS = r"""
import os, re, sys, json
os.environ["XLA_FLAGS"] = re.sub(r"--xla_force_host_platform_device_count=\d+",
                                 "--xla_force_host_platform_device_count=1", os.environ["XLA_FLAGS"])
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[3])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from reflective_jax.train import config, loop
cfg = config.from_dict(config.TrainConfig, json.loads(sys.argv[1]))
loop.train(cfg.replace(process_id=int(sys.argv[2])))
"""


@pytest.mark.slow
def test_two_processes_train_like_one_process(tmp_path):
  """jax.distributed over two local CPU processes of one device each (data axis across
  processes, each feeding its half of the batch) gives the losses of one process that
  feeds the same global batch to two devices."""
  import socket
  with socket.socket() as sock:
    sock.bind(("localhost", 0))
    port = sock.getsockname()[1]
  run = str(tmp_path / "run")
  cfg = CFG.replace(mesh=(2, 1), grad_accum=1, ema_decay=0.0, steps=2, ckpt_every=2,
                    data=CFG.data.replace(path="", batch_size=4), run_dir=run, distributed=True,
                    coordinator_address=f"localhost:{port}", num_processes=2)
  spec = json.dumps(config_lib.to_dict(cfg))
  cache = jax.config.jax_compilation_cache_dir
  procs = [subprocess.Popen([sys.executable, "-c", _PROCESS, spec, str(i), cache],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
           for i in range(2)]
  logs = [p.communicate(timeout=600)[0] for p in procs]
  assert [p.returncode for p in procs] == [0, 0], "\n----\n".join(x[-2000:] for x in logs)
  got = _jsonl(os.path.join(run, "metrics.jsonl"))     # written by process 0 alone
  assert sorted(got) == [1, 2] and ckpt_lib.existing_steps(run) == [2]

  ref = cfg.replace(distributed=False, coordinator_address="", num_processes=None, run_dir="")
  mesh = mesh_lib.make_mesh(ref.mesh)                    # 2 of this process's 8 devices
  tx = step_lib.make_optimizer(ref)
  state = step_lib.init_state(ref, mesh, tx)
  train_step = step_lib.make_train_step(ref, mesh, tx)
  shards = [inputs.SyntheticIterator(MODEL, 2, ref.data.seed, p) for p in range(2)]
  for s in (1, 2):
    batch = jax.tree.map(lambda *x: np.concatenate(x), *[next(it) for it in shards])
    state, m = train_step(state, inputs.to_device(batch, mesh))
    assert float(m["loss"]) == pytest.approx(got[s]["loss"], rel=1e-5), s


# ---------------------------------------------------------------------------- bad input
def test_bad_input_and_cli(capsys):
  with pytest.raises(ValueError, match="needs 16 devices but 8"):
    mesh_lib.make_mesh((4, 4))
  with pytest.raises(ValueError, match="not divisible"):
    mesh_lib.make_mesh((3, -1))
  with pytest.raises(ValueError, match="--data.batch-size 16"):
    inputs.check_batch_size(10, mesh_lib.make_mesh((-1, 1)))
  with pytest.raises(ValueError, match="grad_accum=2"):
    inputs.check_batch_size(8, mesh_lib.make_mesh((-1, 1)), grad_accum=2)
  with pytest.raises(FloatingPointError, match="at step 7.*step 5"):
    metrics.check_finite(7, {"loss": float("nan"), "grad_norm": 1.0}, 5, "runs/x")
  # Experiments are tyro subcommands: tyro names an unknown one or an unknown flag.
  with pytest.raises(SystemExit) as exit_info:
    loop.main(["nope"])
  err = capsys.readouterr().err
  assert exit_info.value.code == 2 and "nope" in err and "tiny_demo" in err and "base_pi05" in err
  with pytest.raises(SystemExit) as exit_info:
    loop.parse(["tiny_demo", "--stepz", "3"])
  err = capsys.readouterr().err
  assert exit_info.value.code == 2 and "--stepz" in err and "--steps" in err
  cfg = loop.parse(["reflective_k8", "--steps", "7", "--model.context-frames", "4",
                    "--mesh", "2", "4", "--optim.lr", "3e-4", "--data.path", "/d"])
  assert (cfg.steps, cfg.model.context_frames, cfg.mesh, cfg.optim.lr, cfg.data.path) == (
      7, 4, (2, 4), 3e-4, "/d")
  assert cfg.model.name == "small" and cfg.data.batch_size == 32
  # Negated booleans of nested fields (tyro spells them --model.no-remat).
  cfg = loop.parse(["tiny_demo", "--model.no-use-proprio", "--model.no-remat"])
  assert (cfg.model.use_proprio, cfg.model.remat) == (False, False)
  # The K family: same model, data and steps; batch x K constant.
  from experiments import get_experiment
  fam = {n: get_experiment(n)() for n in ("reactive_k1", "k2", "k4", "reflective_k8",
                                           "ablation_O", "ablation_OA")}
  assert {c.data.batch_size * c.model.context_frames for c in fam.values()} == {256}
  assert len({(c.steps, c.data.path, c.model.replace(context="OAO'", context_frames=8))
              for c in fam.values()}) == 1
  assert fam["ablation_OA"].model.context == "OA" and fam["reactive_k1"].model.context == "none"
  # Config round trip and diff.
  d = config_lib.to_dict(cfg)
  assert config_lib.from_dict(TrainConfig, json.loads(json.dumps(d))) == cfg
  assert config_lib.diff(d, config_lib.to_dict(cfg.replace(log_every=3))) == []
  assert config_lib.diff(d, config_lib.to_dict(cfg.replace(seed=3))) == ["seed: 0 -> 3"]
  # FLOP accounting: attention counts only allowed pairs (< the dense L^2).
  lengths = flops.sequence_lengths(MODEL)
  assert 0 < flops.allowed_pairs(MODEL) < (lengths["prefix"] + lengths["query"]) ** 2
  padded = MODEL.replace(pad_prefix_to=64)       # PAD tokens are not credited
  assert flops.train_flops_per_example(padded) == flops.train_flops_per_example(MODEL)
  assert flops.tokens_per_example(padded) == flops.tokens_per_example(MODEL)
  assert flops.throughput(MODEL, 8, 1.0, jax.devices())["mfu"] is None
  # The last layer's prefix outputs, which no loss reads: part of one decoder layer's count.
  unread, total = flops.unread_flops_per_example(MODEL), flops.train_flops_per_example(MODEL)
  vit = 6.0 * flops._matmul_params(flops.policy.policy_spec(MODEL)["vit"]) * lengths["image_tokens"]
  assert 0 < unread < (total["total"] - vit) / MODEL.depth
  assert flops.unread_flops_per_example(padded) == unread


def test_loaded_step_is_the_asked_or_the_latest_checkpoint(tmp_path):
  for step in (100, 300, 20):
    (tmp_path / ckpt_lib.CKPT_DIR / str(step)).mkdir(parents=True)
  (tmp_path / ckpt_lib.CKPT_DIR / "300.orbax-checkpoint-tmp").mkdir()   # not a finished step
  assert ckpt_lib.loaded_step(str(tmp_path)) == 300
  assert ckpt_lib.loaded_step(str(tmp_path), 20) == 20
  assert ckpt_lib.loaded_step(str(tmp_path / "elsewhere")) is None
