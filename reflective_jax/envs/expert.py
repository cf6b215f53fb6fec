"""A scripted expert on privileged state, and batched expert rollouts.

The expert plans in *achieved* coordinates (where the TCP should really be) and
issues the command that reaches them under the episode's hidden calibration bias:
c_pos = g_pos - t_b, c_rot = R_b^T R_g, which is how its demonstrations compensate
for the bias. With ``compensate=False`` it is the bias-blind expert: it believes its
TCP is where it commanded it (the achieved pose minus t_b), plans from there and sends
its goals as commands, so every command lands t_b away (the floor of a calibration
suite: what a policy that never infers the bias gets). Under a per-chunk bias schedule
(``rollout(bias_schedule=...)``) it compensates one chunk late: the bias the previous
chunk's consequence showed (``late_estimate``); with ``blind_executed`` chosen chunks
execute the bias-blind commands in free space while the returned targets compensate
(``blind_mix_chunks``). It is a phase machine (``ExpertState``), rate-limited to 1.5 cm per step:

  pick_place / stack: approach above the object (yaw aligned with its faces), descend,
    close, lift, carry above the target, lower, release, retreat.
  push: go behind the object on the line from the region, descend, push with the
    fingers spread across its face (steering the line every step), retreat.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.envs import scene, suite as suite_lib, tasks
from reflective_jax.envs.suite import State, Suite

HOVER_Z = 0.13
XY_SPEED, Z_SPEED, YAW_SPEED, PUSH_SPEED = 0.015, 0.012, 0.12, 0.006   # per control step
PHASE_TIMEOUT = 40
_HALF = jnp.asarray([scene.OBJECT_HALF[n] for n in scene.OBJECTS])          # [N, 3]
_RIM = jnp.asarray([scene.CONTAINER_RIM[n] for n in scene.FIXTURES])        # [F]
(APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT) = range(8)
_CLOSE_STEPS, _RELEASE_STEPS = 8, 6
CHUNK_STEPS = 10   # the policies' action chunk: exploration offsets change at its boundaries


@struct.dataclass
class ExpertState:
  phase: at.Int[at.Array, ""]
  timer: at.Int[at.Array, ""]
  goal: at.Float[at.Array, "3"]     # TCP goal (rate-limited), in the frame it plans in
  yaw: at.Float[at.Array, ""]
  grip: at.Float[at.Array, ""]
  compensating: at.Bool[at.Array, ""]   # the goal's frame: achieved (True) or commanded


def compensating_at(step: at.Int[at.ArrayLike, ""], compensate: at.Bool[at.ArrayLike, ""] = True,
                    blind_steps: at.Int[at.ArrayLike, ""] = 0) -> at.Bool[at.Array, ""]:
  """Whether the expert compensates at ``step``: ``compensate`` from step ``blind_steps``
  on, bias-blind before it (all arguments may be traced)."""
  return jnp.logical_and(compensate, jnp.asarray(step) >= blind_steps)


def planning_pose(su: Suite, state: State, compensate: at.Bool[at.ArrayLike, ""] = True):
  """Where the expert believes its TCP is: the achieved pose (``compensate``), or the
  pose it commanded (achieved minus the bias) for the bias-blind expert. ``compensate``
  may be traced (one compiled program serves both experts)."""
  pos, quat = su.ee_pose(state)
  p = state.perturbation
  believed = suite_lib.quat_mul(suite_lib.quat_conj(suite_lib.rotvec_to_quat(p.bias_rot)), quat)
  return jnp.where(compensate, pos, pos - p.bias_pos), jnp.where(compensate, quat, believed)


def init(su: Suite, state: State, compensate: at.Bool[at.ArrayLike, ""] = True) -> ExpertState:
  """Expert memory at the start of an episode: the goal is where the TCP is (believed)."""
  pos, quat = planning_pose(su, state, compensate)
  return ExpertState(phase=jnp.int32(0), timer=jnp.int32(0), goal=pos,
                     yaw=_yaw(quat), grip=jnp.float32(1.0),
                     compensating=jnp.asarray(compensate, bool))


def _yaw(q):
  w, x, y, z = q
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _face_yaw(q):
  """An object's yaw folded to (-pi/4, pi/4]: any face pair can be grasped."""
  return jnp.mod(_yaw(q) + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def _wrap(a):
  return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def act(su: Suite, state: State, es: ExpertState,
        compensate: at.Bool[at.ArrayLike, ""] = True) -> tuple[at.Float[at.Array, "7"], ExpertState]:
  """One expert command (float32[7], before the hidden bias) and the next memory;
  ``compensate=False`` gives the bias-blind expert (module docstring). When
  ``compensate`` changes from one call to the next, the goal moves into the new frame
  (by +-t_b), so an expert that starts blind and then compensates keeps its plan."""
  comp = jnp.asarray(compensate, bool)
  switch = jnp.where(comp & ~es.compensating, 1.0, jnp.where(~comp & es.compensating, -1.0, 0.0))
  es = es.replace(goal=es.goal + switch * state.perturbation.bias_pos, compensating=comp)
  spec = state.task
  objs = su.object_pos(state)
  fixes = su.fixture_pos(state)
  ee, quat = planning_pose(su, state, compensate)
  o = objs[spec.obj]
  half = _HALF[spec.obj]
  oq = state.data.xquat[jnp.asarray(su.ids.object_bodies)][spec.obj]
  is_stack, is_push = spec.kind == 2, spec.kind == 1
  tgt_obj = objs[jnp.clip(spec.target, 0, len(scene.OBJECTS) - 1)]
  tgt_fix = fixes[jnp.clip(spec.target, 0, len(scene.FIXTURES) - 1)]
  tgt = jnp.where(is_stack, tgt_obj, tgt_fix)
  tgt_half_z = _HALF[jnp.clip(spec.target, 0, len(scene.OBJECTS) - 1), 2]
  place_bottom = jnp.where(is_stack, tgt_obj[2] + tgt_half_z + 0.008,
                           0.008 + 0.0 * _RIM[jnp.clip(spec.target, 0, len(scene.FIXTURES) - 1)])
  grasp_z = o[2] + 0.004
  # Push geometry: the line from the object to the region.
  to_tgt = tgt[:2] - o[:2]
  dist_tgt = jnp.linalg.norm(to_tgt)
  u = to_tgt / jnp.maximum(dist_tgt, 1e-6)
  push_yaw = jnp.arctan2(u[1], u[0])
  behind = o[:2] - u * (half[0] + scene.FINGER_HALF[0] + 0.025)
  push_tcp = o[:2] - u * (half[0] + scene.FINGER_HALF[0] - 0.02)
  u_frozen = jnp.stack([jnp.cos(es.yaw), jnp.sin(es.yaw)])
  backoff = o[:2] - u_frozen * (half[0] + scene.FINGER_HALF[0] + 0.025)
  push_z = scene.FINGER_HALF[2] - scene.FINGER_Z + 0.004

  ph = es.phase
  # Waypoints per phase (x, y, z, yaw, grip) for pick/stack and for push.
  carry_xy = tgt[:2] + (ee[:2] - o[:2])
  pick = [
      (o[:2], HOVER_Z, _face_yaw(oq), 1.0),                         # APPROACH
      (o[:2], grasp_z, _face_yaw(oq), 1.0),                         # DESCEND
      (es.goal[:2], es.goal[2], es.yaw, 0.0),                       # CLOSE
      (es.goal[:2], HOVER_Z, es.yaw, 0.0),                          # LIFT
      (carry_xy, HOVER_Z, es.yaw, 0.0),                             # CARRY
      (carry_xy, place_bottom + half[2] + (ee[2] - o[2]), es.yaw, 0.0),  # LOWER
      (es.goal[:2], es.goal[2], es.yaw, 1.0),                       # RELEASE
      (es.goal[:2], HOVER_Z, es.yaw, 1.0),                          # RETREAT
  ]
  push = [
      (behind, HOVER_Z - 0.03, push_yaw, 0.35),                     # APPROACH
      (behind, push_z, push_yaw, 0.35),                             # DESCEND
      (push_tcp, push_z, push_yaw, 0.35),                           # CLOSE (= push)
      (backoff, push_z, es.yaw, 0.35),                              # LIFT (= back off)
  ] + [(es.goal[:2], HOVER_Z - 0.03, es.yaw, 0.35)] * 4             # CARRY.. (= retreat)
  sel = lambda table, k: jnp.stack([jnp.asarray(w[k], jnp.float32) for w in table])[ph]
  wp_xy = jnp.where(is_push, jnp.stack([w[0] for w in push])[ph], jnp.stack([w[0] for w in pick])[ph])
  wp_z = jnp.where(is_push, sel(push, 1), sel(pick, 1))
  wp_yaw = jnp.where(is_push, sel(push, 2), sel(pick, 2))
  wp_grip = jnp.where(is_push, sel(push, 3), sel(pick, 3))
  wp = jnp.concatenate([wp_xy, wp_z[None]])
  # Rate-limited goal.
  delta = wp - es.goal
  dxy = delta[:2]
  nxy = jnp.linalg.norm(dxy)
  speed = jnp.where(is_push & (ph == CLOSE), PUSH_SPEED, XY_SPEED)
  dxy = dxy * jnp.minimum(1.0, speed / jnp.maximum(nxy, 1e-9))
  dz = jnp.clip(delta[2], -Z_SPEED, Z_SPEED)
  goal = es.goal + jnp.concatenate([dxy, dz[None]])
  yaw = es.yaw + jnp.clip(_wrap(wp_yaw - es.yaw), -YAW_SPEED, YAW_SPEED)
  # Phase transitions.
  reached = (jnp.linalg.norm(wp - goal) < 1e-3) & (jnp.linalg.norm(ee - goal) < 0.006) & (
      jnp.abs(_wrap(wp_yaw - yaw)) < 0.02)
  timer = es.timer + 1
  hold_done = jnp.where(ph == CLOSE, timer >= _CLOSE_STEPS, timer >= _RELEASE_STEPS)
  pick_next = jnp.where((ph == CLOSE) | (ph == RELEASE), hold_done, reached) & (ph < RETREAT)
  push_next = jnp.where(ph == CLOSE, dist_tgt < 0.012, reached) & (ph < CARRY)
  timeout = timer > jnp.where(is_push & (ph == CLOSE), 2 * PHASE_TIMEOUT, PHASE_TIMEOUT)
  advance = jnp.where(is_push, push_next, pick_next) | timeout & (ph < RETREAT)
  new = ExpertState(phase=ph + advance.astype(jnp.int32), timer=jnp.where(advance, 0, timer),
                    goal=goal, yaw=yaw, grip=jnp.asarray(wp_grip, jnp.float32), compensating=comp)
  return command_for(state, goal, yaw, wp_grip, compensate), new


def command_for(state: State, goal, yaw, grip,
                compensate: at.Bool[at.ArrayLike, ""] = True) -> at.Float[at.Array, "7"]:
  """The command whose biased execution puts the TCP at ``goal`` with ``yaw``; without
  ``compensate``, the goal itself (it lands t_b away)."""
  p = state.perturbation
  q_goal = suite_lib.yaw_quat(yaw)
  q_cmd = suite_lib.quat_mul(suite_lib.quat_conj(suite_lib.rotvec_to_quat(p.bias_rot)), q_goal)
  pos = jnp.where(compensate, goal - p.bias_pos, goal)
  rot = jnp.where(compensate, suite_lib.quat_to_rotvec(q_cmd), suite_lib.quat_to_rotvec(q_goal))
  return jnp.concatenate([pos, rot, jnp.reshape(grip, (1,))]).astype(jnp.float32)


class ExpertRollout(NamedTuple):
  """``rollout``'s outputs over T steps: observations before each action, the executed
  commands f32[T, 7], success after each action bool[T], the final State, the expert's
  own commands f32[T, 7] (``targets``: equal to ``actions`` without ``action_noise`` and
  ``blind_executed``), and bool[T]: whether the executed command was the bias-blind one
  (``blind_executed``)."""
  obs: dict
  actions: at.Float[at.Array, "T 7"]
  success: at.Bool[at.Array, "T"]
  state: State
  targets: at.Float[at.Array, "T 7"]
  executed_blind: at.Bool[at.Array, "T"]


def chunk_offsets(rng: at.Key[at.Array, ""], num_steps: int, std: at.Float[at.ArrayLike, ""],
                  chunk_steps: int = CHUNK_STEPS) -> at.Float[at.Array, "T 7"]:
  """Per-step offsets of the executed commands: one N(0, std^2 I) position offset per
  chunk of ``chunk_steps`` steps (constant inside a chunk, independent across chunks),
  zero on rotation and gripper."""
  n = -(-num_steps // chunk_steps)
  pos = std * jax.random.normal(jax.random.fold_in(rng, 0x0FF5E7), (n, 3))
  per_step = jnp.repeat(pos, chunk_steps, axis=0)[:num_steps]
  return jnp.concatenate([per_step, jnp.zeros((num_steps, 4), per_step.dtype)], axis=1)


def late_estimate(state: State, bias_schedule: at.Float[at.Array, "N 3"],
                  chunk_steps: int = CHUNK_STEPS) -> tuple[State, State]:
  """The episode under a per-chunk bias schedule, and the expert's view of it.

  Returns (state with the bias of the current chunk j = step // chunk_steps in force,
  the same state with the bias the expert compensates: that of chunk j - 1, zero in
  chunk 0). The estimate is what the consequence of the previous chunk shows (O' - A
  under achieved proprio), so the expert is one chunk late, as a policy reading its
  context can be at best. Chunks past the schedule's end keep its last bias."""
  n = bias_schedule.shape[0]
  j = jnp.minimum(state.step // chunk_steps, n - 1)
  true = bias_schedule[j]
  estimate = jnp.where(j > 0, bias_schedule[jnp.maximum(j - 1, 0)], jnp.zeros_like(true))
  state = state.replace(perturbation=state.perturbation.replace(bias_pos=true))
  return state, state.replace(perturbation=state.perturbation.replace(bias_pos=estimate))


FREE_PHASES = (APPROACH, CARRY, RETREAT)   # moves through free space: no contact is made or broken


def blind_mix_chunks(rng: at.Key[at.Array, ""], num_steps: int, prob: float,
                     chunk_steps: int = CHUNK_STEPS) -> at.Bool[at.Array, "N"]:
  """Which chunks of an episode execute bias-blind commands (``rollout``'s
  ``blind_executed``): independent Bernoulli(``prob``) per chunk of ``chunk_steps``."""
  if not 0.0 <= prob <= 1.0:
    raise ValueError(f"blind-chunk probability must be in [0, 1], got {prob}")
  return jax.random.bernoulli(jax.random.fold_in(rng, 0xB11D), prob, (-(-num_steps // chunk_steps),))


def rollout(su: Suite, rng: at.Key[at.Array, ""], task: tasks.TaskSpec, perturbation,
            num_steps: int, render: bool = True, compensate: at.Bool[at.ArrayLike, ""] = True,
            blind_steps: at.Int[at.ArrayLike, ""] = 0,
            action_noise: at.Float[at.ArrayLike, ""] = 0.0,
            bias_schedule: at.Float[at.ArrayLike, "N 3"] | None = None,
            blind_executed: at.Bool[at.ArrayLike, "N"] | None = None) -> ExpertRollout:
  """One expert episode (vmap it for batches).
  With ``render=False`` the observations are {"proprio", "frame"}: the render inputs
  (``suite.Frame``), to be rendered later with ``Suite.render`` (cheaper to compile).
  ``blind_steps``: the expert plans bias-blind for the episode's first ``blind_steps``
  steps, then compensates (an expert that corrects its calibration after seeing the
  consequences of its first commands).
  ``action_noise``: the executed command is the expert's plus ``chunk_offsets`` of this
  std (m), so the robot visits states off the expert's path and the expert corrects from
  there (DART-style exploration); ``targets`` keep the expert's own commands. A policy
  can then not predict a target by continuing its context's executed commands, while
  the consequence minus the command still measures the bias exactly.
  ``bias_schedule`` (f32[N, 3], chunk j's translation bias; row 0 replaces the
  perturbation's): the bias changes at chunk boundaries and the expert compensates one
  chunk late (``late_estimate``), so every change is followed by one chunk of commands
  that miss by the change and then by commands the consequence of that chunk
  determines. It replaces ``compensate`` and ``blind_steps`` (chunk 0 is uncompensated).
  ``blind_executed`` (bool[N], per chunk; ``blind_mix_chunks``): in those chunks, at the
  steps whose phase moves through free space (``FREE_PHASES``), the executed command is
  the bias-blind one, the expert's plus the translation bias, while ``targets`` keep the
  compensating expert's (DAgger-style relabelling: the robot visits the states an
  uncorrected controller reaches, the labels correct them). Continuing the context's
  commands then misses a target by the bias after every blind chunk, and the consequence
  minus the command shows the bias after every chunk; the contact phases stay
  compensated, so the episode is still solved."""
  offsets = chunk_offsets(rng, num_steps, action_noise)
  late = bias_schedule is not None
  mixed = blind_executed is not None
  if mixed:
    blind_executed = jnp.asarray(blind_executed, bool)
  if late:
    bias_schedule = jnp.asarray(bias_schedule, jnp.float32)
    perturbation = perturbation.replace(bias_pos=bias_schedule[0])

  def body(carry, offset):
    state, es = carry
    obs = su.observe(state) if render else {"proprio": su.proprio(state), "frame": su.frame(state)}
    phase = es.phase
    if late:
      state, view = late_estimate(state, bias_schedule)
      target, es = act(su, view, es, True)
    else:
      target, es = act(su, state, es, compensating_at(state.step, compensate, blind_steps))
    blind = jnp.zeros((), bool)
    if mixed:
      j = jnp.minimum(state.step // CHUNK_STEPS, blind_executed.shape[0] - 1)
      blind = blind_executed[j] & jnp.isin(phase, jnp.asarray(FREE_PHASES))
      offset = offset.at[:3].add(jnp.where(blind, state.perturbation.bias_pos, 0.0))
    action = target + offset
    state = su.step(state, action)
    return (state, es), (obs, action, state.success, target, blind)

  state = su.reset(rng, task, perturbation)
  if late:
    es0 = init(su, late_estimate(state, bias_schedule)[1], True)
  else:
    es0 = init(su, state, compensating_at(0, compensate, blind_steps))
  (state, _), (obs, actions, success, targets, blind) = jax.lax.scan(body, (state, es0), offsets)
  return ExpertRollout(obs, actions, success, state, targets, blind)
