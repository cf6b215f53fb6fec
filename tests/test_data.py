"""Data pipeline: store, stats, sampler, grain pipeline, sharding, resume, LIBERO importer.

Synthetic episodes carry their identity in the pixels (channel 0 = episode id, channel 1 =
step, channel 2 = camera), so packed batches can be checked against the source exactly.
"""

import dataclasses
import json
import logging
import os

import reflective_jax  # noqa: F401  (sets XLA flags before jax)
import jax
import numpy as np
import pytest

from reflective_jax.cameras import CAMERAS
from reflective_jax.data import libero, pipeline, relative, sampler, stats, stats_command, store
from reflective_jax.data.episode import Episode
from reflective_jax.model.batch import check_batch
from reflective_jax.model.configs import get_config

K, C, G, S = 4, 3, 2, 8
LENGTHS = (30, 22, 9, 5, 3)   # 3 <= C: no query step, skipped (logged)
P, A = 6, 5                   # padded to the tiny config's 7 and 7


def make_episode(e: int, t: int, rng) -> Episode:
  images = {}
  for ci, cam in enumerate(CAMERAS):
    im = np.zeros((t, S, S, 3), np.uint8)
    im[..., 0], im[..., 1], im[..., 2] = e, np.arange(t)[:, None, None], ci
    images[cam] = im
  return Episode(images=images, proprio=rng.normal(size=(t, P)).astype(np.float32),
                 actions=rng.normal(size=(t, A)).astype(np.float32),
                 instruction=f"pick the red cube {e}", task_id=e, task_name=f"task{e}",
                 perturbation={"family": "calib", "bias": np.float32(0.01 * e)})


@pytest.fixture(scope="module")
def data(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ds"))
  rng = np.random.default_rng(0)
  eps = [make_episode(e, t, rng) for e, t in enumerate(LENGTHS)]
  w = store.DatasetWriter(root)
  w.write_shard(1, eps[3:])   # any order
  w.write_shard(0, eps[:3])
  assert w.has_shard(0) and w.has_shard(1) and not w.has_shard(2)
  w.finalize({"suite": "synthetic"})
  return root, eps


def model_cfg(**kw):
  return get_config("tiny", image_size=S, patch_size=4, context_frames=K, chunk=C, **kw)


def data_cfg(root, **kw):
  return pipeline.DataConfig(**{"path": root, "batch_size": 4, "max_gap": G, **kw})


def take(it, n):
  return [jax.tree.map(np.asarray, next(it)) for _ in range(n)]


def assert_batches_equal(a, b):
  for x, y in zip(a, b):
    jax.tree.map(np.testing.assert_array_equal, x, y)


# ---------------------------------------------------------------------------- sampler
@pytest.mark.parametrize("g", [0, 15])
def test_sampler_invariants(g):
  rng = np.random.default_rng(1)
  k, c = 8, 10
  for _ in range(300):
    t = int(rng.integers(c + 1, 200))
    fr = sampler.sample_frames(t, k, c, g, rng)
    n, steps = fr.num_valid, fr.steps
    assert n >= 1 and fr.valid[k - n:].all() and not fr.valid[:k - n].any()  # valid suffix
    assert (steps[:k - n] == -1).all() and (fr.conseq[:k - n] == -1).all()
    vs = steps[k - n:]
    gaps = np.diff(vs)
    assert ((gaps >= c) & (gaps <= c + g)).all(), gaps
    assert (fr.conseq[k - n:] == vs + c).all() and fr.conseq.max() < t
    assert 0 <= fr.query_step <= t - 1 - c
    # Nothing read (frames, chunks t..t+C-1, consequences) after the query's consequence.
    assert max(vs.max() + c - 1, fr.conseq.max()) <= fr.query_step + c
    if n < k:  # padding only when the walk back would cross step 0
      assert vs[0] - c - g < 0


def test_sampler_short_episode_pads_and_rejects_no_query():
  fr = sampler.sample_frames(12, 8, 10, 0, query_step=1)
  np.testing.assert_array_equal(fr.valid, [False] * 7 + [True])
  np.testing.assert_array_equal(fr.conseq, [-1] * 7 + [11])
  fr = sampler.sample_frames(100, 4, 10, 0, query_step=25)  # fixed stride, 3 valid + pad
  np.testing.assert_array_equal(fr.steps, [-1, 5, 15, 25])
  with pytest.raises(ValueError, match="has no query step"):
    sampler.sample_frames(10, 8, 10, 15, 0)
  a = sampler.sample_frames(200, 8, 10, 15, 7)
  b = sampler.sample_frames(200, 8, 10, 15, np.random.default_rng(7))
  np.testing.assert_array_equal(a.steps, b.steps)
  dropped = sampler.drop_context(fr)                  # only the query frame, at its own step
  np.testing.assert_array_equal(dropped.steps, [-1, -1, -1, 25])
  np.testing.assert_array_equal(dropped.conseq, [-1, -1, -1, 35])
  assert dropped.num_valid == 1 and dropped.query_step == 25


# ---------------------------------------------------------------------------- store/stats
def test_mean_valid_frames_is_the_samplers_mean():
  # G=0, K=2, one episode of 31 steps: query steps 0..20, frame 0 valid for t_K >= 10.
  assert sampler.mean_valid_frames(np.array([31]), 2, 10, 0) == pytest.approx(1 + 11 / 21)
  lengths, k, c, g = np.array([31, 55, 80, 8]), 4, 10, 5     # the 8-step episode has no query
  records = [(e, q) for e, n in enumerate(lengths) for q in range(max(n - c, 0))]
  rng = np.random.default_rng(0)
  draws = [sampler.sample_frames(lengths[e], k, c, g, rng, query_step=q).num_valid
           for e, q in (records[i] for i in rng.integers(0, len(records), 20000))]
  assert sampler.mean_valid_frames(lengths, k, c, g) == pytest.approx(np.mean(draws), abs=0.03)
  m = sampler.mean_valid_frames(lengths, k, c, g)
  assert sampler.mean_valid_frames(lengths, k, c, g, context_dropout=0.25) == pytest.approx(0.75 * m + 0.25)
  with pytest.raises(ValueError, match="not a probability"):
    sampler.mean_valid_frames(lengths, k, c, g, context_dropout=1.5)
  with pytest.raises(ValueError, match="no episode has more than C=10"):
    sampler.mean_valid_frames(np.array([5, 10]), k, c, g)
  with pytest.raises(ValueError, match="G >= 0; got K=4, C=10, G=-1"):
    sampler.mean_valid_frames(lengths, k, c, -1)


def test_store_roundtrip_and_stats(data):
  root, eps = data
  ds = store.Dataset(root)
  assert len(ds) == len(LENGTHS) and list(ds.episode_lengths) == list(LENGTHS)
  assert ds.metadata["suite"] == "synthetic" and ds.cameras == CAMERAS
  for i, ep in enumerate(eps):
    got = ds.episode(i)
    for cam in ep.images:
      np.testing.assert_array_equal(got.images[cam], ep.images[cam])
    np.testing.assert_array_equal(got.actions, ep.actions)
    np.testing.assert_array_equal(got.proprio, ep.proprio)
    assert (got.instruction, got.task_id, got.task_name) == (ep.instruction, i, f"task{i}")
    assert got.perturbation["bias"] == pytest.approx(0.01 * i)
  allact = np.concatenate([e.actions for e in eps])
  np.testing.assert_allclose(ds.stats.actions.mean, allact.mean(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(ds.stats.actions.q99, np.quantile(allact, 0.99, 0), rtol=1e-5)
  # to_dict/from_dict, normalize/unnormalize are inverses, and the CLI recomputes.
  s2 = stats.NormStats.from_dict(json.loads(json.dumps(ds.stats.to_dict())))
  for mode in stats.MODES:
    x = stats.normalize(allact, s2.actions, mode)
    np.testing.assert_allclose(stats.unnormalize(x, s2.actions, mode), allact, atol=1e-5)
  os.remove(os.path.join(root, store.STATS_FILE))
  with pytest.raises(FileNotFoundError, match="reflective-jax stats"):
    store.Dataset(root).stats
  stats_command.main([root])
  np.testing.assert_array_equal(store.Dataset(root).stats.actions.q01, s2.actions.q01)


def test_store_bad_input(tmp_path, data):
  root, _ = data
  rng = np.random.default_rng(2)
  with pytest.raises(FileExistsError, match="--overwrite"):
    store.DatasetWriter(root)
  w = store.DatasetWriter(str(tmp_path / "bad"))
  bad = make_episode(0, 10, rng)
  bad.actions[4, 1] = np.nan
  with pytest.raises(ValueError, match=r"shard_00000 episode 1: NaN or inf in actions at step 4"):
    w.write_shard(0, [make_episode(0, 10, rng), bad])
  other = make_episode(1, 10, rng)
  other.images["wrist"] = np.zeros((10, 4, 4, 3), np.uint8)
  with pytest.raises(ValueError, match=r"shard_00000 episode 1: shape mismatch .*wrist"):
    w.write_shard(0, [make_episode(0, 10, rng), other])
  w.write_shard(0, [make_episode(0, 10, rng)])
  with pytest.raises(ValueError, match=r"shard_00001 episode 0: shape mismatch with .*shard_00000"):
    w.write_shard(1, [other])
  w.write_shard(2, [make_episode(2, 10, rng)])
  with pytest.raises(FileNotFoundError, match="shard_00001"):
    w.finalize({})                      # a gap in the shards
  w.write_shard(1, [make_episode(1, 10, rng)])
  w.finalize({})
  # Truncated and missing shard files are named before any read.
  path = str(tmp_path / "bad" / "shard_00001" / "images.wrist.npy")
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) - 10)
  with pytest.raises(ValueError, match=r"shard_00001/images.wrist.npy is truncated"):
    store.Dataset(str(tmp_path / "bad"))
  os.remove(path)
  with pytest.raises(FileNotFoundError, match=r"shard_00001/images.wrist.npy is missing"):
    store.Dataset(str(tmp_path / "bad"))
  with pytest.raises(FileNotFoundError, match="not a finalized dataset"):
    store.Dataset(str(tmp_path))


def test_k_larger_than_any_episode(tmp_path):
  rng = np.random.default_rng(3)
  w = store.DatasetWriter(str(tmp_path))
  w.write_shard(0, [make_episode(0, 8, rng), make_episode(1, 10, rng)])
  w.finalize({})
  with pytest.raises(ValueError, match=r"need 13 steps, but the longest episode .*shard_00000 "
                                       r"episode 1 .* has 10"):
    pipeline.make_dataset(data_cfg(str(tmp_path)), model_cfg())
  ds = pipeline.make_dataset(data_cfg(str(tmp_path), allow_short_episodes=True), model_cfg())
  assert not ds[0]["frame_valid"][:, 0].any()   # padded, never an error


# ---------------------------------------------------------------------------- packing
def test_packed_batch_matches_source(data, caplog):
  root, eps = data
  cfg = model_cfg()
  with caplog.at_level(logging.WARNING):
    it = pipeline.make_train_iterator(data_cfg(root, batch_size=8), cfg)
  assert "skipping 1 of 5 episodes" in caplog.text and "shard_00001 episode 1" in caplog.text
  s = store.Dataset(root).stats
  seen_padding = False
  for b in take(it, 4):
    check_batch(cfg, b)
    assert (~b.action_dim_mask[:, A:]).all() and b.action_dim_mask[:, :A].all()
    for i in range(b.batch_size):
      valid = b.frame_valid[i]
      e = int(b.images[i, -1, 0, 0, 0, 0])
      ep, steps = eps[e], b.frame_step[i]
      assert valid[-1] and (np.diff(steps[valid]) >= C).all()
      assert (np.diff(steps[valid]) <= C + G).all() and steps[-1] + C < ep.num_steps
      seen_padding |= not valid.all()
      assert (steps[~valid] == 0).all() and (b.images[i][~valid] == 0).all()
      assert (b.actions[i][~valid] == 0).all() and (b.conseq_proprio[i][~valid] == 0).all()
      for k in np.flatnonzero(valid):
        t = steps[k]
        for ci, cam in enumerate(cfg.cameras):
          np.testing.assert_array_equal(b.images[i, k, ci], ep.images[cam][t])
          np.testing.assert_array_equal(b.conseq_images[i, k, ci], ep.images[cam][t + C])
        np.testing.assert_allclose(
            b.actions[i, k, :, :A], stats.normalize(ep.actions[t:t + C], s.actions), rtol=1e-6)
        np.testing.assert_allclose(
            b.conseq_proprio[i, k, :P], stats.normalize(ep.proprio[t + C], s.proprio), rtol=1e-6)
        assert (b.proprio[i, k, P:] == 0).all() and (b.actions[i, k, :, A:] == 0).all()
      n_tok = b.token_mask[i].sum()
      assert n_tok > 0 and (b.tokens[i, n_tok:] == 0).all()
    np.testing.assert_array_equal(b.targets, b.actions)   # no targets stored: the executed chunks
  assert seen_padding


def test_targets_apart_from_actions_roundtrip_into_batches(tmp_path):
  """Episodes with targets (exploration noise on the executed commands): the store keeps
  both, every episode of a dataset has them or none does, and a batch's ``targets`` are
  the normalised targets while its ``actions`` (the context's A) stay the executed ones."""
  rng = np.random.default_rng(3)
  eps = [make_episode(e, t, rng) for e, t in enumerate((30, 22))]
  for ep in eps:
    ep.targets = ep.actions + rng.normal(size=ep.actions.shape).astype(np.float32)
  root = str(tmp_path / "ds")
  w = store.DatasetWriter(root)
  with pytest.raises(ValueError, match="episode 1: shape mismatch .*targets absent != present"):
    w.write_shard(0, [eps[0], dataclasses.replace(eps[1], targets=None)])
  with pytest.raises(ValueError, match="targets must have the shape of actions"):
    w.write_shard(0, [dataclasses.replace(eps[0], targets=eps[0].targets[:, :2])])
  w.write_shard(0, eps)
  w.finalize()
  ds = store.Dataset(root)
  for i, ep in enumerate(eps):
    np.testing.assert_array_equal(ds.episode(i).targets, ep.targets)
    np.testing.assert_array_equal(ds.episode(i).actions, ep.actions)
  s = ds.stats
  it = pipeline.make_train_iterator(data_cfg(root, batch_size=4), model_cfg())
  for b in take(it, 2):
    for i in range(b.batch_size):
      ep, steps = eps[int(b.images[i, -1, 0, 0, 0, 0])], b.frame_step[i]
      for k in np.flatnonzero(b.frame_valid[i]):
        t = steps[k]
        np.testing.assert_allclose(b.targets[i, k, :, :A], stats.normalize(ep.targets[t:t + C], s.actions),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b.actions[i, k, :, :A], stats.normalize(ep.actions[t:t + C], s.actions),
                                   rtol=1e-5, atol=1e-6)


def test_relative_actions_in_batches_and_their_stats(data, tmp_path):
  """``relative_action_dims``: each chunk's actions on those dims minus its frame's proprio
  (the other dims and proprio untouched), normalised with statistics over every chunk the
  sampler can draw, computed here by a plain loop."""
  root, eps = data
  dims = (0, 2, 4)
  dc = data_cfg(root, batch_size=8, relative_action_dims=dims)
  cfg = model_cfg()
  on_dims = np.isin(np.arange(A), dims)
  rows = np.stack([ep.actions[t + j] - np.where(on_dims, ep.proprio[t, :A], 0)
                   for ep in eps for t in range(ep.num_steps - C) for j in range(C)])
  s = pipeline.norm_stats_for(dc, cfg)
  np.testing.assert_allclose(s.actions.mean, rows.mean(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(s.actions.q01, np.quantile(rows, 0.01, 0), rtol=1e-5, atol=1e-6)
  absolute = store.Dataset(root).stats
  np.testing.assert_array_equal(s.proprio.mean, absolute.proprio.mean)
  assert not np.allclose(s.actions.mean[list(dims)], absolute.actions.mean[list(dims)])
  for b in take(pipeline.make_train_iterator(dc, cfg), 2):
    for i in range(b.batch_size):
      ep, steps = eps[int(b.images[i, -1, 0, 0, 0, 0])], b.frame_step[i]
      for k in np.flatnonzero(b.frame_valid[i]):
        t = steps[k]
        want = ep.actions[t:t + C].copy()
        want[:, list(dims)] -= ep.proprio[t, list(dims)]
        np.testing.assert_allclose(b.actions[i, k, :, :A], stats.normalize(want, s.actions),
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b.proprio[i, k, :P], stats.normalize(ep.proprio[t], s.proprio),
                                   rtol=1e-6)
  with pytest.raises(ValueError, match="not dims of both proprio"):
    pipeline.make_dataset(data_cfg(root, relative_action_dims=(5,)), cfg)
  with pytest.raises(ValueError, match="distinct"):
    pipeline.make_dataset(data_cfg(root, relative_action_dims=(1, 1)), cfg)
  w = store.DatasetWriter(str(tmp_path / "deltas"))
  w.write_shard(0, eps[:2])
  w.finalize({"delta_actions": True})
  with pytest.raises(ValueError, match="already deltas"):
    pipeline.make_dataset(data_cfg(str(tmp_path / "deltas"), relative_action_dims=(0,)), cfg)


def test_relative_and_absolute_are_inverses_in_numpy_and_under_jit():
  rng = np.random.default_rng(5)
  a = rng.normal(size=(3, 4, 7)).astype(np.float32)
  p = rng.normal(size=(3, 7)).astype(np.float32)
  rel = relative.to_relative(a, p, (0, 1, 2))
  np.testing.assert_array_equal(rel[..., 3:], a[..., 3:])
  np.testing.assert_allclose(rel[..., :3], a[..., :3] - p[:, None, :3], rtol=0, atol=1e-7)
  np.testing.assert_allclose(relative.to_absolute(rel, p, (0, 1, 2)), a, rtol=0, atol=1e-6)
  got = jax.jit(lambda x, q: relative.to_relative(x, q, (0, 1, 2)))(a, p)
  np.testing.assert_allclose(np.asarray(got), rel, rtol=0, atol=1e-7)
  assert relative.to_relative(a, p, ()) is a


def test_context_dropout_keeps_the_query_frame_and_the_stream(data):
  root, _ = data
  cfg = model_cfg()
  base = take(pipeline.make_train_iterator(data_cfg(root), cfg), 3)
  blind = take(pipeline.make_train_iterator(data_cfg(root, context_dropout=1.0), cfg), 3)
  for b, d in zip(base, blind):
    # Every example keeps only its query frame, which is the one the p=0 stream drew.
    assert (d.frame_valid[:, -1]).all() and not d.frame_valid[:, :-1].any()
    np.testing.assert_array_equal(d.frame_step[:, -1], b.frame_step[:, -1])
    np.testing.assert_array_equal(d.images[:, -1], b.images[:, -1])
    assert (d.images[:, :-1] == 0).all() and (d.actions[:, :-1] == 0).all()
  half = take(pipeline.make_train_iterator(data_cfg(root, context_dropout=0.5, batch_size=16), cfg), 4)
  n_valid = np.concatenate([h.frame_valid.sum(1) for h in half])
  full = np.concatenate([b.frame_valid.sum(1) for b in take(pipeline.make_train_iterator(
      data_cfg(root, batch_size=16), cfg), 4)])
  dropped = (n_valid == 1) & (full > 1)
  assert 0 < dropped.sum() < (full > 1).sum()       # some windows dropped, not all
  assert ((n_valid == full) | (n_valid == 1)).all()
  with pytest.raises(ValueError, match="context_dropout must be a probability"):
    pipeline.make_train_iterator(data_cfg(root, context_dropout=-0.1), cfg)


def test_same_seed_same_batches_and_resume(data, tmp_path):
  root, _ = data
  cfg, dcfg = model_cfg(), data_cfg(root)
  run = take(pipeline.make_train_iterator(dcfg, cfg), 6)
  assert_batches_equal(run, take(pipeline.make_train_iterator(dcfg, cfg), 6))
  other = take(pipeline.make_train_iterator(dcfg.replace(seed=1), cfg), 1)[0]
  assert not np.array_equal(other.frame_step, run[0].frame_step)
  # (seed, step) -> batch: the MapDataset recomputes step s directly.
  ds = pipeline.make_dataset(dcfg, cfg)
  np.testing.assert_array_equal(ds[5]["images"], run[5].images)
  # Resume from a saved state: the same next batches as the uninterrupted run.
  it = pipeline.make_train_iterator(dcfg, cfg)
  take(it, 2)
  state = json.loads(json.dumps(pipeline.save_iterator_state(it)))
  fresh = pipeline.make_train_iterator(dcfg, cfg)
  pipeline.restore_iterator_state(fresh, state)
  assert_batches_equal(run[2:], take(fresh, 4))
  # The same through orbax, as the trainer will do it.
  import grain
  import orbax.checkpoint as ocp
  with ocp.CheckpointManager(str(tmp_path / "ckpt"), item_names=("data",)) as mngr:
    mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    fresh = pipeline.make_train_iterator(dcfg, cfg)
    mngr.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
  assert_batches_equal(run[2:], take(fresh, 4))


@pytest.mark.slow
def test_mp_prefetch_workers_match_and_resume(data):
  root, _ = data
  cfg, dcfg = model_cfg(), data_cfg(root)
  run = take(pipeline.make_train_iterator(dcfg, cfg), 4)
  it = pipeline.make_train_iterator(dcfg.replace(num_workers=2), cfg)
  try:
    assert_batches_equal(run[:2], take(it, 2))
    state = pipeline.save_iterator_state(it)
  finally:
    it.close()
  it = pipeline.make_train_iterator(dcfg.replace(num_workers=2), cfg)
  try:
    pipeline.restore_iterator_state(it, state)
    assert_batches_equal(run[2:], take(it, 2))
  finally:
    it.close()


def test_two_shards_disjoint_and_cover(data):
  root, eps = data
  cfg = model_cfg()
  n_records = sum(max(0, t - C) for t in LENGTHS)
  dcfg = data_cfg(root, batch_size=2, num_epochs=1)
  key = lambda b: {(int(b.images[i, -1, 0, 0, 0, 0]), int(b.frame_step[i, -1]))
                   for i in range(b.batch_size)}
  shards = []
  for s in range(2):
    got = [key(b) for b in pipeline.make_train_iterator(dcfg, cfg, shard_index=s, shard_count=2)]
    shards.append(got)
  a, b = set().union(*shards[0]), set().union(*shards[1])
  assert not a & b
  everything = {(e, t) for e, T in enumerate(LENGTHS) for t in range(max(0, T - C))}
  assert a | b == everything and len(everything) == n_records
  # Together the shards' step-s batches are the single-process global batch s.
  single = [key(x) for x in pipeline.make_train_iterator(dcfg, cfg)]
  for s, whole in enumerate(single):
    assert shards[0][s] | shards[1][s] == whole


def test_query_stride_puts_every_window_on_the_evaluation_grid(data):
  # One epoch with query_stride=C and max_gap=0 visits each query step 0, C, 2C, ... < T-C
  # of every episode once (19 records: batches of 2 drop the last one), and every context
  # frame of it lies on the same grid.
  root, _ = data
  cfg = model_cfg()
  dcfg = data_cfg(root, batch_size=2, num_epochs=1, max_gap=0, query_stride=C)
  seen = []
  for b in pipeline.make_train_iterator(dcfg, cfg):
    for i in range(b.batch_size):
      steps = b.frame_step[i][b.frame_valid[i]]
      assert (steps % C == 0).all() and (np.diff(steps) == C).all()
      seen.append((int(b.images[i, -1, 0, 0, 0, 0]), int(steps[-1])))
  everything = [(e, t) for e, T in enumerate(LENGTHS) for t in range(0, max(0, T - C), C)]
  assert len(everything) == 19 and len(set(seen)) == len(seen) == 18
  assert set(seen) <= set(everything)
  lengths = np.array(LENGTHS)
  assert sampler.mean_valid_frames(lengths, K, C, 0, query_stride=C) == pytest.approx(
      np.mean([sampler.sample_frames(LENGTHS[e], K, C, 0, query_step=t).num_valid
               for e, t in everything]))
  with pytest.raises(ValueError, match=r"query_stride=0 must be >= 1 \(1: every step; C=3"):
    sampler.mean_valid_frames(lengths, K, C, 0, query_stride=0)
  with pytest.raises(ValueError, match=r"DataConfig.query_stride must be >= 1 \(1: every step; "
                                       r"C=3: the evaluation's phase\), got 0"):
    pipeline.make_train_iterator(data_cfg(root, query_stride=0), cfg)


def test_global_batch_on_mesh(data):
  root, _ = data
  cfg = model_cfg()
  auto = jax.sharding.AxisType.Auto
  mesh = jax.make_mesh((4, 2), ("data", "model"), axis_types=(auto, auto))
  local = take(pipeline.make_train_iterator(data_cfg(root, batch_size=8), cfg), 1)[0]
  for axes, per_device in ((("data",), 2), (("data", "model"), 1)):
    g = pipeline.to_global_batch(local, mesh, axes)
    check_batch(cfg, g)
    assert isinstance(g.images, jax.Array) and g.images.shape == local.images.shape
    assert g.images.sharding.spec == jax.sharding.PartitionSpec(axes)
    assert {s.data.shape[0] for s in g.tokens.addressable_shards} == {per_device}
    np.testing.assert_array_equal(np.asarray(g.actions), local.actions)


# ---------------------------------------------------------------------------- LIBERO
def write_libero(path, demos, instruction="put the bowl on the plate"):
  h5py = pytest.importorskip("h5py")
  with h5py.File(path, "w") as f:
    d = f.create_group("data")
    d.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
    for j, demo in enumerate(demos):
      g = d.create_group(f"demo_{j}")
      g["actions"] = demo["actions"]
      for k, v in demo["obs"].items():
        g[f"obs/{k}"] = v


def libero_demo(rng, t):
  return {"actions": rng.uniform(-1, 1, (t, 7)).astype(np.float32), "obs": {
      "agentview_rgb": rng.integers(0, 256, (t, S, S, 3), dtype=np.uint8),
      "eye_in_hand_rgb": rng.integers(0, 256, (t, S, S, 3), dtype=np.uint8),
      "ee_pos": rng.normal(size=(t, 3)).astype(np.float32),
      "ee_ori": rng.normal(size=(t, 3)).astype(np.float32),
      "gripper_states": rng.normal(size=(t, 2)).astype(np.float32),
      "joint_states": rng.normal(size=(t, 7)).astype(np.float32)}}


def test_libero_roundtrip_and_bad_demo(tmp_path, caplog):
  rng = np.random.default_rng(4)
  src = tmp_path / "src"
  src.mkdir()
  demos = [libero_demo(rng, t) for t in (14, 20, 11)]
  write_libero(str(src / "KITCHEN_put_the_bowl_demo.hdf5"), demos)
  out = str(tmp_path / "out")
  libero.main(["--src", str(src), "--out", out, "--episodes-per-shard", "2"])
  ds = store.Dataset(out)
  assert len(ds) == 3 and len(ds._index["shards"]) == 2
  assert ds.delta_actions                 # LIBERO actions are end-effector deltas
  for j, demo in enumerate(demos):
    ep = ds.episode(j)
    assert ep.instruction == "put the bowl on the plate" and ep.task_name == "KITCHEN_put_the_bowl"
    np.testing.assert_array_equal(ep.images["third_person"], demo["obs"]["agentview_rgb"])
    np.testing.assert_array_equal(ep.images["wrist"], demo["obs"]["eye_in_hand_rgb"])
    np.testing.assert_array_equal(ep.actions, demo["actions"])
    np.testing.assert_array_equal(ep.proprio, np.concatenate(
        [demo["obs"][k] for k in ("ee_pos", "ee_ori", "gripper_states")], 1))
  # The imported dataset feeds the pipeline (P = 8 proprio dims).
  b = take(pipeline.make_train_iterator(data_cfg(out), model_cfg(proprio_dim=8)), 1)[0]
  check_batch(model_cfg(proprio_dim=8), b)
  # A NaN demo: an error naming file and demo, or a logged skip with --skip-bad.
  demos[1]["actions"][3, 0] = np.nan
  write_libero(str(src / "KITCHEN_put_the_bowl_demo.hdf5"), demos)
  with pytest.raises(ValueError, match=r"KITCHEN_put_the_bowl_demo.hdf5 data/demo_1: NaN"):
    libero.main(["--src", str(src), "--out", out, "--overwrite"])
  with caplog.at_level(logging.WARNING):
    libero.main(["--src", str(src), "--out", out, "--overwrite", "--skip-bad"])
  assert "skipped 1 of 3 demos" in caplog.text and "data/demo_1" in caplog.text
  assert len(store.Dataset(out)) == 2


def test_one_camera_constant():
  """``reflective_jax.cameras.CAMERAS`` is the suite's camera list; the copies that
  predate it agree until their modules import it."""
  from reflective_jax.data import episode  # pylint: disable=import-outside-toplevel
  from reflective_jax.model.configs import ModelConfig  # pylint: disable=import-outside-toplevel
  assert episode.CAMERAS == ModelConfig().cameras == CAMERAS
