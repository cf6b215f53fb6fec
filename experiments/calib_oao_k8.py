"""Reflective VLA with K=8 (seven past triplets).

Goal: Table 3b's K=8 row, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oao_k8 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_oao_k8", "OAO'", 8, **overrides)
