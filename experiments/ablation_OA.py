"""Context-composition ablation: past observations and actions, no consequences (K=8).

Goal: the matched history-only baseline: actions without their consequences recover little (Table 3a).
Expected figure: paper Table 3a: 73.8% average.
Hardware: one H100 (the `small` model, ~tens of M parameters, bf16); batch 32 x K=8
  = 256 supervised frames per step, like every member of the K family.
Launch:
  reflective-jax train ablation_OA --data.path data/suite
  reflective-jax train ablation_OA --data.path data/suite --steps 200 --run-dir runs/ablation_OA_smoke  # smoke
"""

from experiments import common


def get_config(**overrides):
  return common.family("ablation_OA", "OA", 8, **overrides)
