"""Reflective VLA with K=8 (seven past triplets).

Goal: Table 3b's K=8 row, on the identifiable calibration suite (`reflective-jax eval --suite calib`).
Budget: experiments/calib_common.py (the reduced model, 3,000 steps, 256 frames per step).
Remat on (the same arithmetic, recomputed in the backward): XLA's memory analysis of the
train step at batch 62 gives 18.4 GiB of temporaries without it against 3.9 GiB with it
(CPU backend, jax 0.10.2, 2026-12-21; K=4 at batch 81: 8.2 GiB), and without it the run
ran out of memory beside one other run on one H200 (2026-12-21).
Launch (data first: see experiments/calib_tables.py, which runs the whole family):
  reflective-jax train calib_oao_k8 --data.path data/calib
"""

from experiments import calib_common


def get_config(**overrides):
  model = overrides.pop("model", {})
  if isinstance(model, dict):
    model = {"remat": True, **model}
  return calib_common.calib_family("calib_oao_k8", "OAO'", 8, model=model, **overrides)
