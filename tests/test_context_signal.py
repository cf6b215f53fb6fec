"""experiments/context_signal.py on synthetic episodes whose answer is known: the
achieved pose follows the last command plus the bias exactly, the expert compensates from
its ``blind_steps`` on, and each chunk's executed commands carry one exploration offset."""

import numpy as np
import pytest

import json

from experiments import context_signal
from reflective_jax.data import store
from reflective_jax.data.episode import Episode

CHUNK, STEPS, BLIND, NOISE = 10, 40, 20, 0.004


def _episode(rng, bias, noise=NOISE):
  plan = np.zeros((STEPS, 7), np.float32)
  plan[:, :3] = np.linspace(0.0, 0.1, STEPS)[:, None]                # 2.6 mm per step
  targets = plan.copy()
  targets[BLIND:, :3] -= bias                                        # compensating from BLIND on
  offsets = np.repeat(rng.normal(0.0, noise, (STEPS // CHUNK, 3)), CHUNK, 0)
  actions = targets.copy()
  actions[:, :3] += offsets
  proprio = np.zeros_like(actions)
  proprio[1:, :3] = actions[:-1, :3] + bias                          # achieved = last command + t_b
  return Episode(images={"wrist": np.zeros((STEPS, 2, 2, 3), np.uint8)}, proprio=proprio,
                 actions=actions, targets=targets, instruction="",
                 perturbation={"bias_pos": bias.tolist(), "blind_steps": BLIND})


def test_the_consequence_pays_only_at_the_switch():
  rng = np.random.default_rng(0)
  biased = [_episode(rng, rng.uniform(-0.03, 0.03, 3)) for _ in range(200)]
  unbiased = [_episode(rng, np.zeros(3))] * 5                        # skipped
  table = context_signal.signal_table(biased + unbiased, CHUNK)
  sw, other = table["switch"], table["other"]
  assert sw["windows"] == 200 and other["windows"] == 2 * 200        # t = 10 and 30; t = 40 has no chunk
  assert sw["fidelity_mm"] == pytest.approx(0.0, abs=1e-3) and other["fidelity_mm"] == pytest.approx(0.0, abs=1e-3)
  # Elsewhere the copy's error (about the mean step) is the last chunk's offset, which
  # O' - A does not show.
  assert other["copy_mm"] == pytest.approx(NOISE * 1000, rel=0.15)
  assert other["read_mm"] == pytest.approx(other["copy_mm"], rel=0.05)
  # At the switch the copy also misses the bias (rms 17 mm); the read removes it.
  assert sw["copy_mm"] > 3 * sw["read_mm"] and sw["read_mm"] == pytest.approx(NOISE * 1000, rel=0.15)
  assert "| switches of the compensated bias | 200 |" in context_signal.markdown(table)


def test_no_biased_windows_and_bad_chunk():
  table = context_signal.signal_table([_episode(np.random.default_rng(0), np.zeros(3))], CHUNK)
  assert table["switch"]["windows"] == 0 and np.isnan(table["other"]["copy_mm"])
  with pytest.raises(ValueError, match="--chunk must be >= 1"):
    context_signal.signal_table([], 0)


def test_command_reads_a_dataset_and_writes_the_table(tmp_path, capsys):
  rng = np.random.default_rng(1)
  eps = [_episode(rng, rng.uniform(-0.03, 0.03, 3)) for _ in range(4)]
  out = tmp_path / "signal.json"
  context_signal.main(["--data", _write_dataset(tmp_path / "ds", eps), "--chunk", str(CHUNK),
                       "--out", str(out)])
  saved = json.loads(out.read_text())
  assert saved["chunk"] == CHUNK and saved["switch"] == context_signal.signal_table(eps, CHUNK)["switch"]
  assert "| switches of the compensated bias | 4 |" in capsys.readouterr().out


def _late_episode(rng, schedule, noise=NOISE):
  """The achieved pose follows the last command plus the bias of its chunk; the expert
  compensates one chunk late (chunk j's commands subtract chunk j-1's bias)."""
  steps = CHUNK * len(schedule)
  plan = np.zeros((steps, 7), np.float32)
  plan[:, :3] = np.linspace(0.0, 0.1, steps)[:, None]
  estimate = np.concatenate([np.zeros((1, 3)), schedule[:-1]])
  targets = plan.copy()
  targets[:, :3] -= np.repeat(estimate, CHUNK, 0)
  actions = targets.copy()
  actions[:, :3] += np.repeat(rng.normal(0.0, noise, (len(schedule), 3)), CHUNK, 0)
  proprio = np.zeros_like(actions)
  proprio[1:, :3] = actions[:-1, :3] + np.repeat(schedule, CHUNK, 0)[:-1]
  return Episode(images={"wrist": np.zeros((steps, 2, 2, 3), np.uint8)}, proprio=proprio,
                 actions=actions, targets=targets, instruction="",
                 perturbation={"bias_pos": schedule[0].tolist(), "bias_schedule": schedule.tolist(),
                               "chunk_steps": CHUNK})


def _late_episodes(rng, n):
  """``n`` six-chunk late-compensation episodes whose bias is kept at each later boundary
  with probability 0.6 and redrawn otherwise."""
  eps = []
  for _ in range(n):
    s = rng.uniform(-0.03, 0.03, (6, 3))
    for j in range(1, 6):
      s[j] = s[j - 1] if rng.random() < 0.6 else s[j]
    eps.append(_late_episode(rng, s))
  return eps


def _write_dataset(root, episodes):
  w = store.DatasetWriter(str(root))
  w.write_shard(0, episodes)
  w.finalize({})
  return str(root)


def test_redrawn_biases_make_every_change_a_switch_the_last_two_consequences_explain():
  rng = np.random.default_rng(2)
  eps, switches = [], 0
  for _ in range(200):
    s = rng.uniform(-0.03, 0.03, (6, 3))
    keep = rng.random(6) < 0.6                                       # no redraw at these boundaries
    for j in range(1, 6):
      s[j] = s[j - 1] if keep[j] else s[j]
    eps.append(_late_episode(rng, s))
    switches += 1 + int(np.sum(~keep[1:5]))                          # t = C, and redraws before the last chunk
  table = context_signal.signal_table(eps, CHUNK)
  sw, other = table["switch"], table["other"]
  assert sw["windows"] == switches and sw["windows"] + other["windows"] == 5 * 200
  assert sw["fidelity_mm"] == pytest.approx(0.0, abs=1e-3)
  # A change of the compensated bias moves the next target by the change: the copy misses
  # it, the last consequence alone explains the first switch, the last two every switch.
  assert sw["copy_mm"] > 3 * sw["read2_mm"] and sw["read2_mm"] < 0.8 * sw["read_mm"]
  assert sw["read2_mm"] == pytest.approx(NOISE * 1000, rel=0.15)
  assert other["read2_mm"] == pytest.approx(other["copy_mm"], rel=0.05)
  with pytest.raises(ValueError, match="pass --chunk 10"):
    context_signal.signal_table(eps[:1], 5)


def test_off_the_chunk_grid_the_first_target_never_needs_the_consequence():
  # Query steps at every step (the training sampler's default): only those on the grid
  # t = C, 2C, ... see the compensated bias change at their first target; off the grid
  # the change falls later in the target chunk, and copying the last command is as good
  # as any read for the first target.
  eps = _late_episodes(np.random.default_rng(3), 100)
  table = context_signal.phase_table(eps, CHUNK)
  grid_switch, grid, off_first, off_switch, off = (table[n] for n in context_signal.PHASES)
  assert off_first["windows"] == 0                                   # the executed commands are the targets
  # On the grid: t = 10, 20, 30, 40 of 60 steps (the boundary table's t = 50 has its
  # consequence at step 60, past the episode, so the sampler never draws it).
  assert grid_switch["windows"] + grid["windows"] == 4 * 100
  assert 100 < grid_switch["windows"] < context_signal.signal_table(eps, CHUNK)["switch"]["windows"]
  assert off_switch["windows"] + off["windows"] == (60 - 2 * CHUNK - 4) * 100
  assert sum(r["share"] for r in table.values()) == pytest.approx(1.0)
  assert grid_switch["copy_mm"] > 3 * grid_switch["read2_mm"]
  for row in (off_switch, off):
    assert row["copy_mm"] == pytest.approx(NOISE * 1000, rel=0.2)
    assert row["read2_mm"] == pytest.approx(row["copy_mm"], rel=0.05)
  assert "| off the grid, switch later in the target chunk |" in context_signal.phase_markdown(table)
  with pytest.raises(ValueError, match="--chunk must be >= 1"):
    context_signal.phase_table([], 0)


def _mixed_episode(rng, bias, blind_chunks):
  """A constant bias; the targets compensate it at every step, the executed commands of
  the chunks ``blind_chunks`` do not (``generate --blind-mix``)."""
  plan = np.zeros((STEPS, 7), np.float32)
  plan[:, :3] = np.linspace(0.0, 0.1, STEPS)[:, None]
  targets = plan.copy()
  targets[:, :3] -= bias
  blind = np.concatenate([np.arange(j * CHUNK, (j + 1) * CHUNK) for j in blind_chunks] or [[]]).astype(int)
  actions = targets.copy()
  actions[blind, :3] += bias
  actions[:, :3] += np.repeat(rng.normal(0.0, NOISE, (STEPS // CHUNK, 3)), CHUNK, 0)
  proprio = np.zeros_like(actions)
  proprio[1:, :3] = actions[:-1, :3] + bias
  return Episode(images={"wrist": np.zeros((STEPS, 2, 2, 3), np.uint8)}, proprio=proprio,
                 actions=actions, targets=targets, instruction="",
                 perturbation={"bias_pos": bias.tolist(), "blind_mix": 0.5,
                               "executed_blind": blind.tolist()})


def test_blind_executed_chunks_make_a_switch_at_every_step_after_them():
  # After a bias-blind chunk the first target compensates what its last command did not,
  # on the grid and off it: copying misses by the bias, the last consequence removes it.
  rng = np.random.default_rng(4)
  eps, after_blind, sampled, inside = [], 0, 0, 0
  for _ in range(200):
    chunks = [j for j in range(STEPS // CHUNK) if rng.random() < 0.5]
    eps.append(_mixed_episode(rng, rng.uniform(-0.03, 0.03, 3), chunks))
    after_blind += sum(j in chunks for j in (0, 1, 2))               # boundaries t = 10, 20, 30
    sampled += sum(j in chunks for j in (0, 1))                      # the query steps t = 10, 20
    inside += sum(j in chunks for j in (1, 2))                       # t = 11..19, 21..29 after t - 1 in them
  table = context_signal.signal_table(eps, CHUNK)
  assert table["switch"]["windows"] == after_blind
  assert table["switch"]["copy_mm"] > 3 * table["switch"]["read_mm"]
  assert table["switch"]["read_mm"] == pytest.approx(NOISE * 1000, rel=0.2)
  phases = context_signal.phase_table(eps, CHUNK)
  grid_switch, grid, off_first, off_later, off = (phases[n] for n in context_signal.PHASES)
  assert grid_switch["windows"] == sampled and grid["windows"] == 2 * 200 - sampled
  assert off_first["windows"] == 9 * inside and off_later["windows"] == 0
  for row in (grid_switch, off_first):
    assert row["copy_mm"] > 3 * row["read_mm"], row
  assert "| off the grid, switch at the first target |" in context_signal.phase_markdown(phases)


def test_pooled_reads_tell_a_switch_the_context_shows_from_one_it_hides():
  # One read fitted over every window sees only the commands and consequences. With late
  # compensation the last two consequences show every switch: on the grid the pooled
  # read is as good as the one fitted on the switches alone. After a bias-blind chunk the
  # consequence shows the same bias as after a compensating one, so no read of it finds
  # the switches: the pooled read, one coefficient for blind and compensating chunks
  # alike, removes only part of the bias there.
  rng = np.random.default_rng(5)
  late = _late_episodes(rng, 150)
  grid = context_signal.phase_table(late, CHUNK, query_stride=CHUNK)
  switch, other = grid[context_signal.PHASES[0]], grid[context_signal.PHASES[1]]
  assert all(grid[n]["windows"] == 0 for n in context_signal.PHASES[2:])
  assert switch["windows"] + other["windows"] == 4 * 150
  assert switch["pooled_read2_mm"] == pytest.approx(NOISE * 1000, rel=0.2)
  assert switch["pooled_copy_mm"] > 3 * switch["pooled_read2_mm"]
  assert switch["pooled_read2_mm"] < 1.1 * switch["read2_mm"]
  mixed = [_mixed_episode(rng, rng.uniform(-0.03, 0.03, 3),
                          [j for j in range(STEPS // CHUNK) if rng.random() < 0.5]) for _ in range(300)]
  phases = context_signal.phase_table(mixed, CHUNK)
  for name in (context_signal.PHASES[0], context_signal.PHASES[2]):
    row = phases[name]
    assert row["copy_mm"] > 3 * row["read_mm"]                       # the row's own fit knows the row
    assert row["pooled_read2_mm"] > 2 * row["read2_mm"], row         # the context alone does not
    assert row["pooled_read2_mm"] > 0.4 * row["pooled_copy_mm"], row
  with pytest.raises(ValueError, match="--query-stride must be >= 1"):
    context_signal.phase_table(mixed, CHUNK, query_stride=0)


def test_command_writes_one_phase_table_per_query_stride(tmp_path, capsys):
  rng = np.random.default_rng(6)
  eps = [_mixed_episode(rng, rng.uniform(-0.03, 0.03, 3), [0, 2]) for _ in range(3)]
  out = tmp_path / "signal.json"
  context_signal.main(["--data", _write_dataset(tmp_path / "ds", eps), "--query-stride", "1", "10",
                       "--out", str(out)])
  saved = json.loads(out.read_text())
  assert set(saved["phases_by_query_stride"]) == {"1", "10"}
  assert saved["phases_by_query_stride"]["10"] == json.loads(json.dumps(
      context_signal.phase_table(eps, CHUNK, 10)))
  assert saved["phases"] == saved["phases_by_query_stride"]["1"]
  assert "query stride 10:" in capsys.readouterr().out
