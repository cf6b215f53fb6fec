"""Reactive baseline (pi0.5-style, K=1): the current observation only.

Goal: the matched reactive baseline of every Reflective VLA comparison (paper Tables 1-3, pi0.5^dagger).
Expected figure: paper Table 3 row 'Reactive (no history)': 73.1% average on Camera / Camera^dagger / Rob. Calib^dagger.
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 256 x K=1
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train reactive_k1 --data.path data/suite
  reflective-jax train reactive_k1 --data.path data/suite --steps 200 --run-dir runs/reactive_k1_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("reactive_k1", "none", 1, **overrides)
