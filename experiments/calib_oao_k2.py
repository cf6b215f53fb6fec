"""Reflective VLA with K=2 (one past triplet).

Goal: Table 3b's K=2 row, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oao_k2 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_oao_k2", "OAO'", 2, **overrides)
