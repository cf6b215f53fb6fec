"""Reactive baseline (K=1) on position actions relative to the current proprio.

Goal: the floor of calib_oao_rel_k4 in its own action space: it cannot infer the hidden
  bias by construction, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_reactive_rel_k1 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_reactive_rel_k1", "none", 1, relative_actions=True, **overrides)
