"""Context of observations and actions (K=4, context OA).

Goal: Table 3a's OA row, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oa_k4 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_oa_k4", "OA", 4, **overrides)
