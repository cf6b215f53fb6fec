"""``reflective-jax probe``: does a policy read its context? Two measurements on a
checkpoint, next to its evaluation.

  reflective-jax probe --run-dir runs/calib/oao_k4            # -> RUN/probe/{probe.json,md,png}

**Intervention slopes** (offline, on recorded expert contexts). The compensating expert
runs episodes of the ``calib`` suite (achieved proprio, hard Rob. Calib-dagger bias, in
the probe's own namespace: not evaluation instances); the first K frames at the
evaluation stride (gap 0) give each example's context of K-1 triplets and its current
frame. The policy's chunk is predicted with the same noise while the context is shifted
by delta (metres, along one axis at a time, x, y and z in turn):

  proprio      every context proprio position (O and O') += delta;
  actions      every context action position -= delta;
  both         the whole context translated: proprio += delta and actions += delta;
  consequence  only the last triplet's consequence O' += delta (its residual alone
               changes, as after a change of the bias);
  outcome      the last consequence O' and the current frame's proprio += delta
               together: the last chunk ended elsewhere. Under achieved proprio the two
               are one reading (at inference the current frame's tokens are the
               consequence's), so this is the consistent form of ``consequence``.

Only ``outcome`` touches the current frame. With achieved proprio the bias is t = O' - A
(plus tracking lag), and a policy that reads it commands c = goal - t: the first two move
its estimate by +delta, so its commands by -delta, the third leaves the residual and so
the commands unchanged. The reported slope is beta = -d(mean commanded position)/d(delta),
fitted by least squares over every delta, axis and example: 1, 1, 0, 1 and 1 for a policy
that reads A - O'; exactly 0 for a reactive policy in the four context shifts (it has no
context) and for one whose context has no actions under ``actions``. A policy that
continues its last command gives 0, 1, -1, 0 and 0.
The same three uniform shifts cannot tell continuation from the other way to read the
context, the last command plus the *change* of the residual (what an expert that
compensates one chunk late does, ``expert.late_estimate``): with the residual constant
over the context, both give 0, 1, -1. ``consequence`` does: reading the change gives 1
there too, continuation 0. Nor can they tell continuation from a policy that reads the
residual through the current frame, O_t - A_{t-1} (the same number under achieved
proprio), which gives 0, 1, -1, 0 too; ``outcome`` gives 1 for every such reader and 0
for continuation. A reactive policy sees the current frame, so its ``outcome`` slope is
its own response to where the gripper is, not 0: read a context policy's against it.
Every shift is of absolute quantities, so the slopes of a function of the context do not
depend on the action space the policy was trained in (``data.relative``); one function
is only natural in relative actions: repeating the last chunk relative to the current
frame (c = O_t + A_{t-1} - O_{t-1}), which gives 1, 1, 0, 0, -1, the reader's slopes in the
first three. ``consequence`` and ``outcome`` tell them apart. A policy on relative
actions whose relative chunk ignored the current proprio would move its commands with
it (``outcome`` -1); how far from -1 its ``outcome`` lies is how much it corrects for it.
Under achieved proprio a context recorded under bias t' differs from one recorded under
t only in its actions, by t - t': the ``actions`` intervention is also the context
transplant. Its slope is the share of the bias a reader takes from its context, and 1
for continuation too.
Every shift above leaves the images as recorded. A policy that takes the positions from
the images instead of the proprio, reading a share r of A - O', gives 0, r, -r, 0 and 0:
the continuation pattern scaled by r. ``rebias`` tells the two apart: it moves the
images with the proprio.

**Re-biased replay** (``rebias-J``, the image-consistent shift, one entry per J of
``rebias_chunks``). The expert's executed commands of the first J (at least K-1) chunks are
replayed open loop from
the same start under bias t + delta, re-simulated and re-rendered: the context's actions
are as recorded, its images and proprio show the arm where those commands now lead
(delta further once the tracking has caught up; ``realized`` is the current frame's
position change per unit delta). The policy sees the last K of the J + 1 frames. A
reader of A - O' gives 1 whichever source its positions come from (proprio or images);
continuation gives 0. A reactive policy sees the current frame (moved too), so its
slope is its own response to where the gripper is, the reference for the others.

**Bias switch** (closed loop). The same episodes run twice with the same noise: A under
bias t2 throughout, B under t1 until chunk ``switch_chunk`` and t2 from then on
(t2 = -t1). A policy that infers the bias from context brings B's achieved TCP back onto
A's: ``d_j = |p_B - p_A| / |t2 - t1|`` at chunk boundary j is 1 for a policy that never
adapts (its commands ignore the bias, so the achieved paths stay the bias difference
apart), and falls towards 0 as the context re-estimates the bias. Reported per chunk,
with the number of chunks after the switch until the mean d drops below
``converged_below`` for good (every later boundary measured).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import platform
import sys
from typing import Callable, Sequence

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from reflective_jax import array_typing as at
from reflective_jax.data import stats as stats_lib
from reflective_jax.envs import expert as expert_lib
from reflective_jax.envs import perturb, tasks as tasks_lib
from reflective_jax.envs import suite as suite_lib
from reflective_jax.eval import policies, rollout as rollout_lib, suites
from reflective_jax.model import cache as cache_lib
from reflective_jax.model import policy as policy_lib

NAMESPACE = "tabletop-probe"
KINDS = ("proprio", "actions", "both", "consequence", "outcome")
CONTEXT_KINDS = KINDS[:4]   # shifts of the context alone: exactly 0 for a reactive policy
# (context proprio, context action, last consequence, current proprio) shift sign per
# unit delta, and the slope a policy that reads A - O' has (beta, module docstring).
_SIGNS = {"proprio": (1.0, 0.0, 0.0, 0.0), "actions": (0.0, -1.0, 0.0, 0.0),
          "both": (1.0, 1.0, 0.0, 0.0), "consequence": (0.0, 0.0, 1.0, 0.0),
          "outcome": (0.0, 0.0, 1.0, 1.0)}
EXPECTED = {"proprio": 1.0, "actions": 1.0, "both": 0.0, "consequence": 1.0, "outcome": 1.0,
            "rebias": 1.0}
REBIAS = "rebias"                 # the re-simulated shift (module docstring), prefix of its kinds


def rebias_kind(chunks: int) -> str:
  """The slopes' key of the re-biased replay after ``chunks`` replayed chunks."""
  return f"{REBIAS}-{chunks}"


def is_rebias(kind: str) -> bool:
  return kind.startswith(REBIAS + "-")


def rebias_length(kind: str) -> int:
  """J of a ``rebias_kind(J)`` key."""
  return int(kind.removeprefix(REBIAS + "-"))


def read_result(path: str) -> dict:
  """A written ``probe.json``; a single re-biased replay keyed ``rebias`` (the format before
  one slope per J) is keyed ``rebias_kind(J)`` like the others."""
  with open(path) as f:
    result = json.load(f)
  if REBIAS in result["slopes"]:
    entry = result["slopes"].pop(REBIAS)
    result["slopes"][rebias_kind(entry["chunks"])] = entry
  return result


def rebias_points(chunks: Sequence[int], k: int) -> list[int]:
  """The distinct replay lengths J = max(j, K-1) of ``chunks`` (0 skips), ascending."""
  return sorted({max(j, k - 1) for j in chunks if j > 0})


@dataclasses.dataclass(frozen=True)
class ProbeArgs:
  run_dir: str = ""
  """training run directory (or a packaged checkpoint folder)"""
  step: int | None = None
  """checkpoint step (default: the latest)"""
  examples: int = 48
  """recorded expert contexts for the intervention slopes"""
  deltas_mm: tuple[float, ...] = (-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0)
  category: str = "calib_hard"
  """category of the calib suite whose perturbation the probe episodes draw"""
  tasks: tuple[str, ...] = ()
  """task names (default: the calib suite's grasp tasks)"""
  rebias_chunks: tuple[int, ...] = (3, 6)
  """chunks the re-biased replay runs before the current frame, one slope per value (at
  least K-1 are run; 0 alone skips it)"""
  switch_episodes: int = 32
  """closed-loop episodes of the bias switch (0: skip it)"""
  switch_chunk: int = 3
  chunks_after_switch: int = 5
  converged_below: float = 0.3
  num_denoise_steps: int | None = None
  image_size: int = 64
  progress: bool = True
  """a progress bar over the predicted chunks"""
  out: str = ""
  """output directory (default RUN_DIR/probe)"""


# ----------------------------------------------------------------------------- slopes
def fit_slopes(deltas: at.Float[at.ArrayLike, "D"],
               responses: at.Float[at.ArrayLike, "D N X"]) -> dict:
  """Least-squares slope of ``-responses`` against ``deltas`` (both in metres).

  responses[d, n, x]: the change of example n's mean commanded position along axis x
  when the context is shifted by deltas[d] along x. Returns {"slope": pooled over axes
  and examples, "slope_per_axis": [X], "stderr": the slope's standard error over
  examples (examples' own slopes, sd / sqrt(N))}.
  """
  d = np.asarray(deltas, np.float64)
  r = -np.asarray(responses, np.float64)
  if r.ndim != 3 or r.shape[0] != d.shape[0]:
    raise ValueError(f"responses must be [D={d.shape[0]}, N, X], got {r.shape}")
  dc = d - d.mean()
  denom = float(np.sum(dc ** 2))
  if denom == 0:
    raise ValueError("deltas must not all be equal")
  per_example_axis = np.einsum("d,dnx->nx", dc, r - r.mean(0, keepdims=True)) / denom   # [N, X]
  per_example = per_example_axis.mean(-1)
  n = per_example.shape[0]
  return {"slope": float(per_example.mean()),
          "slope_per_axis": per_example_axis.mean(0).tolist(),
          "stderr": float(per_example.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")}


def _shift_responses(measure: Callable, deltas_m: Sequence[float], axes: int) -> list[np.ndarray]:
  """For each of the arrays [N, 3] that ``measure(shift f32[N, 3] or None)`` returns: its
  change along axis x when shifted by deltas[d] along x against ``measure(None)``, [D, N, X]."""
  base = [np.asarray(b) for b in measure(None)]
  out = [[] for _ in base]
  for delta in deltas_m:
    rows = [[] for _ in base]
    for x in range(axes):
      shift = np.zeros((base[0].shape[0], 3), np.float32)
      shift[:, x] = delta
      for row, b, m in zip(rows, base, measure(shift)):
        row.append(np.asarray(m)[:, x] - b[:, x])
    for o, row in zip(out, rows):
      o.append(np.stack(row, -1))
  return [np.stack(o) for o in out]


def intervention_responses(predict: Callable, deltas_m: Sequence[float], kind: str,
                           axes: int = 3) -> at.Float[np.ndarray, "D N X"]:
  """responses[d, n, x] (metres) of ``predict(proprio_shift [N, 3], action_shift [N, 3],
  consequence_shift [N, 3], current_shift [N, 3]) -> positions [N, C, 3]`` (the predicted
  chunk's positions; None: no shift) for the intervention ``kind``: the mean over the
  chunk of the change against no shift."""
  if kind not in _SIGNS:
    raise ValueError(f"unknown intervention {kind!r}; valid: {KINDS}")
  signs = _SIGNS[kind]
  measure = lambda shift: [np.asarray(predict(*(None if shift is None else sign * shift
                                                 for sign in signs))).mean(1)]
  return _shift_responses(measure, deltas_m, axes)[0]


# ----------------------------------------------------------------------------- contexts
@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Contexts:
  """Recorded expert contexts: frames[cam] uint8[N, K, H, W, 3], proprio f32[N, K, 7] and
  steps int32[N, K] at the evaluation stride; actions f32[N, K-1, C, 7] (the executed
  chunks between them); bias f32[N, 3] (the episodes' hidden bias)."""
  frames: dict
  proprio: jax.Array
  steps: jax.Array
  actions: jax.Array
  bias: jax.Array


def episode_specs(category: suites.Category, task_ids: Sequence[int], n: int):
  """(task ids, rollout ids, perturbations) of ``n`` probe episodes cycling over tasks."""
  tid = np.asarray([task_ids[i % len(task_ids)] for i in range(n)], np.int32)
  rid = np.arange(n, dtype=np.int32)
  fn = lambda t, r: perturb.for_episode(NAMESPACE, t, r, category.family, category.level)
  return tid, rid, jax.jit(jax.vmap(fn))(jnp.asarray(tid), jnp.asarray(rid))


def _reset_keys(task_ids, rollout_ids) -> jax.Array:
  return jnp.stack([jax.random.fold_in(perturb.episode_key(NAMESPACE, int(t), int(r)), 0)
                    for t, r in zip(task_ids, rollout_ids)])


def _specs(task_ids):
  return tasks_lib.stack_specs([tasks_lib.TASKS[int(t)] for t in task_ids])


def expert_run(su: suite_lib.Suite, task_ids, rollout_ids, perts,
               num_steps: int) -> tuple[dict, at.Float[at.Array, "N T 7"]]:
  """(observations {key: [N, num_steps, ...]}, executed commands f32[N, num_steps, 7]) of
  the compensating expert on the probe episodes."""
  run = jax.jit(jax.vmap(lambda kk, t, p: expert_lib.rollout(su, kk, t, p, num_steps)[:2]))
  return run(_reset_keys(task_ids, rollout_ids), _specs(task_ids), perts)


@functools.partial(jax.jit, static_argnames=("su",))
def _replay(su: suite_lib.Suite, keys, specs, perts, executed):
  """Observations {key: [N, T + 1, ...]} before each of the T commands of ``executed``
  [N, T, 7] and after the last, run open loop from each episode's start."""
  def one(key, task, pert, commands):
    state = su.reset(key, task, pert)
    state, obs = jax.lax.scan(lambda st, a: (su.step(st, a), su.observe(st)), state, commands)
    return jax.tree.map(lambda o, last: jnp.concatenate([o, last[None]]), obs, su.observe(state))
  return jax.vmap(one)(keys, specs, perts, executed)


def contexts_from(obs: dict, executed: at.Float[at.ArrayLike, "N T 7"], k: int, c: int,
                  cameras: Sequence[str], bias: at.Float[at.ArrayLike, "N 3"]) -> Contexts:
  """The last K frames C apart of an episode's J * C + 1 observations (J = executed's
  steps / C >= K - 1), with the K - 1 executed chunks between them."""
  n, t = executed.shape[:2]
  j = t // c
  if t != j * c or j < k - 1:
    raise ValueError(f"contexts_from: {t} executed steps must be J * C with J >= K - 1 "
                     f"(C={c}, K={k})")
  idx = (np.arange(k) + j - (k - 1)) * c
  return Contexts(frames={cam: obs[cam][:, idx] for cam in cameras}, proprio=obs["proprio"][:, idx],
                  steps=jnp.broadcast_to(jnp.asarray(idx, jnp.int32), (n, k)),
                  actions=executed[:, idx[0]:idx[-1]].reshape(n, k - 1, c, executed.shape[-1]),
                  bias=bias)


def record_contexts(su: suite_lib.Suite, task_ids, rollout_ids, perts, k: int, c: int,
                    cameras: Sequence[str], chunks: int = 0
                    ) -> tuple[Contexts, at.Float[at.Array, "N T 7"]]:
  """Runs the compensating expert for J = max(``chunks``, K-1) chunks and one step; returns
  the contexts of its first K frames C apart and its executed commands of the J chunks
  (T = J * C, what ``rebias_slope`` replays)."""
  j = max(chunks, k - 1)
  obs, actions = expert_run(su, task_ids, rollout_ids, perts, j * c + 1)
  first = jax.tree.map(lambda o: o[:, :(k - 1) * c + 1], obs)
  return (contexts_from(first, actions[:, :(k - 1) * c], k, c, cameras, perts.bias_pos),
          actions[:, :j * c])


def replay_contexts(su: suite_lib.Suite, task_ids, rollout_ids, perts,
                    executed: at.Float[at.ArrayLike, "N T 7"], k: int, c: int,
                    cameras: Sequence[str]) -> Contexts:
  """The contexts (``contexts_from``) of the commands ``executed`` [N, J * C, 7] replayed
  open loop from the probe episodes' starts under ``perts`` (re-simulated, re-rendered)."""
  obs = _replay(su, _reset_keys(task_ids, rollout_ids), _specs(task_ids), perts, executed)
  return contexts_from(obs, executed, k, c, cameras, perts.bias_pos)


def predict_chunk(pol: policies.VLAPolicy, ctx: Contexts, tokens, token_mask, noise,
                  proprio_shift, action_shift, consequence_shift,
                  current_shift=None) -> at.Float[at.Array, "N C 7"]:
  """The policy's chunk (robot units) for the current frame K-1 after a context of the
  K-1 recorded triplets, shifted: ``proprio_shift`` f32[N, 3] added to the position of
  every context proprio (O_j, and O'_j = frame j+1 as the consequence), ``action_shift``
  added to every context action's position, ``consequence_shift`` to the last triplet's
  O' only, ``current_shift`` (None: none) to the current frame's proprio. The shifts are
  of absolute quantities: a policy on relative actions sees each context action relative
  to its frame's shifted proprio, and its chunk is made absolute at the current frame's. Built
  with the cache as at inference (observe, commit, ..., observe, act; exact eviction:
  the window never evicts)."""
  cfg, params = pol.cfg, pol.params
  n, k = ctx.proprio.shape[:2]
  pad = lambda s: jnp.concatenate([s, jnp.zeros((n, ctx.proprio.shape[-1] - 3), s.dtype)], -1)

  shifted = lambda frame_idx, shift: ctx.proprio[:, frame_idx] + pad(shift)

  def encode(frame_idx, shift):
    images = jnp.stack([ctx.frames[cam][:, frame_idx] for cam in cfg.cameras], 1)
    prop = stats_lib.normalize(shifted(frame_idx, shift), pol.proprio_stats, pol.normalization)
    return policy_lib.encode_observation(cfg, params, images, prop)

  kv = cache_lib.reset(cfg, n)
  for j in range(k - 1):
    kv = cache_lib.observe(cfg, params, kv, encode(j, proprio_shift), tokens, token_mask,
                           ctx.steps[:, j], "exact")
    acts = pol.actions_to_model(ctx.actions[:, j] + pad(action_shift)[:, None],
                                shifted(j, proprio_shift))
    last = consequence_shift if j == k - 2 else jnp.zeros_like(consequence_shift)
    kv = cache_lib.commit(cfg, params, kv, acts, encode(j + 1, proprio_shift + last))
  current = jnp.zeros((n, 3)) if current_shift is None else current_shift
  kv = cache_lib.observe(cfg, params, kv, encode(k - 1, current), tokens, token_mask,
                         ctx.steps[:, k - 1], "exact")
  a = cache_lib.act(cfg, params, kv, noise, pol.num_steps)
  return pol.actions_from_model(a, shifted(k - 1, current))


_predict_chunk = jax.jit(predict_chunk)


def chunk_predictor(pol: policies.VLAPolicy, prepared: dict, n: int, rng, bar=None) -> Callable:
  """``predict(ctx, proprio_shift=None, action_shift=None, consequence_shift=None,
  current_shift=None) -> positions f32[N, C, 3]``: ``predict_chunk`` with one noise draw
  from ``rng`` for all calls (None: no shift); ``bar`` (a tqdm bar or None) advances by
  one per call."""
  noise = jax.random.normal(rng, (n, pol.cfg.chunk, pol.cfg.action_dim), jnp.float32)
  tokens, mask = jnp.asarray(prepared["tokens"]), jnp.asarray(prepared["token_mask"])
  zero = jnp.zeros((n, 3), jnp.float32)
  arr = lambda x: zero if x is None else jnp.asarray(x)

  def predict(ctx, *shifts):
    shifts = [arr(x) for x in shifts] + [zero] * (4 - len(shifts))
    out = _predict_chunk(pol, ctx, tokens, mask, noise, *shifts)[..., :3]
    if bar is not None:
      bar.update(1)
    return out
  return predict


def _slope_entry(kind: str, deltas_mm: Sequence[float], resp: np.ndarray) -> dict:
  deltas_m = [d / 1e3 for d in deltas_mm]
  return {**fit_slopes(deltas_m, resp), "expected": EXPECTED[REBIAS if is_rebias(kind) else kind],
          "deltas_mm": list(deltas_mm), "mean_response_mm": (-1e3 * resp.mean((1, 2))).tolist()}


def predictions_per_kind(deltas_mm: Sequence[float], axes: int = 3) -> int:
  """Chunks one intervention kind predicts: the unshifted one and one per delta and axis."""
  return 1 + len(deltas_mm) * axes


def intervention_slopes(pol: policies.VLAPolicy, ctx: Contexts, prepared: dict,
                        deltas_mm: Sequence[float], rng, bar=None) -> dict:
  """{kind: {"slope", "slope_per_axis", "stderr", "expected", "deltas_mm",
  "mean_response_mm": [D] (the pooled -response per delta)}} for every kind of ``KINDS``;
  ``bar`` (a tqdm bar or None) advances by one per predicted chunk."""
  predict = chunk_predictor(pol, prepared, ctx.proprio.shape[0], rng, bar)
  deltas_m = [d / 1e3 for d in deltas_mm]
  return {kind: _slope_entry(kind, deltas_mm, intervention_responses(
      lambda *shifts: predict(ctx, *shifts), deltas_m, kind)) for kind in KINDS}


def rebias_responses(predict: Callable, replay: Callable, deltas_m: Sequence[float],
                     axes: int = 3) -> tuple[at.Float[np.ndarray, "D N X"], at.Float[np.ndarray, "D N X"]]:
  """(responses, realized), each [D, N, X] (metres): the change of the mean commanded
  position of ``predict(Contexts) -> positions [N, C, 3]`` along axis x, and of the
  current frame's proprio position, when the context is ``replay(bias_shift [N, 3])``
  (the commands re-simulated under the bias moved by deltas[d] along x) against
  ``replay(0)``."""
  def measure(shift):
    ctx = replay(np.zeros((1, 3), np.float32) if shift is None else shift)
    return [np.asarray(predict(ctx)).mean(1), ctx.proprio[:, -1, :3]]
  resp, realized = _shift_responses(measure, deltas_m, axes)
  return resp, realized


def rebias_slope(pol: policies.VLAPolicy, su: suite_lib.Suite, task_ids, rollout_ids, perts,
                 executed: at.Float[at.ArrayLike, "N T 7"], prepared: dict,
                 deltas_mm: Sequence[float], rng, bar=None) -> dict:
  """The ``rebias`` entry of the slopes (module docstring) for the expert's commands
  ``executed`` of J = T / C chunks (``record_contexts``): {"slope", "slope_per_axis",
  "stderr", "expected", "deltas_mm", "mean_response_mm", "realized" (the current frame's
  position change per unit delta, pooled), "chunks" (J)}; ``bar`` as in
  ``intervention_slopes``."""
  k, c = pol.cfg.context_frames, pol.chunk
  predict = chunk_predictor(pol, prepared, executed.shape[0], rng, bar)
  replay = lambda shift: replay_contexts(
      su, task_ids, rollout_ids, perts.replace(bias_pos=perts.bias_pos + jnp.asarray(shift)),
      executed, k, c, pol.cfg.cameras)
  deltas_m = [d / 1e3 for d in deltas_mm]
  resp, realized = rebias_responses(predict, replay, deltas_m)
  j = executed.shape[1] // c
  return {**_slope_entry(rebias_kind(j), deltas_mm, resp), "chunks": j,
          "realized": fit_slopes(deltas_m, -realized)["slope"]}


# ----------------------------------------------------------------------------- bias switch
@functools.partial(jax.jit, static_argnames=("su", "switch_chunk", "n_chunks"))
def _tcp_path(su: suite_lib.Suite, pol, episodes: rollout_lib.Episodes, bias_before, bias_after,
              switch_chunk: int, n_chunks: int) -> at.Float[at.Array, "J N 3"]:
  """Achieved TCP positions at chunk boundaries 0..n_chunks, the bias switching from
  ``bias_before`` to ``bias_after`` [N, 3] at chunk ``switch_chunk``."""
  horizon = n_chunks * pol.chunk + 1
  eps = episodes.replace(perturbation=episodes.perturbation.replace(bias_pos=bias_before))
  carry = rollout_lib.init_carry(su, pol, eps, horizon)

  def body(c, j):
    bias = jnp.where(j >= switch_chunk, bias_after, bias_before)
    env = c.env.replace(perturbation=c.env.perturbation.replace(bias_pos=bias))
    c, _ = rollout_lib.chunk_step(su, pol, c.replace(env=env), eps.policy_key, j, horizon)
    return c, jax.vmap(su.ee_pose)(c.env)[0]

  first = jax.vmap(su.ee_pose)(carry.env)[0]
  _, pos = jax.lax.scan(body, carry, jnp.arange(n_chunks))
  return jnp.concatenate([first[None], pos], 0)


def switch_distances(su: suite_lib.Suite, pol, episodes: rollout_lib.Episodes, t1, t2,
                     switch_chunk: int, n_chunks: int) -> np.ndarray:
  """d[j, n] = |p_B - p_A| / |t2 - t1| of the achieved TCP at chunk boundary j = 0..n_chunks
  (module docstring): A under t2 throughout, B under t1 before chunk ``switch_chunk``."""
  pa = _tcp_path(su, pol, episodes, t2, t2, switch_chunk, n_chunks)
  pb = _tcp_path(su, pol, episodes, t1, t2, switch_chunk, n_chunks)
  gap = np.linalg.norm(np.asarray(t2 - t1), axis=-1)
  return np.linalg.norm(np.asarray(pb - pa), axis=-1) / gap


def chunks_to_converge(d_mean: Sequence[float], switch_chunk: int, below: float) -> int | None:
  """Chunks after the switch until the mean distance drops below ``below`` and stays
  there for every later boundary measured (None: it does not). Boundary j is after j
  chunks, so the first boundary that can show a re-estimate is switch_chunk + 1."""
  for j in range(switch_chunk + 1, len(d_mean)):
    if all(d < below for d in d_mean[j:]):
      return j - switch_chunk
  return None


# ----------------------------------------------------------------------------- command
def load(run_dir: str, step: int | None, num_steps: int | None, image_size: int):
  """(VLAPolicy with exact eviction, description) of a checkpoint, checked against the suite;
  the description names the step loaded (None for a packaged checkpoint)."""
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  if not run_dir:
    raise ValueError("--run-dir is required (a training run directory or a packaged checkpoint)")
  tcfg, params, norm = checkpoint.load_for_inference(run_dir, step)
  policies.check_compatible(tcfg.model, image_size)
  pol = policies.VLAPolicy.from_train_config(tcfg, params, norm, eviction="exact",
                                             num_steps=num_steps)
  return pol, {"experiment": tcfg.name, "checkpoint_step": checkpoint.loaded_step(run_dir, step),
               "context": tcfg.model.context,
               "context_frames": tcfg.model.context_frames,
               "relative_action_dims": list(tcfg.data.relative_action_dims)}


def probe(args: ProbeArgs, pol=None, desc: dict | None = None, su=None) -> dict:
  """Runs both measurements and writes ``probe.json``, ``probe.md`` and ``probe.png``."""
  if pol is None:
    pol, desc = load(args.run_dir, args.step, args.num_denoise_steps, args.image_size)
  ev = suites.get_suite("calib")
  cats = {c.name: c for c in ev.categories}
  if args.category not in cats or cats[args.category].family == "none":
    raise ValueError(f"--category {args.category!r}: pick a perturbed category of the calib suite: "
                     f"{[c for c in cats if cats[c].family != 'none']}")
  if min(args.rebias_chunks, default=0) < 0:
    raise ValueError(f"--rebias-chunks must be >= 0 (0 skips the re-biased replay), "
                     f"got {list(args.rebias_chunks)}")
  if args.examples < 2:
    raise ValueError(f"--examples must be >= 2 (a slope's standard error needs two), got {args.examples}")
  if len(set(args.deltas_mm)) < 2:
    raise ValueError(f"--deltas-mm needs at least two distinct values, got {list(args.deltas_mm)}")
  su = su or suites.environment(ev, args.image_size)
  suites.check_environment(ev, su)
  task_ids = suites.resolve_tasks(args.tasks, ev)
  k, c = pol.cfg.context_frames, pol.chunk
  n_all = args.examples + max(args.switch_episodes, 0)
  tid_all, rid_all, perts_all = episode_specs(cats[args.category], task_ids, n_all)
  first = lambda x: x[:args.examples]
  tid, rid, perts = first(tid_all), first(rid_all), jax.tree.map(first, perts_all)
  points = rebias_points(args.rebias_chunks, k)
  ctx, executed = record_contexts(su, tid, rid, perts, k, c, pol.cfg.cameras, max(points, default=0))
  prepared = pol.prepare([tasks_lib.TASKS[int(t)].instruction(0) for t in tid])
  with tqdm.tqdm(total=(len(KINDS) + len(points)) * predictions_per_kind(args.deltas_mm),
                 desc="probe", unit="chunk", disable=not args.progress) as bar:
    slopes = intervention_slopes(pol, ctx, prepared, args.deltas_mm, jax.random.key(0), bar)
    for j in points:
      slopes[rebias_kind(j)] = rebias_slope(pol, su, tid, rid, perts, executed[:, :j * c], prepared,
                                            args.deltas_mm, jax.random.key(0), bar)
  result = {"format": 1, "run_dir": args.run_dir, "policy": desc or {}, "category": args.category,
            "examples": args.examples, "slopes": slopes,
            "date": datetime.date.today().isoformat(),
            "device": {"platform": jax.devices()[0].platform, "kind": jax.devices()[0].device_kind},
            "versions": {"python": platform.python_version(), "jax": jax.__version__}}
  if args.switch_episodes > 0:
    n = args.switch_episodes
    rest = lambda x: x[args.examples:]                            # other episodes than the slopes'
    stid, srid, sperts = rest(tid_all), rest(rid_all), jax.tree.map(rest, perts_all)
    prep = pol.prepare([tasks_lib.TASKS[int(t)].instruction(0) for t in stid])
    keys = jnp.stack([perturb.episode_key(NAMESPACE, int(t), int(r)) for t, r in zip(stid, srid)])
    fold = lambda f: jax.vmap(lambda kk: jax.random.fold_in(kk, f))(keys)
    eps = rollout_lib.Episodes(task=tasks_lib.stack_specs([tasks_lib.TASKS[int(t)] for t in stid]),
                               perturbation=sperts, reset_key=fold(1000), policy_key=fold(1001),
                               prepared=prep)
    t1 = sperts.bias_pos
    d = switch_distances(su, pol, eps, t1, -t1, args.switch_chunk,
                         args.switch_chunk + args.chunks_after_switch)
    d_mean = d.mean(-1).tolist()
    result["switch"] = {"episodes": n, "switch_chunk": args.switch_chunk, "distance_mean": d_mean,
                        "distance_sd": d.std(-1).tolist(), "converged_below": args.converged_below,
                        "chunks_to_converge": chunks_to_converge(d_mean, args.switch_chunk,
                                                                 args.converged_below)}
  out = args.out or os.path.join(args.run_dir or "runs/probe", "probe")
  write(result, out)
  print(markdown(result))
  return result


def markdown(result: dict) -> str:
  pol = result.get("policy", {})
  lines = [f"### Context probe: {pol.get('experiment', '?')} ({pol.get('context', '?')}, "
           f"K={pol.get('context_frames', '?')})", "",
           f"{result['examples']} recorded expert contexts ({result['category']}); slope beta = "
           "-d(commanded position)/d(delta), pooled over x, y, z; a policy that reads A - O' "
           "has 1, 1, 0, 1, 1, one that continues its last command 0, 1, -1, 0, 0, one that "
           "repeats its last chunk relative to the current frame 1, 1, 0, 0, -1 (outcome "
           "shifts the current frame too: a reactive policy's is its response to it). rebias: "
           "the context's commands re-simulated and re-rendered under the bias moved by delta "
           "(images too): 1 for a reader of A - O' from proprio or images, 0 for continuation; "
           "a reactive policy's is its response to the moved current frame."
           + "".join(f" After {s['chunks']} replayed chunks the current frame moved by "
                     f"{s['realized']:.2f} per unit delta." for kind, s in result["slopes"].items()
                     if is_rebias(kind))
           + (f" Actions relative to the frame's proprio on dims {pol['relative_action_dims']}."
              if pol.get("relative_action_dims") else ""), "",
           "| intervention | beta | s.e. | per axis (x, y, z) | expected |", "|---|---:|---:|---|---:|"]
  for kind, s in result["slopes"].items():
    axes = ", ".join(f"{v:.2f}" for v in s["slope_per_axis"])
    lines.append(f"| {kind} | {s['slope']:.3f} | {s['stderr']:.3f} | {axes} | {s['expected']:.0f} |")
  sw = result.get("switch")
  if sw:
    conv = sw["chunks_to_converge"]
    lines += ["", f"Bias switch at chunk {sw['switch_chunk']} ({sw['episodes']} episodes, t2 = -t1): "
              "mean |p_B - p_A| / |t2 - t1| per chunk boundary: "
              + ", ".join(f"{v:.2f}" for v in sw["distance_mean"]) + "; "
              + (f"below {sw['converged_below']} {conv} chunk(s) after the switch."
                 if conv is not None else f"never below {sw['converged_below']} in the chunks measured.")]
  return "\n".join(lines) + "\n"


def write(result: dict, out_dir: str) -> None:
  """probe.json, probe.md and probe.png (response against delta per kind; the switch)."""
  from reflective_jax.plots import Panel, line_panels  # pylint: disable=import-outside-toplevel
  os.makedirs(out_dir, exist_ok=True)
  with open(os.path.join(out_dir, "probe.json"), "w") as f:
    json.dump(result, f, indent=1)
  with open(os.path.join(out_dir, "probe.md"), "w") as f:
    f.write(markdown(result))
  panels = [Panel("-(change of commanded position) [mm] vs context shift [mm]",
                  {k: list(zip(s["deltas_mm"], s["mean_response_mm"]))
                   for k, s in result["slopes"].items()})]
  if result.get("switch"):
    d = result["switch"]["distance_mean"]
    panels.append(Panel(f"bias switch at chunk {result['switch']['switch_chunk']}: |pB-pA|/|t2-t1|",
                        {"mean over episodes": list(enumerate(d))}))
  line_panels(panels, os.path.join(out_dir, "probe.png"))


def main(argv: list[str] | None = None) -> None:
  import tyro  # pylint: disable=import-outside-toplevel
  args = tyro.cli(ProbeArgs, args=sys.argv[1:] if argv is None else argv,
                  prog="reflective-jax probe", description=__doc__)
  probe(args)
