"""Reader for local LeRobot datasets (format v2.0, v2.1 and v3.0): metadata, parquet columns,
images stored in the parquet and MP4 video frames matched to the parquet's timestamps.

Layouts read here (LeRobot's ``lerobot/datasets/utils.py``, codebase 0.4.x)::

  meta/info.json         codebase_version, fps, features {key: {dtype, shape, names}},
                         data_path, video_path (templates), chunks_size
  v2.0 / v2.1 (one parquet and one MP4 per camera per episode):
    meta/episodes.jsonl  {"episode_index", "tasks": [...], "length"} per line
    meta/tasks.jsonl     {"task_index", "task"} per line
    data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet
    videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
  v3.0 (consolidated files; per-episode offsets in the episodes table):
    meta/episodes/chunk-XXX/file-XXX.parquet  episode_index, length, tasks,
        data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
        videos/{key}/chunk_index, videos/{key}/file_index, videos/{key}/from_timestamp, ...
    meta/tasks.parquet   task strings (pandas index) and task_index
    data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet
    videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4

An episode's rows of a v3.0 data file start at its ``dataset_from_index`` minus the smallest
``dataset_from_index`` of the episodes in that file; its frames in a v3.0 video start at
``from_timestamp``. Frame t of an episode is the video frame whose time is within
``tolerance_s`` of ``from_timestamp + timestamp[t]`` (LeRobot's rule, default 1e-4 s).

Features with dtype ``image`` are struct{bytes, path} columns (PNG/JPEG bytes, decoded with
Pillow); ``video`` features are decoded with PyAV. ``pyarrow`` and ``av`` are optional:
``pip install -e '.[lerobot]'``. The import command is ``data/lerobot.py``.
"""

from __future__ import annotations

import dataclasses
import glob
import io
import json
import os
from typing import Any

import numpy as np

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO_PATH = "meta/info.json"
V2_EPISODES, V2_TASKS = "meta/episodes.jsonl", "meta/tasks.jsonl"
V3_EPISODES_GLOB, V3_TASKS = "meta/episodes/chunk-*/file-*.parquet", "meta/tasks.parquet"
TASK_FEATURE = "task"   # not a column: the task string of the frame's task_index


def _pyarrow():
  try:
    import pyarrow  # pylint: disable=import-outside-toplevel
    import pyarrow.parquet  # pylint: disable=import-outside-toplevel,unused-import
  except ImportError as e:
    raise ImportError("the LeRobot importer needs pyarrow and av: pip install -e '.[lerobot]'") from e
  return pyarrow


def _av():
  try:
    import av  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ImportError("the LeRobot importer needs pyarrow and av: pip install -e '.[lerobot]'") from e
  return av


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
  """Where one LeRobot episode's frames are (no arrays).

  Attributes:
    index: LeRobot's ``episode_index``.
    length: frames of the episode (its parquet rows).
    tasks: the episode's task strings from the episodes table.
    data_file: absolute path of the parquet file holding its rows.
    row_start: first row of the episode in ``data_file`` (0 in v2).
    videos: video feature -> (absolute MP4 path, time of the episode's first frame in it).
    video_spans: video feature -> to_timestamp - from_timestamp (v3.0 only, else absent).
  """
  index: int
  length: int
  tasks: tuple[str, ...]
  data_file: str
  row_start: int
  videos: dict[str, tuple[str, float]]
  video_spans: dict[str, float]

  @property
  def where(self) -> str:
    return f"{self.data_file} episode {self.index}"


def _read_jsonl(path: str) -> list[dict]:
  with open(path) as f:
    try:
      return [json.loads(line) for line in f if line.strip()]
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not JSON lines ({e})") from e


class LeRobotSource:
  """A local LeRobot dataset's metadata: ``info`` (meta/info.json), ``fps``, ``features``,
  ``tasks`` (task_index -> text) and, after ``load_episodes``, ``episodes``.

  Raises ValueError naming the file for a folder that is not a LeRobot dataset or a
  ``codebase_version`` other than ``SUPPORTED_VERSIONS``.
  """

  def __init__(self, root: str):
    self.root = os.path.abspath(root)
    info_path = os.path.join(self.root, INFO_PATH)
    if not os.path.isdir(self.root):
      raise FileNotFoundError(f"LeRobot dataset {self.root} does not exist")
    if not os.path.exists(info_path):
      raise ValueError(f"{self.root} is not a LeRobot dataset: no {INFO_PATH} (a LeRobot dataset "
                       "folder holds meta/info.json, meta/ and data/)")
    with open(info_path) as f:
      try:
        self.info: dict = json.load(f)
      except json.JSONDecodeError as e:
        raise ValueError(f"{info_path}: not JSON ({e})") from e
    self.info_path = info_path
    self.version = str(self.info.get("codebase_version", "(missing)"))
    if self.version not in SUPPORTED_VERSIONS:
      raise ValueError(f"{info_path}: codebase_version {self.version} is not supported (supported: "
                       f"{', '.join(SUPPORTED_VERSIONS)}); convert it with LeRobot's "
                       "convert_dataset_v21_to_v30 or an older LeRobot release")
    for key in ("fps", "features", "data_path"):
      if key not in self.info:
        raise ValueError(f"{info_path}: no {key!r}; not a LeRobot dataset's info.json")
    self.fps = float(self.info["fps"])
    self.features: dict[str, dict] = self.info["features"]
    self.tasks = self._load_tasks()
    self.video_features: tuple[str, ...] = ()
    self.episodes: list[EpisodeRef] = []

  def load_episodes(self, video_features: tuple[str, ...] = ()) -> list[EpisodeRef]:
    """Reads the episodes table into ``self.episodes`` (sorted by episode_index), with the
    MP4 of each of ``video_features``."""
    self.video_features = tuple(video_features)
    if self.video_features and not self.info.get("video_path"):
      raise ValueError(f"{self.info_path}: video features {list(self.video_features)} but no "
                       "video_path")
    self.episodes = self._load_v2() if self.version.startswith("v2") else self._load_v3()
    return self.episodes

  # ----------------------------------------------------------------------------- metadata
  def feature(self, key: str, role: str) -> dict:
    """``info['features'][key]``; ValueError naming info.json, the --map role and the keys."""
    if key not in self.features:
      raise ValueError(f"{self.info_path}: no feature {key!r} (named by --map {role}={key}); "
                       f"features: {sorted(self.features)}; map them with --map ROLE=FEATURE")
    return self.features[key]

  def _load_tasks(self) -> dict[int, str]:
    if self.version.startswith("v2"):
      path = os.path.join(self.root, V2_TASKS)
      if not os.path.exists(path):
        raise ValueError(f"{self.root}: no {V2_TASKS}; not a LeRobot {self.version} dataset")
      return {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(path)}
    pa = _pyarrow()
    path = os.path.join(self.root, V3_TASKS)
    if not os.path.exists(path):
      raise ValueError(f"{self.root}: no {V3_TASKS}; not a LeRobot v3.0 dataset")
    table = pa.parquet.read_table(path)
    names = table.column_names
    pandas_meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
    text_col = next((c for c in index_cols + ["task"] if c in names), None)
    if text_col is None or "task_index" not in names:
      raise ValueError(f"{path}: expected a task string column and task_index, got {names}")
    return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(),
                                           table.column(text_col).to_pylist())}

  def _format(self, template_key: str, **kw) -> str:
    try:
      return os.path.join(self.root, self.info[template_key].format(**kw))
    except (KeyError, IndexError) as e:
      raise ValueError(f"{self.info_path}: cannot fill {template_key} "
                       f"{self.info[template_key]!r} ({e})") from e

  def _load_v2(self) -> list[EpisodeRef]:
    path = os.path.join(self.root, V2_EPISODES)
    if not os.path.exists(path):
      raise ValueError(f"{self.root}: no {V2_EPISODES}; not a LeRobot {self.version} dataset")
    chunks_size = int(self.info.get("chunks_size", 1000))
    refs = []
    for r in sorted(_read_jsonl(path), key=lambda r: int(r["episode_index"])):
      e = int(r["episode_index"])
      chunk = e // chunks_size
      videos = {k: (self._format("video_path", episode_chunk=chunk, video_key=k, episode_index=e),
                    0.0) for k in self.video_features}
      refs.append(EpisodeRef(
          index=e, length=int(r["length"]), tasks=tuple(r.get("tasks", ())),
          data_file=self._format("data_path", episode_chunk=chunk, episode_index=e),
          row_start=0, videos=videos, video_spans={}))
    return refs

  def _load_v3(self) -> list[EpisodeRef]:
    pa = _pyarrow()
    files = sorted(glob.glob(os.path.join(self.root, V3_EPISODES_GLOB)))
    if not files:
      raise ValueError(f"{self.root}: no {V3_EPISODES_GLOB}; not a LeRobot v3.0 dataset")
    cols = ["episode_index", "length", "tasks", "data/chunk_index", "data/file_index",
            "dataset_from_index", "dataset_to_index"]
    for k in self.video_features:
      cols += [f"videos/{k}/{c}" for c in ("chunk_index", "file_index", "from_timestamp",
                                          "to_timestamp")]
    rows: list[dict] = []
    for path in files:
      schema = pa.parquet.read_schema(path)
      if missing := [c for c in cols if c not in schema.names]:
        raise ValueError(f"{path}: episodes table lacks columns {missing}")
      rows += pa.parquet.read_table(path, columns=cols).to_pylist()
    rows.sort(key=lambda r: int(r["episode_index"]))
    data_files = [self._format("data_path", chunk_index=int(r["data/chunk_index"]),
                               file_index=int(r["data/file_index"])) for r in rows]
    file_start: dict[str, int] = {}
    for r, f in zip(rows, data_files):
      file_start[f] = min(file_start.get(f, int(r["dataset_from_index"])),
                          int(r["dataset_from_index"]))
    refs = []
    for r, f in zip(rows, data_files):
      e, length = int(r["episode_index"]), int(r["length"])
      span = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
      if span != length:
        raise ValueError(f"{f} episode {e}: length mismatch, episodes table says length {length} "
                         f"but dataset_from_index..dataset_to_index spans {span} rows")
      videos, spans = {}, {}
      for k in self.video_features:
        p = self._format("video_path", video_key=k, chunk_index=int(r[f"videos/{k}/chunk_index"]),
                         file_index=int(r[f"videos/{k}/file_index"]))
        videos[k] = (p, float(r[f"videos/{k}/from_timestamp"]))
        spans[k] = float(r[f"videos/{k}/to_timestamp"]) - videos[k][1]
      refs.append(EpisodeRef(index=e, length=length, tasks=tuple(r["tasks"] or ()), data_file=f,
                             row_start=int(r["dataset_from_index"]) - file_start[f],
                             videos=videos, video_spans=spans))
    return refs

  # ----------------------------------------------------------------------------- checks
  def check_files(self) -> None:
    """Cheap checks of every episode before any frame is decoded: data files exist and hold
    the episode's rows; videos exist and cover the episode (v3.0 spans, v2 frame counts)."""
    pa = _pyarrow()
    rows: dict[str, int] = {}
    for ref in self.episodes:
      if ref.length <= 0:
        raise ValueError(f"{ref.where}: length {ref.length}; an episode needs frames")
      if ref.data_file not in rows:
        if not os.path.exists(ref.data_file):
          raise FileNotFoundError(f"{ref.data_file} (episode {ref.index}'s data) is missing")
        rows[ref.data_file] = pa.parquet.read_metadata(ref.data_file).num_rows
      have = rows[ref.data_file] - ref.row_start
      if self.version.startswith("v2") and rows[ref.data_file] != ref.length:
        raise ValueError(f"{ref.where}: length mismatch, {V2_EPISODES} says {ref.length} frames, "
                         f"the parquet file has {rows[ref.data_file]} rows")
      if have < ref.length:
        raise ValueError(f"{ref.where}: length mismatch, the episode needs rows {ref.row_start}.."
                         f"{ref.row_start + ref.length - 1}, the parquet file has "
                         f"{rows[ref.data_file]}")
      for key, (path, _) in ref.videos.items():
        if not os.path.exists(path):
          raise FileNotFoundError(f"{path} (episode {ref.index}'s video {key!r}) is missing")
        if key in ref.video_spans:
          frames = ref.video_spans[key] * self.fps
          if abs(frames - ref.length) > 0.5:
            raise ValueError(f"{ref.where} field {key!r}: length mismatch, the video spans "
                             f"{ref.video_spans[key]:.4f} s = {frames:.1f} frames at {self.fps:g} "
                             f"fps, the parquet has {ref.length} rows")
        else:
          n = video_num_frames(path)
          if n is not None and n != ref.length:
            what = "shorter than its episode" if n < ref.length else "length mismatch"
            raise ValueError(f"{ref.where} field {key!r}: video {path} has {n} frames, {what} "
                             f"({ref.length} parquet rows)")


def video_num_frames(path: str) -> int | None:
  """Frames of the first video stream from the container header (None if not recorded)."""
  av = _av()
  with av.open(path) as c:
    n = int(c.streams.video[0].frames or 0)
  return n or None


# ------------------------------------------------------------------------------- columns
def column_array(table, key: str, where: str) -> np.ndarray:
  """A numeric column (scalars, or fixed or variable lists of one length) as float32[N, D]."""
  pa = _pyarrow()
  col = table.column(key).combine_chunks()
  n = len(col)
  if col.null_count:
    raise ValueError(f"{where} field {key!r}: {col.null_count} null values")
  while pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or \
      pa.types.is_fixed_size_list(col.type):
    col = col.flatten()
  values = np.asarray(col.to_numpy(zero_copy_only=False), np.float32)
  if values.size % max(n, 1):
    raise ValueError(f"{where} field {key!r}: rows of different lengths ({values.size} values "
                     f"in {n} rows)")
  return values.reshape(n, -1)


def image_bytes(table, key: str, root: str, where: str) -> list[bytes]:
  """An ``image`` column (struct{bytes, path}) as the encoded bytes of each row (read from
  ``path``, relative to the dataset root, where a row has no bytes)."""
  out = []
  for t, cell in enumerate(table.column(key).to_pylist()):
    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if data is None and isinstance(cell, dict) and cell.get("path"):
      path = cell["path"] if os.path.isabs(cell["path"]) else os.path.join(root, cell["path"])
      if not os.path.exists(path):
        raise FileNotFoundError(f"{where} field {key!r} frame {t}: image {path} is missing")
      with open(path, "rb") as f:
        data = f.read()
    if data is None:
      raise ValueError(f"{where} field {key!r} frame {t}: no image bytes or path")
    out.append(data)
  return out


def decode_image(data: bytes, where: str):
  """Encoded PNG/JPEG bytes as an RGB PIL image (``where`` names file, episode, field, frame)."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  try:
    image = Image.open(io.BytesIO(data))
    image.load()
  except OSError as e:
    raise ValueError(f"{where}: cannot decode image ({e})") from e
  return image if image.mode == "RGB" else image.convert("RGB")


def to_square(image, size: int | None) -> np.ndarray:
  """PIL image -> uint8[size, size, 3]: bilinear resize, aspect kept by zero padding
  (openpi's resize_with_pad); ``size=None`` keeps the image as it is."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  if size is None or image.size == (size, size):
    return np.asarray(image, np.uint8)
  w, h = image.size
  scale = size / max(w, h)
  nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
  resized = image.resize((nw, nh), Image.BILINEAR)
  if (nw, nh) == (size, size):
    return np.asarray(resized, np.uint8)
  canvas = Image.new("RGB", (size, size))
  canvas.paste(resized, ((size - nw) // 2, (size - nh) // 2))
  return np.asarray(canvas, np.uint8)


class ParquetRows:
  """Row ranges of one parquet file, reading only the row groups that hold them (the last
  row group read is kept, since consecutive episodes of a v3.0 file share row groups)."""

  def __init__(self, path: str):
    pa = _pyarrow()
    self.path = path
    self._file = pa.parquet.ParquetFile(path)
    md = self._file.metadata
    self.names = self._file.schema_arrow.names
    counts = [md.row_group(i).num_rows for i in range(md.num_row_groups)]
    self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    self._cache: tuple[int, int, tuple[str, ...], Any] | None = None

  def read(self, start: int, stop: int, columns: list[str]):
    pa = _pyarrow()
    g0 = int(np.searchsorted(self._starts, start, side="right")) - 1
    g1 = int(np.searchsorted(self._starts, stop, side="left"))
    key = (g0, g1, tuple(columns))
    if self._cache is None or self._cache[:3] != key:
      groups = list(range(g0, g1))
      table = self._file.read_row_groups(groups, columns=columns) if groups else \
          pa.table({c: [] for c in columns})
      self._cache = (*key, table)
    return self._cache[3].slice(start - int(self._starts[g0]), stop - start)


# --------------------------------------------------------------------------------- video
class VideoReader:
  """Frames of one MP4 at requested times, decoded with PyAV.

  Decodes forward from the current position; seeks (to the key frame before the first
  requested time) only when asked for an earlier time or one more than ``SEEK_AHEAD_S``
  ahead, so the consecutive episodes of a v3.0 file are decoded once.
  """

  SEEK_AHEAD_S = 2.0

  def __init__(self, path: str):
    av = _av()
    self.path = path
    try:
      self._container = av.open(path)
    except av.error.FFmpegError as e:
      raise ValueError(f"{path}: cannot open video ({e})") from e
    self._stream = self._container.streams.video[0]
    self._stream.thread_type = "AUTO"
    self._frames = None     # iterator of decoded frames
    self._next = None       # the next frame not yet passed, or None
    self._last_time = -np.inf

  def close(self) -> None:
    self._container.close()

  def _seek(self, t: float) -> None:
    offset = int(max(t, 0.0) / float(self._stream.time_base))
    self._container.seek(offset, stream=self._stream, backward=True, any_frame=False)
    self._frames, self._next = self._container.decode(self._stream), None
    self._advance()

  def _advance(self) -> None:
    try:
      self._next = next(self._frames)
      self._last_time = float(self._next.time)
    except StopIteration:
      self._next = None

  def frames_at(self, times: np.ndarray, tolerance_s: float, where: str, field: str,
                convert=lambda frame: frame) -> list[Any]:
    """``convert(frame)`` for the decoded frames (``av.VideoFrame``) whose times are within
    ``tolerance_s`` of ``times`` (increasing seconds). ValueError naming ``where``, the field and the video
    if the video ends first ("shorter than its episode") or a time has no frame."""
    times = np.asarray(times, np.float64)
    if len(times) > 1 and np.any(np.diff(times) <= 0):
      raise ValueError(f"{where} field 'timestamp': not increasing")
    if self._frames is None or (self._next is not None and (
        times[0] < float(self._next.time) - tolerance_s or
        times[0] > float(self._next.time) + self.SEEK_AHEAD_S)):
      self._seek(float(times[0]))
    out = []
    for t, q in enumerate(times):
      while self._next is not None and float(self._next.time) < q - tolerance_s:
        self._advance()
      if self._next is None:
        raise ValueError(f"{where} field {field!r}: video {self.path} ends at "
                         f"{self._last_time:.4f} s, shorter than its episode: no frame for "
                         f"frame {t} of {len(times)} at {q:.4f} s")
      if abs(float(self._next.time) - q) > tolerance_s:
        raise ValueError(f"{where} field {field!r}: video {self.path} has no frame within "
                         f"{tolerance_s:g} s of frame {t}'s timestamp {q:.4f} s (nearest "
                         f"{float(self._next.time):.4f} s); timestamps and video disagree")
      out.append(convert(self._next))
    return out
