"""Reflective VLA with K=4 (three past triplets).

Goal: context-length ablation, paper Table 3b (most of the gain, +3.6 points).
Expected figure: paper Table 3b: 76.7% average.
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 64 x K=4
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train k4 --data.path data/suite
  reflective-jax train k4 --data.path data/suite --steps 200 --run-dir runs/k4_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("k4", "OAO'", 4, **overrides)
