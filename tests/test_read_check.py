"""experiments/read_check.py: its synthetic episodes hide the offset from every single
frame and show it exactly in every consequence, the packed batches the model trains on
keep that, and its scores give known answers for a reader, a reactive and a continuing
policy."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import read_check
from reflective_jax.data import pipeline
from reflective_jax.data import stats as stats_lib
from reflective_jax.model.batch import Batch
from reflective_jax.model.configs import get_config, with_context

ARGS = read_check.ReadCheckArgs(episodes=8, steps_per_episode=40, image_size=16)


def _episode(seed, bias_m, hold=1, redraw=0.0, noise=0.0):
  return read_check.synthetic_episode(np.random.default_rng(seed), 40, hold, bias_m, 0.15, 16,
                                      redraw, noise)[0]


def test_one_frame_never_shows_the_offset_and_every_consequence_shows_it_exactly():
  biased, unbiased = _episode(3, 0.03), _episode(3, 0.0)
  bias = np.asarray(biased.perturbation["bias"])
  assert np.abs(bias).max() > 1e-3 and np.abs(bias).max() <= 0.03
  # The same draws with and without the offset: everything a frame shows is identical.
  np.testing.assert_array_equal(biased.proprio, unbiased.proprio)
  np.testing.assert_array_equal(biased.images["third_person"], unbiased.images["third_person"])
  np.testing.assert_allclose(biased.actions[:, :3] - unbiased.actions[:, :3],
                             np.broadcast_to(bias, (40, 3)), atol=1e-6)
  # Command minus the achieved position one step later is the offset, at every step.
  np.testing.assert_allclose(biased.actions[:-1, :3] - biased.proprio[1:, :3],
                             np.broadcast_to(bias, (39, 3)), atol=1e-6)
  # The command is the goal the frame shows plus the offset.
  np.testing.assert_allclose(biased.actions[:, :3] - biased.proprio[:, 3:6],
                             np.broadcast_to(bias, (40, 3)), atol=1e-6)


@pytest.mark.parametrize("hold", [1, 5])
def test_goals_hold_at_most_goal_hold_steps(hold):
  goals = _episode(4, 0.03, hold).proprio[:, 3:6]
  changes = np.flatnonzero(np.any(np.diff(goals, axis=0) != 0, axis=1)) + 1
  runs = np.diff(np.concatenate([[0], changes, [40]]))
  assert runs.max() <= hold
  if hold == 1:
    assert len(changes) == 39


def test_with_redraws_the_command_compensates_what_the_last_consequence_showed():
  ep, goals = read_check.synthetic_episode(np.random.default_rng(5), 40, 30, 0.03, 0.15, 16, 0.25)
  assert ep.perturbation["redraws"] >= 3
  np.testing.assert_array_equal(ep.proprio[:, 3:6], goals)
  residual = ep.actions[:-1, :3] - ep.proprio[1:, :3]             # b_t, the offset at step t
  compensated = ep.actions[:, :3] - goals                           # what command t corrects
  np.testing.assert_allclose(compensated[0], ep.perturbation["bias"], atol=1e-6)
  # One step late: command t compensates b_{t-1}, what the consequence before it showed.
  np.testing.assert_allclose(compensated[1:], residual, atol=1e-6)
  changed = np.any(np.abs(np.diff(residual, axis=0)) > 1e-6, axis=1)
  # Every redraw at steps 1..38 shows (one at the last step, 39, has no consequence).
  assert changed.sum() in (ep.perturbation["redraws"], ep.perturbation["redraws"] - 1)
  # Right after a change, the last command misses the target by the change; the read does not.
  after = np.flatnonzero(changed) + 2                               # the step after a redraw
  after = after[np.all(goals[after] == goals[after - 1], axis=1)]    # where the goal held
  assert len(after) >= 2
  miss = ep.actions[after - 1, :3] - ep.actions[after, :3]
  np.testing.assert_allclose(miss, residual[after - 2] - residual[after - 1], atol=1e-6)
  assert np.abs(miss).max() > 1e-3


def test_block_redraws_are_compensated_one_block_late_from_a_blind_start():
  block = 10
  ep, goals = read_check.synthetic_episode(np.random.default_rng(8), 60, 30, 0.03, 0.15, 16, 0.5,
                                           redraw_every=block)
  assert ep.perturbation["blind_steps"] == block and ep.perturbation["redraws"] >= 1
  residual = ep.actions[:-1, :3] - ep.proprio[1:, :3]             # b_t at steps 0..58
  offsets = residual[::block]                                       # one per block
  # The offset changes only at block starts.
  np.testing.assert_allclose(residual, np.repeat(offsets, block, 0)[:59], atol=1e-6)
  assert np.any(np.abs(np.diff(offsets, axis=0)) > 1e-3)
  compensated = ep.actions[:, :3] - goals
  np.testing.assert_allclose(compensated[:block], 0.0, atol=1e-7)  # block 0: bias-blind
  np.testing.assert_allclose(compensated[block:], np.repeat(offsets[:-1], block, 0), atol=1e-6)
  # On the grid the last consequence gives the whole chunk's compensation; continuing the
  # last command misses at block 1 and after every change.
  starts = np.arange(block, 60, block)
  for t in starts:
    np.testing.assert_allclose(compensated[t:t + block], np.broadcast_to(residual[t - 1], (block, 3)),
                               atol=1e-6)
  assert np.abs(compensated[block] - compensated[block - 1]).max() > 1e-3
  # A constant offset with blocks: one blind block, then compensated.
  const, g = read_check.synthetic_episode(np.random.default_rng(9), 40, 30, 0.03, 0.15, 16,
                                          redraw_every=block)
  np.testing.assert_allclose((const.actions[:, :3] - g)[block:],
                             np.broadcast_to(const.perturbation["bias"], (30, 3)), atol=1e-6)


def test_goal_noise_changes_only_the_goal_the_proprio_shows():
  noisy, exact = _episode(6, 0.03, hold=5, noise=0.02), _episode(6, 0.03, hold=5)
  np.testing.assert_array_equal(noisy.actions, exact.actions)
  np.testing.assert_array_equal(noisy.proprio[:, :3], exact.proprio[:, :3])
  error = noisy.proprio[:, 3:6] - exact.proprio[:, 3:6]
  assert 0.01 < error.std() < 0.03 and abs(error.mean()) < 0.01


def test_the_goal_image_places_the_goal_below_a_pixel():
  goals = np.random.default_rng(0).uniform(-0.15, 0.15, (64, 3)).astype(np.float32)
  image = read_check.goal_image(goals, 0.15, 16).astype(np.float32)
  assert image.shape == (64, 16, 16, 3) and np.all(image[..., 2] == 0)
  grid = np.arange(16, dtype=np.float32)
  centre = lambda w: (w * grid).sum(1) / w.sum(1)                # intensity-weighted centre
  to_m = lambda px: (px / 15 * 2 - 1) * 0.15
  red, green = image[..., 0], image[..., 1]
  inside = np.all(np.abs(goals) < 0.1, axis=1)                    # spots 2.5 px from the edge
  decoded = np.stack([to_m(centre(red.sum(1))), to_m(centre(red.sum(2))),
                      to_m(centre(green.sum(2)))], 1)
  pixel = 0.3 / 15
  assert np.abs(decoded - goals)[inside].max() < 0.1 * pixel      # far below one pixel
  assert np.abs(to_m(centre(green.sum(1))) - goals[:, 0])[inside].max() < 0.1 * pixel


@pytest.mark.parametrize("change", [dict(goal_m=0.0), dict(spot_px=0.0), dict(image_size=1)])
def test_the_goal_image_names_a_range_size_or_spot_that_draws_nothing(change):
  kwargs = dict(goal_m=0.15, image_size=16, spot_px=1.0) | change
  with pytest.raises(ValueError, match=r"goal_image needs goal_m > 0, spot_px > 0 and image_size >= 2"):
    read_check.goal_image(np.zeros((2, 3), np.float32), **kwargs)


def test_with_the_goal_in_the_image_the_proprio_never_shows_it():
  rng = lambda: np.random.default_rng(7)
  drawn, goals = read_check.synthetic_episode(rng(), 40, 5, 0.03, 0.15, 16, 0.25,
                                              redraw_every=10, goal_in_image=True)
  given, _ = read_check.synthetic_episode(rng(), 40, 5, 0.03, 0.15, 16, 0.25, redraw_every=10)
  unbiased, _ = read_check.synthetic_episode(rng(), 40, 5, 0.0, 0.15, 16, 0.25, redraw_every=10,
                                             goal_in_image=True)
  np.testing.assert_array_equal(drawn.actions, given.actions)
  np.testing.assert_array_equal(drawn.proprio[:, :3], given.proprio[:, :3])
  assert np.all(drawn.proprio[:, 3:6] == 0)
  np.testing.assert_array_equal(drawn.images["third_person"],
                                read_check.goal_image(goals, 0.15, 16))
  # The image shows the goal only: an episode without the offset draws the same pixels.
  np.testing.assert_array_equal(drawn.images["third_person"], unbiased.images["third_person"])


def test_the_clean_copy_has_the_same_windows_and_the_true_goals(tmp_path):
  args = dataclasses.replace(ARGS, goal_noise_m=0.02, bias_redraw=0.25, goal_hold=10)
  data = read_check.write_dataset(str(tmp_path / "noisy"), 8, 0, args, str(tmp_path / "clean"))
  cfg = with_context(get_config("tiny", image_size=16, cameras=(read_check.CAMERA,)), "OAO'", 4)
  dcfg = pipeline.DataConfig(path=data, batch_size=8, max_gap=0, allow_short_episodes=True)
  norm = pipeline.norm_stats_for(dcfg, cfg)
  make = lambda path: pipeline.make_dataset(dcfg.replace(path=path), cfg, shard_index=0,
                                            shard_count=1, norm_stats=norm)
  noisy, clean = Batch(**make(data)[0]), Batch(**make(str(tmp_path / "clean"))[0])
  np.testing.assert_array_equal(noisy.targets, clean.targets)
  np.testing.assert_array_equal(noisy.actions, clean.actions)
  prop = lambda b: stats_lib.unnormalize(b.proprio[:, -1, :7], norm.proprio)
  act = lambda x: stats_lib.unnormalize(x[..., :7], norm.actions)
  np.testing.assert_array_equal(prop(noisy)[:, :3], prop(clean)[:, :3])
  assert np.abs(prop(noisy)[:, 3:6] - prop(clean)[:, 3:6]).max() > 5e-3
  # The true goal plus the last consequence's residual is the target (the read is exact).
  valid = noisy.frame_valid[:, -2]
  assert valid.any()
  residual = act(noisy.actions[:, -2])[:, -1, :3] - stats_lib.unnormalize(
      noisy.conseq_proprio[:, -2, :7], norm.proprio)[:, :3]
  target = act(noisy.targets[:, -1])[:, 0, :3]
  np.testing.assert_allclose((prop(clean)[:, 3:6] + residual)[valid], target[valid], atol=3e-4)


def test_packed_batches_keep_the_offset_in_the_consequence(tmp_path):
  data = read_check.write_dataset(str(tmp_path / "data"), 8, 0, ARGS)
  cfg = with_context(get_config("tiny", image_size=16, cameras=(read_check.CAMERA,)), "OAO'", 4)
  dcfg = pipeline.DataConfig(path=data, batch_size=4, max_gap=0, allow_short_episodes=True)
  ds = pipeline.make_dataset(dcfg, cfg, shard_index=0, shard_count=1)
  norm = pipeline.norm_stats_for(dcfg, cfg)
  batch = Batch(**ds[0])
  act = lambda x: stats_lib.unnormalize(x[..., :7], norm.actions)
  prop = lambda x: stats_lib.unnormalize(x[..., :7], norm.proprio)
  target = act(batch.targets[:, -1])[:, 0, :3]
  bias = target - prop(batch.proprio[:, -1])[:, 3:6]
  valid = batch.frame_valid[:, -2]
  assert valid.any()
  residual = act(batch.actions[:, -2])[:, -1, :3] - prop(batch.conseq_proprio[:, -2])[:, :3]
  np.testing.assert_allclose(residual[valid], bias[valid], atol=2e-4)


def test_scores_of_a_reader_a_reactive_and_a_continuing_policy():
  rng = np.random.default_rng(0)
  goal = rng.uniform(-0.15, 0.15, (400, 3))
  bias = rng.uniform(-0.03, 0.03, (400, 3))
  target, last = goal + bias, rng.uniform(-0.15, 0.15, (400, 3)) + bias
  reader = read_check.score(target, target, goal, last)
  assert reader["rms_mm"] == pytest.approx(0.0, abs=1e-6) and reader["slope"] == pytest.approx(1.0)
  reactive = read_check.score(goal, target, goal, last)
  assert reactive["slope"] == pytest.approx(0.0)
  assert reactive["rms_mm"] == pytest.approx(reactive["reactive_mm"])
  assert reactive["reactive_mm"] == pytest.approx(30 / np.sqrt(3), rel=0.1)   # U(+-30 mm)
  half = read_check.score(goal + bias / 2, target, goal, None)
  assert half["slope"] == pytest.approx(0.5) and "continue_mm" not in half
  assert reader["continue_mm"] > 5 * reader["reactive_mm"]           # a fresh goal every step
  jumps = reader["at_jumps"]
  assert jumps["examples"] == 400
  assert jumps["slope"] == pytest.approx(1.0) and jumps["copy_slope"] == pytest.approx(0.0, abs=1e-9)
  guess = read_check.score(goal, target, goal, last)["at_jumps"]
  assert guess["slope"] == pytest.approx(0.0, abs=1e-9) and guess["copy_slope"] == pytest.approx(0.0, abs=1e-9)


def test_continuing_scores_like_a_reader_where_goals_hold_and_not_at_jumps():
  rng = np.random.default_rng(1)
  goal = rng.uniform(-0.15, 0.15, (400, 3))
  bias = rng.uniform(-0.03, 0.03, (400, 3))
  target = goal + bias
  jumped = np.arange(400) % 4 == 0
  previous_goal = np.where(jumped[:, None], rng.uniform(-0.15, 0.15, (400, 3)), goal)
  last = previous_goal + bias
  last[1] = np.nan                                                   # a padded context frame
  cont = read_check.score(np.where(np.isnan(last), goal, last), target, goal, last)
  assert cont["at_jumps"]["examples"] == 100
  held = ~jumped & np.all(np.isfinite(last), axis=1)
  assert read_check.score(last[held], target[held], goal[held], None)["slope"] == pytest.approx(1.0)
  assert cont["at_jumps"]["slope"] == pytest.approx(1.0)
  assert cont["at_jumps"]["copy_slope"] == pytest.approx(1.0)       # it carries the jump
  assert cont["at_jumps"]["rms_mm"] > 3 * cont["reactive_mm"]        # no better than guessing


@pytest.mark.parametrize("change, message", [
    (dict(variants=("calib_oao_k5",)), r"--variants: unknown \['calib_oao_k5'\]; valid: .*calib_oao_k4"),
    (dict(frames_per_batch=30), r"--frames-per-batch 30 is not divisible by K=4 of calib_oao_k4"),
    (dict(goal_hold=0), r"--goal-hold must be >= 1, got 0"),
    (dict(episodes=2), r"--episodes must be >= 4, got 2"),
    (dict(bias_redraw=1.5), r"--bias-redraw must be a probability in \[0, 1\], got 1.5"),
    (dict(goal_noise_m=-0.01), r"--goal-noise-m must be >= 0 \(a std in metres\), got -0.01"),
    (dict(redraw_every=0), r"--redraw-every must be >= 1, got 0"),
    (dict(held_out_episodes=-1), r"--held-out-episodes must be >= 0, got -1"),
    (dict(redraw_every=40), r"--redraw-every 40 leaves no step after the first block"),
])
def test_bad_arguments_are_named_with_the_fix(change, message):
  with pytest.raises(ValueError, match=message):
    read_check.run(dataclasses.replace(ARGS, out="/nonexistent/never-written", **change))


@pytest.mark.slow
def test_run_trains_scores_and_writes_the_table(tmp_path):
  args = dataclasses.replace(ARGS, out=str(tmp_path), variants=("calib_oao_k4",), steps=2,
                             eval_examples=8, frames_per_batch=32, bias_redraw=0.25,
                             goal_noise_m=0.02, held_out_episodes=3,
                             train_flags=read_check.CPU_MODEL_FLAGS + " --data.num-workers 0")
  results = read_check.run(args)
  r = results["variants"]["calib_oao_k4"]
  assert r["examples"] == 8 and np.isfinite(r["rms_mm"]) and "continue_mm" in r
  assert "| calib_oao_k4 |" in (tmp_path / "results.md").read_text()
  assert (tmp_path / "held_out_clean").is_dir()                   # scored against true goals
  index = json.loads((tmp_path / "held_out" / "index.json").read_text())
  assert sum(s["num_episodes"] for s in index["shards"]) == 3     # --held-out-episodes, not a quarter
