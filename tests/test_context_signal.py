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
  assert "| blind -> compensating switch | 200 |" in context_signal.markdown(table)


def test_no_biased_windows_and_bad_chunk():
  table = context_signal.signal_table([_episode(np.random.default_rng(0), np.zeros(3))], CHUNK)
  assert table["switch"]["windows"] == 0 and np.isnan(table["other"]["copy_mm"])
  with pytest.raises(ValueError, match="--chunk must be >= 1"):
    context_signal.signal_table([], 0)


def test_command_reads_a_dataset_and_writes_the_table(tmp_path, capsys):
  rng = np.random.default_rng(1)
  eps = [_episode(rng, rng.uniform(-0.03, 0.03, 3)) for _ in range(4)]
  w = store.DatasetWriter(str(tmp_path / "ds"))
  w.write_shard(0, eps)
  w.finalize({})
  out = tmp_path / "signal.json"
  context_signal.main(["--data", str(tmp_path / "ds"), "--chunk", str(CHUNK), "--out", str(out)])
  saved = json.loads(out.read_text())
  assert saved["chunk"] == CHUNK and saved["switch"] == context_signal.signal_table(eps, CHUNK)["switch"]
  assert "| blind -> compensating switch | 4 |" in capsys.readouterr().out
