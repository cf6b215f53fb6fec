"""The nine perturbation families (paper App. B/C, DESIGN.md §6) as pure functions of a key.

A ``Perturbation`` holds every parameter of every family at its nominal value except
those of the one sampled family, so one pytree type serves all families and vmaps.
Each family has three levels. Every continuous parameter is drawn from a magnitude
band, ``centre + sign * U[lo, hi]``:
  train    the band the training data is drawn from;
  hard     the top third of the train band (in support, ``hard_band``): fresh instances
           where the shift is large but was trained on;
  heldout  a band that starts where the train band ends (disjoint: extrapolation).
(The wrist image transform of ``camera_dagger`` is discrete and drawn from all four at
every level; the continuous parameters still make train and heldout disjoint.)

| family              | parameter          | train             | heldout            |
|---------------------|--------------------|-------------------|--------------------|
| camera_dagger       | azimuth            | +-[0, 45] deg     | +-[45, 75] deg     |
|                     | elevation (added)  | [0, 9] deg        | [9, 15] deg        |
|                     | distance scale     | [1, 1.5]          | [1.5, 2]           |
|                     | endpoint rotation  | +-[0, 6] deg/axis | +-[6, 10] deg/axis |
|                     | wrist FOV          | 75 +-[0, 7.5] deg | 75 +-[7.5, 15] deg |
|                     | wrist transform    | id/hflip/vflip/180| same               |
| robot_calib_dagger  | bias position      | +-[0, 6] mm/axis  | +-[6, 10] mm/axis  |
|                     | bias rotation      | [0, 1.8] deg      | [1.8, 3] deg       |
| robot_calib_wide    | bias position      | +-[0, 30] mm/axis | +-[30, 40] mm/axis |
| camera              | azimuth            | +-[0, 15] deg     | +-[15, 30] deg     |
|                     | elevation          | +-[0, 5] deg      | +-[5, 10] deg      |
|                     | distance scale     | 1 +-[0, 0.1]      | 1 +-[0.1, 0.25]    |
|                     | endpoint rotation  | +-[0, 3] deg/axis | +-[3, 6] deg/axis  |
| robot_init          | start offset x, y  | +-[0, 4] cm       | +-[4, 8] cm        |
|                     | start offset z     | +-[0, 3] cm       | +-[3, 5] cm        |
|                     | start yaw          | +-[0, 15] deg     | +-[15, 30] deg     |
| language            | paraphrase         | 1..4              | 5..8               |
| light               | azimuth offset     | +-[0, 60] deg     | +-[60, 150] deg    |
|                     | elevation          | 60 +-[0, 15] deg  | 60 +-[15, 30] deg  |
|                     | intensity          | 1 +-[0, 0.3]      | 1 +-[0.3, 0.6]     |
|                     | warmth (tint)      | +-[0, 0.3]        | +-[0.3, 0.6]       |
|                     | ambient            | 0.35 +-[0, 0.1]   | 0.35 +-[0.1, 0.2]  |
| background          | table/backdrop hue | [0, 0.5)          | [0.5, 1)           |
|                     | checker contrast   | [0, 0.15]         | [0.15, 0.3]        |
| noise               | pixel noise std    | [0.01, 0.04]      | [0.04, 0.08]       |
| layout              | slot permutation   | 1..8              | 9..16              |

``robot_calib_wide`` is the identifiable calibration shift: a translation only, large
enough that a bias-blind planner fails on grasp tasks (hard level: 20-30 mm per axis),
meant for a suite whose proprio reports the achieved pose (``SuiteConfig.proprio_frame``),
where nothing in one frame depends on the bias. ``robot_calib_dagger`` is the first
design (believed-pose proprio, a small band), kept so earlier results reproduce.

Only the physics sees calibration (on every command), robot_init and layout (at
reset); camera, language, light, background and noise change only what is rendered
or said. Keys: ``episode_key(suite, task_id, rollout_id)``, then one key per quantity.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from reflective_jax import array_typing as at
from reflective_jax.envs import scene

FAMILIES = ("camera_dagger", "robot_calib_dagger", "camera", "robot_init", "language",
            "light", "background", "noise", "layout", "robot_calib_wide")
LEVELS = ("train", "hard", "heldout")
HARD_FRACTION = 2 / 3     # the hard level: the top third of each train magnitude band
WRIST_TRANSFORMS = ("identity", "hflip", "vflip", "rot180")
NUM_LAYOUTS = 16
NOMINAL_WRIST_FOV = 75.0
NOMINAL_TABLE = (0.62, 0.5, 0.38)
NOMINAL_BACKDROP = (0.82, 0.85, 0.9)
_D = np.pi / 180


@struct.dataclass
class Perturbation:
  """Hidden per-episode parameters (angles in radians, lengths in metres)."""
  cam_azimuth: at.Float[at.Array, ""] = 0.0
  cam_elevation: at.Float[at.Array, ""] = 0.0
  cam_distance: at.Float[at.Array, ""] = 1.0
  cam_rotation: at.Float[at.Array, "3"] = (0.0, 0.0, 0.0)   # pan, tilt, roll
  wrist_fov: at.Float[at.Array, ""] = NOMINAL_WRIST_FOV * _D
  wrist_transform: at.Int[at.Array, ""] = 0                 # index into WRIST_TRANSFORMS
  bias_pos: at.Float[at.Array, "3"] = (0.0, 0.0, 0.0)
  bias_rot: at.Float[at.Array, "3"] = (0.0, 0.0, 0.0)       # axis-angle
  init_pos: at.Float[at.Array, "3"] = (0.0, 0.0, 0.0)
  init_yaw: at.Float[at.Array, ""] = 0.0
  paraphrase: at.Int[at.Array, ""] = 0
  light_azimuth: at.Float[at.Array, ""] = 0.0
  light_elevation: at.Float[at.Array, ""] = 60 * _D
  light_intensity: at.Float[at.Array, ""] = 1.0
  light_warmth: at.Float[at.Array, ""] = 0.0
  ambient: at.Float[at.Array, ""] = 0.35
  table_rgb: at.Float[at.Array, "3"] = NOMINAL_TABLE
  backdrop_rgb: at.Float[at.Array, "3"] = NOMINAL_BACKDROP
  checker: at.Float[at.Array, ""] = 0.0
  noise_std: at.Float[at.Array, ""] = 0.0
  layout: at.Int[at.Array, ""] = 0


_INT_FIELDS = ("wrist_transform", "paraphrase", "layout")


def nominal() -> Perturbation:
  """The unperturbed episode, as arrays."""
  p = Perturbation()
  return Perturbation(**{
      f.name: jnp.asarray(getattr(p, f.name), jnp.int32 if f.name in _INT_FIELDS else jnp.float32)
      for f in dataclasses.fields(p)})


# (field, centre, train band, heldout band, signed); bands are magnitudes (lo, hi).
_BANDS: dict[str, list[tuple[str, float, tuple, tuple, bool]]] = {
    "camera_dagger": [("cam_azimuth", 0, (0, 45 * _D), (45 * _D, 75 * _D), True),
                      ("cam_elevation", 0, (0, 9 * _D), (9 * _D, 15 * _D), False),
                      ("cam_distance", 1, (0, 0.5), (0.5, 1.0), False),
                      ("cam_rotation", 0, (0, 6 * _D), (6 * _D, 10 * _D), True),
                      ("wrist_fov", NOMINAL_WRIST_FOV * _D, (0, 7.5 * _D), (7.5 * _D, 15 * _D), True)],
    "robot_calib_dagger": [("bias_pos", 0, (0, 0.006), (0.006, 0.010), True)],
    "robot_calib_wide": [("bias_pos", 0, (0, 0.030), (0.030, 0.040), True)],
    "camera": [("cam_azimuth", 0, (0, 15 * _D), (15 * _D, 30 * _D), True),
               ("cam_elevation", 0, (0, 5 * _D), (5 * _D, 10 * _D), True),
               ("cam_distance", 1, (0, 0.1), (0.1, 0.25), True),
               ("cam_rotation", 0, (0, 3 * _D), (3 * _D, 6 * _D), True)],
    "robot_init": [("init_yaw", 0, (0, 15 * _D), (15 * _D, 30 * _D), True)],
    "light": [("light_azimuth", 0, (0, 60 * _D), (60 * _D, 150 * _D), True),
              ("light_elevation", 60 * _D, (0, 15 * _D), (15 * _D, 30 * _D), True),
              ("light_intensity", 1, (0, 0.3), (0.3, 0.6), True),
              ("light_warmth", 0, (0, 0.3), (0.3, 0.6), True),
              ("ambient", 0.35, (0, 0.1), (0.1, 0.2), True)],
    "background": [("checker", 0, (0, 0.15), (0.15, 0.3), False)],
    "noise": [("noise_std", 0, (0.01, 0.04), (0.04, 0.08), False)],
}
_SHAPES = {"cam_rotation": (3,), "bias_pos": (3,), "bias_rot": (3,), "init_pos": (3,),
           "table_rgb": (3,), "backdrop_rgb": (3,)}
_ROT_ANGLE = {"train": (0, 1.8 * _D), "heldout": (1.8 * _D, 3 * _D)}
_INIT_XY = {"train": (0, 0.04), "heldout": (0.04, 0.08)}
_INIT_Z = {"train": (0, 0.03), "heldout": (0.03, 0.05)}
_PARAPHRASES = {"train": (1, 5), "heldout": (5, 9)}
_LAYOUTS = {"train": (1, 9), "heldout": (9, NUM_LAYOUTS + 1)}
_HUES = {"train": (0.0, 0.5), "heldout": (0.5, 1.0)}

# Documented global ranges (union over families and levels), checked by validate().
RANGES: dict[str, tuple[float, float]] = {
    "cam_azimuth": (-75 * _D, 75 * _D), "cam_elevation": (-10 * _D, 15 * _D),
    "cam_distance": (0.75, 2.0), "cam_rotation": (-10 * _D, 10 * _D),
    "wrist_fov": (60 * _D, 90 * _D), "wrist_transform": (0, 3),
    "bias_pos": (-0.040, 0.040), "bias_rot": (-3 * _D, 3 * _D),
    "init_pos": (-0.08, 0.08), "init_yaw": (-30 * _D, 30 * _D), "paraphrase": (0, 8),
    "light_azimuth": (-150 * _D, 150 * _D), "light_elevation": (30 * _D, 90 * _D),
    "light_intensity": (0.4, 1.6), "light_warmth": (-0.6, 0.6), "ambient": (0.15, 0.55),
    "table_rgb": (0.0, 1.0), "backdrop_rgb": (0.0, 1.0), "checker": (0.0, 0.3),
    "noise_std": (0.0, 0.08), "layout": (0, NUM_LAYOUTS),
}


def check_name(family: str, level: str = "train") -> None:
  if family not in FAMILIES + ("none",):
    raise ValueError(f"unknown perturbation family {family!r}; valid: {('none',) + FAMILIES}")
  if level not in LEVELS:
    raise ValueError(f"unknown perturbation level {level!r}; valid: {LEVELS}")


def episode_key(suite: str, task_id: int, rollout_id: int) -> at.Key[at.Array, ""]:
  """The key of one rollout: a pure function of (suite name, task id, rollout id)."""
  base = jax.random.key(zlib.crc32(suite.encode()) & 0x7FFFFFFF)
  return jax.random.fold_in(jax.random.fold_in(base, task_id), rollout_id)


def _band(key, centre, band, signed, shape):
  k_mag, k_sign = jax.random.split(key)
  mag = jax.random.uniform(k_mag, shape, minval=band[0], maxval=band[1])
  sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, shape), 1.0, -1.0) if signed else 1.0
  return jnp.float32(centre) + sign * mag


def _hsv(h, s, v):
  """HSV in [0, 1] -> RGB (a smooth approximation good enough for colours)."""
  k = jnp.mod(jnp.array([5.0, 3.0, 1.0]) + h * 6.0, 6.0)
  return v - v * s * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def hard_band(band: tuple[float, float]) -> tuple[float, float]:
  """The ``hard`` level's magnitudes: the top ``1 - HARD_FRACTION`` of a train band."""
  lo, hi = band
  return (lo + HARD_FRACTION * (hi - lo), hi)


def _level_band(level: str, train: tuple, heldout: tuple) -> tuple:
  return {"train": train, "hard": hard_band(train), "heldout": heldout}[level]


def _discrete(table: dict[str, tuple[int, int]], level: str) -> tuple[int, int]:
  """A discrete family's id range: its train set is all of its support (hard = train)."""
  return table["heldout" if level == "heldout" else "train"]


def sample(key: at.Key[at.Array, ""], family: str, level: str = "train") -> Perturbation:
  """Draws one perturbation of ``family`` at ``level`` ("none" gives the nominal one)."""
  check_name(family, level)
  p = nominal()
  if family == "none":
    return p
  upd = {}
  keys = jax.random.split(key, 8)
  for i, (field, centre, tr, ho, signed) in enumerate(_BANDS.get(family, [])):
    upd[field] = _band(jax.random.fold_in(keys[0], i), centre, _level_band(level, tr, ho), signed,
                       _SHAPES.get(field, ()))
  if family == "camera_dagger":
    upd["wrist_transform"] = jax.random.randint(keys[1], (), 0, len(WRIST_TRANSFORMS))
  elif family == "robot_calib_dagger":
    axis = jax.random.normal(keys[1], (3,))
    lo, hi = _level_band(level, _ROT_ANGLE["train"], _ROT_ANGLE["heldout"])
    angle = jax.random.uniform(keys[2], (), minval=lo, maxval=hi)
    upd["bias_rot"] = axis / jnp.linalg.norm(axis) * angle
  elif family == "robot_init":
    xy = _band(keys[1], 0, _level_band(level, _INIT_XY["train"], _INIT_XY["heldout"]), True, (2,))
    z = _band(keys[2], 0, _level_band(level, _INIT_Z["train"], _INIT_Z["heldout"]), True, (1,))
    upd["init_pos"] = jnp.concatenate([xy, z])
  elif family == "language":
    upd["paraphrase"] = jax.random.randint(keys[1], (), *_discrete(_PARAPHRASES, level))
  elif family == "background":
    lo, hi = _level_band(level, _HUES["train"], _HUES["heldout"])
    h = jax.random.uniform(keys[1], (2,), minval=lo, maxval=hi)
    s = jax.random.uniform(keys[2], (2,), minval=0.2, maxval=0.6)
    v = jax.random.uniform(keys[3], (2,), minval=0.4, maxval=0.85)
    upd["table_rgb"] = _hsv(h[0], s[0], v[0])
    upd["backdrop_rgb"] = _hsv(h[1], s[1], v[1])
  elif family == "layout":
    upd["layout"] = jax.random.randint(keys[1], (), *_discrete(_LAYOUTS, level))
  return p.replace(**{k: jnp.asarray(v, jnp.int32 if k in _INT_FIELDS else jnp.float32)
                      for k, v in upd.items()})


def for_episode(suite: str, task_id: int, rollout_id: int, family: str,
                level: str = "train") -> Perturbation:
  """The perturbation of one rollout, deterministic in (suite, task, rollout, family, level)."""
  key = jax.random.fold_in(episode_key(suite, task_id, rollout_id), 1 + FAMILIES.index(family)
                           if family in FAMILIES else 0)
  return sample(key, family, level)


def bias_schedule(key: at.Key[at.Array, ""], family: str, level: str, first: at.Float[at.ArrayLike, "3"],
                  num_chunks: int, redraw_prob: float) -> at.Float[at.Array, "N 3"]:
  """A translation bias per chunk (``expert.rollout``'s ``bias_schedule``): ``first`` in
  chunk 0; at each later chunk boundary, with probability ``redraw_prob``, a fresh draw of
  ``family``'s bias at ``level``, else the previous chunk's. A family without a bias
  (or "none") keeps ``first`` throughout."""
  check_name(family, level)
  if not 0.0 <= redraw_prob <= 1.0:
    raise ValueError(f"redraw probability must be in [0, 1], got {redraw_prob}")
  first = jnp.broadcast_to(jnp.asarray(first, jnp.float32), (num_chunks, 3))
  if "bias_pos" not in {field for field, *_ in _BANDS.get(family, [])}:
    return first
  k_draw, k_when = jax.random.split(jax.random.fold_in(key, 0xB1A5))
  draws = jax.vmap(lambda k: sample(k, family, level).bias_pos)(jax.random.split(k_draw, num_chunks))
  redraw = jax.random.bernoulli(k_when, redraw_prob, (num_chunks,)).at[0].set(False)
  last = jax.lax.cummax(jnp.where(redraw, jnp.arange(num_chunks), 0))   # latest redraw <= j
  return jnp.where((last > 0)[:, None], draws[last], first)


def validate(p: Perturbation) -> None:
  """Refuses (ValueError) concrete values outside the documented RANGES."""
  for field, (lo, hi) in RANGES.items():
    v = getattr(p, field)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(v)):
      continue
    v = np.asarray(v)
    if not np.all(np.isfinite(v)) or np.any(v < lo - 1e-6) or np.any(v > hi + 1e-6):
      raise ValueError(f"perturbation {field}={v.tolist()} is outside its documented range "
                       f"[{lo:.6g}, {hi:.6g}] (see reflective_jax.envs.perturb)")


def to_dict(p: Perturbation, family: str = "none", level: str = "train") -> dict[str, Any]:
  """Flat JSON-serialisable description: family, level and the parameters it sets."""
  out: dict[str, Any] = {"family": family, "level": level}
  ref = nominal()
  for field in RANGES:
    v, r = np.asarray(getattr(p, field)), np.asarray(getattr(ref, field))
    if not np.array_equal(v, r):
      out[field] = v.tolist()
  return out


def layout_slots(index: int) -> np.ndarray:
  """int32[len(scene.ITEMS)]: the slot of each item under layout ``index`` (0 nominal)."""
  return _LAYOUT_TABLE[index]


def _layout_table() -> np.ndarray:
  rng = np.random.default_rng(20240617)  # a fixed table, not a global RNG
  nominal_slots = [scene.NOMINAL_SLOTS[n] for n in scene.ITEMS]
  rows = [nominal_slots]
  while len(rows) < NUM_LAYOUTS + 1:
    perm = rng.permutation(9)[:len(scene.ITEMS)].tolist()
    if perm not in rows:
      rows.append(perm)
  return np.array(rows, np.int32)


_LAYOUT_TABLE = _layout_table()
