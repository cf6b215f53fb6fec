"""Reflective VLA, OAO' triplets (K=4), on position actions relative to the chunk's proprio.

Goal: tell apart "the context's commands are copied because they are absolute" from "the
  model does not read consequences at all": with ``data.relative_action_dims = (0, 1, 2)``
  (openpi's DeltaActions) every use of a context command must pass through the proprio it
  was issued at, so the feature A - O that carries the bias is one the model has to build.
  Copying the last command is still the same function in either space; only the inductive
  bias changes. Same data, model size and budget as calib_oao_k4; paired against
  calib_reactive_rel_k1.
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oao_rel_k4 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  return calib_common.calib_family("calib_oao_rel_k4", "OAO'", 4, relative_actions=True, **overrides)
