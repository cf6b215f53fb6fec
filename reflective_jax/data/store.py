"""Episode storage: sharded ``.npy`` arrays plus a JSON index; one library writes and reads.

On-disk layout (format version 1; also in ``docs/DATASET.md``)::

  ROOT/
    index.json             written last by ``finalize``: its presence marks a finalized dataset
    stats.json             normalisation statistics (``stats.NormStats``), see stats.py
    shard_00000/
      meta.json            spec + one record per episode (offset, length, instruction, ...)
      actions.npy          float32[S, A]   S = total steps of the shard's episodes
      targets.npy          float32[S, A]   only where the spec says "targets": the commands
                                           to learn, where they differ from the executed ones
      proprio.npy          float32[S, P]
      images.<camera>.npy  uint8[S, H, W, 3], one file per camera
    shard_00001/ ...

Episode j of a shard occupies rows ``offset_j : offset_j + length_j`` of every array.
Arrays are read through ``np.memmap``, so the sampler touches only the steps it needs
(a K-frame example reads 2K image rows per camera, never a whole episode).

``index.json`` holds ``{"format": 1, "metadata": {...}, "spec": {...}, "shards": [{"name",
"num_episodes", "num_steps", "files": {file: bytes}}], "episodes": [[shard, offset, length,
instruction, task_id, task_name, perturbation, success], ...]}``; the byte sizes let
``Dataset`` name a truncated file before any read. Shards are written atomically (a
temporary directory renamed into place), so ``has_shard`` is a safe resume test.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import threading
import uuid
from typing import Any, Iterator

import numpy as np

from reflective_jax.data import stats as stats_lib
from reflective_jax.data.episode import Episode

_OPEN_LOCK = threading.Lock()   # serialises np.load of shard headers (see shard_arrays)

FORMAT_VERSION = 1
INDEX_FILE, STATS_FILE, SHARD_META = "index.json", "stats.json", "meta.json"
_CAMERA_RE = re.compile(r"^[A-Za-z0-9_]+$")


def shard_name(i: int) -> str:
  return f"shard_{i:05d}"


def _json_default(x):
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def _write_json_atomic(path: str, obj: Any) -> None:
  tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
  with open(tmp, "w") as f:
    json.dump(obj, f, default=_json_default)
  os.replace(tmp, path)


def _episode_spec(ep: Episode) -> dict:
  """Shapes every episode of a dataset shares; ``"targets": True`` only where episodes
  carry targets apart from their actions (so datasets without them keep their spec)."""
  spec = {"cameras": {c: list(img.shape[1:]) for c, img in sorted(ep.images.items())},
          "proprio_dim": int(ep.proprio.shape[1]), "action_dim": int(ep.actions.shape[1])}
  if ep.targets is not None:
    spec["targets"] = True
  return spec


def _spec_mismatch(spec: dict, ref: dict) -> str | None:
  if sorted(spec["cameras"]) != sorted(ref["cameras"]):
    return f"cameras {sorted(spec['cameras'])} != {sorted(ref['cameras'])}"
  for cam, shape in spec["cameras"].items():
    if list(shape) != list(ref["cameras"][cam]):
      return f"images[{cam!r}] of shape [T, {', '.join(map(str, shape))}] != [T, " \
             f"{', '.join(map(str, ref['cameras'][cam]))}]"
  for key in ("proprio_dim", "action_dim"):
    if spec[key] != ref[key]:
      return f"{key} {spec[key]} != {ref[key]}"
  if spec.get("targets", False) != ref.get("targets", False):
    return (f"targets {'present' if spec.get('targets') else 'absent'} != "
            f"{'present' if ref.get('targets') else 'absent'} (all episodes have them, or none)")
  return None


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
  """Where episode ``i`` lives and its per-episode fields (no arrays)."""
  shard: int
  offset: int
  length: int
  instruction: str
  task_id: int
  task_name: str
  perturbation: dict
  success: bool


class DatasetWriter:
  """Writes shards of episodes, then ``finalize`` writes the index and the statistics.

  Shards may be written in any order, by several processes (one per shard), and a crashed
  run resumes by skipping shards for which ``has_shard(i)`` is True.
  """

  def __init__(self, root: str, overwrite: bool = False):
    self.root = os.path.abspath(root)
    if os.path.exists(os.path.join(self.root, INDEX_FILE)):
      if not overwrite:
        raise FileExistsError(f"{self.root} already holds a finalized dataset ({INDEX_FILE}); "
                              "pass --overwrite to replace it")
      for name in os.listdir(self.root):  # only what this module writes
        path = os.path.join(self.root, name)
        if name.startswith("shard_") and os.path.isdir(path):
          shutil.rmtree(path)
        elif name in (INDEX_FILE, STATS_FILE):
          os.remove(path)
    os.makedirs(self.root, exist_ok=True)

  def shard_path(self, i: int) -> str:
    return os.path.join(self.root, shard_name(i))

  def has_shard(self, i: int) -> bool:
    return os.path.exists(os.path.join(self.shard_path(i), SHARD_META))

  def _reference_spec(self, skip: int) -> tuple[dict, str] | None:
    for name in sorted(os.listdir(self.root)):
      meta = os.path.join(self.root, name, SHARD_META)
      if name.startswith("shard_") and name != shard_name(skip) and os.path.exists(meta):
        with open(meta) as f:
          return json.load(f)["spec"], meta
    return None

  def write_shard(self, i: int, episodes: list[Episode]) -> None:
    """Validates ``episodes`` and writes them as shard ``i`` (atomically replacing it)."""
    final = self.shard_path(i)
    if not episodes:
      raise ValueError(f"{final}: write_shard({i}) got no episodes")
    ref = self._reference_spec(skip=i)
    ref_spec, ref_where = ref if ref else (None, None)
    for j, ep in enumerate(episodes):
      where = f"{final} episode {j}"
      ep.validate(where)
      for cam in ep.images:
        if not _CAMERA_RE.match(cam):
          raise ValueError(f"{where}: camera name {cam!r} must match {_CAMERA_RE.pattern}")
      spec = _episode_spec(ep)
      if ref_spec is None:
        ref_spec, ref_where = spec, f"{final} episode 0"
      elif (msg := _spec_mismatch(spec, ref_spec)) is not None:
        raise ValueError(f"{where}: shape mismatch with {ref_where}: {msg}")
      try:
        json.dumps(ep.perturbation, default=_json_default)
      except TypeError as e:
        raise ValueError(f"{where}: perturbation is not JSON-serialisable: {e}") from e

    lengths = [ep.num_steps for ep in episodes]
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).tolist()
    total = int(sum(lengths))
    tmp = os.path.join(self.root, f".{shard_name(i)}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.makedirs(tmp)
    try:
      fields = {"actions": (np.float32, [ref_spec["action_dim"]], lambda e: e.actions),
                "proprio": (np.float32, [ref_spec["proprio_dim"]], lambda e: e.proprio)}
      if ref_spec.get("targets", False):
        fields["targets"] = (np.float32, [ref_spec["action_dim"]], lambda e: e.targets)
      for cam, shape in ref_spec["cameras"].items():
        fields[f"images.{cam}"] = (np.uint8, shape, lambda e, cam=cam: e.images[cam])
      for name, (dtype, shape, get) in fields.items():
        out = np.lib.format.open_memmap(os.path.join(tmp, f"{name}.npy"), mode="w+",
                                        dtype=dtype, shape=(total, *shape))
        for ep, off in zip(episodes, offsets):
          out[off:off + ep.num_steps] = get(ep)
        out.flush()
        del out
      meta = {"format": FORMAT_VERSION, "spec": ref_spec, "episodes": [
          {"offset": int(off), "length": int(ep.num_steps), "instruction": ep.instruction,
           "task_id": int(ep.task_id), "task_name": ep.task_name,
           "perturbation": ep.perturbation, "success": bool(ep.success)}
          for ep, off in zip(episodes, offsets)]}
      with open(os.path.join(tmp, SHARD_META), "w") as f:
        json.dump(meta, f, default=_json_default)
      if os.path.exists(final):
        shutil.rmtree(final)
      os.rename(tmp, final)
    except BaseException:
      shutil.rmtree(tmp, ignore_errors=True)
      raise

  def finalize(self, metadata: dict | None = None, *, compute_stats: bool = True) -> "Dataset":
    """Writes ``index.json`` (and ``stats.json``) over shards 0..n-1; returns the Dataset.

    Shards must be contiguous from 0; ``metadata['num_shards']``, if given, is checked.
    """
    metadata = dict(metadata or {})
    present = sorted(int(n[len("shard_"):]) for n in os.listdir(self.root)
                     if re.fullmatch(r"shard_\d{5}", n) and self.has_shard(int(n[len("shard_"):])))
    n = int(metadata.get("num_shards", (max(present) + 1) if present else 0))
    missing = sorted(set(range(n)) - set(present))
    if not present or missing:
      raise FileNotFoundError(f"{self.root}: cannot finalize, missing shards "
                              f"{[shard_name(i) for i in missing] or '(none written)'}")
    index = {"format": FORMAT_VERSION, "metadata": metadata, "spec": None, "shards": [],
             "episodes": []}
    for i in range(n):
      path = self.shard_path(i)
      with open(os.path.join(path, SHARD_META)) as f:
        meta = json.load(f)
      if index["spec"] is None:
        index["spec"], ref_where = meta["spec"], path
      elif (msg := _spec_mismatch(meta["spec"], index["spec"])) is not None:
        raise ValueError(f"{path} episode 0: shape mismatch with {ref_where}: {msg}")
      files = {name: os.path.getsize(os.path.join(path, name))
               for name in sorted(os.listdir(path)) if name.endswith(".npy")}
      index["shards"].append({"name": shard_name(i), "num_episodes": len(meta["episodes"]),
                              "num_steps": sum(e["length"] for e in meta["episodes"]),
                              "files": files})
      for e in meta["episodes"]:
        index["episodes"].append([i, e["offset"], e["length"], e["instruction"], e["task_id"],
                                  e["task_name"], e["perturbation"], e["success"]])
    dataset = Dataset(self.root, _index=index)
    if compute_stats:
      stats_lib.compute_stats(dataset).save(os.path.join(self.root, STATS_FILE))
    _write_json_atomic(os.path.join(self.root, INDEX_FILE), index)
    return Dataset(self.root)


class Dataset:
  """Random access to a finalized dataset; arrays are memory-mapped lazily.

  Picklable (grain workers reopen the memmaps), cheap to construct (reads two JSON files
  and stats each shard file to catch missing or truncated ones up front).
  """

  def __init__(self, root: str, *, _index: dict | None = None):
    self.root = os.path.abspath(root)
    if _index is None:
      path = os.path.join(self.root, INDEX_FILE)
      if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: {self.root} is not a finalized dataset "
                                "(write it with `reflective-jax generate` or "
                                "DatasetWriter.finalize)")
      with open(path) as f:
        _index = json.load(f)
    if _index.get("format") != FORMAT_VERSION:
      raise ValueError(f"{self.root}: dataset format {_index.get('format')} is not "
                       f"{FORMAT_VERSION}; re-generate it")
    self._index = _index
    self.metadata: dict = _index["metadata"]
    self.spec: dict = _index["spec"]
    for shard in _index["shards"]:
      for name, size in shard["files"].items():
        path = os.path.join(self.root, shard["name"], name)
        if not os.path.exists(path):
          raise FileNotFoundError(f"dataset file {path} is missing (listed in {INDEX_FILE})")
        if (got := os.path.getsize(path)) != size:
          raise ValueError(f"dataset file {path} is truncated or modified: {got} bytes, "
                           f"{INDEX_FILE} says {size}; re-generate {shard['name']}")
    eps = _index["episodes"]
    self._shard = np.array([e[0] for e in eps], np.int64)
    self._offset = np.array([e[1] for e in eps], np.int64)
    self.episode_lengths = np.array([e[2] for e in eps], np.int64)
    self._arrays: dict[int, dict[str, np.ndarray]] = {}
    self._stats = None

  def __len__(self) -> int:
    return len(self._index["episodes"])

  def __getstate__(self):
    return {"root": self.root, "_index": self._index}

  def __setstate__(self, state):
    self.__init__(state["root"], _index=state["_index"])

  @property
  def cameras(self) -> tuple[str, ...]:
    return tuple(self.spec["cameras"])

  @property
  def num_steps(self) -> int:
    return int(self.episode_lengths.sum())

  @property
  def delta_actions(self) -> bool:
    """Whether actions are deltas (``metadata["delta_actions"]``, set by importers) rather
    than absolute commands; False for datasets that do not say."""
    return bool(self.metadata.get("delta_actions", False))

  @property
  def stats(self):
    """``stats.NormStats`` from ``stats.json``; raises naming the file and the fix."""
    if self._stats is None:
      path = os.path.join(self.root, STATS_FILE)
      if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found; run `reflective-jax stats {self.root}`")
      self._stats = stats_lib.NormStats.load(path)
    return self._stats

  def shard_arrays(self, shard: int) -> dict[str, np.ndarray]:
    """Memmaps of shard ``shard``: 'actions', 'proprio', 'images.<camera>'. Thread-safe:
    grain's read threads open shards concurrently, and ``np.load`` parses headers with
    ``ast.literal_eval``, which CPython 3.11 does not allow from several threads at once
    (it raises "AST constructor recursion depth mismatch")."""
    if shard in self._arrays:
      return self._arrays[shard]
    with _OPEN_LOCK:
      return self._open_shard(shard)

  def _open_shard(self, shard: int) -> dict[str, np.ndarray]:
    if shard not in self._arrays:
      info = self._index["shards"][shard]
      arrays = {}
      for name in info["files"]:
        path = os.path.join(self.root, info["name"], name)
        try:
          arrays[name[:-len(".npy")]] = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as e:
          raise ValueError(f"cannot read dataset file {path}: {e}") from e
        if arrays[name[:-len(".npy")]].shape[0] != info["num_steps"]:
          raise ValueError(f"dataset file {path} has {arrays[name[:-4]].shape[0]} rows, "
                           f"{INDEX_FILE} says {info['num_steps']}")
      self._arrays[shard] = arrays
    return self._arrays[shard]

  def iter_shard_arrays(self, field: str) -> Iterator[np.ndarray]:
    for i in range(len(self._index["shards"])):
      yield self.shard_arrays(i)[field]

  def info(self, i: int) -> EpisodeInfo:
    if not 0 <= i < len(self):
      raise IndexError(f"episode {i} out of range for {self.root} ({len(self)} episodes)")
    e = self._index["episodes"][i]
    return EpisodeInfo(shard=e[0], offset=e[1], length=e[2], instruction=e[3], task_id=e[4],
                       task_name=e[5], perturbation=e[6], success=e[7])

  def where(self, i: int) -> str:
    """'ROOT/shard_00003 episode 7' for error messages."""
    info = self.info(i)
    first = int(np.searchsorted(self._shard, info.shard))
    return f"{os.path.join(self.root, shard_name(info.shard))} episode {i - first} (global {i})"

  def view(self, i: int) -> Episode:
    """Episode ``i`` with memmap *views* as arrays: indexing reads only those steps."""
    info = self.info(i)
    arrays = self.shard_arrays(info.shard)
    sl = slice(info.offset, info.offset + info.length)
    return Episode(images={c: arrays[f"images.{c}"][sl] for c in self.cameras},
                   proprio=arrays["proprio"][sl], actions=arrays["actions"][sl],
                   instruction=info.instruction, task_id=info.task_id, task_name=info.task_name,
                   perturbation=info.perturbation, success=info.success,
                   targets=arrays["targets"][sl] if "targets" in arrays else None)

  def episode(self, i: int) -> Episode:
    """Episode ``i`` loaded into memory (copies)."""
    v = self.view(i)
    return dataclasses.replace(v, images={c: np.array(x) for c, x in v.images.items()},
                               proprio=np.array(v.proprio), actions=np.array(v.actions),
                               targets=None if v.targets is None else np.array(v.targets))
