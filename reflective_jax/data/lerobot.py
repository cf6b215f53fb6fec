"""``reflective-jax import-lerobot SRC --out ROOT``: a local LeRobot dataset (v2.0, v2.1 or
v3.0; cameras as images in the parquet or as MP4 videos) into the project's format (store.py).

``--map ROLE=FEATURE ...`` says which LeRobot features become what; roles are ``proprio``,
``actions`` (one feature, or several joined with ``+`` and concatenated in that order),
``task`` (``task``: the text of the frame's ``task_index``) and any other name, which is a
camera of the imported dataset (``[A-Za-z0-9_]+``). The defaults are openpi's LIBERO layout
(``physical-intelligence/libero``)::

  third_person=image  wrist=wrist_image  proprio=state  actions=actions  task=task

Naming any camera in ``--map`` replaces the default cameras; the other roles keep their
defaults unless named. Values are copied as float32 at their own dimension (the pipeline pads
them to ``ModelConfig.proprio_dim``/``action_dim`` and masks the padding); actions are kept as
they are, and ``--action-space delta|absolute`` (required: LeRobot's metadata does not say)
is recorded as ``metadata["action_space"]`` and ``metadata["delta_actions"]``. Images are
resized to ``--image-size`` (bilinear; a non-square image is padded to a square first, as
openpi's ``resize_with_pad`` does). An episode's instruction is its first frame's task.

Streaming and resumption: episodes are read one at a time and written in shards of at most
``--shard-mb`` of arrays; shard boundaries are planned from the episode lengths before any
frame is read and recorded in ``ROOT/lerobot_import.json``, so a rerun with the same source and
options skips the shards already on disk, and a rerun with others is refused (``--overwrite``
starts over). ``index.json``, which ``store.Dataset`` needs, is written only after every
shard, so an interrupted or failed import never leaves a dataset that loads.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import os
import re
import shutil
import sys
from typing import Literal

import numpy as np
import tqdm
import tyro

from reflective_jax.data import lerobot_format as fmt
from reflective_jax.data.episode import Episode
from reflective_jax.data.store import DatasetWriter, INDEX_FILE, STATS_FILE

log = logging.getLogger(__name__)
PLAN_FILE = "lerobot_import.json"
ROLES = ("proprio", "actions", "task")
DEFAULT_MAP = {"third_person": "image", "wrist": "wrist_image", "proprio": "state",
               "actions": "actions", "task": fmt.TASK_FEATURE}
_CAMERA_RE = re.compile(r"^[A-Za-z0-9_]+$")
_NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")


@dataclasses.dataclass(frozen=True)
class FeatureMap:
  """Which LeRobot features the importer reads.

  Attributes:
    cameras: camera name of the imported dataset -> LeRobot feature (dtype image or video).
    proprio: features concatenated (in order) into proprio.
    actions: features concatenated (in order) into actions.
    task: ``task`` (the task text of the frame's task_index) or a string feature.
  """
  cameras: dict[str, str]
  proprio: tuple[str, ...]
  actions: tuple[str, ...]
  task: str

  def to_dict(self) -> dict:
    return {"cameras": dict(self.cameras), "proprio": list(self.proprio),
            "actions": list(self.actions), "task": self.task}


def parse_map(entries: tuple[str, ...] | list[str]) -> FeatureMap:
  """``("wrist=observation.images.wrist", "actions=action", ...)`` over ``DEFAULT_MAP``."""
  given: dict[str, str] = {}
  for entry in entries:
    role, sep, feature = entry.partition("=")
    if not sep or not role or not feature:
      raise ValueError(f"--map entry {entry!r} is not ROLE=FEATURE (e.g. proprio=observation.state)")
    if role in given:
      raise ValueError(f"--map names {role!r} twice")
    if role not in ROLES and not _CAMERA_RE.match(role):
      raise ValueError(f"--map camera name {role!r} must match {_CAMERA_RE.pattern}")
    given[role] = feature
  cameras = {r: f for r, f in given.items() if r not in ROLES} or \
      {r: f for r, f in DEFAULT_MAP.items() if r not in ROLES}
  merged = {**DEFAULT_MAP, **given}
  return FeatureMap(cameras=cameras, proprio=tuple(merged["proprio"].split("+")),
                    actions=tuple(merged["actions"].split("+")), task=merged["task"])


@dataclasses.dataclass(frozen=True)
class ImportArgs:
  """Import a local LeRobot dataset (v2.0, v2.1 or v3.0) into OUT."""
  src: tyro.conf.Positional[str]   # the LeRobot dataset's folder (holding meta/info.json)
  out: str                         # the dataset to write (store.py's format)
  action_space: Literal["delta", "absolute"]   # what the actions are (kept as they are)
  map: tuple[str, ...] = ()       # ROLE=FEATURE entries over the openpi LIBERO defaults
  image_size: int | None = None   # square side to resize cameras to (None: keep)
  shard_mb: float = 512.0         # arrays per shard (bounds the memory an import holds)
  tolerance_s: float = 1e-4       # video frame to parquet timestamp (LeRobot's default)
  overwrite: bool = False         # replace a finalized dataset or a partial import in OUT
  progress: bool = True           # a tqdm progress bar over frames
  threads: int = 0                # image decode/resize threads (0: one per CPU core)


def check_features(src: fmt.LeRobotSource, fmap: FeatureMap) -> tuple[str, ...]:
  """Checks the mapped features against info.json; returns the video features."""
  videos = []
  for cam, key in fmap.cameras.items():
    dtype = src.feature(key, cam)["dtype"]
    if dtype not in ("image", "video"):
      raise ValueError(f"{src.info_path}: feature {key!r} (--map {cam}={key}) has dtype {dtype!r}, "
                       "a camera needs dtype image or video")
    if dtype == "video":
      videos.append(key)
  for role in ("proprio", "actions"):
    for key in getattr(fmap, role):
      dtype = src.feature(key, role)["dtype"]
      if dtype not in _NUMERIC:
        raise ValueError(f"{src.info_path}: feature {key!r} (--map {role}={key}) has dtype "
                         f"{dtype!r}, {role} needs numbers")
  if fmap.task != fmt.TASK_FEATURE:
    src.feature(fmap.task, "task")
  elif "task_index" not in src.features:
    raise ValueError(f"{src.info_path}: no feature 'task_index' for --map task=task")
  return tuple(videos)


def frame_bytes(src: fmt.LeRobotSource, fmap: FeatureMap, image_size: int | None) -> int:
  """Bytes one imported frame takes (images dominate; from info.json's shapes)."""
  total = 4 * 64   # proprio and actions, generously
  for key in fmap.cameras.values():
    shape = src.features[key].get("shape") or [1, 1, 3]
    total += 3 * image_size ** 2 if image_size else int(np.prod(shape))
  return total


def plan_shards(lengths: list[int], bytes_per_frame: int, shard_bytes: float) -> list[list[int]]:
  """Consecutive episodes (positions into ``lengths``) grouped into shards of at most
  ``shard_bytes`` (an episode larger than that gets a shard of its own)."""
  shards: list[list[int]] = []
  size = 0.0
  for i, t in enumerate(lengths):
    ep = t * bytes_per_frame
    if not shards or size + ep > shard_bytes:
      shards.append([])
      size = 0.0
    shards[-1].append(i)
    size += ep
  return shards


class EpisodeReader:
  """Reads LeRobot episodes (in any order, fastest in file order) as ``Episode``s, keeping
  the current parquet file and one video per camera open between episodes."""

  def __init__(self, src: fmt.LeRobotSource, fmap: FeatureMap, image_size: int | None,
               tolerance_s: float, threads: int = 1):
    self.src, self.fmap, self.size, self.tol = src, fmap, image_size, tolerance_s
    self._rows: fmt.ParquetRows | None = None
    self._videos: dict[str, fmt.VideoReader] = {}
    # Pillow's decoders and resize and PyAV's colour conversion release the GIL.
    self._pool = concurrent.futures.ThreadPoolExecutor(threads) if threads > 1 else None

  def close(self) -> None:
    for v in self._videos.values():
      v.close()
    self._videos = {}
    if self._pool is not None:
      self._pool.shutdown()

  def _submit(self, fn, *args):
    if self._pool is None:
      return _Done(fn(*args))
    return self._pool.submit(fn, *args)

  def _parquet(self, path: str) -> fmt.ParquetRows:
    if self._rows is None or self._rows.path != path:
      self._rows = fmt.ParquetRows(path)
    return self._rows

  def _video(self, key: str, path: str) -> fmt.VideoReader:
    if key in self._videos and self._videos[key].path != path:
      self._videos.pop(key).close()
    if key not in self._videos:
      self._videos[key] = fmt.VideoReader(path)
    return self._videos[key]

  def _image(self, data: bytes, where: str) -> np.ndarray:
    return fmt.to_square(fmt.decode_image(data, where), self.size)

  def _numbers(self, table, keys: tuple[str, ...], role: str, where: str) -> np.ndarray:
    parts = []
    for key in keys:
      x = fmt.column_array(table, key, where)
      if not np.all(np.isfinite(x)):
        t = int(np.argwhere(~np.isfinite(x))[0, 0])
        raise ValueError(f"{where} field {key!r} (--map {role}): NaN or inf at frame {t}")
      parts.append(x)
    return np.concatenate(parts, axis=1)

  def read(self, ref: fmt.EpisodeRef) -> Episode:
    src, fmap, where = self.src, self.fmap, ref.where
    rows = self._parquet(ref.data_file)
    image_keys = [k for k in fmap.cameras.values() if src.features[k]["dtype"] == "image"]
    wanted = [*fmap.proprio, *fmap.actions, *image_keys,
              *([fmap.task] if fmap.task != fmt.TASK_FEATURE else ["task_index"]),
              "timestamp", "episode_index"]
    wanted = list(dict.fromkeys(wanted))
    if missing := [k for k in wanted if k not in rows.names and k not in ("timestamp",
                                                                          "episode_index")]:
      raise ValueError(f"{where}: the parquet file has no column {missing[0]!r} "
                       f"(columns: {rows.names})")
    table = rows.read(ref.row_start, ref.row_start + ref.length,
                      [k for k in wanted if k in rows.names])
    if table.num_rows != ref.length:
      raise ValueError(f"{where}: length mismatch, {table.num_rows} parquet rows for "
                       f"{ref.length} frames")
    if "episode_index" in table.column_names:
      got = np.unique(np.asarray(table.column("episode_index").to_numpy()))
      if got.tolist() != [ref.index]:
        raise ValueError(f"{where}: length mismatch, rows {ref.row_start}..{ref.row_start + ref.length - 1} "
                         f"hold episode_index {got.tolist()[:4]}; the episodes table is off")
    proprio = self._numbers(table, fmap.proprio, "proprio", where)
    actions = self._numbers(table, fmap.actions, "actions", where)
    if "timestamp" in table.column_names:
      times = np.asarray(table.column("timestamp").to_numpy(), np.float64)
    else:
      times = np.arange(ref.length) / src.fps
    images = {}
    for cam, key in fmap.cameras.items():
      if key in image_keys:
        pending = [self._submit(self._image, data, f"{where} field {key!r} frame {t}")
                   for t, data in enumerate(fmt.image_bytes(table, key, src.root, where))]
      else:
        path, start = ref.videos[key]
        pending = self._video(key, path).frames_at(
            start + times, self.tol, where, key,
            convert=lambda f: self._submit(lambda g: fmt.to_square(g.to_image(), self.size), f))
      frames = [p.result() for p in pending]
      if len({f.shape for f in frames}) != 1:
        raise ValueError(f"{where} field {key!r}: frames of different sizes "
                         f"{sorted({f.shape for f in frames})[:3]}; pass --image-size")
      images[cam] = np.stack(frames)
    if fmap.task == fmt.TASK_FEATURE:
      task_id = int(table.column("task_index")[0].as_py())
      if task_id not in src.tasks:
        raise ValueError(f"{where} field 'task_index': task {task_id} is not in the tasks table")
      instruction = src.tasks[task_id]
    else:
      task_id, instruction = 0, str(table.column(fmap.task)[0].as_py())
    ep = Episode(images=images, proprio=proprio, actions=actions, instruction=instruction,
                 task_id=task_id, task_name=instruction, perturbation={}, success=True)
    ep.validate(where)
    return ep


class _Done:
  """A finished result with a Future's ``result()`` (the single-threaded path)."""

  def __init__(self, value):
    self.value = value

  def result(self):
    return self.value


def _clear_partial(out: str) -> None:
  """Removes what an earlier import wrote to ``out`` (shards, temporaries, plan, index)."""
  if not os.path.isdir(out):
    return
  for name in os.listdir(out):
    path = os.path.join(out, name)
    if re.fullmatch(r"\.?shard_\d{5}(\.tmp-.*)?", name) and os.path.isdir(path):
      shutil.rmtree(path)
    elif name in (PLAN_FILE, INDEX_FILE, STATS_FILE):
      os.remove(path)


def _write_json(path: str, obj) -> None:
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1)
  os.replace(tmp, path)


def import_lerobot(args: ImportArgs, *, reader_cls=EpisodeReader):
  """Imports ``args.src`` into ``args.out``; returns the finalized ``store.Dataset``.

  Every check that needs no decoding (layout, version, features, file lengths, video spans)
  runs before anything is written to ``args.out``.
  """
  fmap = parse_map(args.map)
  if args.image_size is not None and args.image_size < 1:
    raise ValueError(f"--image-size must be positive, got {args.image_size}")
  if args.threads < 0:
    raise ValueError(f"--threads must be >= 0 (0: one per CPU core), got {args.threads}")
  if args.shard_mb <= 0:
    raise ValueError(f"--shard-mb must be positive, got {args.shard_mb}")
  src = fmt.LeRobotSource(args.src)
  if not 0 < args.tolerance_s < 0.5 / src.fps:
    raise ValueError(f"--tolerance-s {args.tolerance_s} must lie in (0, 0.5/fps = "
                     f"{0.5 / src.fps:g}) so that a timestamp matches at most one frame")
  src.load_episodes(check_features(src, fmap))
  if not src.episodes:
    raise ValueError(f"{src.root}: the episodes table lists no episodes")
  src.check_files()
  out = os.path.abspath(args.out)
  if out == src.root or out.startswith(src.root + os.sep):
    raise ValueError(f"--out {out} lies inside the LeRobot dataset {src.root}; choose another")
  shards = plan_shards([r.length for r in src.episodes],
                       frame_bytes(src, fmap, args.image_size), args.shard_mb * 2 ** 20)
  plan = {"format": 1, "source": src.root, "codebase_version": src.version,
          "options": {"map": fmap.to_dict(), "image_size": args.image_size,
                      "action_space": args.action_space, "tolerance_s": args.tolerance_s},
          "shards": [[src.episodes[i].index for i in s] for s in shards]}

  if args.overwrite:
    _clear_partial(out)
  writer = DatasetWriter(out)   # FileExistsError if out is finalized (and not --overwrite)
  plan_path = os.path.join(out, PLAN_FILE)
  if os.path.exists(plan_path):
    with open(plan_path) as f:
      old = json.load(f)
    if old != plan:
      raise ValueError(f"{out} holds a partial import of another source or with other options "
                       f"({plan_path}); rerun with the same ones to resume, or pass --overwrite")
  elif any(n.startswith("shard_") for n in os.listdir(out)):
    raise ValueError(f"{out} holds shards that no LeRobot import planned; pass --overwrite or "
                     "choose another --out")
  else:
    _write_json(plan_path, plan)

  reader = reader_cls(src, fmap, args.image_size, args.tolerance_s,
                      threads=args.threads or os.cpu_count() or 1)
  total = sum(r.length for r in src.episodes)
  done = sum(src.episodes[i].length for s, eps in enumerate(shards) if writer.has_shard(s)
             for i in eps)
  if done:
    log.info("resuming %s: %d of %d frames already imported", out, done, total)
  bar = tqdm.tqdm(total=total, initial=done, unit="frame", desc="import-lerobot",
                  disable=not args.progress, file=sys.stderr)
  try:
    for s, eps in enumerate(shards):
      if writer.has_shard(s):
        continue
      episodes = []
      for i in eps:
        episodes.append(reader.read(src.episodes[i]))
        bar.update(src.episodes[i].length)
      writer.write_shard(s, episodes)
  finally:
    reader.close()
    bar.close()
  meta = {"source": "lerobot", "lerobot_root": src.root, "codebase_version": src.version,
          "fps": src.fps, "robot_type": src.info.get("robot_type"), "map": fmap.to_dict(),
          "action_space": args.action_space, "delta_actions": args.action_space == "delta",
          "image_size": args.image_size, "tolerance_s": args.tolerance_s,
          "episode_index": [r.index for r in src.episodes], "num_shards": len(shards)}
  dataset = writer.finalize(meta)
  os.remove(plan_path)
  return dataset


def main(argv: list[str] | None = None) -> None:
  logging.basicConfig(level=logging.INFO)
  args = tyro.cli(ImportArgs, args=sys.argv[1:] if argv is None else argv)
  ds = import_lerobot(args)
  print(f"imported {len(ds)} episodes ({ds.num_steps} frames) into {ds.root}")
