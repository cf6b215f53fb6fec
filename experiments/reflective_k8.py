"""Reflective VLA, K=8 full (O, A, O') context: the paper's main model.

Goal: the main result: in-context triplets recover camera and calibration shifts (paper Tables 1-3).
Expected figure: paper Table 3: 77.8% average on Camera / Camera^dagger / Rob. Calib^dagger (+4.7 over reactive).
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 32 x K=8
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train reflective_k8 --data.path data/suite
  reflective-jax train reflective_k8 --data.path data/suite --steps 200 --run-dir runs/reflective_k8_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("reflective_k8", "OAO'", 8, **overrides)
