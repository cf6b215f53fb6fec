"""Reflective VLA, OAO' triplets (K=4) whose consequence token is paired with its command.

Goal: tell apart "the residual O' - A is not in the data" from "it is, but the model does
  not learn to subtract two tokens": ``ModelConfig.conseq_command`` feeds the chunk's last
  command into the consequence's proprio token (an MLP of [O', A_last]), so the residual
  is a function of one token's input. Same data, model size and budget as calib_oao_k4.
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oao_cmd_k4 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  model = dict(overrides.pop("model", {}) or {}, conseq_command=True)
  return calib_common.calib_family("calib_oao_cmd_k4", "OAO'", 4, model=model, **overrides)
