"""experiments/plan_oracle.py: the plan it recovers from a redraw episode is the expert's,
its copies differ only in the plan dims, and its scores give known answers for a reader,
a policy that commands its plan and one that continues its last command."""

import dataclasses

import numpy as np
import pytest

from experiments import plan_oracle, read_check
from reflective_jax.data import store
from reflective_jax.data.episode import Episode

CHUNK = 10


def _redraw_episode(seed: int, steps: int = 60, size: int = 8) -> tuple[Episode, np.ndarray]:
  """An episode of the redraw expert's form (module docstring) and its plan float[T, 3]."""
  rng = np.random.default_rng(seed)
  chunks = -(-steps // CHUNK)
  schedule = rng.uniform(-0.03, 0.03, (chunks, 3)).astype(np.float32)
  schedule[2] = schedule[1]                                  # no change at chunk 3
  plan = rng.uniform(-0.15, 0.15, (steps, 3)).astype(np.float32)
  compensated = np.zeros((steps, 3), np.float32)
  for j in range(1, chunks):
    compensated[j * CHUNK:(j + 1) * CHUNK] = schedule[j - 1]
  actions = np.zeros((steps, 7), np.float32)
  actions[:, :3] = plan - compensated
  actions[:, 6] = 1.0
  proprio = rng.normal(size=(steps, 7)).astype(np.float32)
  images = {c: rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
            for c in ("third_person", "wrist")}
  ep = Episode(images=images, proprio=proprio, actions=actions, instruction="put it there",
               perturbation={"family": "robot_calib_wide", "chunk_steps": CHUNK,
                             "bias_schedule": schedule.tolist()})
  return ep, plan


def _write(root, eps: list[Episode]) -> str:
  writer = store.DatasetWriter(str(root))
  writer.write_shard(0, eps)
  writer.finalize({})
  return str(root)


def test_the_plan_is_the_command_plus_the_bias_it_compensates():
  ep, plan = _redraw_episode(0)
  np.testing.assert_allclose(plan_oracle.plan_positions(ep), plan, atol=1e-6)
  bias = plan_oracle.compensated_bias(ep.perturbation, ep.num_steps)
  assert np.all(bias[:CHUNK] == 0)                           # chunk 0 compensates nothing
  np.testing.assert_array_equal(bias[CHUNK:2 * CHUNK], np.broadcast_to(
      np.asarray(ep.perturbation["bias_schedule"][0], np.float32), (CHUNK, 3)))
  # Past the schedule's end the last bias holds, as in expert.late_estimate.
  long = plan_oracle.compensated_bias(ep.perturbation, ep.num_steps + 25)
  np.testing.assert_array_equal(long[-1], np.asarray(ep.perturbation["bias_schedule"][-2], np.float32))


def test_the_plan_is_taken_from_the_targets_where_the_episode_has_them():
  ep, plan = _redraw_episode(3)
  noisy = dataclasses.replace(ep, targets=ep.actions.copy(), actions=ep.actions + 0.01)
  np.testing.assert_allclose(plan_oracle.plan_positions(noisy), plan, atol=1e-6)
  np.testing.assert_array_equal(noisy.target_actions, ep.actions)


def test_copies_differ_only_in_the_plan_dims():
  ep, plan = _redraw_episode(1)
  visible, blank = plan_oracle.with_plan(ep, True), plan_oracle.with_plan(ep, False)
  for copy in (visible, blank):
    assert copy.proprio.shape == (ep.num_steps, plan_oracle.PLAN.stop)
    np.testing.assert_array_equal(copy.proprio[:, :7], ep.proprio)
    np.testing.assert_array_equal(copy.actions, ep.actions)
  np.testing.assert_allclose(visible.proprio[:, plan_oracle.PLAN], plan, atol=1e-6)
  assert not blank.proprio[:, plan_oracle.PLAN].any()


def test_an_episode_without_a_schedule_is_refused_by_name():
  ep, _ = _redraw_episode(2)
  ep = dataclasses.replace(ep, perturbation={"family": "robot_calib_wide"})
  with pytest.raises(ValueError, match="shard_7 episode 3: no bias_schedule.*--bias-redraw"):
    plan_oracle.plan_positions(ep, "shard_7 episode 3")


def test_derive_holds_out_every_nth_episode_in_both_copies(tmp_path):
  eps = [_redraw_episode(s)[0] for s in range(7)]
  paths = plan_oracle.derive(_write(tmp_path / "src", eps), str(tmp_path / "out"), held_out_every=3)
  for copy in plan_oracle.COPIES:
    train, held = store.Dataset(paths[f"{copy}/train"]), store.Dataset(paths[f"{copy}/held_out"])
    assert (len(train), len(held)) == (4, 3)                  # held out: episodes 0, 3, 6
    for got, want in ((held.episode(1), eps[3]), (train.episode(0), eps[1])):
      np.testing.assert_array_equal(got.actions, want.actions)
      np.testing.assert_array_equal(got.images["wrist"], want.images["wrist"])
  np.testing.assert_allclose(store.Dataset(paths["visible/held_out"]).episode(2).proprio[:, 7:],
                             plan_oracle.plan_positions(eps[6]), atol=1e-6)


def test_derive_refuses_copies_of_another_dataset_or_split(tmp_path):
  src = _write(tmp_path / "src", [_redraw_episode(s)[0] for s in range(4)])
  plan_oracle.derive(src, str(tmp_path / "out"), held_out_every=2)
  plan_oracle.derive(src, str(tmp_path / "out"), held_out_every=2)        # reused as written
  with pytest.raises(ValueError, match="held_out_every=2, not of .* with 3; pass another --out"):
    plan_oracle.derive(src, str(tmp_path / "out"), held_out_every=3)


def test_scores_of_a_reader_a_planner_and_a_continuing_policy(tmp_path):
  eps = [_redraw_episode(s)[0] for s in range(6)]
  ds = store.Dataset(_write(tmp_path / "d", eps))
  windows = plan_oracle.grid_windows(ds, CHUNK)
  assert len(windows) == 6 * 5 and all(q % CHUNK == 0 for _, q in windows)
  truth = plan_oracle.truths(ds, windows, CHUNK)
  # Changes at chunks 1 (from nothing), 2 and 4 of every episode; chunk 3 repeats chunk 2's bias.
  assert truth["change"].sum() == 6 * 3
  reader = plan_oracle.score(truth["target"], truth)
  assert reader["rms_mm"] < 1e-3 and abs(reader["slope"] - 1) < 1e-5
  assert abs(reader["at_changes"]["slope"] - 1) < 1e-5 and abs(reader["at_changes"]["copy_slope"]) < 1e-5
  planner = plan_oracle.score(truth["plan"], truth)
  assert abs(planner["slope"]) < 1e-6 and abs(planner["rms_mm"] - planner["reactive_mm"]) < 1e-3
  last = np.where(np.isfinite(truth["last"]), truth["last"], truth["plan"])
  cont = plan_oracle.score(last, truth)["at_changes"]
  assert abs(cont["slope"] - 1) < 1e-5 and abs(cont["copy_slope"] - 1) < 1e-5
  assert abs(cont["rms_mm"] - cont["continue_mm"]) < 1e-3


@pytest.mark.parametrize("change, message", [
    ({"variant": "calib_reactive_k1"}, "needs a calibration variant with context"),
    ({"copies": ("visible", "shown")}, "unknown \\['shown'\\]"),
    ({"held_out_every": 1}, "--held-out-every must be >= 2"),
    ({"frames_per_batch": 30}, "not divisible by the variant's K=4"),
])
def test_bad_arguments_are_refused_with_the_fix(change, message):
  with pytest.raises(ValueError, match=message):
    plan_oracle.run(dataclasses.replace(plan_oracle.PlanOracleArgs(out="/nonexistent/x"), **change))


@pytest.mark.slow
def test_run_trains_both_copies_and_scores_the_held_out_windows(tmp_path):
  eps = [_redraw_episode(s, steps=60, size=16)[0] for s in range(6)]
  args = plan_oracle.PlanOracleArgs(
      data=_write(tmp_path / "src", eps), out=str(tmp_path / "out"), held_out_every=3, steps=2,
      frames_per_batch=32, train_flags=read_check.CPU_MODEL_FLAGS + " --data.num-workers 0")
  results = plan_oracle.run(args)
  for copy in plan_oracle.COPIES:
    r = results["copies"][copy][2]
    assert r["examples"] == 2 * 5 and np.isfinite(r["rms_mm"])
    assert r["at_changes"]["examples"] == 2 * 3
  assert "| visible | 2 |" in (tmp_path / "out" / "results.md").read_text()
  # Scoring again without training gives the same numbers from the same checkpoints.
  again = plan_oracle.run(dataclasses.replace(args, score_only=True, steps=1000))
  assert again["copies"]["blank"][2] == results["copies"]["blank"][2]


def test_score_only_refuses_a_run_without_checkpoints(tmp_path):
  eps = [_redraw_episode(s)[0] for s in range(4)]
  args = plan_oracle.PlanOracleArgs(data=_write(tmp_path / "src", eps), out=str(tmp_path / "out"),
                                    held_out_every=2, score_only=True)
  with pytest.raises(ValueError, match="--score-only: .* has no checkpoint; train it first"):
    plan_oracle.run(args)
