"""The tabletop scene, written as MJCF in code (nothing is downloaded).

World frame: metres, z up, the table top is the plane z = 0, the workspace is
x, y in [-0.2, 0.2]; the third-person camera looks from +x towards -x.

Bodies:
  ``ee_target``   mocap body; the absolute end-effector command moves it.
  ``gripper``     free body welded to ``ee_target``. Its origin is the tool centre
                  point (TCP, between the finger pads); at identity rotation the
                  fingers point down (-z) and open along the gripper's y axis.
  ``finger_l/r``  slide joints along the gripper's y axis, position actuators.
  ``obj_*``       movable cubes (free joints) of distinct colours and sizes.
  ``bowl``, ``plate``, ``box``, ``region``  mocap bodies (static in the physics,
                  placed per episode): containers built from primitives and a
                  marked target region. They are visual only: an object placed in a
                  container rests on the table, hidden ``BASE_THICKNESS`` into the
                  container's floor (4 mm, under a pixel at 64x64). This keeps the
                  contact set small (MJX has no box-cylinder collision either).

Collisions are explicit ``<pair>``s only (contype = conaffinity = 0 everywhere):
object-table, object-finger, object-object and finger-table; 14 pairs in all.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

OBJECTS = ("red_cube", "green_cube", "blue_block")
# Half sizes (x, y, z) in metres and RGB.
OBJECT_HALF = {"red_cube": (0.02, 0.02, 0.02), "green_cube": (0.02, 0.02, 0.02),
               "blue_block": (0.018, 0.018, 0.028)}
OBJECT_RGB = {"red_cube": (0.85, 0.15, 0.12), "green_cube": (0.15, 0.7, 0.2),
              "blue_block": (0.15, 0.3, 0.85)}
CONTAINERS = ("bowl", "plate", "box")
FIXTURES = CONTAINERS + ("region",)
# Inner half extent (m) within which an object counts as inside, and rim height.
CONTAINER_INNER = {"bowl": 0.04, "plate": 0.045, "box": 0.04, "region": 0.045}
CONTAINER_RIM = {"bowl": 0.03, "plate": 0.008, "box": 0.035, "region": 0.003}
BASE_THICKNESS = 0.004
MAX_FINGER = 0.045        # finger joint range (m): 0 closed .. MAX_FINGER fully open
FINGER_HALF = (0.012, 0.006, 0.025)
FINGER_Z = 0.005          # finger centre above the TCP, in the gripper frame
PALM_Z = 0.04
WRIST_CAM_POS = (-0.03, 0.0, 0.055)  # wrist camera in the gripper frame, looking down
TABLE_HALF = (0.45, 0.6, 0.02)

# Nine layout slots on a 3x3 grid; NOMINAL_SLOTS gives each item's slot.
SLOT_SPACING = 0.13
ITEMS = OBJECTS + FIXTURES
NOMINAL_SLOTS = {"red_cube": 3, "green_cube": 4, "blue_block": 5, "bowl": 0,
                 "plate": 1, "box": 2, "region": 7}
START_POS = (0.0, 0.0, 0.22)


def slot_xy(slot: int) -> tuple[float, float]:
  """Slot 0..8 -> (x, y); row 0 is the far row (x = -SLOT_SPACING)."""
  r, c = divmod(slot, 3)
  return ((r - 1) * SLOT_SPACING, (c - 1) * SLOT_SPACING)


def _f(v) -> str:
  return " ".join(f"{x:.6g}" for x in np.atleast_1d(v))


def _ring(name: str, radius: float, height: float, rgb, n: int = 8) -> str:
  """n thin vertical boxes forming a polygonal ring (the bowl's wall)."""
  half_len = radius * np.tan(np.pi / n) + 0.002
  out = []
  for i in range(n):
    a = 2 * np.pi * i / n
    out.append(f'<geom name="{name}_wall{i}" type="box" size="0.003 {half_len:.5f} {height / 2:.5f}" '
               f'pos="{_f([radius * np.cos(a), radius * np.sin(a), height / 2])}" '
               f'euler="0 0 {a:.6f}" rgba="{_f(rgb)} 1"/>')
  return "\n".join(out)


def _fixture_xml(name: str) -> str:
  if name == "bowl":
    rgb = (0.95, 0.95, 0.9)
    body = (f'<geom name="bowl_base" type="cylinder" size="0.05 {BASE_THICKNESS / 2}" '
            f'pos="0 0 {BASE_THICKNESS / 2}" rgba="{_f(rgb)} 1"/>' +
            _ring("bowl", 0.05, CONTAINER_RIM["bowl"], (0.8, 0.8, 0.75)))
  elif name == "plate":
    body = (f'<geom name="plate_base" type="cylinder" size="0.055 {BASE_THICKNESS / 2}" '
            f'pos="0 0 {BASE_THICKNESS / 2}" rgba="0.95 0.85 0.3 1"/>'
            f'<geom name="plate_rim" type="cylinder" size="0.06 0.0015" pos="0 0 0.0015" '
            f'rgba="0.75 0.6 0.2 1"/>')
  elif name == "box":
    rgb, h = (0.55, 0.35, 0.2), CONTAINER_RIM["box"]
    walls = [("px", (0.05, 0), (0.003, 0.053)), ("nx", (-0.05, 0), (0.003, 0.053)),
             ("py", (0, 0.05), (0.053, 0.003)), ("ny", (0, -0.05), (0.053, 0.003))]
    body = f'<geom name="box_base" type="box" size="0.053 0.053 {BASE_THICKNESS / 2}" ' \
           f'pos="0 0 {BASE_THICKNESS / 2}" rgba="0.45 0.28 0.15 1"/>'
    for tag, (x, y), (sx, sy) in walls:
      body += (f'<geom name="box_{tag}" type="box" size="{sx} {sy} {h / 2}" '
               f'pos="{x} {y} {h / 2}" rgba="{_f(rgb)} 1"/>')
  else:
    body = (f'<geom name="region_mark" type="cylinder" size="{CONTAINER_INNER["region"] + 0.005} 0.0005" '
            f'pos="0 0 0.0005" rgba="0.95 0.55 0.1 1"/>')
  x, y = slot_xy(NOMINAL_SLOTS[name])
  return f'<body name="{name}" mocap="true" pos="{x} {y} 0">{body}</body>'


def scene_xml(timestep: float = 0.01, solver_iterations: int = 4, ls_iterations: int = 6) -> str:
  """The MJCF string of the tabletop scene."""
  objs = []
  for name in OBJECTS:
    x, y = slot_xy(NOMINAL_SLOTS[name])
    hz = OBJECT_HALF[name][2]
    objs.append(f'<body name="{name}" pos="{x} {y} {hz}"><freejoint name="{name}_joint"/>'
                f'<geom name="{name}" type="box" size="{_f(OBJECT_HALF[name])}" mass="0.05" '
                f'rgba="{_f(OBJECT_RGB[name])} 1" friction="1.0 0.01 0.001"/></body>')
  fingers = []
  for side, sign in (("l", 1), ("r", -1)):
    fingers.append(
        f'<body name="finger_{side}" pos="0 0 0"><joint name="finger_{side}" type="slide" axis="0 {sign} 0" '
        f'range="0 {MAX_FINGER}" damping="2" armature="0.01"/>'
        f'<geom name="finger_{side}" type="box" size="{_f(FINGER_HALF)}" '
        f'pos="0 {sign * FINGER_HALF[1]} {FINGER_Z}" mass="0.05" rgba="0.3 0.3 0.32 1" '
        f'friction="1.5 0.01 0.001"/></body>')
  pairs = []
  for i, a in enumerate(OBJECTS):
    pairs.append(f'<pair geom1="table_plane" geom2="{a}"/>')
    pairs += [f'<pair geom1="{a}" geom2="finger_{s}"/>' for s in "lr"]
    pairs += [f'<pair geom1="{a}" geom2="{b}"/>' for b in OBJECTS[i + 1:]]
  pairs += [f'<pair geom1="table_plane" geom2="finger_{s}"/>' for s in "lr"]
  fixtures = "\n".join(_fixture_xml(n) for n in FIXTURES)
  return f"""
<mujoco model="reflective_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="{solver_iterations}" ls_iterations="{ls_iterations}"
          integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <default><geom contype="0" conaffinity="0" condim="3" solref="0.02 1"/></default>
  <worldbody>
    <geom name="table_plane" type="plane" size="1 1 0.01" group="3"/>
    <geom name="table" type="box" size="{_f(TABLE_HALF)}" pos="0 0 {-TABLE_HALF[2]}" rgba="0.62 0.5 0.38 1"/>
    <body name="ee_target" mocap="true" pos="{_f(START_POS)}"/>
    <body name="gripper" pos="{_f(START_POS)}">
      <freejoint name="gripper_joint"/>
      <geom name="palm" type="box" size="0.02 0.05 0.01" pos="0 0 {PALM_Z}" mass="0.4" rgba="0.2 0.2 0.22 1"/>
      <geom name="wrist" type="box" size="0.015 0.015 0.04" pos="0 0 {PALM_Z + 0.05}" mass="0.1" rgba="0.7 0.7 0.72 1"/>
      {"".join(fingers)}
    </body>
    {"".join(objs)}
    {fixtures}
  </worldbody>
  <contact>{"".join(pairs)}</contact>
  <equality><weld body1="ee_target" body2="gripper" solref="0.02 1"/></equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 {MAX_FINGER}"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 {MAX_FINGER}"/>
  </actuator>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class SceneIds:
  """MuJoCo name -> id lookups, resolved once (Python ints / tuples)."""
  gripper_body: int
  gripper_qpos: int            # qpos address of the gripper's free joint (7 values)
  finger_qpos: tuple[int, int]
  object_bodies: tuple[int, ...]
  object_qpos: tuple[int, ...]
  fixture_mocap: tuple[int, ...]  # mocap index of each FIXTURES item
  ee_mocap: int
  table_geom: int
  render_geoms: tuple[int, ...]   # geoms drawn by the renderer (group != 3)


@functools.lru_cache(maxsize=8)
def build_model(timestep: float = 0.01, solver_iterations: int = 4,
                ls_iterations: int = 6) -> mujoco.MjModel:
  """Compiles the scene (cached per option set)."""
  return mujoco.MjModel.from_xml_string(scene_xml(timestep, solver_iterations, ls_iterations))


def scene_ids(m: mujoco.MjModel) -> SceneIds:
  bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
  jadr = lambda n: int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)])
  return SceneIds(
      gripper_body=bid("gripper"),
      gripper_qpos=jadr("gripper_joint"),
      finger_qpos=(jadr("finger_l"), jadr("finger_r")),
      object_bodies=tuple(bid(n) for n in OBJECTS),
      object_qpos=tuple(jadr(f"{n}_joint") for n in OBJECTS),
      fixture_mocap=tuple(int(m.body_mocapid[bid(n)]) for n in FIXTURES),
      ee_mocap=int(m.body_mocapid[bid("ee_target")]),
      table_geom=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table"),
      render_geoms=tuple(int(g) for g in np.flatnonzero(m.geom_group != 3)),
  )
