"""Context-composition ablation: past observations only (K=8, no actions or consequences).

Goal: show that history alone does not help (paper Table 3a, row O).
Expected figure: paper Table 3a: 72.3% average (slightly below reactive).
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 32 x K=8
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train ablation_O --data.path data/suite
  reflective-jax train ablation_O --data.path data/suite --steps 200 --run-dir runs/ablation_O_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("ablation_O", "O", 8, **overrides)
