"""The MJX tabletop suite: scene, renderer, tasks, perturbations, expert.

Action and proprio: float32[7] = absolute end-effector position (3, metres, world
frame), rotation (3, axis-angle, radians; zero = fingers pointing down), gripper
opening (1, 0 closed .. 1 open). Cameras: "third_person" and "wrist", uint8[H, W, 3].
See ``suite`` for the full contract and ``perturb`` for the nine families.
"""

from reflective_jax.envs.expert import ExpertState, rollout
from reflective_jax.envs.perturb import FAMILIES, LEVELS, Perturbation
from reflective_jax.envs.suite import ACTION_DIM, State, Suite, SuiteConfig, make
from reflective_jax.envs.tasks import TASK_NAMES, TASKS, Task, TaskSpec, get_task

from reflective_jax.cameras import CAMERAS

__all__ = ["ACTION_DIM", "CAMERAS", "ExpertState", "FAMILIES", "LEVELS", "Perturbation", "State",
           "Suite", "SuiteConfig", "TASKS", "TASK_NAMES", "Task", "TaskSpec", "get_task", "make",
           "rollout"]
