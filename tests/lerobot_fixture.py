"""Writes small LeRobot datasets for the importer's tests, following the layouts of LeRobot
0.4.4 (``lerobot/datasets/utils.py``: ``DEFAULT_DATA_PATH``, ``DEFAULT_VIDEO_PATH``,
``DEFAULT_EPISODES_PATH``, ``LEGACY_*_PATH``; ``lerobot_dataset.py``; and
``v30/convert_dataset_v21_to_v30.py``, which documents the v2.1 layout it converts from).

LeRobot's own writer (``lerobot`` and the standalone ``lerobot-dataset`` 0.4.4) imports
torch, ``datasets`` and pandas, too heavy for this test environment, so this module writes the
same files with pyarrow and PyAV:

* v2.1: ``data/chunk-000/episode_{e:06d}.parquet`` (one per episode),
  ``videos/chunk-000/{key}/episode_{e:06d}.mp4``, ``meta/episodes.jsonl``,
  ``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``;
* v3.0: ``data/chunk-000/file-{f:03d}.parquet`` (``episodes_per_file`` episodes each),
  ``videos/{key}/chunk-000/file-{f:03d}.mp4`` (``episodes_per_video`` episodes each, frames
  concatenated, so an episode starts at its ``from_timestamp``),
  ``meta/episodes/chunk-000/file-000.parquet`` (``dataset_from_index``/``dataset_to_index``,
  per-video chunk/file indices and timestamps), ``meta/tasks.parquet`` (task strings as the
  pandas index, as ``pandas.DataFrame.to_parquet`` writes it), ``meta/stats.json``.

Image features are struct{bytes (PNG), path} columns (HF ``datasets.Image``); video frames are
H.264 (yuv420p, GOP 2; LeRobot's default is AV1 through the same PyAV/FFmpeg stack).
"""

from __future__ import annotations

import dataclasses
import fractions
import io
import json
import os

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image


@dataclasses.dataclass
class FixtureEpisode:
  """cameras: key -> uint8[T, H, W, 3]; numbers: key -> float32[T, D]; task: its text."""
  cameras: dict[str, np.ndarray]
  numbers: dict[str, np.ndarray]
  task: str

  @property
  def length(self) -> int:
    return int(next(iter(self.numbers.values())).shape[0])


def _png(image: np.ndarray) -> bytes:
  buf = io.BytesIO()
  Image.fromarray(image).save(buf, format="PNG")
  return buf.getvalue()


CODEC_OPTIONS = {"libx264": {"g": "2", "crf": "10"},
                 "libsvtav1": {"g": "2", "crf": "30", "preset": "12"}}   # LeRobot's default codec


def write_mp4(path: str, frames: np.ndarray, fps: int, codec: str = "libx264") -> None:
  """uint8[N, H, W, 3] as an MP4 with frame i at i / fps seconds."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with av.open(path, "w") as container:
    stream = container.add_stream(codec, rate=fps)
    stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
    stream.options = CODEC_OPTIONS[codec]
    for i, image in enumerate(frames):
      frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
      frame.pts, frame.time_base = i, fractions.Fraction(1, fps)
      for packet in stream.encode(frame):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)


def decode_mp4(path: str) -> np.ndarray:
  """Every frame of an MP4 as uint8[N, H, W, 3] (the reference the importer must match)."""
  with av.open(path) as container:
    return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _features(ep: FixtureEpisode, video: bool, fps: int, version: str, codec: str) -> dict:
  feats = {}
  for key, im in ep.cameras.items():
    h, w = im.shape[1:3]
    feats[key] = {"dtype": "video" if video else "image", "shape": [h, w, 3],
                  "names": ["height", "width", "channel"]}
    if video:
      feats[key]["info"] = {"video.height": h, "video.width": w, "video.codec": codec,
                            "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                            "video.fps": fps, "video.channels": 3, "has_audio": False}
  for key, x in ep.numbers.items():
    feats[key] = {"dtype": "float32", "shape": [x.shape[1]],
                  "names": [f"{key}_{i}" for i in range(x.shape[1])]}
  for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"),
                     ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64")):
    feats[key] = {"dtype": dtype, "shape": [1], "names": None}
  if version == "v3.0":
    for key, ft in feats.items():
      if ft["dtype"] != "video":
        ft["fps"] = fps
  return feats


def _table(episodes, indices, first_index, task_index, video, fps, fixed_size):
  cols: dict[str, list] = {}
  ep0 = episodes[indices[0]]
  arrays = {}
  for key in ep0.numbers:
    x = np.concatenate([episodes[e].numbers[key] for e in indices]).astype(np.float32)
    flat = pa.array(x.reshape(-1))
    arrays[key] = pa.FixedSizeListArray.from_arrays(flat, x.shape[1]) if fixed_size else \
        pa.ListArray.from_arrays(pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)),
                                 flat)
  if not video:
    for key in ep0.cameras:
      cells = [{"bytes": _png(im), "path": f"frame_{t:06d}.png"}
               for e in indices for t, im in enumerate(episodes[e].cameras[key])]
      arrays[key] = pa.array(cells, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
  lengths = [episodes[e].length for e in indices]
  cols["timestamp"] = np.concatenate([np.arange(t) / fps for t in lengths]).astype(np.float32)
  cols["frame_index"] = np.concatenate([np.arange(t) for t in lengths]).astype(np.int64)
  cols["episode_index"] = np.concatenate([np.full(t, e) for e, t in zip(indices, lengths)]).astype(np.int64)
  cols["index"] = first_index + np.arange(sum(lengths), dtype=np.int64)
  cols["task_index"] = np.concatenate([np.full(t, task_index[episodes[e].task])
                                       for e, t in zip(indices, lengths)]).astype(np.int64)
  arrays.update({k: pa.array(v) for k, v in cols.items()})
  return pa.table(arrays)


def _stats(x: np.ndarray) -> dict:
  x = x.reshape(len(x), -1).astype(np.float64)
  return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
          "std": x.std(0).tolist(), "count": [len(x)]}


def write_dataset(root: str, episodes: list[FixtureEpisode], *, version: str = "v3.0",
                  fps: int = 10, video: bool = False, episodes_per_file: int = 2,
                  episodes_per_video: int = 3, video_frames: dict[int, int] | None = None,
                  robot_type: str = "panda", codec: str = "libx264") -> str:
  """Writes ``episodes`` as a LeRobot dataset at ``root``; returns ``root``.

  ``video_frames[e] = n`` writes only the first n frames of episode e's video (a video
  shorter than its episode), leaving the metadata as the full episode would have it.
  """
  if version not in ("v2.1", "v3.0"):
    raise ValueError(f"fixture writes v2.1 or v3.0, not {version}")
  video_frames = video_frames or {}
  os.makedirs(os.path.join(root, "meta"), exist_ok=True)
  tasks = list(dict.fromkeys(ep.task for ep in episodes))
  task_index = {t: i for i, t in enumerate(tasks)}
  lengths = [ep.length for ep in episodes]
  starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
  n = len(episodes)
  features = _features(episodes[0], video, fps, version, codec)
  cams = list(episodes[0].cameras)

  def cam_frames(e, key):
    return episodes[e].cameras[key][:video_frames.get(e, lengths[e])]

  info = {"codebase_version": version, "robot_type": robot_type, "total_episodes": n,
          "total_frames": int(starts[-1]), "total_tasks": len(tasks), "chunks_size": 1000,
          "fps": fps, "splits": {"train": f"0:{n}"}, "features": features}
  if version == "v2.1":
    info.update({"total_videos": n * len(cams) if video else 0, "total_chunks": 1,
                 "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/"
                               "episode_{episode_index:06d}.mp4" if video else None})
    for e in range(n):
      path = os.path.join(root, info["data_path"].format(episode_chunk=0, episode_index=e))
      os.makedirs(os.path.dirname(path), exist_ok=True)
      pq.write_table(_table(episodes, [e], starts[e], task_index, video, fps, False), path)
      if video:
        for key in cams:
          write_mp4(os.path.join(root, info["video_path"].format(
              episode_chunk=0, video_key=key, episode_index=e)), cam_frames(e, key), fps, codec)
    with open(os.path.join(root, "meta/episodes.jsonl"), "w") as f:
      for e, ep in enumerate(episodes):
        f.write(json.dumps({"episode_index": e, "tasks": [ep.task], "length": lengths[e]}) + "\n")
    with open(os.path.join(root, "meta/tasks.jsonl"), "w") as f:
      for t, i in task_index.items():
        f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    with open(os.path.join(root, "meta/episodes_stats.jsonl"), "w") as f:
      for e, ep in enumerate(episodes):
        f.write(json.dumps({"episode_index": e, "stats": {k: _stats(x) for k, x in
                                                          ep.numbers.items()}}) + "\n")
  else:
    info.update({"data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
                 "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/"
                               "file-{file_index:03d}.mp4" if video else None})
    data_file = [e // episodes_per_file for e in range(n)]
    video_file = [e // episodes_per_video for e in range(n)]
    for f in sorted(set(data_file)):
      eps = [e for e in range(n) if data_file[e] == f]
      path = os.path.join(root, info["data_path"].format(chunk_index=0, file_index=f))
      os.makedirs(os.path.dirname(path), exist_ok=True)
      pq.write_table(_table(episodes, eps, starts[eps[0]], task_index, video, fps, True), path,
                     row_group_size=7)   # row groups straddling episodes
    rows = {"episode_index": list(range(n)), "tasks": [[ep.task] for ep in episodes],
            "length": lengths, "data/chunk_index": [0] * n, "data/file_index": data_file,
            "dataset_from_index": starts[:-1].tolist(), "dataset_to_index": starts[1:].tolist()}
    if video:
      for key in cams:
        from_ts = []
        for f in sorted(set(video_file)):
          eps = [e for e in range(n) if video_file[e] == f]
          write_mp4(os.path.join(root, info["video_path"].format(video_key=key, chunk_index=0,
                                                                 file_index=f)),
                    np.concatenate([cam_frames(e, key) for e in eps]), fps, codec)
          from_ts += (np.concatenate([[0], np.cumsum([lengths[e] for e in eps])[:-1]]) / fps).tolist()
        rows[f"videos/{key}/chunk_index"] = [0] * n
        rows[f"videos/{key}/file_index"] = video_file
        rows[f"videos/{key}/from_timestamp"] = from_ts
        rows[f"videos/{key}/to_timestamp"] = [t + lengths[e] / fps for e, t in enumerate(from_ts)]
    rows["meta/episodes/chunk_index"], rows["meta/episodes/file_index"] = [0] * n, [0] * n
    for key in episodes[0].numbers:
      for stat in ("min", "max", "mean", "std"):
        rows[f"stats/{key}/{stat}"] = [_stats(ep.numbers[key])[stat] for ep in episodes]
    path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(pa.table(rows), path)
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
         "numpy_type": "int64", "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
         "numpy_type": "object", "metadata": None}], "creator": {"library": "pyarrow"}}
    table = pa.table({"task_index": pa.array(list(task_index.values()), pa.int64()),
                      "__index_level_0__": pa.array(list(task_index))})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}),
                   os.path.join(root, "meta/tasks.parquet"))
    with open(os.path.join(root, "meta/stats.json"), "w") as f:
      json.dump({k: _stats(np.concatenate([ep.numbers[k] for ep in episodes]))
                 for k in episodes[0].numbers}, f)
  with open(os.path.join(root, "meta/info.json"), "w") as f:
    json.dump(info, f, indent=4)
  return root
