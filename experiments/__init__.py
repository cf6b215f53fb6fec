"""Named training experiments: one small module per experiment, each with a docstring
(goal, expected figure, hardware, launch command) and ``get_config(**overrides) ->
TrainConfig``. ``reflective-jax train NAME`` runs one; ``reflective-jax train --help``
lists them.

The K family (``reactive_k1``, ``k2``, ``k4``, ``reflective_k8``, ``ablation_O``,
``ablation_OA``) shares ``common.family`` (model ``small``, data, steps, optimizer) and
differs only in K and the context ablation, at a matched budget of supervised frames:
batch size x K = 256 for every member (the paper's 8 GPUs x 32 at K=1 and x 4 at K=8).
"""

from __future__ import annotations

import importlib

EXPERIMENTS = ("tiny_demo", "reactive_k1", "k2", "k4", "reflective_k8", "ablation_O",
               "ablation_OA", "base_pi05", "calib_reactive_k1", "calib_o_k4", "calib_oa_k4",
               "calib_oao_k4", "calib_oao_k2", "calib_oao_k8", "calib_oao_cmd_k4",
               "calib_reactive_rel_k1", "calib_oao_rel_k4")


def get_experiment(name: str):
  """The ``get_config`` function of experiment ``name``; unknown names list the valid ones."""
  if name not in EXPERIMENTS:
    raise KeyError(f"unknown experiment {name!r}; valid: {', '.join(EXPERIMENTS)}")
  return importlib.import_module(f"experiments.{name}").get_config


def summary(name: str) -> str:
  doc = importlib.import_module(f"experiments.{name}").__doc__ or ""
  return doc.strip().splitlines()[0] if doc.strip() else ""
