"""LeRobot importer: v2.1 and v3.0 layouts, images in the parquet and MP4 videos, the round
trip through the K-frame packer, resumption, and every bad input naming file, episode, field.

Datasets come from ``lerobot_fixture`` (LeRobot 0.4.4's layouts written with pyarrow/PyAV).
Pixels carry identity (channel 0 = episode, channel 1 = step, channel 2 = camera) so that a
wrong frame is caught even through H.264; exact comparisons for videos are against frames
decoded independently from the source MP4s.
"""

import dataclasses
import json
import os
import sys

import reflective_jax  # noqa: F401  (sets XLA flags before jax)
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pytest.importorskip("av")
import pyarrow.parquet as pq  # noqa: E402
from PIL import Image  # noqa: E402

from lerobot_fixture import FixtureEpisode, decode_mp4, write_dataset  # noqa: E402
from reflective_jax import cli  # noqa: E402
from reflective_jax.data import lerobot, lerobot_format, pipeline, store  # noqa: E402
from reflective_jax.model.batch import Batch, check_batch  # noqa: E402
from reflective_jax.model.configs import get_config  # noqa: E402

S, K, C, FPS = 16, 2, 3, 10
LENGTHS = (12, 9, 15, 7)
P_STATE, A = 3, 5             # proprio 3 (+1 gripper with the LeRobot-style map), actions 5
LEROBOT_NAMES = {"image": "observation.images.top", "wrist_image": "observation.images.wrist",
                 "state": "observation.state", "actions": "action"}
LEROBOT_MAP = ["third_person=observation.images.top", "wrist=observation.images.wrist",
               "proprio=observation.state+observation.gripper", "actions=action"]


def episodes(names=None, seed=0):
  names = names or {}
  rng = np.random.default_rng(seed)
  out = []
  for e, t in enumerate(LENGTHS):
    cams = {}
    for ci, key in enumerate(("image", "wrist_image")):
      im = np.zeros((t, S, S, 3), np.uint8)
      im[..., 0] = 40 * e + 2 * np.arange(S)[None, None, :]
      im[..., 1] = 9 * np.arange(t)[:, None, None]
      im[..., 2] = 100 * ci
      cams[names.get(key, key)] = im
    numbers = {names.get("state", "state"): rng.normal(size=(t, P_STATE)).astype(np.float32),
               names.get("actions", "actions"): rng.uniform(-1, 1, (t, A)).astype(np.float32)}
    if names:
      numbers["observation.gripper"] = rng.uniform(0, 0.04, (t, 1)).astype(np.float32)
    out.append(FixtureEpisode(cams, numbers, task=f"put the bowl {e % 2} on the plate"))
  return out


def model_cfg(**kw):
  return get_config("tiny", **{"image_size": S, "patch_size": 4, "context_frames": K,
                               "chunk": C, **kw})


def source_frames(src_root, version, video, eps, e, key):
  """The frames the importer must produce for episode e's camera ``key``."""
  if not video:
    return eps[e].cameras[key]
  if version == "v2.1":
    return decode_mp4(os.path.join(src_root, f"videos/chunk-000/{key}/episode_{e:06d}.mp4"))
  first = 3 * (e // 3)                              # the fixture puts 3 episodes per video
  frames = decode_mp4(os.path.join(src_root, f"videos/{key}/chunk-000/file-{e // 3:03d}.mp4"))
  start = sum(LENGTHS[first:e])
  return frames[start:start + LENGTHS[e]]


def resized(frames, size):
  return np.stack([lerobot_format.to_square(Image.fromarray(f), size) for f in frames])


@pytest.mark.parametrize("version,video,lerobot_names,image_size", [
    ("v2.1", False, False, None), ("v2.1", True, True, None),
    ("v3.0", False, True, None), ("v3.0", True, False, 8)])
def test_import_roundtrip(tmp_path, capsys, version, video, lerobot_names, image_size):
  eps = episodes(LEROBOT_NAMES if lerobot_names else None)
  src = write_dataset(str(tmp_path / "src"), eps, version=version, video=video, fps=FPS)
  out = str(tmp_path / "out")
  argv = [src, "--out", out, "--action-space", "delta"]
  argv += ["--map", *LEROBOT_MAP] if lerobot_names else []
  argv += ["--image-size", str(image_size)] if image_size else []
  lerobot.main(argv)
  assert "import-lerobot" in capsys.readouterr().err        # the tqdm bar
  ds = store.Dataset(out)
  assert len(ds) == len(LENGTHS) and ds.num_steps == sum(LENGTHS)
  assert ds.delta_actions and ds.metadata["action_space"] == "delta"
  assert ds.metadata["codebase_version"] == version and ds.metadata["episode_index"] == [0, 1, 2, 3]
  names = LEROBOT_NAMES if lerobot_names else {k: k for k in LEROBOT_NAMES}
  p = P_STATE + (1 if lerobot_names else 0)
  assert ds.spec["proprio_dim"] == p and ds.spec["action_dim"] == A
  expected = {}
  for e, ep in enumerate(eps):
    got = ds.episode(e)
    assert got.instruction == ep.task and got.task_id == e % 2
    np.testing.assert_array_equal(got.actions, ep.numbers[names["actions"]])
    proprio = ep.numbers[names["state"]]
    if lerobot_names:
      proprio = np.concatenate([proprio, ep.numbers["observation.gripper"]], 1)
    np.testing.assert_array_equal(got.proprio, proprio)
    for cam, key in (("third_person", names["image"]), ("wrist", names["wrist_image"])):
      frames = source_frames(src, version, video, eps, e, key)
      if image_size:
        frames = resized(frames, image_size)
      np.testing.assert_array_equal(got.images[cam], frames)
      original = ep.cameras[key] if not image_size else resized(ep.cameras[key], image_size)
      assert np.abs(got.images[cam].astype(int) - original).max() <= 8   # H.264 at crf 10
      expected[e, cam] = frames
    expected[e, "proprio"], expected[e, "actions"] = proprio, got.actions

  # Round trip: the K-frame packer's examples are the source frames, padded dims masked.
  size = image_size or S
  cfg = model_cfg(image_size=size, patch_size=4)
  dcfg = pipeline.DataConfig(path=out, batch_size=2, max_gap=1, normalization="none")
  pack = pipeline.PackExample(ds, cfg, dcfg, ds.stats)
  rng = np.random.default_rng(0)
  for e, q in ((0, 8), (2, 11), (3, 0), (1, 5)):
    ex = pack.random_map(np.array([e, q]), rng)
    assert ex["frame_valid"][-1] and ex["frame_step"][-1] == q
    np.testing.assert_array_equal(ex["action_dim_mask"], np.arange(cfg.action_dim) < A)
    for k in np.flatnonzero(ex["frame_valid"]):
      t = int(ex["frame_step"][k])
      for i, cam in enumerate(cfg.cameras):
        np.testing.assert_array_equal(ex["images"][k, i], expected[e, cam][t])
        np.testing.assert_array_equal(ex["conseq_images"][k, i], expected[e, cam][t + C])
      np.testing.assert_array_equal(ex["proprio"][k, :p], expected[e, "proprio"][t])
      np.testing.assert_array_equal(ex["conseq_proprio"][k, :p], expected[e, "proprio"][t + C])
      np.testing.assert_array_equal(ex["actions"][k, :, :A], expected[e, "actions"][t:t + C])
      assert not ex["proprio"][k, p:].any() and not ex["actions"][k, :, A:].any()
  check_batch(cfg, Batch(**pipeline.make_dataset(dcfg, cfg)[0]))


def test_openpi_libero_defaults_and_v20(tmp_path):
  """openpi's LIBERO layout (codebase v2.0: v2.1's files without episodes_stats) imports
  with no --map; non-square images are padded to a square."""
  eps = episodes()
  src = write_dataset(str(tmp_path / "src"), eps, version="v2.1")
  info_path = os.path.join(src, "meta/info.json")
  with open(info_path) as f:
    info = json.load(f)
  info["codebase_version"] = "v2.0"
  with open(info_path, "w") as f:
    json.dump(info, f)
  os.remove(os.path.join(src, "meta/episodes_stats.jsonl"))
  ds = lerobot.import_lerobot(lerobot.ImportArgs(src=src, out=str(tmp_path / "out"),
                                                 action_space="absolute", progress=False,
                                                 threads=1))
  assert not ds.delta_actions and ds.metadata["map"]["cameras"] == {
      "third_person": "image", "wrist": "wrist_image"}
  np.testing.assert_array_equal(ds.episode(2).images["wrist"], eps[2].cameras["wrist_image"])
  wide = lerobot_format.to_square(Image.fromarray(np.full((4, 8, 3), 200, np.uint8)), 8)
  assert wide.shape == (8, 8, 3) and not wide[:2].any() and not wide[6:].any()
  assert (wide[2:6] == 200).all()


def test_parse_map_and_plan_shards():
  m = lerobot.parse_map(["proprio=observation.state+observation.gripper", "top=cam_high"])
  assert m.cameras == {"top": "cam_high"} and m.actions == ("actions",) and m.task == "task"
  assert m.proprio == ("observation.state", "observation.gripper")
  assert lerobot.parse_map([]).cameras == {"third_person": "image", "wrist": "wrist_image"}
  for bad, match in ((["proprio"], "not ROLE=FEATURE"), (["a-b=x"], "camera name"),
                     (["actions=a", "actions=b"], "twice")):
    with pytest.raises(ValueError, match=match):
      lerobot.parse_map(bad)
  assert lerobot.plan_shards([5, 5, 5, 20, 1], 10, 100) == [[0, 1], [2], [3], [4]]


def test_interrupted_import_resumes_or_refuses(tmp_path):
  src = write_dataset(str(tmp_path / "src"), episodes(), version="v3.0")
  out = str(tmp_path / "out")
  args = lerobot.ImportArgs(src=src, out=out, action_space="delta", shard_mb=1e-6,
                            progress=False)            # one shard per episode
  reads = []

  class Crashing(lerobot.EpisodeReader):
    def read(self, ref):
      reads.append(ref.index)
      if ref.index == 2 and len(reads) == 3:
        raise KeyboardInterrupt
      return super().read(ref)

  with pytest.raises(KeyboardInterrupt):
    lerobot.import_lerobot(args, reader_cls=Crashing)
  assert os.path.isdir(os.path.join(out, "shard_00001"))
  with pytest.raises(FileNotFoundError, match="not a finalized dataset"):
    store.Dataset(out)                                   # a partial import never loads
  with pytest.raises(ValueError, match="partial import of another source or with other"):
    lerobot.import_lerobot(dataclasses.replace(args, image_size=8))
  ds = lerobot.import_lerobot(args, reader_cls=Crashing)
  assert reads == [0, 1, 2, 2, 3]                       # episodes 0 and 1 were not read again
  assert len(ds) == 4 and len(ds._index["shards"]) == 4
  fresh = lerobot.import_lerobot(dataclasses.replace(args, out=str(tmp_path / "b")))
  for e in range(4):
    a, b = ds.episode(e), fresh.episode(e)
    np.testing.assert_array_equal(a.images["wrist"], b.images["wrist"])
    np.testing.assert_array_equal(a.actions, b.actions)
  assert not os.path.exists(os.path.join(out, lerobot.PLAN_FILE))
  with pytest.raises(FileExistsError, match="--overwrite"):
    lerobot.import_lerobot(args)
  assert len(lerobot.import_lerobot(dataclasses.replace(args, overwrite=True))) == 4


def _rewrite_episodes_table(src, column, fn):
  path = os.path.join(src, "meta/episodes/chunk-000/file-000.parquet")
  table = pq.read_table(path)
  values = fn(table.column(column).to_pylist())
  i = table.column_names.index(column)
  pq.write_table(table.set_column(i, column, pa.array(values, table.schema.field(column).type)),
                 path)


def test_bad_input_names_file_episode_and_field(tmp_path):
  out = str(tmp_path / "out")

  def fails(src, match, error=ValueError, **kw):
    args = lerobot.ImportArgs(src=src, out=out, action_space="delta", progress=False, **kw)
    with pytest.raises(error, match=match):
      lerobot.import_lerobot(args)
    assert not os.path.exists(os.path.join(out, store.INDEX_FILE))

  os.makedirs(tmp_path / "empty")
  fails(str(tmp_path / "empty"), r"empty is not a LeRobot dataset: no meta/info.json")
  fails(str(tmp_path / "nowhere"), "does not exist", FileNotFoundError)

  eps = episodes()
  old = write_dataset(str(tmp_path / "old"), eps[:2], version="v2.1")
  with open(os.path.join(old, "meta/info.json")) as f:
    info = json.load(f)
  with open(os.path.join(old, "meta/info.json"), "w") as f:
    json.dump({**info, "codebase_version": "v1.6"}, f)
  fails(old, r"old/meta/info.json: codebase_version v1.6 is not supported")

  v3 = write_dataset(str(tmp_path / "v3"), eps, version="v3.0", video=True)
  fails(v3, r"v3/meta/info.json: no feature 'observation.state' \(named by --map "
            r"proprio=observation.state\)", map=("proprio=observation.state",))
  assert not os.path.exists(out)                        # checks run before anything is written

  # v2.1: a video with fewer frames than its parquet rows (from the MP4 header).
  short2 = write_dataset(str(tmp_path / "short2"), eps, version="v2.1", video=True,
                         video_frames={1: 6})
  fails(short2, r"short2/data/chunk-000/episode_000001.parquet episode 1 field 'image': "
                r"video .*image/episode_000001.mp4 has 6 frames, shorter than its episode")
  # v3.0: the consolidated video ends before its last episode does (found while decoding);
  # shards already written stay, but nothing loads.
  short3 = write_dataset(str(tmp_path / "short3"), eps, version="v3.0", video=True,
                         video_frames={2: 10})
  fails(short3, r"short3/data/chunk-000/file-001.parquet episode 2 field '(wrist_)?image': "
                r"video .*file-000.mp4 ends at .* shorter than its episode", shard_mb=1e-6)
  with pytest.raises(FileNotFoundError):
    store.Dataset(out)
  # Lengths that disagree: the episodes table and the video span, the table and the parquet.
  _rewrite_episodes_table(v3, "videos/image/to_timestamp", lambda v: [x + 0.3 * (i == 3)
                                                                      for i, x in enumerate(v)])
  fails(v3, r"v3/data/chunk-000/file-001.parquet episode 3 field 'image': length mismatch, "
            r"the video spans 1.0000 s = 10.0 frames", overwrite=True)
  v2 = write_dataset(str(tmp_path / "v2"), eps, version="v2.1")
  with open(os.path.join(v2, "meta/episodes.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  rows[2]["length"] += 1
  with open(os.path.join(v2, "meta/episodes.jsonl"), "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
  fails(v2, r"episode_000002.parquet episode 2: length mismatch, meta/episodes.jsonl says 16 "
            r"frames, the parquet file has 15 rows", overwrite=True)

  # Parquet timestamps 0.3 frames off the video's frame times: no frame within tolerance.
  shifted = write_dataset(str(tmp_path / "shifted"), eps[:2], version="v3.0", video=True)
  path = os.path.join(shifted, "data/chunk-000/file-000.parquet")
  table = pq.read_table(path)
  times = pa.array(table.column("timestamp").to_numpy() + np.float32(0.03))
  pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", times), path)
  fails(shifted, r"file-000.parquet episode 0 field 'image': video .*image/chunk-000/file-000.mp4 "
                 r"has no frame within 0.0001 s of frame 0's timestamp 0.0300 s", overwrite=True)
  fails(shifted, r"--tolerance-s 0.06 must lie in \(0, 0.5/fps = 0.05\)", tolerance_s=0.06)

  # NaN in actions: one line naming file, episode and field; the CLI prints just that line.
  eps[1].numbers["actions"][3, 2] = np.nan
  nan = write_dataset(str(tmp_path / "nan"), eps, version="v3.0")
  fails(nan, r"nan/data/chunk-000/file-000.parquet episode 1 field 'actions' \(--map actions\): "
             r"NaN or inf at frame 3", overwrite=True)
  with pytest.raises(SystemExit) as exc:
    cli.main(["import-lerobot", nan, "--out", out, "--action-space", "delta", "--overwrite",
              "--no-progress"])
  message = str(exc.value)
  assert message.startswith("reflective-jax import-lerobot: error: ") and "\n" not in message
  assert "episode 1 field 'actions'" in message


def test_throughput_benchmark_runs(monkeypatch, capsys):
  import importlib.util  # pylint: disable=import-outside-toplevel
  path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "lerobot_import.py")
  spec = importlib.util.spec_from_file_location("benchmarks_lerobot_import", path)
  bench = importlib.util.module_from_spec(spec)
  monkeypatch.setitem(sys.modules, spec.name, bench)   # dataclasses look the module up
  spec.loader.exec_module(bench)
  monkeypatch.setattr("sys.argv", ["lerobot_import.py", "--episodes", "2", "--frames", "6",
                                   "--source-size", "32", "--image-size", "16",
                                   "--codec", "libx264"])
  bench.main()
  rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| v")]
  assert len(rows) == 2 and all(float(r.split("|")[-2]) > 0 for r in rows)
