"""The MJX tabletop suite: pure, jittable, vmappable ``reset``, ``step``, ``step_chunk``
and ``observe`` over a ``flax.struct`` State.

Conventions (also the dataset's):
  action   float32[7] = absolute end-effector (TCP) command in the world frame:
           position (3, metres), rotation (3, axis-angle, radians; zero = fingers
           pointing straight down, opening along world y), gripper opening
           (1, 0 = closed .. 1 = open). Positions are clipped to ``POS_LOW..POS_HIGH``
           and the opening to [0, 1].
  proprio  float32[7], same layout, in one of two frames (``SuiteConfig.proprio_frame``):
           "believed" (the first design): the achieved TCP pose with the hidden
             calibration bias taken out (p - t_b, R_b^T R). It is consistent with the
             commands, so one frame's proprio plus the wrist view gives the compensated
             command away: the bias is inferable from a single frame.
           "achieved": the achieved TCP pose (p, R). The episode's start is then placed
             in the achieved frame too (the TCP starts at START whatever t_b), so the
             images and proprio of one frame are independent of the bias and only the
             residual between a command and its consequence reveals it.
           Both report the achieved finger opening; with no bias they are equal.
  bias     p' = p + t_b, R' = R_b R on every command before the physics; gripper unchanged.
  images   "third_person" and "wrist": uint8[H, W, 3], H = W = ``image_size``.
  timing   one ``step`` = ``substeps`` physics steps of ``timestep`` (default 5 x 10 ms,
           20 Hz control). Step t's observation is taken before action t.

A wrong-shape action raises ValueError (shapes are static, also under jit); a NaN
action raises outside jit, and under jit it is replaced by the previous command and
``state.invalid_action`` is set (sticky), so NaN never reaches the physics.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from reflective_jax import array_typing as at
from reflective_jax.envs import perturb, render, scene, tasks
from reflective_jax.envs.perturb import Perturbation
from reflective_jax.envs.tasks import TaskSpec

ACTION_DIM = 7
POS_LOW = np.array([-0.35, -0.35, -0.01], np.float32)
POS_HIGH = np.array([0.35, 0.35, 0.45], np.float32)
OBJECT_JITTER = 0.012       # m, nominal per-episode position jitter of every item
OBJECT_YAW_JITTER = np.pi / 6
PROPRIO_FRAMES = ("believed", "achieved")


# ----------------------------------------------------------------------------- rotations
def quat_mul(a: at.Float[at.Array, "4"], b: at.Float[at.Array, "4"]) -> at.Float[at.Array, "4"]:
  """Hamilton product of (w, x, y, z) quaternions."""
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                    w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_conj(q):
  return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def rotvec_to_quat(r: at.Float[at.Array, "3"]) -> at.Float[at.Array, "4"]:
  angle = jnp.sqrt(jnp.sum(r * r) + 1e-20)
  s = jnp.where(angle > 1e-8, jnp.sin(angle / 2) / angle, 0.5)
  return jnp.concatenate([jnp.cos(angle / 2)[None], r * s])


def quat_to_rotvec(q: at.Float[at.Array, "4"]) -> at.Float[at.Array, "3"]:
  q = jnp.where(q[0] < 0, -q, q)
  n = jnp.sqrt(jnp.sum(q[1:] ** 2) + 1e-30)
  angle = 2 * jnp.arctan2(n, q[0])
  return q[1:] * jnp.where(n > 1e-8, angle / n, 2.0 / jnp.maximum(q[0], 1e-8))


def yaw_quat(yaw):
  return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def _compiled_when_concrete(method):
  """Runs ``method`` as one compiled program (made once per Suite) when no argument is
  traced, and inline when traced. Op-by-op dispatch of an MJX forward compiles about
  1,400 small programs: over a minute on a CPU, against ~10 s for the whole function."""
  name = method.__name__

  @functools.wraps(method)
  def wrapper(self, *args):
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
      return method(self, *args)
    fn = self._compiled.get(name)
    if fn is None:
      fn = self._compiled[name] = jax.jit(functools.partial(method, self))
    return fn(*args)

  return wrapper


# ----------------------------------------------------------------------------- state
@struct.dataclass
class State:
  """One environment. Batched states carry a leading [B] axis on every leaf."""
  data: mjx.Data
  task: TaskSpec
  perturbation: Perturbation
  command: at.Float[at.Array, "7"]        # last accepted command, before the bias
  step: at.Int[at.Array, ""]
  success: at.Bool[at.Array, ""]          # success test on the current state
  invalid_action: at.Bool[at.Array, ""]   # sticky: some action was NaN/inf
  noise_key: at.Key[at.Array, ""]         # pixel noise, folded with the step


@dataclasses.dataclass(frozen=True)
class SuiteConfig:
  name: str = "tabletop"
  image_size: int = 64          # 64 default; 224 supported
  substeps: int = 5
  timestep: float = 0.01
  max_steps: int = 200          # episode horizon used by the expert and generate
  solver_iterations: int = 4
  ls_iterations: int = 6
  proprio_frame: str = "believed"
  """"believed" (p - t_b: the bias is visible in one frame) or "achieved" (p, and the
  start placed in the achieved frame: no single frame depends on the bias)"""


class Suite:
  """Holds the compiled model and static tables; its methods are pure functions."""

  def __init__(self, config: SuiteConfig = SuiteConfig()):
    if config.image_size < 8:
      raise ValueError(f"SuiteConfig.image_size must be >= 8, got {config.image_size}")
    if config.proprio_frame not in PROPRIO_FRAMES:
      raise ValueError(f"SuiteConfig.proprio_frame must be one of {PROPRIO_FRAMES}, got "
                       f"{config.proprio_frame!r}")
    self.config = config
    self.mj_model = scene.build_model(config.timestep, config.solver_iterations,
                                      config.ls_iterations)
    self.ids = scene.scene_ids(self.mj_model)
    self.mjx_model = mjx.put_model(self.mj_model)
    self._data0 = mjx.make_data(self.mjx_model)
    self.geoms = render.GeomTable.from_model(self.mj_model, self.ids.render_geoms,
                                             self.ids.table_geom)
    self._layouts = jnp.asarray(perturb._LAYOUT_TABLE)
    self._compiled = {}

  # --------------------------------------------------------------------------- reset
  def reset(self, rng: at.Key[at.Array, ""], task: TaskSpec, perturbation: Perturbation) -> State:
    """A fresh episode: item placement from the layout (+ jitter from ``rng``), the
    gripper at its (possibly perturbed) start pose, fingers open. The start pose is a
    command (the TCP starts at START + t_b) under "believed" proprio, and an achieved
    pose (the TCP starts at START; the first command is START - t_b) under "achieved".
    A concrete perturbation outside its documented ranges raises ValueError."""
    perturb.validate(perturbation)
    return self._reset(rng, task, perturbation)

  @_compiled_when_concrete
  def _reset(self, rng, task: TaskSpec, perturbation: Perturbation) -> State:
    ids, p = self.ids, perturbation
    k_xy, k_yaw, k_noise = jax.random.split(rng, 3)
    n_items = len(scene.ITEMS)
    slots = self._layouts[p.layout]                                     # [I]
    rows, cols = slots // 3, slots % 3
    xy = jnp.stack([(rows - 1) * scene.SLOT_SPACING, (cols - 1) * scene.SLOT_SPACING], -1)
    xy = xy + jax.random.uniform(k_xy, (n_items, 2), minval=-OBJECT_JITTER, maxval=OBJECT_JITTER)
    yaw = jax.random.uniform(k_yaw, (len(scene.OBJECTS),), minval=-OBJECT_YAW_JITTER,
                             maxval=OBJECT_YAW_JITTER)
    qpos = self._data0.qpos
    for i, name in enumerate(scene.OBJECTS):
      a = ids.object_qpos[i]
      pos = jnp.array([0.0, 0.0, scene.OBJECT_HALF[name][2]]).at[:2].set(xy[i])
      qpos = qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(yaw_quat(yaw[i]))
    mocap_pos = self._data0.mocap_pos
    for j, _ in enumerate(scene.FIXTURES):
      m = ids.fixture_mocap[j]
      mocap_pos = mocap_pos.at[m, :2].set(xy[len(scene.OBJECTS) + j]).at[m, 2].set(0.0)
    start = jnp.asarray(scene.START_POS) + p.init_pos
    command = jnp.concatenate([start, jnp.array([0.0, 0.0, 1.0]) * p.init_yaw, jnp.ones(1)])
    if self.config.proprio_frame == "achieved":
      tpos, tquat = start, rotvec_to_quat(command[3:6])
      cmd_rot = quat_to_rotvec(quat_mul(quat_conj(rotvec_to_quat(p.bias_rot)), tquat))
      command = jnp.concatenate([start - p.bias_pos, cmd_rot, command[6:]])
    else:
      tpos, tquat = self._biased_pose(command, p)
    g = ids.gripper_qpos
    qpos = qpos.at[g:g + 3].set(tpos).at[g + 3:g + 7].set(tquat)
    for f in ids.finger_qpos:
      qpos = qpos.at[f].set(scene.MAX_FINGER)
    data = self._data0.replace(
        qpos=qpos, mocap_pos=mocap_pos.at[ids.ee_mocap].set(tpos),
        mocap_quat=self._data0.mocap_quat.at[ids.ee_mocap].set(tquat),
        ctrl=jnp.full_like(self._data0.ctrl, scene.MAX_FINGER))
    data = mjx.forward(self.mjx_model, data)
    state = State(data=data, task=task, perturbation=p, command=command.astype(jnp.float32),
                  step=jnp.int32(0), success=jnp.bool_(False), invalid_action=jnp.bool_(False),
                  noise_key=k_noise)
    return state.replace(success=self.success(state))

  # --------------------------------------------------------------------------- step
  def step(self, state: State, action: at.Float[at.ArrayLike, "7"]) -> State:
    """Applies one absolute EE command for ``substeps`` physics steps."""
    action = jnp.asarray(action, jnp.float32) if not isinstance(action, jax.core.Tracer) else action
    if action.shape != (ACTION_DIM,):
      raise ValueError(f"action must have shape ({ACTION_DIM},) = [x, y, z, rx, ry, rz, gripper], "
                       f"got {action.shape} (use jax.vmap for batches)")
    if not isinstance(action, jax.core.Tracer) and not bool(np.all(np.isfinite(np.asarray(action)))):
      raise ValueError(f"action contains NaN or inf: {np.asarray(action).tolist()}")
    return self._step(state, action)

  @_compiled_when_concrete
  def _step(self, state: State, action) -> State:
    valid = jnp.all(jnp.isfinite(action))
    action = jnp.where(valid, action, state.command)
    action = jnp.concatenate([jnp.clip(action[:3], POS_LOW, POS_HIGH), action[3:6],
                              jnp.clip(action[6:], 0.0, 1.0)])
    tpos, tquat = self._biased_pose(action, state.perturbation)
    ee = self.ids.ee_mocap
    d = state.data
    d = d.replace(mocap_pos=d.mocap_pos.at[ee].set(tpos), mocap_quat=d.mocap_quat.at[ee].set(tquat),
                  ctrl=jnp.full_like(d.ctrl, 1.0) * action[6] * scene.MAX_FINGER)
    d = jax.lax.fori_loop(0, self.config.substeps, lambda _, x: mjx.step(self.mjx_model, x), d)
    new = state.replace(data=d, command=action, step=state.step + 1,
                        invalid_action=state.invalid_action | ~valid)
    return new.replace(success=self.success(new))

  def step_chunk(self, state: State, actions: at.Float[at.ArrayLike, "C 7"]) -> State:
    """Executes a chunk of C commands in order (a ``lax.scan`` of ``step``)."""
    actions = jnp.asarray(actions) if not isinstance(actions, jax.core.Tracer) else actions
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
      raise ValueError(f"actions must have shape (C, {ACTION_DIM}), got {actions.shape}")
    if not isinstance(actions, jax.core.Tracer) and not bool(np.all(np.isfinite(np.asarray(actions)))):
      raise ValueError("actions contain NaN or inf")
    return self._step_chunk(state, actions)

  @_compiled_when_concrete
  def _step_chunk(self, state: State, actions) -> State:
    return jax.lax.scan(lambda s, a: (self._step(s, a), None), state, actions)[0]

  # --------------------------------------------------------------------------- readouts
  def _biased_pose(self, command, p: Perturbation):
    pos = command[:3] + p.bias_pos
    quat = quat_mul(rotvec_to_quat(p.bias_rot), rotvec_to_quat(command[3:6]))
    return pos, quat

  def ee_pose(self, state: State) -> tuple[at.Float[at.Array, "3"], at.Float[at.Array, "4"]]:
    """The achieved TCP position and quaternion (privileged)."""
    b = self.ids.gripper_body
    return state.data.xpos[b], state.data.xquat[b]

  def opening(self, state: State) -> at.Float[at.Array, ""]:
    q = state.data.qpos[jnp.array(self.ids.finger_qpos)]
    return jnp.mean(q) / scene.MAX_FINGER

  def object_pos(self, state: State) -> at.Float[at.Array, "N 3"]:
    return state.data.xpos[jnp.array(self.ids.object_bodies)]

  def fixture_pos(self, state: State) -> at.Float[at.Array, "F 3"]:
    return state.data.mocap_pos[jnp.array(self.ids.fixture_mocap)]

  @_compiled_when_concrete
  def success(self, state: State) -> at.Bool[at.Array, ""]:
    return tasks.success(state.task, self.object_pos(state), self.fixture_pos(state),
                         self.opening(state))

  @_compiled_when_concrete
  def proprio(self, state: State) -> at.Float[at.Array, "7"]:
    """The believed pose (achieved pose with the calibration bias taken out) or the
    achieved pose, by ``SuiteConfig.proprio_frame``; then the achieved opening."""
    pos, quat = self.ee_pose(state)
    if self.config.proprio_frame == "achieved":
      return jnp.concatenate([pos, quat_to_rotvec(quat), self.opening(state)[None]]).astype(jnp.float32)
    p = state.perturbation
    believed = quat_mul(quat_conj(rotvec_to_quat(p.bias_rot)), quat)
    return jnp.concatenate([pos - p.bias_pos, quat_to_rotvec(believed),
                            self.opening(state)[None]]).astype(jnp.float32)

  def frame(self, state: State) -> "Frame":
    """What the renderer needs of a state (record these to render later)."""
    pos, quat = self.ee_pose(state)
    return Frame(geom_xpos=state.data.geom_xpos, geom_xmat=state.data.geom_xmat, ee_pos=pos,
                 ee_quat=quat, step=state.step)

  def render(self, frame: "Frame", perturbation: Perturbation,
             noise_key: at.Key[at.Array, ""]) -> tuple[at.UInt8[at.Array, "H W 3"], at.UInt8[at.Array, "H W 3"]]:
    """(third_person, wrist) images of a recorded frame."""
    key = jax.random.fold_in(noise_key, frame.step)
    return render.render_cameras(self.geoms, frame.geom_xpos, frame.geom_xmat, frame.ee_pos,
                                 frame.ee_quat, perturbation, key, self.config.image_size)

  @_compiled_when_concrete
  def observe(self, state: State) -> dict[str, at.Array]:
    """{"third_person": uint8[H, W, 3], "wrist": uint8[H, W, 3], "proprio": f32[7]}."""
    third, wrist = self.render(self.frame(state), state.perturbation, state.noise_key)
    return {"third_person": third, "wrist": wrist, "proprio": self.proprio(state)}


@struct.dataclass
class Frame:
  """Render inputs of one state: geom poses [G, 3] / [G, 3, 3], TCP pose, step."""
  geom_xpos: at.Float[at.Array, "G 3"]
  geom_xmat: at.Float[at.Array, "G 3 3"]
  ee_pos: at.Float[at.Array, "3"]
  ee_quat: at.Float[at.Array, "4"]
  step: at.Int[at.Array, ""]


def make(image_size: int = 64, **kwargs) -> Suite:
  return Suite(SuiteConfig(image_size=image_size, **kwargs))
