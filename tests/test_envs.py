"""Tests of the MJX tabletop suite (reflective_jax.envs) and of ``generate``.

MJX compiles slowly on CPU, so every jitted function is built once per module
(fixtures below) and batches stay small.
"""

import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo's renderer as a reference, if it runs

import reflective_jax  # noqa: F401  (sets XLA flags before jax)
import reflective_jax.generate as generate_lib
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from reflective_jax.envs import expert, perturb, render, scene, suite as suite_lib, tasks

B = 3


@pytest.fixture(scope="module")
def su():
  return suite_lib.make()


@pytest.fixture(scope="module")
def fns(su):
  """Compiled single and batched functions, shared by all tests."""
  return {
      "reset": jax.jit(su.reset), "step": jax.jit(su.step), "observe": jax.jit(su.observe),
      "vreset": jax.jit(jax.vmap(su.reset)), "vobserve": jax.jit(jax.vmap(su.observe)),
      "vchunk": jax.jit(jax.vmap(su.step_chunk)),
  }


def _stack(xs):
  return jax.tree.map(lambda *a: jnp.stack(a), *xs)


def _key(i):
  return jax.random.key(i)


def _batch():
  ts = [tasks.get_task(i) for i in (0, 6, 9)]
  ps = [perturb.nominal(), perturb.for_episode("tabletop", 6, 0, "robot_calib_dagger", "heldout"),
        perturb.for_episode("tabletop", 9, 0, "camera_dagger", "train")]
  return jnp.stack([_key(i) for i in range(B)]), tasks.stack_specs(ts), _stack(ps)


def _chunk(state_command, c=10, seed=0):
  """A chunk of C commands moving smoothly from the current command."""
  rng = np.random.default_rng(seed)
  step = rng.uniform(-0.006, 0.006, size=(c, 7)).astype(np.float32)
  step[:, 3:6] *= 2
  step[:, 6] = -0.05
  return jnp.asarray(state_command)[None] + jnp.cumsum(jnp.asarray(step), axis=0)


# ----------------------------------------------------------------------------- bad input
def test_bad_names_and_ranges(su):
  with pytest.raises(ValueError, match="valid tasks"):
    tasks.get_task("put_unicorn_in_bowl")
  with pytest.raises(ValueError, match="camera_dagger"):
    perturb.sample(_key(0), "sunspots")
  with pytest.raises(ValueError, match="heldout"):
    perturb.sample(_key(0), "light", "extreme")
  bad = perturb.nominal().replace(bias_pos=jnp.array([0.05, 0.0, 0.0]))
  with pytest.raises(ValueError, match="bias_pos"):
    su.reset(_key(0), tasks.get_task(0).spec(), bad)
  with pytest.raises(ValueError, match="proprio_frame"):
    suite_lib.make(proprio_frame="commanded")


@pytest.mark.slow
def test_bad_actions(su, fns):
  state = fns["reset"](_key(0), tasks.get_task(0).spec(), perturb.nominal())
  with pytest.raises(ValueError, match="shape"):
    su.step(state, jnp.zeros(6))
  with pytest.raises(ValueError, match="shape"):
    fns["step"](state, jnp.zeros((2, 7)))
  nan = state.command.at[2].set(jnp.nan)
  with pytest.raises(ValueError, match="NaN"):
    su.step(state, nan)
  flagged = fns["step"](state, nan)  # under jit: flagged, previous command kept
  assert bool(flagged.invalid_action) and not bool(state.invalid_action)
  assert np.all(np.isfinite(np.asarray(flagged.data.qpos)))
  np.testing.assert_array_equal(flagged.command, state.command)
  # Called on concrete arrays, step runs as one compiled program: the same state as
  # under an outer jit.
  a = state.command.at[2].add(-0.02)
  eager, traced = su.step(state, a), fns["step"](state, a)
  np.testing.assert_allclose(eager.data.qpos, traced.data.qpos, atol=1e-6)
  np.testing.assert_array_equal(eager.command, traced.command)


# ----------------------------------------------------------------------------- physics
@pytest.mark.slow
def test_determinism_and_batch_equals_loop(su, fns):
  keys, specs, perts = _batch()
  vs = fns["vreset"](keys, specs, perts)
  chunks = jnp.stack([_chunk(vs.command[i], seed=i) for i in range(B)])
  vs2 = fns["vchunk"](vs, chunks)
  again = fns["vchunk"](fns["vreset"](keys, specs, perts), chunks)
  np.testing.assert_array_equal(vs2.data.qpos, again.data.qpos)  # same seeds, same states
  obs, obs_again = fns["vobserve"](vs2), fns["vobserve"](again)
  for cam in ("third_person", "wrist"):
    np.testing.assert_array_equal(obs[cam], obs_again[cam])
  for i in range(B):  # a loop of single environments
    s = fns["reset"](keys[i], jax.tree.map(lambda x: x[i], specs), jax.tree.map(lambda x: x[i], perts))
    for a in chunks[i]:
      s = fns["step"](s, a)
    np.testing.assert_allclose(s.data.qpos, vs2.data.qpos[i], atol=2e-4)
    o = fns["observe"](s)
    for cam in ("third_person", "wrist"):
      diff = np.abs(np.asarray(o[cam], int) - np.asarray(obs[cam][i], int))
      assert (diff > 2).mean() < 0.01, cam
  other = fns["vreset"](keys[::-1], specs, perts)
  assert not np.allclose(other.data.qpos, vs.data.qpos)


def _hold(fns, state, command, n):
  for _ in range(n):
    state = fns["step"](state, command)
  return state


@pytest.mark.slow
def test_calibration_bias_moves_ee_by_bias_only(su, fns):
  task = tasks.get_task(0).spec()
  bias_p = jnp.array([0.008, -0.006, 0.005])
  bias_r = jnp.array([0.02, -0.03, 0.03])  # 2.5 deg
  pb = perturb.nominal().replace(bias_pos=bias_p, bias_rot=bias_r)
  s0 = fns["reset"](_key(3), task, perturb.nominal())
  s1 = fns["reset"](_key(3), task, pb)
  cmd = s0.command.at[:3].add(jnp.array([0.03, 0.02, -0.05])).at[5].set(0.3)
  s0, s1 = _hold(fns, s0, cmd, 30), _hold(fns, s1, cmd, 30)
  (p0, q0), (p1, q1) = su.ee_pose(s0), su.ee_pose(s1)
  np.testing.assert_allclose(p1 - p0, bias_p, atol=1e-3)
  q_expected = suite_lib.quat_mul(suite_lib.rotvec_to_quat(bias_r), q0)
  assert abs(float(jnp.dot(q_expected, q1))) > np.cos(np.deg2rad(0.3) / 2)
  np.testing.assert_allclose(fns["observe"](s1)["proprio"], fns["observe"](s0)["proprio"], atol=3e-3)
  np.testing.assert_allclose(su.object_pos(s1), su.object_pos(s0), atol=1e-4)
  np.testing.assert_allclose(s1.command, s0.command)


@pytest.mark.slow
def test_camera_changes_pixels_not_physics(su, fns):
  task = tasks.get_task(2).spec()
  pc = perturb.for_episode("tabletop", 2, 0, "camera_dagger", "heldout")
  s0 = fns["reset"](_key(5), task, perturb.nominal())
  s1 = fns["reset"](_key(5), task, pc)
  cmd = _chunk(s0.command, seed=5)
  for a in cmd:
    s0, s1 = fns["step"](s0, a), fns["step"](s1, a)
  np.testing.assert_array_equal(s0.data.qpos, s1.data.qpos)
  o0, o1 = fns["observe"](s0), fns["observe"](s1)
  assert np.mean(np.asarray(o0["third_person"]) != np.asarray(o1["third_person"])) > 0.2
  np.testing.assert_array_equal(o0["proprio"], o1["proprio"])


@pytest.mark.slow
def test_wrist_transforms_equal_flipped_images(su, fns):
  s = fns["reset"](_key(7), tasks.get_task(1).spec(), perturb.nominal())
  base = fns["observe"](s)
  flips = {1: lambda x: x[:, ::-1], 2: lambda x: x[::-1], 3: lambda x: x[::-1, ::-1]}
  for tf, flip in flips.items():
    o = fns["observe"](s.replace(perturbation=s.perturbation.replace(wrist_transform=jnp.int32(tf))))
    np.testing.assert_array_equal(o["wrist"], flip(np.asarray(base["wrist"])))
    np.testing.assert_array_equal(o["third_person"], base["third_person"])


# ----------------------------------------------------------------------------- renderer
@pytest.mark.slow
def test_renderer_matches_mujoco(su, fns):
  """Geom-id silhouettes of our ray caster vs MuJoCo's own renderer (EGL) from the same
  camera; where no GL context exists, vs mujoco.mj_ray on every pixel."""
  s = fns["reset"](_key(11), tasks.get_task(0).spec(), perturb.nominal())
  s = _hold(fns, s, s.command.at[2].set(0.08), 15)
  d = mjx.get_data(su.mj_model, s.data)
  pos, rot = render.third_person_camera(perturb.nominal())
  size = 64
  depth, ids = render.depth_and_ids(su.geoms, s.data.geom_xpos, s.data.geom_xmat, pos, rot,
                                    jnp.deg2rad(render.THIRD_FOVY), size)
  ids = np.asarray(ids)
  xml = scene.scene_xml().replace(
      "<worldbody>", f'<worldbody><camera name="check" pos="{" ".join(map(str, np.asarray(pos)))}" '
      f'xyaxes="{" ".join(map(str, np.asarray(rot[:, 0])))} {" ".join(map(str, np.asarray(rot[:, 1])))}" '
      f'fovy="{render.THIRD_FOVY}"/>', 1)
  m = mujoco.MjModel.from_xml_string(xml)
  md = mujoco.MjData(m)
  md.qpos[:], md.mocap_pos[:], md.mocap_quat[:] = d.qpos, d.mocap_pos, d.mocap_quat
  mujoco.mj_forward(m, md)
  try:
    r = mujoco.Renderer(m, size, size)
    r.enable_segmentation_rendering()
    r.update_scene(md, camera="check")
    seg = r.render()
    ref = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
    r.close()
    reference = "mujoco.Renderer"
  except Exception:  # no GL here: cast MuJoCo's rays (it skips no geom type)
    ref = np.full((size, size), -1)
    o_, d_ = render.camera_rays(pos, rot, jnp.deg2rad(render.THIRD_FOVY), size)
    dirs = np.stack([np.asarray(x) for x in d_], -1)
    geomid = np.zeros(1, np.int32)
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    for i, dv in enumerate(dirs):
      mujoco.mj_ray(m, md, np.asarray(pos, np.float64), dv.astype(np.float64), group, 1, -1, geomid)
      ref.flat[i] = geomid[0]
    reference = "mujoco.mj_ray"
  agree = np.mean(ids == ref)
  print(f"renderer vs {reference}: {agree:.4%} of pixels agree")
  assert agree > 0.97, (reference, agree)
  for name in scene.OBJECTS + ("bowl_base", "palm"):  # every object is where MuJoCo draws it
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    a, b = ids == g, ref == g
    assert b.sum() > 3 and (a & b).sum() / (a | b).sum() > 0.7, name


# ----------------------------------------------------------------------------- tasks
def test_success_tests_on_hand_built_states():
  half = {n: scene.OBJECT_HALF[n][2] for n in scene.OBJECTS}
  fix = jnp.array([[-0.13, -0.13, 0.0], [-0.13, 0.0, 0.0], [-0.13, 0.13, 0.0], [0.13, 0.0, 0.0]])
  apart = jnp.array([[0.0, -0.13, half["red_cube"]], [0.0, 0.0, half["green_cube"]],
                     [0.0, 0.13, half["blue_block"]]])
  for t in tasks.TASKS:
    spec, i = t.spec(), scene.OBJECTS.index(t.obj)
    assert not bool(tasks.success(spec, apart, fix, jnp.float32(1.0))), t.name
    if t.kind == "stack":
      j = scene.OBJECTS.index(t.target)
      good = apart.at[i].set(apart[j] + jnp.array([0.005, 0.0, half[t.obj] + half[t.target]]))
      floating = good.at[i, 2].add(0.05)
    else:
      f = fix[scene.FIXTURES.index(t.target)]
      good = apart.at[i].set(f + jnp.array([0.01, -0.01, half[t.obj]]))
      floating = good.at[i, 2].add(0.08)
    assert bool(tasks.success(spec, good, fix, jnp.float32(1.0))), t.name
    assert not bool(tasks.success(spec, floating, fix, jnp.float32(1.0))), t.name
    assert not bool(tasks.success(spec, good.at[i, :2].add(0.07), fix, jnp.float32(1.0))), t.name
    if t.kind != "push":  # still held
      assert not bool(tasks.success(spec, good, fix, jnp.float32(0.4))), t.name
  assert len(tasks.TASKS) >= 10 and {t.kind for t in tasks.TASKS} == set(tasks.KINDS)
  assert len({t.instruction(k) for t in tasks.TASKS[:1] for k in range(tasks.NUM_PARAPHRASES)}) == 9


# ----------------------------------------------------------------------------- perturbations
def test_perturbations_deterministic_disjoint_and_serialisable():
  for fam in perturb.FAMILIES:
    a = perturb.for_episode("tabletop", 3, 7, fam, "train")
    b = perturb.for_episode("tabletop", 3, 7, fam, "train")
    c = perturb.for_episode("tabletop", 3, 8, fam, "train")
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert perturb.to_dict(a, fam) != perturb.to_dict(c, fam) or fam == "language"
    json.dumps(perturb.to_dict(a, fam, "train"))
    perturb.validate(a)
    perturb.validate(perturb.for_episode("tabletop", 3, 7, fam, "heldout"))
  # Train and held-out bands do not overlap.
  keys = jax.random.split(_key(0), 16)
  checks = {"camera_dagger": lambda p: jnp.abs(p.cam_azimuth), "robot_calib_dagger":
            lambda p: jnp.max(jnp.abs(p.bias_pos)), "noise": lambda p: p.noise_std,
            "light": lambda p: jnp.abs(p.light_intensity - 1), "layout": lambda p: p.layout,
            "language": lambda p: p.paraphrase, "background": lambda p: p.checker}
  for fam, f in checks.items():
    tr = np.array([float(f(perturb.sample(k, fam, "train"))) for k in keys])
    ho = np.array([float(f(perturb.sample(k, fam, "heldout"))) for k in keys])
    assert tr.max() <= ho.min(), fam
  rot = [float(jnp.linalg.norm(perturb.sample(k, "robot_calib_dagger", "heldout").bias_rot))
         for k in keys]
  assert max(rot) <= np.deg2rad(3) + 1e-6


def test_hard_level_is_the_top_of_the_train_band():
  """robot_calib_wide: train +-[0, 30] mm per axis, hard +-[20, 30] (in support), heldout
  +-[30, 40] (extrapolation); translation only. Every family's hard level stays in its
  train band's top third."""
  keys = jax.random.split(_key(1), 32)
  mag = {lv: np.stack([np.abs(np.asarray(perturb.sample(k, "robot_calib_wide", lv).bias_pos))
                       for k in keys]) for lv in perturb.LEVELS}
  assert mag["train"].max() <= 0.030 + 1e-7 and mag["train"].min() < 0.020
  assert 0.020 - 1e-7 <= mag["hard"].min() and mag["hard"].max() <= 0.030 + 1e-7
  assert 0.030 - 1e-7 <= mag["heldout"].min() and mag["heldout"].max() <= 0.040 + 1e-7
  signs = np.sign(np.stack([np.asarray(perturb.sample(k, "robot_calib_wide", "hard").bias_pos)
                            for k in keys]))
  assert (signs > 0).any(0).all() and (signs < 0).any(0).all()
  for k in keys[:4]:
    p = perturb.sample(k, "robot_calib_wide", "hard")
    np.testing.assert_array_equal(p.bias_rot, 0.0)
    perturb.validate(p)
  az = np.array([abs(float(perturb.sample(k, "camera_dagger", "hard").cam_azimuth)) for k in keys])
  assert az.min() >= np.deg2rad(30) - 1e-6 and az.max() <= np.deg2rad(45) + 1e-6
  assert perturb.hard_band((0.0, 0.03)) == pytest.approx((0.02, 0.03))


def test_bias_schedule_redraws_in_band_at_chunk_boundaries():
  first = perturb.sample(_key(2), "robot_calib_wide", "train").bias_pos
  s = np.asarray(perturb.bias_schedule(_key(3), "robot_calib_wide", "train", first, 400, 0.25))
  np.testing.assert_array_equal(s[0], first)
  changed = np.any(s[1:] != s[:-1], axis=1)
  assert 0.18 < changed.mean() < 0.32                      # a redraw at about 1 boundary in 4
  assert np.abs(s).max() <= 0.030 + 1e-7 and len(np.unique(s[:, 0])) == 1 + changed.sum()
  hard = np.asarray(perturb.bias_schedule(_key(3), "robot_calib_wide", "hard", first, 50, 1.0))
  assert np.all(np.abs(hard[1:]) >= 0.020 - 1e-7) and np.all(np.any(hard[1:] != hard[:-1], axis=1))
  for fam, prob in (("robot_calib_wide", 0.0), ("camera_dagger", 1.0), ("none", 1.0)):
    np.testing.assert_array_equal(perturb.bias_schedule(_key(3), fam, "train", first, 8, prob),
                                  np.broadcast_to(first, (8, 3)))
  with pytest.raises(ValueError, match="probability must be in"):
    perturb.bias_schedule(_key(3), "robot_calib_wide", "train", first, 8, 1.5)


# ----------------------------------------------------------------------------- achieved proprio
@pytest.fixture(scope="module")
def su_achieved():
  return suite_lib.make(proprio_frame="achieved")


def _achieved_plan(su_a, n=24):
  """Achieved-frame TCP targets on a 2**-12 m grid (so target - t_b + t_b is exact in
  float32): from the start towards the red cube's nominal slot, then down, then close."""
  q = lambda x: np.round(np.asarray(x, np.float64) * 4096) / 4096
  start = np.asarray(scene.START_POS)
  cube = np.array([-0.1, -0.1, 0.05])
  plan = np.zeros((n, 7), np.float32)
  for i in range(n):
    f = min(1.0, (i + 1) / (n - 6))
    plan[i, :3] = q(start + f * (cube - start))
    plan[i, 6] = 1.0 if i < n - 4 else 0.0
  return jnp.asarray(plan)


@pytest.mark.slow
def test_achieved_proprio_hides_the_bias_in_every_frame(su_achieved, su, fns):
  """Under proprio_frame="achieved", an episode under bias t and one under bias 0, driven
  by the same achieved-frame plan (commands = plan - t), give identical images and proprio
  at every step, from the reset on: no reactive policy can infer t. Only the commands
  (the actions in the context) differ, by exactly -t."""
  su_a = su_achieved
  t_b = jnp.array([25.0, -22.0, 18.0]) / 1024            # exact in float32, hard sub-band
  p_bias = perturb.nominal().replace(bias_pos=t_b)
  plan = _achieved_plan(su_a)
  task = tasks.get_task(0).spec()

  def episode(p, commands):
    s = su_a.reset(_key(5), task, p)

    def body(state, a):
      nxt = su_a.step(state, a)
      return nxt, (su_a.frame(state), su_a.proprio(state), state.command)

    frames, proprio, cmds = jax.lax.scan(body, s, commands)[1]
    # Rendered after the physics (what observe(state) computes: render(frame(state), ...)),
    # two small programs that compile faster than one scan with the renderer inside.
    third, wrist = jax.lax.map(lambda f: su_a.render(f, p, s.noise_key), frames)
    return {"third_person": third, "wrist": wrist, "proprio": proprio}, cmds

  run = jax.jit(jax.vmap(episode))
  shifted = plan.at[:, :3].add(-t_b)
  obs, cmds = run(_stack([perturb.nominal(), p_bias]), jnp.stack([plan, shifted]))
  for key in ("third_person", "wrist", "proprio"):
    np.testing.assert_array_equal(obs[key][0], obs[key][1], err_msg=key)
  np.testing.assert_allclose(cmds[1, 0, :3] - cmds[0, 0, :3], -t_b, atol=1e-7)  # start command
  # The episode moved (the test is not vacuous) and the images are not blank.
  assert np.abs(obs["proprio"][0, -1, :3] - obs["proprio"][0, 0, :3]).max() > 0.05
  assert obs["wrist"][0].std() > 5
  # Under believed proprio, the same bias shows in one frame: proprio is shifted by -t.
  assert su.config.proprio_frame == "believed"
  s0 = fns["reset"](_key(5), task, perturb.nominal())
  s1 = fns["reset"](_key(5), task, p_bias)
  np.testing.assert_allclose(su.ee_pose(s1)[0] - su.ee_pose(s0)[0], t_b, atol=1e-6)


@pytest.mark.slow
def test_blind_expert_fails_where_the_compensating_one_succeeds(su_achieved):
  """The bounds of a calibration suite: at a hard robot_calib_wide bias the compensating
  expert still solves grasp tasks and the bias-blind one (plans in the commanded frame)
  mostly does not; with no bias the two are the same expert."""
  su_a = su_achieved
  cases = [(0, 3), (1, 4), (9, 5)]
  keys = jnp.stack([jax.random.fold_in(perturb.episode_key("test", t, r), 0) for t, r in cases])
  specs = tasks.stack_specs([tasks.get_task(t) for t, _ in cases])
  hard = _stack([perturb.for_episode("test", t, r, "robot_calib_wide", "hard") for t, r in cases])
  none = _stack([perturb.nominal()] * len(cases))
  # One compiled rollout; the expert's mode, blind steps and noise are traced inputs.
  run = jax.jit(jax.vmap(lambda k, t, p, c, b, n: expert.rollout(
      su_a, k, t, p, 160, render=False, compensate=c, blind_steps=b, action_noise=n),
      in_axes=(0, 0, 0, None, None, None)))
  out = {}
  for comp in (True, False):
    for name, p in (("hard", hard), ("none", none)):
      r = run(keys, specs, p, comp, 0, 0.0)
      np.testing.assert_array_equal(r.actions, r.targets)   # no exploration noise
      out[comp, name] = (np.asarray(r.success).any(-1), np.asarray(r.actions))
  assert out[True, "hard"][0].all() and out[True, "none"][0].all() and out[False, "none"][0].all()
  # Missing the grasp point by 20-30 mm per axis fails most episodes, not every one: a
  # miss can still nudge the cube into place (1 of 20 hard episodes in the CPU-scale runs),
  # and which marginal episode does depends on float rounding (it differs between XLA's
  # CPU optimisation levels), so at most one of the three may succeed.
  assert out[False, "hard"][0].sum() <= 1, out[False, "hard"][0]
  np.testing.assert_array_equal(out[True, "none"][1], out[False, "none"][1])
  # Blind for the first 20 steps, then compensating: the same commands as the blind expert
  # until the switch, and the episode still solved (the plan moved into the achieved frame).
  r = run(keys, specs, hard, True, 20, 0.0)
  actions = np.asarray(r.actions)
  np.testing.assert_array_equal(actions[:, :20], out[False, "hard"][1][:, :20])
  assert np.abs(actions[:, 25, :3] - out[False, "hard"][1][:, 25, :3]).max() > 0.01
  assert np.asarray(r.success).any(-1).all()
  # Exploration noise: executed = expert's command + one position offset per 10-step
  # chunk; the expert's commands (targets) react to the states the offsets led to.
  std = 0.005
  noisy = run(keys, specs, hard, True, 20, std)
  off = np.asarray(noisy.actions) - np.asarray(noisy.targets)        # [E, T, 7]
  np.testing.assert_allclose(off[..., 3:], 0.0, atol=1e-6)
  per_chunk = off[:, :, :3].reshape(len(cases), 16, 10, 3)
  np.testing.assert_allclose(per_chunk, np.broadcast_to(per_chunk[:, :, :1], per_chunk.shape), atol=1e-6)
  assert 0.6 * std < per_chunk[:, :, 0].std() < 1.4 * std
  np.testing.assert_array_equal(np.asarray(noisy.targets)[:, 0], actions[:, 0])  # before any offset acted
  assert np.abs(np.asarray(noisy.targets)[:, 1:] - actions[:, 1:]).max() > 1e-3


@pytest.mark.slow
def test_late_expert_compensates_the_previous_chunks_bias(su_achieved):
  """Under a bias schedule the expert compensates one chunk late: after a change of the
  bias at chunk 5 its commands keep the old compensation for that chunk and jump by the
  change at chunk 6, where the consequence of chunk 5 shows the new bias; it solves the
  hard episodes (constant bias, and a sign flip mid-episode), and with no bias it is the
  compensating expert."""
  cases = [(0, 3), (1, 4), (9, 5)]
  keys = jnp.stack([jax.random.fold_in(perturb.episode_key("test", t, r), 0) for t, r in cases])
  specs = tasks.stack_specs([tasks.get_task(t) for t, _ in cases])
  hard = _stack([perturb.for_episode("test", t, r, "robot_calib_wide", "hard") for t, r in cases])
  run = jax.jit(jax.vmap(lambda k, t, p, s: expert.rollout(su_achieved, k, t, p, 160, render=False,
                                                           bias_schedule=s)))
  t1 = np.asarray(hard.bias_pos)
  constant = np.repeat(t1[:, None], 16, 1)
  flipped = constant.copy()
  flipped[:, 5:] = -t1[:, None]
  runs = {name: run(keys, specs, hard, jnp.asarray(s, jnp.float32))
          for name, s in (("constant", constant), ("flipped", flipped), ("zero", 0 * constant))}
  for name in ("constant", "flipped"):
    assert np.asarray(runs[name].success).any(-1).all(), name
  a = np.asarray(runs["flipped"].actions)[..., :3]
  step = np.asarray([0.0155, 0.0155, 0.0125])                       # the rate limits, per axis
  assert np.all(np.abs(a[:, 50] - a[:, 49]) <= step)
  assert np.all(np.abs((a[:, 60] - a[:, 59]) - 2 * t1) <= step)      # t1 - t2 = 2 t1
  np.testing.assert_allclose(np.asarray(runs["flipped"].obs["proprio"])[:, 60, :3] - a[:, 59], -t1, atol=0.005)
  ref = jax.jit(jax.vmap(lambda k, t, p: expert.rollout(su_achieved, k, t, p, 160, render=False)))(
      keys, specs, _stack([perturb.nominal()] * len(cases)))
  np.testing.assert_allclose(runs["zero"].actions, ref.actions, atol=1e-5)


@pytest.mark.slow
def test_blind_mixed_chunks_execute_the_uncompensated_command_in_free_space(su_achieved):
  """``blind_executed``: in the chosen chunks, where the expert moves through free space,
  the executed command is its compensating command plus the bias (what a bias-blind
  controller sends), the targets stay compensating, the consequence minus the executed
  command still shows the bias, and the contact phases stay compensated: the hard
  episodes are still solved."""
  cases = [(0, 3), (1, 4), (9, 5)]
  keys = jnp.stack([jax.random.fold_in(perturb.episode_key("test", t, r), 0) for t, r in cases])
  specs = tasks.stack_specs([tasks.get_task(t) for t, _ in cases])
  hard = _stack([perturb.for_episode("test", t, r, "robot_calib_wide", "hard") for t, r in cases])
  mask = np.zeros(16, bool)
  mask[[0, 1, 3, 6, 9, 12]] = True
  run = jax.jit(jax.vmap(lambda k, t, p: expert.rollout(su_achieved, k, t, p, 160, render=False,
                                                        blind_executed=mask)))
  r = run(keys, specs, hard)
  blind = np.asarray(r.executed_blind)
  t_b = np.asarray(hard.bias_pos)
  off = np.asarray(r.actions) - np.asarray(r.targets)
  np.testing.assert_allclose(off[..., :3], np.where(blind[..., None], t_b[:, None], 0.0), atol=1e-6)
  np.testing.assert_allclose(off[..., 3:], 0.0, atol=1e-6)
  assert blind[:, :10].all(axis=1).all()                             # chunk 0 approaches in free space
  assert not blind[:, np.repeat(~mask, 10)].any()                    # never outside the chosen chunks
  assert np.asarray(r.success).any(-1).all()
  # At the end of a blind chunk the achieved pose is the executed command plus the bias.
  proprio = np.asarray(r.obs["proprio"])[..., :3]
  a = np.asarray(r.actions)[..., :3]
  np.testing.assert_allclose(proprio[:, 10] - a[:, 9], t_b, atol=0.005)
  with pytest.raises(ValueError, match="must be in \\[0, 1\\]"):
    expert.blind_mix_chunks(jax.random.key(0), 160, 1.5)
  drawn = np.asarray(expert.blind_mix_chunks(jax.random.key(0), 160, 0.5))
  assert drawn.shape == (16,) and 0 < drawn.sum() < 16


# ----------------------------------------------------------------------------- expert
@pytest.fixture(scope="module")
def expert_runs(su):
  """All 12 tasks nominally plus 4 perturbed episodes, in one batched expert rollout."""
  cases = [(i, "none", "train") for i in range(len(tasks.TASKS))]
  cases += [(0, "robot_calib_dagger", "heldout"), (9, "robot_calib_dagger", "heldout"),
            (6, "robot_init", "heldout"), (3, "layout", "train")]
  keys = jnp.stack([jax.random.fold_in(perturb.episode_key("test", t, 0), 0) for t, _, _ in cases])
  specs = tasks.stack_specs([tasks.get_task(t) for t, _, _ in cases])
  perts = _stack([perturb.for_episode("test", t, 0, f, lv) if f != "none" else perturb.nominal()
                  for t, f, lv in cases])
  run = jax.jit(jax.vmap(lambda k, t, p: expert.rollout(su, k, t, p, 160, render=False)))
  r = run(keys, specs, perts)
  actions, success, final = r.actions, r.success, r.state
  return cases, np.asarray(success), np.asarray(actions)


@pytest.mark.slow
def test_expert_succeeds(expert_runs):
  cases, success, actions = expert_runs
  failed = [(tasks.get_task(t).name, f) for (t, f, _), s in zip(cases, success) if not s.any()]
  assert not failed, failed
  assert np.all(np.isfinite(actions))
  assert np.all(np.abs(actions[:, 1:, :3] - actions[:, :-1, :3]) < 0.03)  # smooth commands


# ----------------------------------------------------------------------------- generate
@pytest.mark.slow
def test_generate_writes_resumes_and_refuses_overwrite(tmp_path, capsys):
  store = pytest.importorskip("reflective_jax.data.store",
                              reason="reflective_jax.data.store (dataset writer) is missing")
  args = generate_lib.GenerateArgs(
      out=tmp_path / "ds", episodes_per_task=8, batch_size=16, max_steps=160,
      tasks=("push_green_cube_to_region", "put_green_cube_in_plate"),
      perturbations=("none", "robot_calib_dagger", "camera_dagger", "language"), action_noise=0.003,
      bias_redraw=0.5)
  with pytest.raises(ValueError, match="exclude each other"):
    generate_lib.generate(dataclasses.replace(args, blind_chunks=2))
  with pytest.raises(ValueError, match="--blind-mix excludes --bias-redraw"):
    generate_lib.generate(dataclasses.replace(args, blind_mix=0.5))
  with pytest.raises(ValueError, match="--blind-mix must be a probability"):
    generate_lib.generate(dataclasses.replace(args, bias_redraw=0.0, blind_mix=2.0))
  generate_lib.generate(args)
  assert "dropped" in capsys.readouterr().out
  ds = store.Dataset(str(args.out))
  assert 14 <= len(ds) <= 16
  ep = ds.episode(0)
  t = ep.num_steps
  assert ep.images["third_person"].shape == (t, 64, 64, 3) and ep.images["wrist"].shape == (t, 64, 64, 3)
  assert ep.proprio.shape == (t, 7) and ep.actions.shape == (t, 7) and ep.success
  # Executed commands carry the per-chunk exploration offsets; targets are the expert's.
  off = ep.actions - ep.targets
  assert ep.perturbation["action_noise"] == 0.003 and np.abs(off[:, :3]).max() > 1e-4
  np.testing.assert_allclose(off[:, 3:], 0.0, atol=1e-6)
  fams = {ds.episode(i).perturbation["family"] for i in range(len(ds))}
  assert fams == {"none", "robot_calib_dagger", "camera_dagger", "language"}
  # Each episode records the bias of every chunk it ran: calibration ones start at their
  # bias_pos and change at some boundary, the others stay unbiased.
  changes = 0
  for i in range(len(ds)):
    e = ds.episode(i)
    sched = np.asarray(e.perturbation["bias_schedule"])
    assert sched.shape == (-(-e.num_steps // 10), 3) and e.perturbation["bias_redraw"] == 0.5
    np.testing.assert_array_equal(sched[0], e.perturbation.get("bias_pos", np.zeros(3)))
    if e.perturbation["family"] == "robot_calib_dagger":
      changes += int(np.any(sched[1:] != sched[:-1]))
    else:
      assert not np.any(sched)
  assert changes >= 1
  # The recorded observation equals what the suite observes on the same state.
  su = suite_lib.make()
  p = generate_lib._perturbation(args, ep.task_id, 0, "none")
  s0 = su.reset(jax.random.fold_in(perturb.episode_key("tabletop", ep.task_id, 0), 0),
                tasks.get_task(ep.task_id).spec(), p)
  np.testing.assert_array_equal(ep.proprio[0], su.proprio(s0))
  np.testing.assert_array_equal(ep.images["wrist"][0], jax.jit(su.observe)(s0)["wrist"])
  with pytest.raises(FileExistsError, match="--overwrite"):
    generate_lib.generate(args)
  os.remove(args.out / "index.json")  # interrupted before finalize: resume skips the shard
  generate_lib.generate(args)
  assert "1 shards already present" in capsys.readouterr().out
  assert len(store.Dataset(str(args.out))) == len(ds)
