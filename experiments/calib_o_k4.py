"""Context of past observations only (K=4, context O).

Goal: Table 3a's O row: sees where it was, never what it commanded, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_o_k4 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_o_k4", "O", 4, **overrides)
