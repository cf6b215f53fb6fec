"""Importer for LIBERO HDF5 demonstrations into the project's dataset format (store.py).

LIBERO layout read here (one file per task, ~50 demos each)::

  data.attrs["problem_info"]       JSON with "language_instruction"
  data/demo_<i>/actions            [T, 7]   (LIBERO: delta EE command in [-1, 1])
  data/demo_<i>/obs/agentview_rgb  uint8[T, H, W, 3] -> camera "third_person"
  data/demo_<i>/obs/eye_in_hand_rgb uint8[T, H, W, 3] -> camera "wrist"
  data/demo_<i>/obs/{ee_pos [T,3], ee_ori [T,3], gripper_states [T,2], joint_states [T,7]}

proprio = concat(ee_pos, ee_ori, gripper_states[, joint_states]) as float32 (P = 8, or 15
with ``--include-joints``); actions are stored as float32 unchanged (note: the paper converts
LIBERO to absolute EE actions by replay, which needs the simulator and is not done here).
Values round-trip exactly up to the float32 cast; images are copied bit for bit unless
``--image-size`` resizes them or ``--rotate-180`` undoes LIBERO's upside-down rendering.

Episode e of the sorted (file, demo) list goes to shard e // episodes_per_shard, so an
interrupted import resumes where it stopped. ``h5py`` is optional: ``pip install -e '.[libero]'``.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import logging
import os
import re
import sys

import numpy as np
import tyro

from reflective_jax.data.episode import Episode
from reflective_jax.data.store import DatasetWriter

log = logging.getLogger(__name__)
CAMERA_KEYS = {"third_person": "agentview_rgb", "wrist": "eye_in_hand_rgb"}
PROPRIO_KEYS = ("ee_pos", "ee_ori", "gripper_states")


def _h5py():
  try:
    import h5py  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ImportError("the LIBERO importer needs h5py: pip install -e '.[libero]'") from e
  return h5py


@dataclasses.dataclass(frozen=True)
class ImportArgs:
  """Import LIBERO HDF5 demonstrations (files or directories of *.hdf5) into OUT."""
  src: tuple[str, ...]
  out: str
  overwrite: bool = False
  episodes_per_shard: int = 50
  image_size: int | None = None   # resize square images to this size (None: keep)
  include_joints: bool = False    # append joint_states to proprio
  rotate_180: bool = False        # LIBERO renders upside down; openpi rotates by 180 degrees
  skip_bad: bool = False          # skip (and log) demos failing validation instead of raising


def _files(src) -> list[str]:
  out = []
  for s in src:
    if os.path.isdir(s):
      out += sorted(glob.glob(os.path.join(s, "*.hdf5")))
    elif os.path.exists(s):
      out.append(s)
    else:
      raise FileNotFoundError(f"LIBERO source {s} does not exist")
  if not out:
    raise FileNotFoundError(f"no .hdf5 files in {list(src)}")
  return sorted(dict.fromkeys(os.path.abspath(f) for f in out))


def _demo_keys(f, path: str) -> list[str]:
  if "data" not in f:
    raise ValueError(f"{path}: no 'data' group; not a LIBERO demonstration file")
  keys = [k for k in f["data"].keys() if re.fullmatch(r"demo_\d+", k)]
  return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _instruction(f, path: str) -> str:
  attrs = f["data"].attrs
  if "problem_info" in attrs:
    raw = attrs["problem_info"]
    info = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    if "language_instruction" in info:
      text = info["language_instruction"]
      return " ".join(text) if isinstance(text, (list, tuple)) else str(text)
  raise ValueError(f"{path}: data.attrs has no problem_info.language_instruction")


def _task_name(path: str) -> str:
  stem = os.path.splitext(os.path.basename(path))[0]
  return stem[:-len("_demo")] if stem.endswith("_demo") else stem


def _resize(images: np.ndarray, size: int) -> np.ndarray:
  from PIL import Image  # pylint: disable=import-outside-toplevel
  return np.stack([np.asarray(Image.fromarray(im).resize((size, size), Image.BILINEAR))
                   for im in images])


def read_demo(f, path: str, key: str, task_id: int, args: ImportArgs) -> Episode:
  """One demo of an open LIBERO file as an ``Episode`` (validated, naming file and demo)."""
  where = f"{path} data/{key}"
  demo = f["data"][key]
  try:
    obs = demo["obs"]
    images = {}
    for cam, k in CAMERA_KEYS.items():
      im = np.asarray(obs[k])
      if args.rotate_180:
        im = im[:, ::-1, ::-1]
      if args.image_size is not None and im.shape[1:3] != (args.image_size, args.image_size):
        im = _resize(im, args.image_size)
      images[cam] = np.ascontiguousarray(im)
    keys = PROPRIO_KEYS + (("joint_states",) if args.include_joints else ())
    proprio = np.concatenate([np.asarray(obs[k], np.float32).reshape(len(images["wrist"]), -1)
                              for k in keys], axis=1)
    actions = np.asarray(demo["actions"], np.float32)
  except KeyError as e:
    raise ValueError(f"{where}: missing dataset {e}") from e
  ep = Episode(images=images, proprio=proprio, actions=actions,
               instruction=_instruction(f, path), task_id=task_id,
               task_name=_task_name(path), perturbation={}, success=True)
  ep.validate(where)
  return ep


def import_libero(args: ImportArgs):
  """Imports ``args.src`` into ``args.out``; returns the finalized ``store.Dataset``."""
  h5py = _h5py()
  files = _files(args.src)
  writer = DatasetWriter(args.out, overwrite=args.overwrite)
  entries = []  # (file index, demo key) in a fixed global order
  for i, path in enumerate(files):
    with h5py.File(path, "r") as f:
      entries += [(i, k) for k in _demo_keys(f, path)]
  n = args.episodes_per_shard
  chunks = [entries[s:s + n] for s in range(0, len(entries), n)]
  skipped = []
  for shard, chunk in enumerate(chunks):
    if writer.has_shard(shard):
      continue
    episodes = []
    for i, key in chunk:
      with h5py.File(files[i], "r") as f:
        try:
          episodes.append(read_demo(f, files[i], key, i, args))
        except ValueError as e:
          if not args.skip_bad:
            raise
          skipped.append(str(e))
          log.warning("skipped: %s", e)
    if not episodes:
      raise ValueError(f"every demo of shard {shard} failed validation: {skipped[-len(chunk):]}")
    writer.write_shard(shard, episodes)
  if skipped:
    log.warning("skipped %d of %d demos failing validation (names above)", len(skipped),
                len(entries))
  meta = {"source": "libero", "files": files, "cameras": CAMERA_KEYS,
          "proprio": list(PROPRIO_KEYS) + (["joint_states"] if args.include_joints else []),
          "action_space": "libero_delta_eef", "delta_actions": True, "rotate_180": args.rotate_180,
          "image_size": args.image_size, "skipped": skipped, "num_shards": len(chunks)}
  return writer.finalize(meta)


def main(argv: list[str] | None = None) -> None:
  logging.basicConfig(level=logging.INFO)
  args = tyro.cli(ImportArgs, args=sys.argv[1:] if argv is None else argv)
  ds = import_libero(args)
  print(f"imported {len(ds)} episodes ({ds.num_steps} steps) into {ds.root}")
