"""The context probe: slope arithmetic on synthetic policies with known slopes, the
probe's context = the inference path's, what cannot respond does not, the re-biased
replay = the recording at the recorded bias and moved with it otherwise, and the
command end to end on a tiny model."""

import json

import reflective_jax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax.data import stats as stats_lib
from reflective_jax.eval import policies, probe, suites
from reflective_jax.model import configs, policy as policy_lib

DELTAS = [d / 1e3 for d in (-20, -10, 0, 10, 20)]


def _shifts(n, *xs):
  return [np.zeros((n, 3)) if x is None else np.asarray(x) for x in xs]


def _synthetic(gain: float, n: int = 5, c: int = 4):
  """A policy that commands goal - gain * (O' - A): shifting context proprio by ps,
  actions by sa and the last consequence by sc moves its estimate by ps - sa + sc; the
  current frame (cur) does not enter it."""
  base = np.random.default_rng(0).normal(size=(n, c, 3)).astype(np.float32)

  def predict(ps, sa, sc, cur):
    ps, sa, sc, _ = _shifts(n, ps, sa, sc, cur)
    return base - gain * (ps - sa + sc)[:, None, :]
  return predict


def _current_frame_reader(n: int = 5, c: int = 4):
  """A policy that commands goal - (O_t - A_{t-1}): the residual through the current
  frame's proprio (the same number as O' - A under achieved proprio)."""
  base = np.random.default_rng(2).normal(size=(n, c, 3)).astype(np.float32)

  def predict(ps, sa, sc, cur):
    _, sa, _, cur = _shifts(n, ps, sa, sc, cur)
    return base - (cur - sa)[:, None, :]
  return predict


def _continuing(reads_change: bool, n: int = 5, c: int = 4):
  """A policy that commands its last context command plus a step, minus (if
  ``reads_change``) the change of the residual O' - A between the last two triplets: the
  one-chunk-late expert's rule. Uniform shifts move both residuals alike."""
  base = np.random.default_rng(1).normal(size=(n, c, 3)).astype(np.float32)

  def predict(ps, sa, sc, cur):
    ps, sa, sc, _ = _shifts(n, ps, sa, sc, cur)
    r_last, r_prev = ps - sa + sc, ps - sa                        # each residual's shift
    return base + (sa - (r_last - r_prev) * reads_change)[:, None, :]
  return predict


@pytest.mark.parametrize("gain", [1.0, 0.8, 0.0])
def test_slopes_of_a_policy_with_a_known_gain(gain):
  for kind in probe.KINDS:
    resp = probe.intervention_responses(_synthetic(gain), DELTAS, kind)
    assert resp.shape == (len(DELTAS), 5, 3)
    s = probe.fit_slopes(DELTAS, resp)
    expected = gain * probe.EXPECTED[kind]
    assert s["slope"] == pytest.approx(expected, abs=1e-6), kind
    np.testing.assert_allclose(s["slope_per_axis"], expected, atol=1e-6)
    assert s["stderr"] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("reads_change", [True, False])
def test_uniform_shifts_cannot_tell_continuation_from_reading_the_change(reads_change):
  slopes = {kind: probe.fit_slopes(DELTAS, probe.intervention_responses(
      _continuing(reads_change), DELTAS, kind))["slope"] for kind in probe.KINDS}
  want = {"proprio": 0.0, "actions": 1.0, "both": -1.0, "consequence": float(reads_change),
          "outcome": float(reads_change)}
  assert slopes == pytest.approx(want, abs=1e-6)


def test_outcome_tells_a_current_frame_reader_from_continuation():
  """Reading the residual through the current frame looks like continuation in the four
  context shifts (0, 1, -1, 0); only ``outcome`` (1 against 0) tells them apart."""
  slopes = {kind: probe.fit_slopes(DELTAS, probe.intervention_responses(
      _current_frame_reader(), DELTAS, kind))["slope"] for kind in probe.KINDS}
  assert slopes == pytest.approx({"proprio": 0.0, "actions": 1.0, "both": -1.0,
                                  "consequence": 0.0, "outcome": 1.0}, abs=1e-6)


def test_slope_noise_and_bad_input():
  rng = np.random.default_rng(1)
  d = np.asarray(DELTAS)
  resp = -0.5 * d[:, None, None] + 1e-3 * rng.normal(size=(len(d), 40, 3))
  s = probe.fit_slopes(d, resp)
  assert abs(s["slope"] - 0.5) < 3 * s["stderr"] + 1e-3 and 0 < s["stderr"] < 0.05
  with pytest.raises(ValueError, match=r"\[D=5, N, X\]"):
    probe.fit_slopes(d, resp[:3])
  with pytest.raises(ValueError, match="equal"):
    probe.fit_slopes([0.01] * 5, resp)
  with pytest.raises(ValueError, match="valid"):
    probe.intervention_responses(_synthetic(1.0), DELTAS, "sideways")
  assert probe.chunks_to_converge([1, 0.1, 0.2, 1.0, 0.6, 0.2], 3, 0.3) == 2
  assert probe.chunks_to_converge([1, 0.1, 0.2, 1.0, 0.6], 3, 0.3) is None
  assert probe.chunks_to_converge([1, 0.1, 0.2, 1.0, 0.2, 0.6], 3, 0.3) is None   # not for good


def _replayed(n: int = 4, k: int = 3, c: int = 4, lag: float = 0.8):
  """A stand-in for the simulator: recorded commands A and achieved proprio O = A + t
  (frame 0 at the start, whatever the bias); replay(shift) moves the bias by ``shift``,
  the later frames following it by ``lag`` of it (the tracking), the actions unchanged."""
  rng = np.random.default_rng(3)
  actions = rng.normal(size=(n, k - 1, c, 7)).astype(np.float32)
  bias = rng.normal(scale=0.02, size=(n, 3)).astype(np.float32)
  start = rng.normal(size=(n, 7)).astype(np.float32)

  def replay(shift):
    prop = np.repeat(start[:, None], k, 1)
    moved = np.zeros((n, 7), np.float32)
    moved[:, :3] = bias + lag * np.broadcast_to(shift, (n, 3))
    prop[:, 1:] = actions[:, :, -1] + moved[:, None]
    return probe.Contexts(frames={}, proprio=prop, steps=np.zeros((n, k), np.int32),
                          actions=actions, bias=bias + shift)
  return replay


def test_rebias_points_and_the_single_replay_format(tmp_path):
  """One slope per distinct replay length J = max(j, K-1), 0 skipped; a probe.json written
  with one replay keyed ``rebias`` reads back keyed by its J."""
  assert probe.rebias_points((3, 6), k=4) == [3, 6]
  assert probe.rebias_points((3, 6), k=8) == [7]
  assert probe.rebias_points((0,), k=4) == [] and probe.rebias_points((), k=4) == []
  assert probe.rebias_points((6, 0, 3, 3), k=2) == [3, 6]
  entry = {"slope": 0.2, "chunks": 6}
  (tmp_path / "probe.json").write_text(json.dumps({"slopes": {"actions": {"slope": 0.6},
                                                              "rebias": entry}}))
  assert probe.read_result(str(tmp_path / "probe.json"))["slopes"] == {
      "actions": {"slope": 0.6}, "rebias-6": entry}
  assert probe.is_rebias("rebias-6") and not probe.is_rebias("actions")


def test_rebias_tells_a_reader_from_continuation():
  """Under the re-simulated shift a policy that reads O' - A (whatever the frames it
  takes positions from) moves its commands by the realized shift; one that continues
  its last command does not move at all."""
  goal = np.random.default_rng(4).normal(size=(4, 4, 3)).astype(np.float32)
  reader = lambda ctx: goal - (ctx.proprio[:, -1, :3] - ctx.actions[:, -1, -1, :3])[:, None]
  continuing = lambda ctx: np.repeat(ctx.actions[:, -1, -1:, :3], 4, 1)
  resp, realized = probe.rebias_responses(reader, _replayed(lag=0.8), DELTAS)
  assert resp.shape == realized.shape == (len(DELTAS), 4, 3)
  assert probe.fit_slopes(DELTAS, resp)["slope"] == pytest.approx(0.8, abs=1e-5)
  assert probe.fit_slopes(DELTAS, -realized)["slope"] == pytest.approx(0.8, abs=1e-5)
  resp, _ = probe.rebias_responses(continuing, _replayed(), DELTAS)
  assert probe.fit_slopes(DELTAS, resp)["slope"] == 0.0


@pytest.fixture(scope="module")
def calib_su():
  return suites.environment(suites.get_suite("calib"), 64)


@pytest.mark.slow
def test_replay_is_the_recording_and_moves_with_the_bias(calib_su):
  """The expert's commands replayed open loop under the recorded bias give the recorded
  context (the same frames, proprio and actions); under the bias moved by 20 mm along x,
  the first frame (the start) stays, the current frame's position moves along x by most
  of the 20 mm and its images change, and the actions stay as recorded."""
  ev = suites.get_suite("calib")
  cat = next(c for c in ev.categories if c.name == "calib_hard")
  tid, rid, perts = probe.episode_specs(cat, suites.resolve_tasks(("put_red_cube_in_bowl",), ev), 2)
  k, c, cams = 3, 10, ("third_person", "wrist")
  obs, executed = probe.expert_run(calib_su, tid, rid, perts, 2 * c + 1)
  executed = executed[:, :2 * c]
  rec = probe.contexts_from(obs, executed, k, c, cams, perts.bias_pos)
  again = probe.replay_contexts(calib_su, tid, rid, perts, executed, k, c, cams)
  np.testing.assert_allclose(again.proprio, rec.proprio, atol=1e-5)
  for cam in cams:
    assert np.mean(np.asarray(again.frames[cam]) != np.asarray(rec.frames[cam])) < 1e-3
  moved = probe.replay_contexts(calib_su, tid, rid,
                                perts.replace(bias_pos=perts.bias_pos + jnp.asarray([0.02, 0.0, 0.0])),
                                executed, k, c, cams)
  np.testing.assert_array_equal(moved.actions, rec.actions)
  np.testing.assert_allclose(moved.proprio[:, 0], rec.proprio[:, 0], atol=1e-5)
  dx = np.asarray(moved.proprio[:, -1, :3] - rec.proprio[:, -1, :3])
  assert np.all(dx[:, 0] > 0.012) and np.all(dx[:, 0] < 0.024) and np.all(np.abs(dx[:, 1:]) < 0.004)
  assert np.mean(np.asarray(moved.frames["third_person"][:, -1]) != np.asarray(rec.frames["third_person"][:, -1])) > 1e-3
  with pytest.raises(ValueError, match="J >= K - 1"):
    probe.contexts_from(obs, executed[:, :c], k, c, cams, perts.bias_pos)


# ----------------------------------------------------------------------------- on a tiny model
def _norm():
  lo = np.array([-0.2, -0.2, 0.0, -0.2, -0.2, -0.2, 0.0], np.float32)
  hi = np.array([0.2, 0.2, 0.3, 0.2, 0.2, 0.2, 1.0], np.float32)
  d = stats_lib.DimStats((lo + hi) / 2, (hi - lo) / 4, lo, hi)
  return stats_lib.NormStats(d, d)


def _policy(k: int, context: str = "OAO'", relative_action_dims=()):
  cfg = configs.with_context(configs.get_config("tiny", context_frames=k, num_denoise_steps=2),
                             context if k > 1 else "none")
  return policies.VLAPolicy.create(cfg, policy_lib.init(cfg, jax.random.key(k)), _norm(),
                                   eviction="exact", relative_action_dims=relative_action_dims)


def _contexts(k: int, n: int = 2, c: int = 10) -> probe.Contexts:
  rng = np.random.default_rng(k)
  frames = {cam: jnp.asarray(rng.integers(0, 255, (n, k, 64, 64, 3), np.uint8))
            for cam in ("third_person", "wrist")}
  proprio = jnp.asarray(rng.uniform(-0.1, 0.2, (n, k, 7)).astype(np.float32))
  actions = jnp.asarray(rng.uniform(-0.1, 0.2, (n, k - 1, c, 7)).astype(np.float32))
  steps = jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32) * c, (n, k))
  return probe.Contexts(frames=frames, proprio=proprio, steps=steps, actions=actions,
                        bias=jnp.zeros((n, 3)))


@pytest.mark.slow
@pytest.mark.parametrize("relative_action_dims", [(), (0, 1, 2)])
def test_probe_context_is_the_inference_path(relative_action_dims):
  """With no shift, the probe's chunk equals what VLAPolicy computes after committing the
  same K-1 triplets one by one (observe/act/commit, as in a rollout) with the same noise,
  for absolute and for relative actions."""
  k = 3
  pol, ctx = _policy(k, relative_action_dims=relative_action_dims), _contexts(k)
  prep = pol.prepare(["put the red cube in the bowl", "stack the blue block on the red cube"])
  keys = jax.random.split(jax.random.key(7), 2)
  noise = jnp.concatenate([jax.random.normal(kk, (1, pol.cfg.chunk, pol.cfg.action_dim)) for kk in keys])
  zero = jnp.zeros((2, 3))
  got = jax.jit(probe.predict_chunk)(pol, ctx, jnp.asarray(prep["tokens"]), jnp.asarray(prep["token_mask"]),
                                     noise, zero, zero, zero, zero)
  init, act, commit = jax.jit(pol.init_state), jax.jit(pol.act), jax.jit(pol.commit)
  for i in range(2):
    obs = lambda j: {"third_person": ctx.frames["third_person"][i, j], "wrist": ctx.frames["wrist"][i, j],
                     "proprio": ctx.proprio[i, j], "step": ctx.steps[i, j]}
    one = {k_: v[i] for k_, v in prep.items() if k_ != "truncated"}
    state = init(one, obs(0), None)
    for j in range(k - 1):
      _, state = act(state, obs(j), None, jax.random.key(99))
      state = commit(state, ctx.actions[i, j], obs(j + 1))
    want, _ = act(state, obs(k - 1), None, keys[i])
    np.testing.assert_allclose(got[i], want, atol=2e-5)


@pytest.mark.slow
def test_what_cannot_respond_does_not():
  """K=1 has no context: every context shift's slope is exactly 0 (``outcome`` moves the
  current frame, which any policy sees). Context "O" keeps no actions: the action
  intervention changes nothing. OAO' responds to the proprio of its consequences."""
  for k, ctxname in ((1, "none"), (3, "O"), (3, "OAO'")):
    pol, ctx = _policy(k, ctxname), _contexts(k)
    prep = pol.prepare(["put the red cube in the bowl"] * 2)
    res = probe.intervention_slopes(pol, ctx, prep, (-20.0, 0.0, 20.0), jax.random.key(0))
    if k == 1:
      assert all(res[kind]["slope"] == 0.0 for kind in probe.CONTEXT_KINDS)
      assert res["outcome"]["slope"] != 0.0
    elif ctxname == "O":
      assert res["actions"]["slope"] == 0.0 and res["actions"]["slope_per_axis"] == [0.0] * 3
    else:
      assert min(abs(res[kind]["slope"]) for kind in ("proprio", "actions", "consequence")) > 0


@pytest.mark.slow
def test_probe_command_end_to_end(tmp_path, calib_su):
  """``probe`` on a tiny random K=2 model: recorded expert contexts in the calib suite,
  every slope, the re-biased replay, the bias switch; the report files."""
  pol = _policy(2)
  args = probe.ProbeArgs(examples=2, deltas_mm=(-10.0, 10.0), tasks=("put_red_cube_in_bowl",),
                         switch_episodes=2, switch_chunk=1, chunks_after_switch=1, rebias_chunks=(2,),
                         out=str(tmp_path / "probe"))
  res = probe.probe(args, pol=pol, desc={"experiment": "tiny", "context": "OAO'", "context_frames": 2},
                    su=calib_su)
  assert set(res["slopes"]) == {*probe.KINDS, probe.rebias_kind(2)}
  rebias = res["slopes"][probe.rebias_kind(2)]
  assert rebias["chunks"] == 2 and 0.5 < rebias["realized"] <= 1.1 and np.isfinite(rebias["slope"])
  assert len(res["switch"]["distance_mean"]) == 3 and np.isfinite(res["switch"]["distance_mean"]).all()
  # The achieved frame places the start whatever the bias: at chunk 0 A and B coincide.
  assert res["switch"]["distance_mean"][0] == pytest.approx(0.0, abs=1e-6)
  for name in ("probe.json", "probe.md", "probe.png"):
    assert (tmp_path / "probe" / name).is_file()
  assert json.loads((tmp_path / "probe" / "probe.json").read_text())["examples"] == 2
  with pytest.raises(ValueError, match="calib"):
    probe.probe(probe.ProbeArgs(category="nominal"), pol=pol, desc={})
  with pytest.raises(ValueError, match="examples"):
    probe.probe(probe.ProbeArgs(examples=1), pol=pol, desc={})
  with pytest.raises(ValueError, match="rebias-chunks"):
    probe.probe(probe.ProbeArgs(rebias_chunks=(3, -1)), pol=pol, desc={})
