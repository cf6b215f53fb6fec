"""Task registry: 12 tabletop tasks in three kinds, each with an instruction, a
language-perturbation set of paraphrases, and a pure success test.

Kinds:
  pick_place  put an object in (on) a container: its centre within the container's
              inner radius, its bottom below the rim, and the gripper released.
  push        push an object onto the orange region: centre within the region's
              radius and on the table (not lifted; a tipped block counts).
  stack       put one cube on another: centres within 2 cm in xy, heights apart by
              the two half heights (+-1 cm), and the gripper released.

``TaskSpec`` is the array form that ``suite.reset`` takes, so tasks can be vmapped.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.envs import scene

KINDS = ("pick_place", "push", "stack")
RELEASED = 0.6  # gripper opening (0..1) above which the object counts as released
_NAMES = {"red_cube": "red cube", "green_cube": "green cube", "blue_block": "blue block",
          "bowl": "bowl", "plate": "plate", "box": "box", "region": "orange region"}
_PREP = {"bowl": "in", "plate": "on", "box": "in"}

# Templates: index 0 is canonical; 1-4 train paraphrases; 5-8 held-out paraphrases.
_TEMPLATES = {
    "pick_place": (
        "put the {obj} {prep} the {tgt}",
        "place the {obj} {prep} the {tgt}", "pick up the {obj} and put it {prep} the {tgt}",
        "move the {obj} {prep} the {tgt}", "could you drop the {obj} {prep} the {tgt}",
        "grab the {obj} and leave it {prep} the {tgt}", "transfer the {obj} {prep} the {tgt}",
        "the {obj} goes {prep} the {tgt}", "i need the {obj} {prep} the {tgt}, please"),
    "push": (
        "push the {obj} to the {tgt}",
        "slide the {obj} onto the {tgt}", "shove the {obj} into the {tgt}",
        "push the {obj} until it is on the {tgt}", "move the {obj} to the {tgt} by pushing it",
        "nudge the {obj} over to the {tgt}", "without lifting it, bring the {obj} to the {tgt}",
        "the {obj} should be pushed onto the {tgt}", "drive the {obj} across to the {tgt}"),
    "stack": (
        "stack the {obj} on the {tgt}",
        "put the {obj} on top of the {tgt}", "place the {obj} onto the {tgt}",
        "pick up the {obj} and set it on the {tgt}", "build a tower: the {obj} on the {tgt}",
        "balance the {obj} on the {tgt}", "the {obj} goes on top of the {tgt}",
        "lift the {obj} and rest it upon the {tgt}", "make a stack with the {obj} above the {tgt}"),
}
NUM_PARAPHRASES = len(_TEMPLATES["push"])


@struct.dataclass
class TaskSpec:
  """Array form of a task. kind: index into KINDS; obj: index into scene.OBJECTS;
  target: index into scene.FIXTURES (pick_place, push) or scene.OBJECTS (stack)."""
  kind: at.Int[at.Array, ""]
  obj: at.Int[at.Array, ""]
  target: at.Int[at.Array, ""]


@dataclasses.dataclass(frozen=True)
class Task:
  name: str
  kind: str
  obj: str
  target: str

  def instruction(self, paraphrase: int = 0) -> str:
    """The instruction; paraphrase 0 is canonical, 1-4 train, 5-8 held-out."""
    if not 0 <= paraphrase < NUM_PARAPHRASES:
      raise ValueError(f"paraphrase must be in [0, {NUM_PARAPHRASES}), got {paraphrase}")
    return _TEMPLATES[self.kind][paraphrase].format(
        obj=_NAMES[self.obj], tgt=_NAMES[self.target], prep=_PREP.get(self.target, "on"))

  def spec(self) -> TaskSpec:
    tgt = (scene.OBJECTS if self.kind == "stack" else scene.FIXTURES).index(self.target)
    return TaskSpec(kind=jnp.int32(KINDS.index(self.kind)),
                    obj=jnp.int32(scene.OBJECTS.index(self.obj)), target=jnp.int32(tgt))


def _registry() -> tuple[Task, ...]:
  pick = [("red_cube", "bowl"), ("green_cube", "plate"), ("blue_block", "box"),
          ("red_cube", "box"), ("green_cube", "bowl"), ("blue_block", "plate")]
  stack = [("red_cube", "green_cube"), ("green_cube", "red_cube"), ("blue_block", "red_cube")]
  tasks = [Task(f"put_{o}_in_{t}", "pick_place", o, t) for o, t in pick]
  tasks += [Task(f"push_{o}_to_region", "push", o, "region") for o in scene.OBJECTS]
  tasks += [Task(f"stack_{o}_on_{t}", "stack", o, t) for o, t in stack]
  return tuple(tasks)


TASKS: tuple[Task, ...] = _registry()
TASK_NAMES: tuple[str, ...] = tuple(t.name for t in TASKS)


def get_task(name_or_id: str | int) -> Task:
  """A task by registry name or index; unknown ones raise listing the valid names."""
  if isinstance(name_or_id, (int, np.integer)):
    if not 0 <= int(name_or_id) < len(TASKS):
      raise ValueError(f"task id {name_or_id} out of range [0, {len(TASKS)}); tasks: {TASK_NAMES}")
    return TASKS[int(name_or_id)]
  if name_or_id not in TASK_NAMES:
    raise ValueError(f"unknown task {name_or_id!r}; valid tasks: {TASK_NAMES}")
  return TASKS[TASK_NAMES.index(name_or_id)]


def stack_specs(tasks: list[Task]) -> TaskSpec:
  """A batch of TaskSpecs with a leading [B] axis."""
  specs = [t.spec() for t in tasks]
  return TaskSpec(*(jnp.stack([getattr(s, f) for s in specs]) for f in ("kind", "obj", "target")))


_HALF = np.array([scene.OBJECT_HALF[n] for n in scene.OBJECTS], np.float32)      # [N, 3]
_INNER = np.array([scene.CONTAINER_INNER[n] for n in scene.FIXTURES], np.float32)  # [F]
_RIM = np.array([scene.CONTAINER_RIM[n] for n in scene.FIXTURES], np.float32)      # [F]


def success(spec: TaskSpec, obj_pos: at.Float[at.Array, "N 3"], fix_pos: at.Float[at.Array, "F 3"],
            opening: at.Float[at.Array, ""]) -> at.Bool[at.Array, ""]:
  """Pure success test on object centres, fixture origins and the achieved gripper
  opening (0 closed .. 1 open)."""
  p = obj_pos[spec.obj]
  half = jnp.asarray(_HALF)[spec.obj]
  bottom = p[2] - half[2]
  released = opening > RELEASED
  # pick_place and push: relative to a fixture.
  f = fix_pos[jnp.clip(spec.target, 0, len(scene.FIXTURES) - 1)]
  dxy = jnp.linalg.norm(p[:2] - f[:2])
  inner = jnp.asarray(_INNER)[jnp.clip(spec.target, 0, len(scene.FIXTURES) - 1)]
  rim = jnp.asarray(_RIM)[jnp.clip(spec.target, 0, len(scene.FIXTURES) - 1)]
  in_container = (dxy < inner) & (bottom < rim) & (bottom > -0.01) & released
  on_region = (dxy < inner) & (p[2] < half[2] + 0.01)  # on the table (upright or tipped)
  # stack: relative to another object.
  ti = jnp.clip(spec.target, 0, len(scene.OBJECTS) - 1)
  q = obj_pos[ti]
  dz = p[2] - q[2] - half[2] - jnp.asarray(_HALF)[ti, 2]
  stacked = (jnp.linalg.norm(p[:2] - q[:2]) < 0.02) & (jnp.abs(dz) < 0.01) & released
  stacked &= spec.obj != spec.target
  return jnp.select([spec.kind == 0, spec.kind == 1], [in_container, on_region], stacked)
