"""A jittable struct-of-arrays ray caster for the scene's primitives (boxes, cylinders).

``mjx.ray`` skips cylinders, so the suite casts its own rays: one primary ray per
pixel, rays held as separate x, y, z arrays of shape [R] (DESIGN.md §6: 3.7x faster
than a trailing xyz axis), tested against every drawn geom at once ([G, R] arrays),
nearest hit wins. Shading is lambert from one directional light plus ambient:
``rgb = albedo * (ambient + intensity * light_rgb * max(0, n . l))``; no shadows.
Misses show the backdrop colour. The table top has an optional checker pattern
(``Perturbation.checker``). Both cameras are cast in one call, vmap it for batches.

Cameras (pinhole, square pixels, MuJoCo convention: looking along -z, y up):
  third_person  looks at ``LOOKAT`` from azimuth 0 (+x side), elevation 50 deg,
                distance 0.62 m, fovy 45 deg; perturbed by azimuth (about the vertical
                through LOOKAT), added elevation, distance scale, then endpoint
                rotations pan / tilt / roll about the camera's own y / x / z axes.
  wrist         rigidly on the gripper at ``scene.WRIST_CAM_POS``, looking along the
                gripper's -z; image up = gripper +x, fingers at the left/right edges;
                fovy ``Perturbation.wrist_fov``; image transforms (h/v flip, 180)
                are done by mirroring the pixel grid, so they equal flipped images.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from reflective_jax import array_typing as at
from reflective_jax.envs import scene

LOOKAT = (0.0, 0.0, 0.02)
THIRD_AZIMUTH, THIRD_ELEVATION, THIRD_DISTANCE, THIRD_FOVY = 0.0, 50.0, 0.62, 45.0
LIGHT_AZIMUTH = 35.0  # nominal light azimuth (deg) in world; elevation is a parameter
CHECKER_SIZE = 0.05   # m
_EPS = 1e-4


@dataclasses.dataclass(frozen=True)
class GeomTable:
  """Static per-geom tables (numpy), split by primitive type."""
  box_ids: np.ndarray      # int[Gb] MuJoCo geom ids
  box_size: np.ndarray     # f32[Gb, 3] half sizes
  cyl_ids: np.ndarray      # int[Gc]
  cyl_size: np.ndarray     # f32[Gc, 2] radius, half height
  rgb: np.ndarray          # f32[Gb + Gc, 3], boxes first
  table: int               # index of the table in the concatenated order

  @staticmethod
  def from_model(m: mujoco.MjModel, geom_ids, table_geom: int) -> "GeomTable":
    box = [g for g in geom_ids if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    cyl = [g for g in geom_ids if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER]
    other = sorted(set(geom_ids) - set(box) - set(cyl))
    if other:
      raise ValueError(f"renderer draws boxes and cylinders only; geoms {other} have types "
                       f"{[int(m.geom_type[g]) for g in other]} (put them in group 3)")
    ids = box + cyl
    return GeomTable(np.array(box, np.int32), m.geom_size[box].astype(np.float32),
                     np.array(cyl, np.int32), m.geom_size[cyl, :2].astype(np.float32),
                     m.geom_rgba[ids, :3].astype(np.float32), ids.index(table_geom))


def _mat_from_quat(q):
  w, x, y, z = q
  return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot(axis: int, a):
  c, s = jnp.cos(a), jnp.sin(a)
  o, z = jnp.ones_like(a), jnp.zeros_like(a)
  if axis == 0:
    return jnp.array([[o, z, z], [z, c, -s], [z, s, c]])
  if axis == 1:
    return jnp.array([[c, z, s], [z, o, z], [-s, z, c]])
  return jnp.array([[c, -s, z], [s, c, z], [z, z, o]])


def third_person_camera(p) -> tuple[at.Float[at.Array, "3"], at.Float[at.Array, "3 3"]]:
  """Position and world-from-camera rotation of the (perturbed) third-person camera."""
  az = jnp.deg2rad(THIRD_AZIMUTH) + p.cam_azimuth
  el = jnp.deg2rad(THIRD_ELEVATION) + p.cam_elevation
  dist = THIRD_DISTANCE * p.cam_distance
  look = jnp.asarray(LOOKAT)
  pos = look + dist * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
  fwd = (look - pos) / dist
  right = jnp.cross(fwd, jnp.array([0.0, 0.0, 1.0]))
  right = right / jnp.linalg.norm(right)
  up = jnp.cross(right, fwd)
  rot = jnp.stack([right, up, -fwd], axis=1)
  r = p.cam_rotation
  return pos, rot @ _rot(1, r[0]) @ _rot(0, r[1]) @ _rot(2, r[2])


# Wrist camera axes in the gripper frame: x_cam = -y_g, y_cam = x_g, z_cam = z_g.
_WRIST_R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)


def wrist_camera(ee_pos, ee_quat):
  rg = _mat_from_quat(ee_quat)
  return ee_pos + rg @ jnp.asarray(scene.WRIST_CAM_POS), rg @ jnp.asarray(_WRIST_R)


def camera_rays(pos, rot, fovy, size: int, u_sign=1.0, v_sign=1.0):
  """Ray origins (3 scalars) and directions (3 arrays [H*W], unnormalised), row-major,
  row 0 at the top. The grid is exactly symmetric, so flipping a sign mirrors pixels."""
  k = jnp.arange(size, dtype=jnp.float32)
  g = (2 * k + 1 - size) / size                                  # exact +-symmetry
  tan = jnp.tan(fovy / 2)
  u = jnp.broadcast_to(g[None, :], (size, size)).reshape(-1) * (u_sign * tan)
  v = jnp.broadcast_to(g[:, None], (size, size)).reshape(-1) * (-v_sign * tan)
  dirs = [rot[i, 0] * u + rot[i, 1] * v - rot[i, 2] for i in range(3)]
  return [pos[i] for i in range(3)], dirs


def _safe_inv(x):
  return 1.0 / jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _local(o, d, c, m):
  """Ray (SoA) into geom frames: o, d lists of [R]; c [G,3], m [G,3,3] -> lists of [G,R]."""
  rel = [o[i][None] - c[:, i, None] for i in range(3)]
  ol = [sum(m[:, i, k, None] * rel[i] for i in range(3)) for k in range(3)]
  dl = [sum(m[:, i, k, None] * d[i][None] for i in range(3)) for k in range(3)]
  return ol, dl


def _hit_boxes(o, d, c, m, size):
  ol, dl = _local(o, d, c, m)
  tn, tf = -jnp.inf, jnp.inf
  for k in range(3):
    inv = _safe_inv(dl[k])
    s = size[:, k, None]
    t1, t2 = (-s - ol[k]) * inv, (s - ol[k]) * inv
    tn, tf = jnp.maximum(tn, jnp.minimum(t1, t2)), jnp.minimum(tf, jnp.maximum(t1, t2))
  return jnp.where((tf >= tn) & (tn > _EPS), tn, jnp.inf)


def _hit_cylinders(o, d, c, m, size):
  ol, dl = _local(o, d, c, m)
  r, h = size[:, 0, None], size[:, 1, None]
  a = dl[0] ** 2 + dl[1] ** 2
  b = 2 * (ol[0] * dl[0] + ol[1] * dl[1])
  cc = ol[0] ** 2 + ol[1] ** 2 - r * r
  disc = b * b - 4 * a * cc
  ts = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(2 * a, 1e-20)
  side_ok = (disc >= 0) & (ts > _EPS) & (jnp.abs(ol[2] + ts * dl[2]) <= h)
  t = jnp.where(side_ok, ts, jnp.inf)
  inv = _safe_inv(dl[2])
  for zc in (h, -h):
    tc = (zc - ol[2]) * inv
    x, y = ol[0] + tc * dl[0], ol[1] + tc * dl[1]
    t = jnp.minimum(t, jnp.where((tc > _EPS) & (x * x + y * y <= r * r), tc, jnp.inf))
  return t


def cast(geoms: GeomTable, geom_xpos, geom_xmat, o, d):
  """Nearest hit per ray: (t [R], geom index [R] in GeomTable order, world normal 3x[R])."""
  bc, bm = geom_xpos[geoms.box_ids], geom_xmat[geoms.box_ids]
  cc, cm = geom_xpos[geoms.cyl_ids], geom_xmat[geoms.cyl_ids]
  t_all = jnp.concatenate([_hit_boxes(o, d, bc, bm, jnp.asarray(geoms.box_size)),
                           _hit_cylinders(o, d, cc, cm, jnp.asarray(geoms.cyl_size))], axis=0)
  idx = jnp.argmin(t_all, axis=0)
  t = jnp.min(t_all, axis=0)
  # Normal of the winning geom, from the hit point in its frame.
  c_all, m_all = jnp.concatenate([bc, cc]), jnp.concatenate([bm, cm])
  nb = len(geoms.box_ids)
  size3 = jnp.concatenate([jnp.asarray(geoms.box_size),
                           jnp.asarray(geoms.cyl_size)[:, [0, 0, 1]]])
  tt = jnp.where(jnp.isfinite(t), t, 0.0)
  hit = [o[i] + tt * d[i] for i in range(3)]
  cw, mw, sw = c_all[idx], m_all[idx], size3[idx]                   # [R,3], [R,3,3], [R,3]
  pl = [sum(mw[:, i, k] * (hit[i] - cw[:, i]) for i in range(3)) for k in range(3)]
  q = [jnp.abs(pl[k]) / sw[:, k] for k in range(3)]
  is_box = idx < nb
  # box: the face whose normalised coordinate is largest.
  ax0, ax1 = (q[0] >= q[1]) & (q[0] >= q[2]), (q[1] > q[0]) & (q[1] >= q[2])
  ax = [ax0, ax1, ~ax0 & ~ax1]
  nb_l = [jnp.where(ax[k], jnp.sign(pl[k]), 0.0) for k in range(3)]
  # cylinder: a cap if |z|/h beats the radial ratio, else radial.
  rho = jnp.sqrt(pl[0] ** 2 + pl[1] ** 2) + 1e-12
  cap = q[2] > rho / sw[:, 0]
  nc_l = [jnp.where(cap, 0.0, pl[0] / rho), jnp.where(cap, 0.0, pl[1] / rho),
          jnp.where(cap, jnp.sign(pl[2]), 0.0)]
  nl = [jnp.where(is_box, nb_l[k], nc_l[k]) for k in range(3)]
  n = [sum(mw[:, i, k] * nl[k] for k in range(3)) for i in range(3)]
  return t, idx, n, hit


def shade(geoms: GeomTable, p, t, idx, n, hit):
  """Lambert shading -> f32[R, 3] in [0, 1] (before noise)."""
  az = jnp.deg2rad(LIGHT_AZIMUTH) + p.light_azimuth
  el = p.light_elevation
  l = [jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)]
  lam = jnp.maximum(0.0, n[0] * l[0] + n[1] * l[1] + n[2] * l[2])
  w = p.light_warmth
  light_rgb = jnp.stack([1 + 0.35 * w, 1 + 0.05 * w, 1 - 0.35 * w])
  rgb = jnp.asarray(geoms.rgb)[idx]                                   # [R, 3]
  chk = (jnp.floor(hit[0] / CHECKER_SIZE) + jnp.floor(hit[1] / CHECKER_SIZE)) % 2
  table_rgb = p.table_rgb[None] * (1 - p.checker * chk)[:, None]
  rgb = jnp.where((idx == geoms.table)[:, None], table_rgb, rgb)
  lit = rgb * (p.ambient + p.light_intensity * light_rgb[None] * lam[:, None])
  return jnp.where(jnp.isfinite(t)[:, None], lit, p.backdrop_rgb[None])


def render_cameras(geoms: GeomTable, geom_xpos: at.Float[at.Array, "G 3"],
                   geom_xmat: at.Float[at.Array, "G 3 3"], ee_pos: at.Float[at.Array, "3"],
                   ee_quat: at.Float[at.Array, "4"], p, key: at.Key[at.Array, ""],
                   size: int = 64) -> tuple[at.UInt8[at.Array, "H W 3"], at.UInt8[at.Array, "H W 3"]]:
  """Both cameras of one environment in one cast: (third_person, wrist) uint8[H, W, 3]."""
  tp, tr = third_person_camera(p)
  wp, wr = wrist_camera(ee_pos, ee_quat)
  tf = p.wrist_transform
  u_sign = jnp.where((tf == 1) | (tf == 3), -1.0, 1.0)
  v_sign = jnp.where((tf == 2) | (tf == 3), -1.0, 1.0)
  o1, d1 = camera_rays(tp, tr, jnp.deg2rad(THIRD_FOVY), size)
  o2, d2 = camera_rays(wp, wr, p.wrist_fov, size, u_sign, v_sign)
  n_pix = size * size
  o = [jnp.concatenate([jnp.full((n_pix,), o1[i]), jnp.full((n_pix,), o2[i])]) for i in range(3)]
  d = [jnp.concatenate([d1[i], d2[i]]) for i in range(3)]
  t, idx, n, hit = cast(geoms, geom_xpos, geom_xmat, o, d)
  rgb = shade(geoms, p, t, idx, n, hit)
  rgb = rgb + p.noise_std * jax.random.normal(key, rgb.shape)
  img = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255).astype(jnp.uint8).reshape(2, size, size, 3)
  return img[0], img[1]


def depth_and_ids(geoms: GeomTable, geom_xpos, geom_xmat, pos, rot, fovy, size: int):
  """Ray distance along unit directions f32[H,W] (inf = miss) and MuJoCo geom id int[H,W]
  (-1 = miss) for one camera; for checks against mujoco.mj_ray / MuJoCo's renderer."""
  o, d = camera_rays(pos, rot, fovy, size)
  norm = jnp.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
  t, idx, _, _ = cast(geoms, geom_xpos, geom_xmat, o, d)
  ids = jnp.asarray(np.concatenate([geoms.box_ids, geoms.cyl_ids]))[idx]
  return (t * norm).reshape(size, size), jnp.where(jnp.isfinite(t), ids, -1).reshape(size, size)
