"""The shipped policies load, act in the calib suite and answer the probe; the demo
refuses a missing, corrupted or mismatched checkpoint and an --out holding another demo."""

import json
import os
import shutil
from pathlib import Path

import reflective_jax  # noqa: F401
import jax
import numpy as np
import pytest

from reflective_jax import demo
from reflective_jax.eval import policies, probe, rollout, suites
from reflective_jax.train import checkpoint, package

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"


@pytest.fixture(scope="module")
def shipped_pair():
  """(role -> package path, image size) of the shipped policies, validated once."""
  return demo.check_shipped(str(CHECKPOINTS))


@pytest.fixture(scope="module")
def shipped(shipped_pair):
  return shipped_pair[0]


@pytest.fixture(scope="module")
def shipped_image_size(shipped_pair):
  return shipped_pair[1]


def test_shipped_checkpoints_have_provenance(shipped):
  for role, path in shipped.items():
    text = (Path(path) / "PROVENANCE.md").read_text()
    for needle in ("commit", "Commands", "python -m experiments.calib_tables", "Probe slopes"):
      assert needle in text, (role, needle)
    assert os.path.getsize(Path(path) / package.PARAMS_FILE) < 16 * 2 ** 20


@pytest.mark.slow
def test_shipped_policies_act_and_the_probe_runs(shipped, shipped_image_size):
  ev = suites.get_suite("calib", categories=["calib_hard"], horizon=20)
  su = suites.environment(ev, shipped_image_size)
  for role, path in shipped.items():
    tcfg, params, norm = checkpoint.load_for_inference(path)
    pol = policies.VLAPolicy.from_train_config(tcfg, params, norm, eviction="exact")
    eps = suites.make_episodes(ev, suites.instances(ev, (0, 9), 1), pol)
    res = jax.device_get(rollout.rollout(su, pol, eps, 20))
    assert np.isfinite(res.actions).all() and res.actions.shape == (2, 2, pol.chunk, 7)
    assert np.abs(res.actions[..., :3]).max() < 1.0          # metres, in the workspace
    k = tcfg.model.context_frames
    rng = np.random.default_rng(0)
    ctx = probe.Contexts(
        frames={c: jax.numpy.asarray(rng.integers(0, 255, (2, k) + (tcfg.model.image_size,) * 2 + (3,), np.uint8))
                for c in tcfg.model.cameras},
        proprio=jax.numpy.asarray(np.tile(np.array([0, 0, 0.2, 0, 0, 0, 1], np.float32), (2, k, 1))),
        steps=jax.numpy.broadcast_to(jax.numpy.arange(k) * pol.chunk, (2, k)),
        actions=jax.numpy.asarray(np.tile(np.array([0, 0, 0.2, 0, 0, 0, 1], np.float32), (2, k - 1, pol.chunk, 1))),
        bias=jax.numpy.zeros((2, 3)))
    res = probe.intervention_slopes(pol, ctx, pol.prepare(["put the red cube in the bowl"] * 2),
                                    (-10.0, 10.0), jax.random.key(0))
    assert all(np.isfinite(s["slope"]) for s in res.values())
    if k == 1:   # no context: every context shift is exactly 0 (outcome moves the current frame)
      assert all(res[kind]["slope"] == 0.0 for kind in probe.CONTEXT_KINDS)


def test_bad_checkpoints_and_out(tmp_path, shipped):
  with pytest.raises(FileNotFoundError, match="--from-scratch"):
    demo.check_shipped(str(tmp_path))
  folder = tmp_path / "ckpt"
  for name in demo.SHIPPED.values():
    shutil.copytree(CHECKPOINTS / name, folder / name)
  reflective = folder / demo.SHIPPED["reflective"]
  with open(reflective / package.PARAMS_FILE, "r+b") as f:       # corrupted
    f.truncate(1000)
  with pytest.raises(ValueError, match="not a readable .npz"):
    demo.check_shipped(str(folder))
  shutil.copy(CHECKPOINTS / demo.SHIPPED["reflective"] / package.PARAMS_FILE, reflective)
  cfg = json.loads((reflective / "config.json").read_text())     # another suite's images
  cfg["model"]["cameras"] = ["third_person", "left_wrist"]
  (reflective / "config.json").write_text(json.dumps(cfg))
  with pytest.raises(ValueError, match="left_wrist"):
    demo.check_shipped(str(folder))
  out = tmp_path / "demo"
  out.mkdir()
  (out / demo.SUMMARY).write_text("{}")
  with pytest.raises(FileExistsError, match="--overwrite"):
    demo.prepare_out(demo.DemoArgs(out=str(out), compile_cache=False))
  assert (out / demo.SUMMARY).exists()
  demo.prepare_out(demo.DemoArgs(out=str(out), overwrite=True, compile_cache=False))
  assert not (out / demo.SUMMARY).exists()


def test_table_rows():
  cat = lambda r, n: {"rate": r, "n": n, "ci95": [max(0.0, r - 0.1), min(1.0, r + 0.1)]}
  md = demo.table([("reactive", {"nominal": cat(0.9, 18), "calib_hard": cat(0.1, 18)}, None),
                   ("reflective", {"nominal": cat(0.9, 18), "calib_hard": cat(0.8, 18)},
                    {k: {"slope": v} for k, v in (("proprio", 0.9), ("actions", 1.1), ("both", 0.05))})])
  assert "| reflective | 90% [80, 100] (N=18) | 80% [70, 90] (N=18) | 0.90 / 1.10 / 0.05 |" in md
  assert "| reactive | 90% [80, 100] (N=18) | 10% [0, 20] (N=18) | – |" in md


def test_eval_and_serve_load_a_shipped_policy_like_a_run_dir(shipped):
  from reflective_jax.envs import suite as suite_lib
  from reflective_jax.eval import run as eval_run
  for path in shipped.values():
    cfg, _, _ = package.load(path)
    su = suite_lib.make(cfg.model.image_size, proprio_frame="achieved")
    pol, desc = eval_run.load_policy(eval_run.EvalArgs(run_dir=path, image_size=cfg.model.image_size), su)
    assert isinstance(pol, policies.VLAPolicy) and desc["checkpoint_step"] is None
    assert desc["context_frames"] == cfg.model.context_frames
  with pytest.raises(ValueError, match="drop --step"):
    eval_run.load_policy(eval_run.EvalArgs(run_dir=shipped["reactive"], step=3, image_size=cfg.model.image_size), su)


def test_probe_loads_a_shipped_policy_with_exact_eviction(shipped, shipped_image_size):
  pol, desc = probe.load(shipped["reflective"], None, None, shipped_image_size)
  assert pol.eviction == "exact" and desc["context"] == "OAO'" and desc["context_frames"] == 4
  assert desc["checkpoint_step"] is None             # a package has one set of weights, no steps
  with pytest.raises(ValueError, match="--run-dir is required"):
    probe.load("", None, None, 32)
