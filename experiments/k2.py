"""Reflective VLA with K=2 (one past (O, A, O') triplet).

Goal: context-length ablation, paper Table 3b.
Expected figure: paper Table 3b: 75.3% average (vs 73.1% at K=1).
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 128 x K=2
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train k2 --data.path data/suite
  reflective-jax train k2 --data.path data/suite --steps 200 --run-dir runs/k2_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("k2", "OAO'", 2, **overrides)
