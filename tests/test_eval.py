"""Evaluation: the scanned rollout against the expert's own rollout and a Python loop,
context isolation between episodes, suites, Wilson intervals, reports, bad input."""

import json

import reflective_jax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax.data import stats as stats_lib
from reflective_jax.envs import expert, perturb, suite as suite_lib
from reflective_jax.eval import run as eval_run
from reflective_jax.eval import policies, report, rollout, suites
from reflective_jax.model import configs, policy as policy_lib

CFG = configs.get_config("tiny", context_frames=3, num_denoise_steps=2)
VLA_HORIZON = 40           # 4 chunks: the K=3 window fills and evicts once
EXPERT_HORIZON = 80        # the expert succeeds within ~60 steps on these tasks
VLA_TASKS, EXPERT_TASKS = (0, 6), (0, 6, 9)   # pick-place, push, stack


@pytest.fixture(scope="module")
def su():
  return suite_lib.make(CFG.image_size)


def _norm():
  # Narrow action ranges: a random-init policy then commands the gripper through free
  # space above the objects (z 0.2-0.4 m), where the physics is smooth, so the loop and
  # the scan (compiled separately, equal to ~1e-7) stay comparable over several chunks.
  lo = np.array([-0.05, -0.05, 0.27, -0.05, -0.05, -0.05, 0.4], np.float32)
  hi = np.array([0.05, 0.05, 0.33, 0.05, 0.05, 0.05, 0.6], np.float32)
  d = stats_lib.DimStats((lo + hi) / 2, (hi - lo) / 4, lo, hi)
  return stats_lib.NormStats(d, d)


@pytest.fixture(scope="module")
def vla():
  return policies.VLAPolicy.create(CFG, policy_lib.init(CFG, jax.random.key(0)), _norm())


@pytest.fixture(scope="module")
def vla_run(su, vla):
  ev = suites.get_suite("nominal", horizon=VLA_HORIZON)
  eps = suites.make_episodes(ev, suites.instances(ev, VLA_TASKS, 1), vla)
  return eps, jax.device_get(rollout.rollout(su, vla, eps, VLA_HORIZON, record=[1]))


@pytest.mark.slow
def test_expert_reaches_its_own_success_rate(su):
  ev = suites.get_suite("plus-hard", categories=["robot_calib_dagger"], horizon=EXPERT_HORIZON)
  pol = policies.ExpertPolicy.create(su, chunk=10)   # array leaves: the late expert reuses its program
  eps = suites.make_episodes(ev, suites.instances(ev, EXPERT_TASKS, 1), pol)
  res = rollout.rollout(su, pol, eps, EXPERT_HORIZON)
  ref = jax.jit(jax.vmap(lambda k, t, p: expert.rollout(su, k, t, p, EXPERT_HORIZON, render=False)[2]))(
      eps.reset_key, eps.task, eps.perturbation)
  ref = np.asarray(ref)
  np.testing.assert_array_equal(np.asarray(res.success), ref.any(1))
  assert np.asarray(res.success).all(), "the expert should solve these tasks under a calibration bias"
  # The episode stops at its first success. The reference is another program (the expert
  # stepped directly, not through chunks): the two agree to float rounding, which can move
  # a success threshold's crossing by one step (48 against 49 in one of these episodes on
  # a 2-core CPU, jax 0.10.2), so a step either side is allowed; stopping late by a chunk
  # or running to the horizon is not.
  steps, first = np.asarray(res.steps), ref.argmax(1) + 1
  assert (np.abs(steps - first) <= 1).all(), f"stopped at {steps}, first success at {first}"
  # The one-chunk-late expert (`--policy late_expert`) is the rollout's blind_steps=10.
  late, desc = eval_run.load_policy(eval_run.EvalArgs(policy="late_expert"), su)
  assert desc["kind"] == "late_expert" and int(late.blind_steps) == 10
  res = rollout.rollout(su, late, eps, EXPERT_HORIZON)
  ref = jax.jit(jax.vmap(lambda k, t, p: expert.rollout(su, k, t, p, EXPERT_HORIZON, render=False,
                                                        blind_steps=10)[2]))(
      eps.reset_key, eps.task, eps.perturbation)
  np.testing.assert_array_equal(np.asarray(res.success), np.asarray(ref).any(1))


@pytest.mark.slow
def test_scan_equals_python_loop(su, vla, vla_run):
  """The scan against a Python loop over chunks of the same jitted chunk step (equal up
  to float reassociation), over every chunk including one eviction."""
  eps, res = vla_run
  carry = jax.jit(rollout.init_carry, static_argnames=("suite", "horizon"))(su, vla, eps, VLA_HORIZON)
  step = jax.jit(rollout.chunk_step, static_argnames=("suite", "horizon"))
  actions = []
  for t in range(rollout.num_chunks(VLA_HORIZON, CFG.chunk)):
    carry, a = step(su, vla, carry, eps.policy_key, t, VLA_HORIZON)
    actions.append(np.asarray(a))
  np.testing.assert_allclose(res.actions, np.stack(actions, 1), atol=1e-5)
  np.testing.assert_array_equal(res.success, np.asarray(carry.env.success))
  np.testing.assert_array_equal(res.steps, np.asarray(carry.env.step))
  assert not res.diverged.any() and np.isfinite(res.actions).all()
  # Frames of the recorded episode are its observations at chunk boundaries.
  assert res.frames["wrist"].shape == (1, rollout.num_chunks(VLA_HORIZON, CFG.chunk) + 1, 64, 64, 3)
  np.testing.assert_array_equal(res.frames["wrist"][0, -1], np.asarray(carry.obs["wrist"][1]))


@pytest.mark.slow
def test_scan_follows_the_protocol_step_by_step(su, vla, vla_run):
  """An independent loop of the primitives, env step by env step: reset -> init (empty
  context) -> {act -> C x step -> observe -> commit}. Separately compiled policy pieces
  differ from the scan's by ~1e-6 in the cache, which the closed loop (rendering in
  particular) can amplify, so chunk 0 is compared tightly and chunk 1 loosely."""
  eps, res = vla_run
  obs_fn = jax.jit(jax.vmap(lambda e: rollout.observation(su, e)))
  step_fn = jax.jit(jax.vmap(su.step))
  act_fn, commit_fn = jax.jit(jax.vmap(vla.act)), jax.jit(jax.vmap(vla.commit))
  env = jax.jit(jax.vmap(su.reset))(eps.reset_key, eps.task, eps.perturbation)
  obs = obs_fn(env)
  pstate = jax.jit(jax.vmap(vla.init_state))(eps.prepared, obs, env)
  for t, atol in ((0, 1e-5), (1, 1e-3)):
    rng = jax.vmap(lambda k: jax.random.fold_in(k, t))(eps.policy_key)
    actions, pstate = act_fn(pstate, obs, env, rng)
    np.testing.assert_allclose(res.actions[:, t], np.asarray(actions), atol=atol, err_msg=f"chunk {t}")
    for i in range(CFG.chunk):
      env = step_fn(env, actions[:, i])
    obs = obs_fn(env)
    pstate = commit_fn(pstate, actions, obs)
    if t == 0:
      np.testing.assert_array_equal(res.frames["third_person"][0, 1], np.asarray(obs["third_person"][1]))


@pytest.mark.slow
def test_policy_batch_gives_the_same_rollout(su, vla, vla_run):
  """--policy-batch runs act/commit on groups of episodes in sequence (less memory);
  the rollout must not change."""
  eps, res = vla_run
  res1 = jax.device_get(rollout.rollout(su, vla, eps, VLA_HORIZON, record=[1], policy_batch=1))
  np.testing.assert_allclose(res1.actions[:, 0], res.actions[:, 0], atol=1e-5)
  np.testing.assert_allclose(res1.actions, res.actions, atol=1e-3)
  np.testing.assert_array_equal(res1.steps, res.steps)
  np.testing.assert_array_equal(res1.success, res.success)
  with pytest.raises(ValueError, match="policy_batch must be >= 1"):
    rollout.rollout(su, vla, eps, VLA_HORIZON, policy_batch=0)


@pytest.mark.slow
def test_episodes_do_not_share_context(su, vla, vla_run):
  eps, res = vla_run
  # Change only episode 1's observations (a camera and pixel-noise shift it never sees).
  pert = eps.perturbation.replace(
      cam_azimuth=eps.perturbation.cam_azimuth.at[1].set(0.4),
      noise_std=eps.perturbation.noise_std.at[1].set(0.06))
  res2 = jax.device_get(rollout.rollout(su, vla, eps.replace(perturbation=pert), VLA_HORIZON, record=[1]))
  np.testing.assert_array_equal(res2.actions[0], res.actions[0])
  assert np.abs(res2.actions[1] - res.actions[1]).max() > 1e-6   # it did see its own change


def _random_obs(rng, step: int, proprio_scale: float) -> dict:
  """One episode's observation: random images, proprio ~ N(0, proprio_scale)."""
  o = {c: jnp.asarray(rng.integers(0, 255, (CFG.image_size, CFG.image_size, 3)), jnp.uint8)
       for c in policies.ENV_CAMERAS}
  return {**o, "proprio": jnp.asarray(rng.normal(size=7) * proprio_scale, jnp.float32),
          "step": jnp.int32(step)}


def _prepared(vla) -> dict:
  """``prepare`` of one instruction, without the batch axis."""
  return {k: v[0] for k, v in vla.prepare(["put the red cube in the bowl"]).items() if k != "truncated"}


def test_blind_context_acts_as_at_an_episodes_start(vla):
  """--blind-context: after a committed chunk, the blind policy acts exactly as a fresh
  episode would on the same frame (the context and the pending chunk are dropped), while
  the normal policy acts differently (it reads its context)."""
  rng = np.random.default_rng(0)
  obs = lambda step: _random_obs(rng, step, 0.02)
  prep = _prepared(vla)
  blind = vla.replace(blind_context=True)
  o0, o1 = obs(0), obs(CFG.chunk)
  k0, k1 = jax.random.key(1), jax.random.key(2)
  act, blind_act = jax.jit(vla.act), jax.jit(blind.act)
  init, commit = jax.jit(vla.init_state), jax.jit(vla.commit)
  a0, s = act(init(prep, o0, None), o0, None, k0)
  s = commit(s, a0, o1)
  fresh, _ = act(init(prep, o1, None), o1, None, k1)
  seen, _ = act(s, o1, None, k1)
  np.testing.assert_allclose(np.asarray(blind_act(s, o1, None, k1)[0]), np.asarray(fresh), atol=1e-5)
  assert np.abs(np.asarray(seen) - np.asarray(fresh)).max() > 1e-4


def test_relative_actions_leave_act_absolute_and_commit_relative(vla):
  """A policy trained on relative positions: its first chunk is the absolute policy's
  (the same network on the same inputs) plus the frame's proprio on dims 0..2; ``commit``
  hands the cache the executed chunk relative to the frame it was decided at, so after a
  commit the two policies see the same context exactly when that chunk is shifted."""
  rel = vla.replace(relative_action_dims=(0, 1, 2))
  rng = np.random.default_rng(1)
  obs = lambda step: _random_obs(rng, step, 0.05)
  prep = _prepared(vla)
  o0, o1 = obs(0), obs(CFG.chunk)
  key = jax.random.key(3)
  a_abs, s_abs = jax.jit(vla.act)(vla.init_state(prep, o0), o0, None, key)
  a_rel, s_rel = jax.jit(rel.act)(rel.init_state(prep, o0), o0, None, key)
  shift = np.concatenate([np.asarray(o0["proprio"][:3]), np.zeros(4)])
  np.testing.assert_allclose(np.asarray(a_rel), np.asarray(a_abs) + shift, rtol=0, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(s_rel.chunk_origin), np.asarray(o0["proprio"]))
  executed = a_rel
  c_rel = jax.jit(rel.commit)(s_rel, executed, o1)
  c_abs = jax.jit(vla.commit)(s_abs, executed - shift, o1)
  np.testing.assert_allclose(np.asarray(c_rel.prev_actions), np.asarray(c_abs.prev_actions),
                             rtol=0, atol=1e-5)
  with pytest.raises(ValueError, match="not dims of both"):
    policies.VLAPolicy.create(CFG, vla.params, _norm(), relative_action_dims=(7,))


@pytest.mark.slow
def test_latency_is_measured(su, vla, vla_run):
  eps, _ = vla_run
  lat = rollout.measure_latency(su, vla, eps, CFG.context_frames, repeats=2)
  assert lat["batch"] == 2 and lat["context_frames"] == 3
  assert 0 < lat["first_chunk_ms"] < 60_000 and 0 < lat["full_window_ms"] < 60_000
  # With a policy batch, one policy call of the rollout is timed: that many episodes.
  assert rollout.measure_latency(su, vla, eps, 1, repeats=1, policy_batch=1)["batch"] == 1
  with pytest.raises(ValueError, match="policy_batch must be >= 1"):
    rollout.measure_latency(su, vla, eps, 1, policy_batch=0)


def test_instances_are_deterministic(vla):
  ev = suites.get_suite("plus", categories=["camera", "language"])
  a = suites.instances(ev, (0, 3), 2)
  assert len(a) == 8 and a == suites.instances(ev, (0, 3), 2)
  assert {i.category for i in a} == {"camera", "language"}
  # The same instance gets the same perturbation and keys in any batch.
  e1 = suites.make_episodes(ev, a, vla)
  e2 = suites.make_episodes(ev, [a[5], a[1]], vla)
  for j, i in ((5, 0), (1, 1)):
    for f in ("cam_azimuth", "paraphrase", "noise_std"):
      assert np.asarray(getattr(e1.perturbation, f))[j] == np.asarray(getattr(e2.perturbation, f))[i]
    np.testing.assert_array_equal(jax.random.key_data(e1.reset_key[j]), jax.random.key_data(e2.reset_key[i]))
  cat = ev.categories[0]
  ref = perturb.for_episode(suites.NAMESPACE, a[1].task_id, a[1].rollout_id, cat.family, cat.level)
  np.testing.assert_allclose(np.asarray(e1.perturbation.cam_azimuth)[1], np.asarray(ref.cam_azimuth))
  # Language instances carry their paraphrase; rollouts 0 and 1 of a task differ in layout jitter.
  assert any(i.instruction != "put the red cube in the bowl" for i in a if i.category == "language")
  assert not np.array_equal(jax.random.key_data(e1.reset_key[0]), jax.random.key_data(e1.reset_key[1]))


def test_wilson_known_values():
  np.testing.assert_allclose(report.wilson(8, 10), (0.490, 0.943), atol=5e-4)
  np.testing.assert_allclose(report.wilson(0, 10), (0.0, 0.278), atol=5e-4)
  np.testing.assert_allclose(report.wilson(10, 10), (0.722, 1.0), atol=5e-4)
  np.testing.assert_allclose(report.wilson(50, 100), (0.404, 0.596), atol=5e-4)
  with pytest.raises(ValueError, match="successes <= n"):
    report.wilson(11, 10)


def test_mcnemar_exact_known_values():
  # Two-sided exact binomial test on the discordant pairs: 2 * P(X <= min) under Bin(n, 1/2).
  assert report.mcnemar_exact(1, 9) == pytest.approx(22 / 1024)       # (C(10,0) + C(10,1)) * 2 / 2^10
  assert report.mcnemar_exact(10, 2) == pytest.approx(158 / 4096)     # (1 + 12 + 66) * 2 / 2^12
  assert report.mcnemar_exact(0, 5) == pytest.approx(1 / 16)
  assert report.mcnemar_exact(9, 1) == report.mcnemar_exact(1, 9)     # symmetric
  assert report.mcnemar_exact(5, 5) == 1.0 and report.mcnemar_exact(0, 0) == 1.0
  with pytest.raises(ValueError, match=">= 0"):
    report.mcnemar_exact(-1, 3)


def _fake_results(label, suite, rates, n=10):
  ev = suites.get_suite(suite)
  eps = [{"category": c.name, "task": "put_red_cube_in_bowl", "success": k < round(r * n), "steps": 50}
         for c, r in zip(ev.categories, rates) for k in range(n)]
  return {"label": label, "suite": suite, "title": ev.title, "horizon": ev.horizon,
          "episodes_per_task": n, **report.summarize(ev, eps)}


def test_report_tables_and_gif(tmp_path):
  r = _fake_results("reflective", "plus-hard", [0.8, 0.6])
  assert r["categories"][0]["ci95"] == pytest.approx(list(report.wilson(8, 10)))
  assert r["average"]["rate"] == pytest.approx(0.7)
  md = report.markdown(r)
  assert "| Method | Camera† | Rob. Calib† | Avg |" in md and "| reflective | 80.0 | 60.0 | 70.0 |" in md
  js, _ = report.write(r, str(tmp_path / "a"))
  assert json.load(open(js))["average"]["successes"] == 14
  runs = [[_fake_results("reactive", "plus-hard", [0.7, 0.5]), _fake_results("reactive", "nominal", [0.9])],
          report.load_results(str(tmp_path / "a"))]
  table = report.compare_table(runs, ["reactive", "reflective"])
  assert table.splitlines()[0] == "| Method | Nominal | Camera† | Rob. Calib† | Avg (LIBERO-Plus-Hard) |"
  assert "| reactive | **90.0** | 70.0 | 50.0 | 60.0 |" in table
  assert "| reflective | – | **80.0** | **60.0** | **70.0** |" in table
  t3 = report.compare_table(runs, ["reactive", "reflective"], ["camera_dagger", "robot_calib_dagger"])
  assert t3.splitlines()[0] == "| Method | Camera† | Rob. Calib† | Avg |"
  with pytest.raises(ValueError, match="present"):
    report.compare_table(runs, ["a", "b"], ["layout"])
  frames = report.gif_frames(np.zeros((3, 64, 64, 3), np.uint8), np.full((3, 64, 64, 3), 200, np.uint8),
                             "put the red cube in the bowl", ["t=0", "t=10", "t=20 success"])
  assert frames[0].shape[1] == (64 * 2 + 2) * 3
  report.write_gif(str(tmp_path / "g.gif"), frames)
  assert (tmp_path / "g.gif").stat().st_size > 0
  with pytest.raises(FileNotFoundError, match="reflective-jax eval"):
    report.load_results(str(tmp_path / "nothing"))


def test_bad_input(vla):
  with pytest.raises(ValueError, match=r"valid: \['calib', 'nominal', 'plus', 'plus-hard'\]"):
    suites.get_suite("libero")
  with pytest.raises(ValueError, match="valid: \\['camera_dagger', 'robot_calib_dagger'\\]"):
    suites.get_suite("plus-hard", categories=["camera"])
  with pytest.raises(ValueError, match="valid tasks"):
    suites.resolve_tasks(["fly_to_the_moon"])
  with pytest.raises(ValueError, match="image_size=64 but the suite renders 128x128"):
    policies.check_compatible(CFG, 128)
  with pytest.raises(ValueError, match="'left_wrist'"):
    policies.check_compatible(CFG.replace(cameras=("third_person", "left_wrist")), 64)
  with pytest.raises(ValueError, match="action_dim=8"):
    policies.check_compatible(CFG.replace(action_dim=8), 64)
  with pytest.raises(ValueError, match="eviction"):
    policies.VLAPolicy.create(CFG, vla.params, _norm(), eviction="lazy")
  from reflective_jax.eval import run as eval_run
  with pytest.raises(ValueError, match="the expert has none"):
    eval_run.load_policy(eval_run.EvalArgs(policy="expert", blind_context=True), None)
  with pytest.raises(ValueError, match="blind_expert"):
    eval_run.load_policy(eval_run.EvalArgs(policy="oracle"), None)
  with pytest.raises(ValueError, match="proprio_frame='achieved'"):
    suites.check_environment(suites.get_suite("calib"), suite_lib.make())
  d = stats_lib.DimStats(*(np.zeros(6, np.float32),) * 4)
  with pytest.raises(ValueError, match="actions have 6 dims"):
    policies.VLAPolicy.create(CFG, vla.params, stats_lib.NormStats(_norm().proprio, d))
  with pytest.raises(ValueError, match="episodes_per_task"):
    suites.instances(suites.get_suite("nominal"), (0,), 0)
  # Over-long instructions are truncated and flagged, not refused.
  prep = vla.prepare(["put the red cube in the bowl " * 4, "put the red cube in the bowl"])
  assert prep["tokens"].shape == (2, CFG.max_lang_tokens) and prep["truncated"].tolist() == [True, False]
