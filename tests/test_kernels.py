"""The block-sparse kernel (Pallas interpret mode on CPU) against the dense references.

Shapes are tiny (L <= 128) and 16x16 tiles make every case span several tiles, so tile
skipping, partial tiles and padding are all exercised. Tolerances: float32 outputs and
gradients within atol=rtol=2e-5 of the jnp reference (interpret mode computes in f32);
bfloat16 within 3e-2 relative norm error of the f32 reference.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax.kernels import block_sparse, plan, reference
from reflective_jax.model import attention, masks

R = masks.Role
TILES = block_sparse.BlockSizes(16, 16, 16, 16, 16, 16)


SMALL = {R.LANG: (1, 3), R.TIME: (1, 1), R.OBS: (1, 6), R.QUERY: (1, 4),
         R.ACTION: (0, 3), R.CONSEQ: (0, 4)}
# Closer to the real layout (long OBS/CONSEQ runs), so some 16x16 tiles are fully allowed.
BIG = {R.LANG: (2, 4), R.TIME: (1, 1), R.OBS: (12, 24), R.QUERY: (2, 5),
       R.ACTION: (2, 5), R.CONSEQ: (12, 24)}


def random_layout(rng, num_frames, length, order="range", sizes=SMALL):
  """(frames, roles) int32 [length]: random part sizes, PAD sprinkled in and at the end."""
  frames, roles = [], []
  for f in range(num_frames):
    for role, (lo, hi) in sizes.items():
      for _ in range(rng.integers(lo, hi + 1)):
        frames.append(f)
        roles.append(int(R.PAD) if rng.random() < (0.1 if sizes is SMALL else 0.01)
                     else int(role))
  frames, roles = np.array(frames[:length]), np.array(roles[:length])
  if order == "shuffled":
    p = rng.permutation(len(roles))
    frames, roles = frames[p], roles[p]
  elif order == "model":  # [all prefix | all query], as the model calls attention
    p = np.argsort(roles == R.QUERY, kind="stable")
    frames, roles = frames[p], roles[p]
  pad = length - len(roles)
  return (np.concatenate([frames, np.zeros(pad, int)]).astype(np.int32),
          np.concatenate([roles, np.zeros(pad, int)]).astype(np.int32))


def batch_layout(seed, batch, num_frames, length, order, sizes=SMALL):
  rng = np.random.default_rng(seed)
  fr, ro = zip(*[random_layout(rng, num_frames, length, order, sizes)
                 for _ in range(batch)])
  return jnp.asarray(np.stack(fr)), jnp.asarray(np.stack(ro))


@pytest.mark.parametrize("order", ["range", "shuffled", "model"])
def test_range_form_is_the_rule_table(order):
  """Sorting + ranges reproduce block_causal_mask exactly, also for Lq != Lk."""
  lay = batch_layout(1, 16, 4, 80, order)
  # Jitted: one compile per shape instead of one per eager op.
  range_form, dense_mask = jax.jit(masks.range_form), jax.jit(masks.block_causal_mask)
  take = jax.jit(jax.vmap(lambda m, p, s: m[p][:, s]))
  q_perm, k_perm, k_end, q_start, q_end = range_form(lay, lay)
  sorted_dense = take(dense_mask(*lay), q_perm, k_perm)
  np.testing.assert_array_equal(masks.ranges_to_mask(k_end, q_start, q_end), sorted_dense)
  # Cache attention: 20 arbitrary query tokens against all 80 keys.
  sel = np.random.default_rng(2).permutation(80)[:20]
  qlay = (lay[0][:, sel], lay[1][:, sel])
  q_perm, k_perm, k_end, q_start, q_end = range_form(qlay, lay)
  sorted_dense = take(dense_mask(*qlay, *lay), q_perm, k_perm)
  np.testing.assert_array_equal(masks.ranges_to_mask(k_end, q_start, q_end), sorted_dense)


def test_tile_lists_cover_every_allowed_pair():
  lay = batch_layout(3, 4, 4, 96, "range", BIG)
  _, _, k_end, q_start, q_end = masks.range_form(lay, lay)
  rows, cols = plan._tile_lists(k_end, q_start, q_end, 16, 32)  # pylint: disable=protected-access
  dense = np.asarray(masks.ranges_to_mask(k_end, q_start, q_end)).reshape(4, 6, 16, 3, 32)
  needed, full = dense.any(axis=(2, 4)), dense.all(axis=(2, 4))          # [B, nq, nk]
  for lists, need, is_full in ((rows, needed, full),
                               (cols, needed.transpose(0, 2, 1), full.transpose(0, 2, 1))):
    lists = np.asarray(lists)
    for b in range(4):
      for i in range(lists.shape[1]):
        n, n_partial = lists[b, i, :2]
        assert set(np.nonzero(need[b, i])[0]) <= set(lists[b, i, 2:2 + n])
        assert is_full[b, i, lists[b, i, 2 + n_partial:2 + n]].all()
  assert int(rows[..., 0].sum()) < 4 * 6 * 3  # some tiles really are skipped
  assert int((rows[..., 0] - rows[..., 1]).sum()) > 0  # and some need no mask


def test_range_order_known_at_trace_time_is_the_run_time_order():
  """``masks.is_range_ordered`` says whether ``range_form``'s sort leaves a layout as it is
  (random layouts with PAD, in range and shuffled order); a layout made from an ordered
  one by turning tokens into PAD stays ordered; and ``make_plan`` marks a side as known to
  be in range order (no permutation) only when its layout is concrete and ordered, or a
  traced layout comes with ordered ``static`` layouts."""
  rng = np.random.default_rng(11)
  seen = set()
  for seed in range(12):
    lay = batch_layout(seed, 1, 3, 64, "range" if seed % 2 else "shuffled")
    q_perm = np.asarray(masks.range_form(lay, lay)[0])
    seen.add(masks.is_range_ordered(*map(np.asarray, lay)))
    assert masks.is_range_ordered(*map(np.asarray, lay)) == bool((q_perm == np.arange(64)).all())
  assert seen == {True, False}
  static = tuple(np.asarray(a)[0] for a in batch_layout(3, 1, 3, 64, "range", BIG))
  static = (static[0], np.where(static[1] == R.PAD, int(R.OBS), static[1]))   # nothing PAD
  assert masks.is_range_ordered(*static)
  for _ in range(5):
    roles = np.where(rng.random(64) < 0.3, int(R.PAD), static[1])
    assert (np.asarray(masks.range_form((static[0][None], roles[None]),
                                        (static[0][None], roles[None]))[0]) == np.arange(64)).all()
  shuffled = batch_layout(0, 1, 3, 64, "shuffled")
  lay = tuple(jnp.asarray(a[None]) for a in static)
  assert plan.make_plan(lay, shuffled, TILES).q_id and not plan.make_plan(lay, shuffled, TILES).k_id

  got = []

  def record(frames, roles):                      # traced: the flags come from static only
    traced = (frames, roles)
    got.append(plan.make_plan(traced, traced, TILES).q_id)
    got.append(plan.make_plan(traced, traced, TILES, static, static).k_id)
    numpy_lay = tuple(a[None] for a in static)                 # numpy, closed over
    got.append(plan.make_plan(numpy_lay, numpy_lay, TILES).q_id)
    return frames
  jax.eval_shape(record, *lay)
  assert got == [False, True, True]


def test_attend_gathers_a_traced_layout_of_unknown_order(monkeypatch):
  """Layouts passed into a jitted call (their order known only at run time) take the
  gather path, in range order and out of it, and give what closed-over layouts give;
  numpy layouts closed over by a jitted call keep their order known (no permutation)."""
  flags = []
  make_plan = block_sparse.make_plan
  monkeypatch.setattr(block_sparse, "make_plan",
                      lambda *a, **kw: flags.append((p := make_plan(*a, **kw)).q_id) or p)
  lay = tuple(np.asarray(a) for a in batch_layout(8, 2, 3, 64, "range", BIG))
  q = jnp.zeros((2, 64, 2, 16))
  jax.jit(lambda q_, f, r: block_sparse.attend(q_, q_, q_, (f, r), (f, r), block_sizes=TILES)
          ).lower(q, *lay)
  jax.jit(lambda q_: block_sparse.attend(q_, q_, q_, lay, lay, block_sizes=TILES)).lower(q)
  assert flags == [False, True]
  for order in ("range", "model"):
    lay = batch_layout(8, 2, 3, 64, order, BIG)
    ks = jax.random.split(jax.random.PRNGKey(4), 3)
    q, k, v = (jax.random.normal(kk, (2, 64, 2, 16)) for kk in ks)
    traced = jax.jit(lambda q_, k_, v_, f, r: block_sparse.attend(
        q_, k_, v_, (f, r), (f, r), block_sizes=TILES))(q, k, v, *lay)
    np.testing.assert_allclose(traced, block_sparse.attend(q, k, v, lay, lay, block_sizes=TILES),
                               atol=1e-6)
    np.testing.assert_allclose(traced, reference.attend_reference(q, k, v, lay, lay),
                               atol=2e-5, rtol=2e-5)


def _loss_and_grads(fn, q, k, v, ct):
  out, vjp = jax.vjp(fn, q, k, v)
  return out, vjp(ct)


@pytest.mark.parametrize("order,hkv,e,sizes,length,splits,key_major,group_loop",
                         [("range", 4, 32, BIG, 128, 1, False, False),
                          ("model", 2, 24, SMALL, 72, 2, True, False),
                          ("range", 2, 32, BIG, 128, 1, True, False),
                          ("model", 2, 24, SMALL, 72, 2, True, True),
                          ("range", 1, 32, BIG, 128, 1, False, True)])
def test_matches_reference_f32(order, hkv, e, sizes, length, splits, key_major, group_loop):
  """Forward and gradients in f32; the second case is GQA, non-range order, E=24 (padded
  to 32), with the dK/dV kernel's head dim split over two programs; the third runs that
  kernel key-major (``BlockSizes.dkv_key_major``); the last two loop over each KV head's
  query heads in one dK/dV program (``dkv_group_loop``; 2 and 4 query heads per KV head)."""
  b, hq = 3, 4
  lay = batch_layout(4, b, 3, length, order, sizes)
  # Example 2 is all PAD: every row attends to nothing.
  lay = (lay[0], lay[1].at[2].set(R.PAD))
  ks = jax.random.split(jax.random.PRNGKey(0), 4)
  q = jax.random.normal(ks[0], (b, length, hq, e))
  k = jax.random.normal(ks[1], (b, length, hkv, e))
  v = jax.random.normal(ks[2], (b, length, hkv, e))
  ct = jax.random.normal(ks[3], q.shape)
  ours = jax.jit(lambda *a: _loss_and_grads(
      lambda q_, k_, v_: block_sparse.attend(
          q_, k_, v_, lay, lay, block_sizes=dataclasses.replace(
              TILES, dkv_splits=splits, dkv_key_major=key_major, dkv_group_loop=group_loop)),
      *a))(q, k, v, ct)
  ref = _loss_and_grads(lambda *a: reference.attend_reference(*a, lay, lay),
                        q, k, v, ct)
  xla = attention.attend(q, k, v, lay, lay, backend="xla")
  np.testing.assert_allclose(ours[0], ref[0], atol=2e-5, rtol=2e-5)
  np.testing.assert_allclose(ours[0], xla, atol=2e-5, rtol=2e-5)
  for got, want in zip(ours[1], ref[1]):
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=2e-5)
  # PAD rows: exact zeros out, zero gradient into their queries; everything finite.
  pad = np.asarray(lay[1] == R.PAD)
  assert pad.any(axis=1).all()
  np.testing.assert_array_equal(np.asarray(ours[0])[pad], 0.0)
  np.testing.assert_array_equal(np.asarray(ours[1][0])[pad], 0.0)
  np.testing.assert_array_equal(np.asarray(ours[1][1])[2], 0.0)
  assert all(np.isfinite(np.asarray(x)).all() for x in (ours[0], *ours[1]))


def test_each_side_padded_to_its_own_tiles():
  """Queries pad to the largest query tile of the three kernels, keys to the largest key
  tile (``BlockSizes.q_multiple`` / ``k_multiple``), not both to the largest of all six;
  with tiles of different shapes per kernel and side, forward and gradients still match
  the reference (Lq=40 against Lk=72: queries pad to 64 for the 64-row dq tiles, keys to
  96 for the 32-key dK/dV tiles)."""
  blocks = block_sparse.BlockSizes(block_q=16, block_k=16, block_q_dq=64, block_k_dq=16,
                                   block_q_dkv=16, block_k_dkv=32)
  b, length, hq, hkv, e = 2, 72, 2, 1, 32
  lay = batch_layout(6, b, 3, length, "model", BIG)
  qlay = tuple(x[:, 20:60] for x in lay)
  the_plan = plan.make_plan(qlay, lay, blocks)
  assert the_plan.k_end.shape == (b, 64) and the_plan.q_start.shape == (b, 96)
  assert the_plan.fwd_rows.shape[1] == 4 and the_plan.dq_rows.shape[1] == 1
  assert the_plan.dkv_cols.shape[1] == 3
  ks = jax.random.split(jax.random.PRNGKey(2), 4)
  q = jax.random.normal(ks[0], (b, 40, hq, e))
  k = jax.random.normal(ks[1], (b, length, hkv, e))
  v = jax.random.normal(ks[2], (b, length, hkv, e))
  ct = jax.random.normal(ks[3], q.shape)
  ours = jax.jit(lambda *a: _loss_and_grads(
      lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, qlay, lay, block_sizes=blocks),
      *a))(q, k, v, ct)
  ref = _loss_and_grads(lambda *a: reference.attend_reference(*a, qlay, lay), q, k, v, ct)
  for got, want in zip((ours[0], *ours[1]), (ref[0], *ref[1])):
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=2e-5)


def test_cache_attention_bf16():
  """Lq != Lk (new query tokens against a cache), bf16, against the f32 reference."""
  b, length, hq, hkv, e = 2, 96, 4, 1, 64
  lay = batch_layout(5, b, 4, length, "range")
  # The queries: 30 tokens from the middle (several frames, any roles) + two PAD rows.
  idx = np.tile(np.concatenate([np.arange(40, 70), [length - 1] * 2])[None], (b, 1))
  qlay = tuple(jnp.take_along_axis(x, jnp.asarray(idx), 1) for x in lay)
  qlay = (qlay[0], qlay[1].at[:, -2:].set(R.PAD))
  ks = jax.random.split(jax.random.PRNGKey(1), 4)
  q = jax.random.normal(ks[0], (b, idx.shape[1], hq, e), jnp.bfloat16)
  k = jax.random.normal(ks[1], (b, length, hkv, e), jnp.bfloat16)
  v = jax.random.normal(ks[2], (b, length, hkv, e), jnp.bfloat16)
  ct = jax.random.normal(ks[3], q.shape, jnp.bfloat16)
  ours = jax.jit(lambda *a: _loss_and_grads(
      lambda q_, k_, v_: attention.attend(q_, k_, v_, qlay, lay, backend="pallas",
                                          block_sizes=TILES), *a))(q, k, v, ct)
  f32 = lambda x: x.astype(jnp.float32)
  ref = _loss_and_grads(lambda *a: reference.attend_reference(*a, qlay, lay),
                        f32(q), f32(k), f32(v), f32(ct))
  assert ours[0].dtype == jnp.bfloat16
  for got, want in zip((ours[0], *ours[1]), (ref[0], *ref[1])):
    got, want = np.asarray(f32(got)), np.asarray(want)
    assert np.isfinite(got).all()
    assert np.linalg.norm(got - want) <= 3e-2 * np.linalg.norm(want)
  np.testing.assert_array_equal(np.asarray(f32(ours[0]))[:, -2:], 0.0)


@pytest.mark.parametrize("key_splits", [2, 3, 7])
def test_forward_key_splits_match_reference(key_splits):
  """``fwd_key_splits``: the parts of each query tile's k-tile list merged by one softmax
  equal one pass over the list, as a cache write calls the kernel (the window's keys and
  the new tokens' own, GQA 4:1), in f32 and for the gradients (the backward reads the
  merged log-sum-exp). 7 parts exceed some tiles' lists, so some parts see no key; the
  second example's queries are all PAD (zeros out); the queries' last rows are PAD."""
  b, length, hq, hkv, e = 2, 128, 4, 1, 32
  lay = batch_layout(6, b, 4, length, "range", BIG)
  idx = np.tile(np.concatenate([np.arange(60, 112), [length - 1] * 4])[None], (b, 1))
  qlay = tuple(jnp.take_along_axis(x, jnp.asarray(idx), 1) for x in lay)
  qlay = (qlay[0], qlay[1].at[:, -4:].set(R.PAD).at[1].set(R.PAD))
  ks = jax.random.split(jax.random.PRNGKey(2), 4)
  q = jax.random.normal(ks[0], (b, idx.shape[1], hq, e))
  k = jax.random.normal(ks[1], (b, length, hkv, e))
  v = jax.random.normal(ks[2], (b, length, hkv, e))
  ct = jax.random.normal(ks[3], q.shape)
  split = dataclasses.replace(TILES, fwd_key_splits=key_splits)
  ours = jax.jit(lambda *a: _loss_and_grads(
      lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, qlay, lay, block_sizes=split), *a))(q, k, v, ct)
  ref = _loss_and_grads(lambda *a: reference.attend_reference(*a, qlay, lay), q, k, v, ct)
  for got, want in zip((ours[0], *ours[1]), (ref[0], *ref[1])):
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=2e-5)
  np.testing.assert_array_equal(np.asarray(ours[0])[np.asarray(qlay[1] == R.PAD)], 0.0)
  # With 7 parts some query tile's list really is shorter than the parts (lists of 5-8).
  counts = np.asarray(plan.make_plan(qlay, lay, split).fwd_rows)[0, :, 0]
  assert (counts.min() < key_splits) == (key_splits == 7), counts
  one = block_sparse.attend(q, k, v, qlay, lay, block_sizes=TILES)
  np.testing.assert_allclose(ours[0], one, atol=2e-5, rtol=2e-5)


def test_plan_of_layouts_known_at_trace_time_is_a_constant():
  """Layouts closed over by a jitted call (numpy) give a plan computed while tracing:
  the compiled call holds no sort (range form, tile lists), and its result equals the
  call's whose layouts are traced arguments, which does sort."""
  lay = tuple(np.asarray(a) for a in batch_layout(8, 2, 3, 64, "model", BIG))
  ks = jax.random.split(jax.random.PRNGKey(4), 3)
  q, k, v = (jax.random.normal(kk, (2, 64, 2, 16)) for kk in ks)
  closed = jax.jit(lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, lay, lay, block_sizes=TILES))
  traced = jax.jit(lambda q_, k_, v_, f, r: block_sparse.attend(q_, k_, v_, (f, r), (f, r),
                                                                block_sizes=TILES))
  assert "stablehlo.sort" not in closed.lower(q, k, v).as_text()
  assert "stablehlo.sort" in traced.lower(q, k, v, *lay).as_text()
  np.testing.assert_allclose(closed(q, k, v), traced(q, k, v, *lay), atol=1e-6)


def test_ds_slots_number_each_active_pair_once():
  """``plan._with_ds_slots``: the active pairs of a tiling get distinct slots below nq * nk,
  and a pair's slot in its q tile's row list is the one in its k tile's column list."""
  lay = batch_layout(3, 4, 4, 96, "range", BIG)
  _, _, k_end, q_start, q_end = masks.range_form(lay, lay)
  rows, cols = (np.asarray(a) for a in plan._with_ds_slots(  # pylint: disable=protected-access
      *plan._tile_lists(k_end, q_start, q_end, 16, 32)))      # pylint: disable=protected-access
  nq, nk = rows.shape[1], cols.shape[1]
  for b in range(4):
    by_cols = {(int(cols[b, j, 2 + t]), j): int(cols[b, j, 2 + nq + t])
               for j in range(nk) for t in range(cols[b, j, 0])}
    by_rows = {(i, int(rows[b, i, 2 + t])): int(rows[b, i, 2 + nk + t])
               for i in range(nq) for t in range(rows[b, i, 0])}
    assert by_rows == by_cols and len(by_cols) > 0
    slots = sorted(by_cols.values())
    assert len(set(slots)) == len(slots) and 0 <= slots[0] and slots[-1] < nq * nk


def _ds_backward_matches_reference(blocks, order: str, hkv: int, seed: int):
  """Loss and gradients of ``blocks``' kernels equal the reference (f32, B=2, L=128, 4
  query heads over ``hkv`` KV heads of 32 dims, 12 frames in ``order``); returns (the
  layout, our (loss, grads)) for further checks."""
  b, length, hq, e = 2, 128, 4, 32
  lay = batch_layout(12, b, 4, length, order, BIG)
  ks = jax.random.split(jax.random.PRNGKey(seed), 4)
  q = jax.random.normal(ks[0], (b, length, hq, e))
  k, v = (jax.random.normal(kk, (b, length, hkv, e)) for kk in ks[1:3])
  ct = jax.random.normal(ks[3], q.shape)
  ours = jax.jit(lambda *a: _loss_and_grads(
      lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, lay, lay, block_sizes=blocks), *a))(q, k, v, ct)
  ref = _loss_and_grads(lambda *a: reference.attend_reference(*a, lay, lay), q, k, v, ct)
  for got, want in zip((ours[0], *ours[1]), (ref[0], *ref[1])):
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=2e-5)
  return lay, ours


@pytest.mark.parametrize("order", ["range", "model"])
def test_attend_from_saved_is_attend(order):
  """``attend_saving`` returns ``attend``'s output, and ``attend_from_saved`` on what it
  saved gives that output and ``attend``'s gradients (f32, GQA 2:1, over the queries of
  part of the sequence) without a forward kernel in its gradient's program; the saved
  arrays get no gradient."""
  lay = batch_layout(3, 2, 3, 48, order)
  q_lay = tuple(a[:, 20:] for a in lay)        # the last 28 tokens' queries, all keys
  ks = jax.random.split(jax.random.key(5), 4)
  q = jax.random.normal(ks[0], (2, 28, 4, 16))
  k, v = (jax.random.normal(kk, (2, 48, 2, 16)) for kk in ks[1:3])
  do = jax.random.normal(ks[3], q.shape)
  kw = dict(block_sizes=TILES)
  out, vjp = jax.vjp(lambda *a: block_sparse.attend(*a, q_lay, lay, **kw), q, k, v)
  saved_out, saved = block_sparse.attend_saving(q, k, v, q_lay, lay, **kw)
  np.testing.assert_array_equal(saved_out, out)
  replay = lambda a, b_, c, s: block_sparse.attend_from_saved(a, b_, c, s, q_lay, lay, **kw)
  got, vjp_saved = jax.vjp(replay, q, k, v, saved)
  np.testing.assert_array_equal(got, out)
  *grads, d_saved = vjp_saved(do)
  for g, r in zip(grads, vjp(do)):
    np.testing.assert_allclose(g, r, atol=1e-6)
  assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(d_saved))
  hlo = jax.jit(lambda *a: jax.vjp(replay, *a)[1](do)[:3]).lower(q, k, v, saved).compile().as_text()
  assert "block_sparse_fwd" not in hlo and "block_sparse_dkv" in hlo


@pytest.mark.parametrize("group_loop", [False, True])
@pytest.mark.parametrize("dk_from_ds", [False, True])
@pytest.mark.parametrize("order,hkv", [("range", 4), ("model", 2), ("range", 1)])
def test_dq_from_ds_matches_reference(order, hkv, dk_from_ds, group_loop):
  """``dq_from_ds``: dQ as one matmul per tile over the dS tiles the dK/dV kernel stored
  equals the reference, like dK and dV (f32; MHA, GQA 2:1 in model order, MQA); PAD
  queries get zero gradients. With ``dk_from_ds`` dK comes from those tiles too, summed
  over each KV head's query heads in its own kernel; with ``dkv_group_loop`` one dK/dV
  program per KV head stores its query heads' tiles."""
  blocks = dataclasses.replace(TILES, dq_from_ds=True, dkv_key_major=True,
                               dk_from_ds=dk_from_ds, dkv_group_loop=group_loop)
  assert blocks.takes_dq_from_ds and blocks.takes_dk_from_ds == dk_from_ds
  lay, ours = _ds_backward_matches_reference(blocks, order, hkv, seed=7)
  np.testing.assert_array_equal(np.asarray(ours[1][0])[np.asarray(lay[1] == R.PAD)], 0.0)


@pytest.mark.parametrize("order,hkv", [("range", 1), ("model", 2)])
def test_delta_kernel_matches_reference(order, hkv):
  """``delta_kernel``: delta = rowsum(o * dO) from its own kernel gives the reference's
  gradients (f32; MQA in range order, GQA 2:1 in model order), PAD queries zero; off the
  dS path (``takes_dq_from_ds`` False) the field changes nothing."""
  blocks = dataclasses.replace(TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=True,
                               delta_kernel=True)
  lay, ours = _ds_backward_matches_reference(blocks, order, hkv, seed=13)
  np.testing.assert_array_equal(np.asarray(ours[1][0])[np.asarray(lay[1] == R.PAD)], 0.0)
  q = jnp.ones((2, 128, 4, 32))
  k = v = jnp.ones((2, 128, hkv, 32))
  recompute = dataclasses.replace(TILES, delta_kernel=True)
  assert not recompute.takes_dq_from_ds
  text = jax.jit(jax.grad(lambda q_: block_sparse.attend(
      q_, k, v, lay, lay, block_sizes=recompute).sum())).lower(q).as_text()
  assert "block_sparse_delta" not in text


@pytest.mark.parametrize("hkv,splits", [(1, 2), (1, 4), (2, 2), (4, 2)])
def test_dk_from_ds_head_splits_match_reference(hkv, splits):
  """``dk_ds_head_splits``: the dK-from-dS kernel's programs each over a share of a KV
  head's query heads, their float32 partials summed, give the reference's dK (f32; MQA in
  halves and quarters, GQA 2:1 in halves; MHA, where 2 does not divide its 1 query head
  per KV head, one program as without)."""
  blocks = dataclasses.replace(TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=True,
                               dk_ds_head_splits=splits)
  assert blocks.dk_ds_splits(4 // hkv) == (splits if hkv < 4 else 1)
  assert dataclasses.replace(blocks, dk_ds_head_splits=0).dk_ds_splits(4) == 1
  _ds_backward_matches_reference(blocks, "model", hkv, seed=11)


def _one_frame_layout():
  """(frame ids, roles) [1, 64]: one frame of 64 OBS tokens."""
  return jnp.zeros((1, 64), jnp.int32), jnp.full((1, 64), int(R.OBS), jnp.int32)


def _lowered_for_cuda(fn) -> str:
  """StableHLO text of jitted ``fn(q, k, v)`` lowered for CUDA (no GPU needed) at
  ``_one_frame_layout``'s length: q [1, 64, 4, 32], k = v [1, 64, 1, 32], bf16."""
  q = jax.ShapeDtypeStruct((1, 64, 4, 32), jnp.bfloat16)
  k = jax.ShapeDtypeStruct((1, 64, 1, 32), jnp.bfloat16)
  return jax.jit(fn).trace(q, k, k).lower(lowering_platforms=("cuda",)).as_text()


def _backward_lowered_for_cuda(blocks) -> str:
  """``_lowered_for_cuda`` of the fwd+bwd (grads of q, k, v) of ``attend`` at ``blocks``."""
  lay = _one_frame_layout()
  loss = lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, lay, lay, block_sizes=blocks,
                                                interpret=False).astype(jnp.float32).sum()
  return _lowered_for_cuda(jax.grad(loss, argnums=(0, 1, 2)))


@pytest.mark.parametrize("key_splits", [1, 3])
def test_forward_lowers_to_triton_for_cuda(key_splits):
  """The forward's Pallas-to-Triton lowering runs here too (jax lowers for CUDA without a
  GPU): one Triton call whose grid holds (q tiles, B, Hq x key splits) programs."""
  lay = _one_frame_layout()
  blocks = dataclasses.replace(TILES, fwd_key_splits=key_splits)
  text = _lowered_for_cuda(lambda q_, k_, v_: block_sparse.attend(
      q_, k_, v_, lay, lay, block_sizes=blocks, interpret=False))
  assert text.count("__gpu$xla.gpu.triton") == 1
  assert f"grid_x = 4 : i32, grid_y = 1 : i32, grid_z = {4 * key_splits} : i32" in text


def test_backward_lowers_to_triton_for_cuda():
  """The whole fwd+bwd lowers to three Triton calls for CUDA (forward, dQ with its delta,
  dK/dV) and the dQ call returns delta beside dq, so no XLA pass over o and dO
  computes it."""
  text = _backward_lowered_for_cuda(TILES)
  assert text.count("__gpu$xla.gpu.triton") == 3
  assert "block_sparse_dq" in text and "block_sparse_dkv" in text
  dq_call = next(line for line in text.splitlines()
                 if "__gpu$xla.gpu.triton" in line and "block_sparse_dq" in line)
  assert "tensor<1x4x64xf32>" in dq_call.split("->")[-1]     # delta [B, Hq, Lq]


@pytest.mark.parametrize("group_loop", [False, True])
@pytest.mark.parametrize("dk_from_ds", [False, True])
def test_backward_from_ds_lowers_to_triton_for_cuda(dk_from_ds, group_loop):
  """With ``dq_from_ds`` the fwd+bwd lowers to three Triton calls for CUDA: the forward,
  dK/dV (which also returns the dS slots) and the dQ kernel that reads them; with
  ``dk_from_ds`` a fourth, the dK kernel over the same slots, and no float32 dK partials
  (one call returns dK [B, Lk, Hkv, E] in bf16); also with one dK/dV program per KV head
  (``dkv_group_loop``, 4 query heads each)."""
  text = _backward_lowered_for_cuda(dataclasses.replace(
      TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=dk_from_ds,
      dkv_group_loop=group_loop))
  assert text.count("__gpu$xla.gpu.triton") == 3 + dk_from_ds
  assert "block_sparse_dq_from_ds" in text and "block_sparse_dkv" in text
  assert ("block_sparse_dk_from_ds" in text) == dk_from_ds
  if dk_from_ds:
    dk_call = next(line for line in text.splitlines()
                   if "__gpu$xla.gpu.triton" in line and "block_sparse_dk_from_ds" in line)
    assert dk_call.split("->")[-1].strip().startswith("tensor<1x64x1x32xbf16>")


def test_delta_kernel_lowers_to_one_more_triton_call():
  """``delta_kernel``: delta = rowsum(o * dO) lowers to a Triton call of its own that
  returns float32 [B, Hq, Lq] (the order of lse) with one program per (q tile, batch,
  head)."""
  text = _backward_lowered_for_cuda(dataclasses.replace(
      TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=True, delta_kernel=True))
  assert text.count("__gpu$xla.gpu.triton") == 5
  delta_call = next(line for line in text.splitlines()
                    if "__gpu$xla.gpu.triton" in line and "block_sparse_delta" in line)
  assert delta_call.split("->")[-1].strip().startswith("tensor<1x4x64xf32>")
  bq = TILES.block_q_dkv
  assert f"grid_x = {64 // bq} : i32, grid_y = 1 : i32, grid_z = 4 : i32" in delta_call


def test_dk_from_ds_head_splits_lower_to_float32_partials():
  """With ``dk_ds_head_splits`` = 2 the dK-from-dS call has twice the programs along its
  head axis and returns float32 partials [B, Lk, Hkv x 2, E], summed after it."""
  text = _backward_lowered_for_cuda(dataclasses.replace(
      TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=True, dk_ds_head_splits=2))
  dk_call = next(line for line in text.splitlines()
                 if "__gpu$xla.gpu.triton" in line and "block_sparse_dk_from_ds" in line)
  assert dk_call.split("->")[-1].strip().startswith("tensor<1x64x2x32xf32>")
  assert "grid_x = 4 : i32, grid_y = 1 : i32, grid_z = 2 : i32" in dk_call


@pytest.mark.parametrize("change", [dict(dkv_key_major=False), dict(dkv_splits=2)])
def test_dq_from_ds_applies_only_where_the_dkv_kernel_stores_ds(change):
  """``dq_from_ds`` (and ``dk_from_ds``) with a dK/dV kernel that cannot store dS
  (query-major, split) lowers to the recomputing dQ kernel and dK in the dK/dV kernel,
  and its plan has no dS slots."""
  lay = _one_frame_layout()
  stores = dataclasses.replace(TILES, dq_from_ds=True, dkv_key_major=True, dk_from_ds=True)
  blocks = dataclasses.replace(stores, **change)
  assert stores.takes_dq_from_ds and not blocks.takes_dq_from_ds
  assert stores.takes_dk_from_ds and not blocks.takes_dk_from_ds
  made = plan.make_plan(lay, lay, blocks)
  assert plan.plan_fits(made, dataclasses.replace(blocks, dq_from_ds=False))
  assert not plan.plan_fits(made, stores)
  text = _backward_lowered_for_cuda(blocks)
  assert "block_sparse_dq" in text and "block_sparse_dq_from_ds" not in text
  assert "block_sparse_dk_from_ds" not in text


def test_errors_name_the_values():
  lay = batch_layout(0, 1, 1, 16, "range")
  q = jnp.zeros((1, 16, 3, 32))
  with pytest.raises(ValueError, match="Hq=3 a multiple of Hkv=2"):
    block_sparse.attend(q, jnp.zeros((1, 16, 2, 32)), jnp.zeros((1, 16, 2, 32)), lay, lay)
  with pytest.raises(ValueError, match=r"q_layout arrays \(1, 16\).*\(1, 8\)"):
    q = jnp.zeros((1, 8, 2, 32))
    block_sparse.attend(q, jnp.zeros((1, 16, 2, 32)), jnp.zeros((1, 16, 2, 32)), lay, lay)
  with pytest.raises(ValueError, match="powers of two"):
    z = jnp.zeros((1, 16, 2, 32))
    block_sparse.attend(z, z, z, lay, lay,
                        block_sizes=block_sparse.BlockSizes(block_q=24))
  with pytest.raises(ValueError, match="dkv_splits=4 .* head dim 32"):
    block_sparse.attend(z, z, z, lay, lay, block_sizes=block_sparse.BlockSizes(dkv_splits=4))
  with pytest.raises(ValueError, match="scale=-0.5 must be > 0"):
    block_sparse.attend(z, z, z, lay, lay, scale=-0.5)
  with pytest.raises(ValueError, match="fwd_key_splits=0 must be >= 1"):
    block_sparse.attend(z, z, z, lay, lay, block_sizes=block_sparse.BlockSizes(fwd_key_splits=0))
  # A plan made for other blocks: other query tiles, or dK/dV lists with(out) dS slots.
  ds = dataclasses.replace(TILES, dq_from_ds=True, dkv_key_major=True)
  for made, used in ((TILES, dataclasses.replace(TILES, block_q=32)), (TILES, ds), (ds, TILES)):
    assert plan.plan_fits(plan.make_plan(lay, lay, made), made)
    assert not plan.plan_fits(plan.make_plan(lay, lay, made), used)
    with pytest.raises(ValueError, match="made for other blocks than"):
      block_sparse.attend(z, z, z, lay, lay, block_sizes=used,
                          plan=plan.make_plan(lay, lay, made))


@pytest.mark.slow
def test_splash_static_mask_with_dynamic_pad_equals_reference():
  """TPU path (interpret mode here): the static layout's mask plus PAD as segment ids
  equals the rule table on the dynamic roles, forward and gradients, with GQA, a length
  that is not a block multiple, PAD frames, and a cache-shaped (Lq != Lk) call."""
  from reflective_jax.kernels import splash
  rng = np.random.default_rng(5)
  frames, roles = random_layout(rng, 3, 10_000, "model", {r: (hi, hi) for r, (_, hi) in BIG.items()})
  keep = roles != R.PAD
  static = (frames[keep], roles[keep])                      # every frame valid, no PAD
  L, b, hq, hkv, e = len(static[0]), 3, 4, 2, 16           # L = 189: two 128-blocks, padded
  # Per example: frame 1 invalid in example 0, frames 0 and 2 partly PAD in example 2.
  dyn = np.repeat(static[1][None], b, 0)
  dyn[0, static[0] == 1] = R.PAD
  dyn[2, rng.random(L) < 0.3] = R.PAD
  dyn = jnp.asarray(dyn)
  fr = jnp.asarray(np.repeat(static[0][None], b, 0))
  ks = jax.random.split(jax.random.key(0), 3)
  q = jax.random.normal(ks[0], (b, L, hq, e))
  k = jax.random.normal(ks[1], (b, L, hkv, e))
  v = jax.random.normal(ks[2], (b, L, hkv, e))

  def ours(q, k, v):
    return splash.attend(q, k, v, static, static, dyn, dyn)

  def ref(q, k, v):
    return attention.attend(q, k, v, (fr, dyn), (fr, dyn), backend="xla")

  np.testing.assert_allclose(ours(q, k, v), ref(q, k, v), atol=2e-5, rtol=2e-5)
  assert np.all(np.asarray(ours(q, k, v))[np.asarray(dyn == R.PAD)] == 0)
  loss = lambda f: (lambda *a: jnp.sum(jnp.sin(f(*a))))
  for g_ours, g_ref in zip(jax.grad(loss(ours), (0, 1, 2))(q, k, v),
                           jax.grad(loss(ref), (0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(g_ours, g_ref, atol=2e-5, rtol=2e-5)
  # Cache shape: the last 7 tokens (queries) against all keys.
  sq = (static[0][-7:], static[1][-7:])
  out = splash.attend(q[:, -7:], k, v, sq, static, dyn[:, -7:], dyn)
  want = attention.attend(q[:, -7:], k, v, (fr[:, -7:], dyn[:, -7:]), (fr, dyn), backend="xla")
  np.testing.assert_allclose(out, want, atol=2e-5, rtol=2e-5)
  with pytest.raises(ValueError, match="multiple of 128"):
    splash.attend(q, k, v, static, static, dyn, dyn, block=64)
  with pytest.raises(ValueError, match="must hold no PAD"):
    splash.attend(q, k, v, (frames[:L], roles[:L] * 0), static, dyn, dyn)


def test_level_without_a_gather_is_the_table():
  roles = jnp.arange(len(R))
  np.testing.assert_array_equal(masks._level(roles), masks.LEVEL)  # pylint: disable=protected-access


def test_decode_kernel_matches_reference():
  """Split-key decode attention (interpret mode): a few queries of any roles and frames,
  GQA, keys in model order with PAD, a key count that is not a split multiple, several
  splits (one of them all PAD), and an example whose queries are all PAD."""
  from reflective_jax.kernels import decode
  b, length, hq, hkv, e = 3, 150, 4, 2, 32
  lay = batch_layout(6, b, 4, length, "model", BIG)
  lay = (lay[0], lay[1].at[:, 40:72].set(R.PAD))          # keys 40..71: one whole split of 32
  idx = np.tile(np.concatenate([np.arange(100, 110), [3, 77]])[None], (b, 1))
  qlay = tuple(jnp.take_along_axis(x, jnp.asarray(idx), 1) for x in lay)
  qlay = (qlay[0], qlay[1].at[2].set(R.PAD))
  ks = jax.random.split(jax.random.PRNGKey(2), 3)
  q = jax.random.normal(ks[0], (b, idx.shape[1], hq, e))
  k = jax.random.normal(ks[1], (b, length, hkv, e))
  v = jax.random.normal(ks[2], (b, length, hkv, e))
  blocks = decode.DecodeBlocks(block_k=16, keys_per_split=32)
  ours = jax.jit(lambda *a: decode.attend(*a, qlay, lay, blocks=blocks))(q, k, v)
  ref = reference.attend_reference(q, k, v, qlay, lay)
  np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=2e-5)
  assert np.asarray(jnp.abs(ref[:2]).sum(axis=(2, 3)) > 0).all()   # rows really see keys
  np.testing.assert_array_equal(np.asarray(ours[2]), 0.0)
  via_entry = attention.attend(q, k, v, qlay, lay, backend="decode")
  np.testing.assert_allclose(via_entry, ref, atol=2e-5, rtol=2e-5)
  one_split = decode.DecodeBlocks(block_k=16, keys_per_split=160)   # the kernel normalises
  np.testing.assert_allclose(decode.attend(q, k, v, qlay, lay, blocks=one_split), ref,
                             atol=2e-5, rtol=2e-5)
  e_slices = dataclasses.replace(blocks, merge_elements=64)   # merge blocks [8 splits, 8 of E]
  np.testing.assert_allclose(decode.attend(q, k, v, qlay, lay, blocks=e_slices), ref,
                             atol=2e-5, rtol=2e-5)
  kernels = lambda bl: str(jax.make_jaxpr(lambda *a: decode.attend(*a, qlay, lay, blocks=bl))(
      q, k, v)).count("pallas_call")
  assert (kernels(blocks), kernels(one_split)) == (2, 1)   # splits + merge; one split alone
  with pytest.raises(ValueError, match=r"decode.attend: k_layout arrays \(3, 149\).*\(3, 150\)"):
    decode.attend(q, k, v, qlay, (lay[0][:, 1:], lay[1][:, 1:]))
  with pytest.raises(ValueError, match="rows_per_tile=24 must be a power of two"):
    decode.attend(q, k, v, qlay, lay, blocks=decode.DecodeBlocks(rows_per_tile=24))
  with pytest.raises(ValueError, match="merge_elements=100 must be a power of two"):
    decode.attend(q, k, v, qlay, lay, blocks=decode.DecodeBlocks(merge_elements=100))


@pytest.mark.parametrize("shape, tiles, merge_elements", [
    ((3, 2, 2, 16, 40), (16, 16, 16, 4), 4096),   # G=1, 3 splits
    ((5, 4, 2, 16, 33), (16, 64, 16, 4), 4096),   # one split
    ((4, 2, 2, 48, 200), (16, 16, 16, 4), 512)])  # E=48 merged in slices of 16 (not 32)
def test_decode_kernel_on_random_layouts(shape, tiles, merge_elements):
  """Frame ids and roles drawn at random (PAD, QUERY and every level among them), query
  heads one per key head (G=1, T=16 tokens per tile) or two, in float32 and bfloat16:
  the reference's values, in the inputs' dtype; also where E is not a power of two
  (interpret mode) and the merge's slices of E must divide it."""
  from reflective_jax.kernels import decode
  lq, hq, hkv, e, lk = shape
  rng = np.random.default_rng(lk)
  lay = (jnp.asarray(rng.integers(0, 4, (1, lk))), jnp.asarray(rng.integers(0, len(R), (1, lk))))
  idx = jnp.asarray(rng.integers(0, lk, (1, lq)))
  qlay = tuple(jnp.take_along_axis(x, idx, 1) for x in lay)
  q, k, v = (jnp.asarray(rng.normal(size=(1, n, h, e)), jnp.float32)
             for n, h in ((lq, hq), (lk, hkv), (lk, hkv)))
  blocks = dataclasses.replace(decode.DecodeBlocks().with_tiles(*tiles), merge_elements=merge_elements)
  ref = reference.attend_reference(q, k, v, qlay, lay)
  assert np.asarray(jnp.abs(ref).sum(axis=(2, 3)) > 0).any()
  np.testing.assert_allclose(decode.attend(q, k, v, qlay, lay, blocks=blocks), ref, atol=2e-5, rtol=2e-5)
  low = decode.attend(*(x.astype(jnp.bfloat16) for x in (q, k, v)), qlay, lay, blocks=blocks)
  assert low.dtype == jnp.bfloat16
  np.testing.assert_allclose(low.astype(jnp.float32), ref, atol=3e-2, rtol=3e-2)


def test_decode_kernel_tiles_many_queries():
  """The advance's shape: a whole frame of queries (more than one tile, the last one
  partly padding) against the cache and themselves, in model order; tiles of 16 rows
  (8 tokens x 2 heads) and splits of 32 keys give the reference's values."""
  from reflective_jax.kernels import decode
  b, length, hq, hkv, e = 2, 150, 4, 2, 32
  lay = batch_layout(6, b, 4, length, "model", BIG)
  qlay = tuple(x[:, 50:] for x in lay)                      # 100 queries: 13 tiles of 8
  ks = jax.random.split(jax.random.PRNGKey(3), 3)
  q = jax.random.normal(ks[0], (b, 100, hq, e))
  k = jax.random.normal(ks[1], (b, length, hkv, e))
  v = jax.random.normal(ks[2], (b, length, hkv, e))
  blocks = decode.DecodeBlocks(block_k=16, keys_per_split=32, rows_per_tile=16)
  assert blocks.queries_per_tile(100, hq // hkv) == 8
  assert blocks.tiles() == (16, 32, 16, 4)
  assert blocks.with_tiles(64, 512).tiles() == (64, 512, 16, 4)   # the rest kept
  assert blocks.with_tiles(64, 512).num_stages == blocks.num_stages
  with pytest.raises(ValueError, match=r"with_tiles takes 1 to 4 values \(block_k, .*got 5"):
    blocks.with_tiles(1, 2, 3, 4, 5)
  ours = jax.jit(lambda *a: decode.attend(*a, qlay, lay, blocks=blocks))(q, k, v)
  ref = reference.attend_reference(q, k, v, qlay, lay)
  np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=2e-5)
  assert np.asarray(jnp.abs(ref).sum(axis=(2, 3)) > 0).mean() > 0.5   # rows really see keys


def test_backward_kernels_launch_with_their_own_warps(monkeypatch):
  """dq launches with num_warps_bwd / num_stages_bwd, dK/dV with num_warps_dkv /
  num_stages_dkv where set; with float32 inputs dq runs one stage (its shared memory
  would not fit otherwise). The kernels that read the stored dS tiles take dK/dV's launch
  unless their own fields are set; with ``delta_kernel`` delta = rowsum(o * dO) launches
  before them with 4 warps and 1 stage. Traced only: the launch parameters are fixed at
  trace time."""
  launched = []
  real = block_sparse._params
  monkeypatch.setattr(block_sparse, "_params", lambda w, s: launched.append((w, s)) or real(w, s))
  lay = batch_layout(4, 1, 2, 64, "range", SMALL)
  bf16 = dataclasses.replace(TILES, num_warps_bwd=4, num_stages_bwd=3)
  ds = dataclasses.replace(bf16, dkv_key_major=True, dq_from_ds=True, dk_from_ds=True)
  for sizes, dtype, want in (
      (bf16, jnp.bfloat16, [(4, 3), (4, 3)]),
      (dataclasses.replace(bf16, num_warps_dkv=8, num_stages_dkv=1), jnp.bfloat16, [(4, 3), (8, 1)]),
      (bf16, jnp.float32, [(4, 1), (4, 3)]),
      # [fwd, dkv, dk from dS, dq from dS]
      (dataclasses.replace(ds, num_warps_dkv=8), jnp.bfloat16, [(8, 3), (8, 3), (8, 3)]),
      (dataclasses.replace(ds, num_warps_dk_ds=2, num_stages_dq_ds=4), jnp.bfloat16,
       [(4, 3), (2, 3), (4, 4)]),
      (dataclasses.replace(ds, num_stages_dk_ds=1, num_warps_dq_ds=8, dk_from_ds=False),
       jnp.bfloat16, [(4, 3), (8, 3)]),
      # [fwd, delta, dkv, dk from dS, dq from dS]
      (dataclasses.replace(ds, delta_kernel=True), jnp.bfloat16, [(4, 1), (4, 3), (4, 3), (4, 3)])):
    q = jnp.ones((1, 64, 2, 16), dtype)
    kv = jnp.ones((1, 64, 1, 16), dtype)
    launched.clear()
    fn = lambda q_, k_, v_: block_sparse.attend(q_, k_, v_, lay, lay, block_sizes=sizes).sum()
    jax.make_jaxpr(jax.grad(fn, argnums=(0, 1, 2)))(q, kv, kv)
    assert launched[1:] == want          # [fwd, dq, dkv], or as above with dS tiles


def test_checkpoint_names_are_the_kernels():
  """The remat policies name the residuals the kernel tags (``block_sparse`` owns them)."""
  from reflective_jax.model import configs  # pylint: disable=import-outside-toplevel
  assert (configs.ATTENTION_RESIDUAL, configs.ATTENTION_QUERY) == (
      block_sparse.ATTENTION_RESIDUAL, block_sparse.ATTENTION_QUERY)


# ---------------------------------------------------------------------------- on a GPU
# The compiled Triton kernels (not interpret mode) against the xla backend at the
# benchmark's layout (benchmarks/mask_kernels.py): bf16 within 2e-2, f32 within 5e-3
# relative norm error; outputs and gradients finite; PAD rows exactly zero.
# Run on a GPU host: JAX_PLATFORMS= python -m pytest -m gpu tests/test_kernels.py
GPU_CASES = [("range order", 2, False, 16, 16, jnp.bfloat16, 128, 2e-2),
             ("model order GQA", 2, True, 16, 4, jnp.bfloat16, 128, 2e-2),
             ("range order K=3 GQA", 3, False, 8, 2, jnp.bfloat16, 256, 2e-2),
             ("model order K=3 MQA", 3, True, 8, 1, jnp.bfloat16, 256, 2e-2),
             ("range order K=3 GQA f32", 3, False, 8, 2, jnp.float32, 128, 5e-3)]


def _bench_layout(num_frames, batch, model_order=False):
  import importlib.util  # pylint: disable=import-outside-toplevel
  import pathlib  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
  sys.path.insert(0, str(path))
  spec = importlib.util.spec_from_file_location("benchmarks_mask_kernels", path / "mask_kernels.py")
  mk = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mk)
  return mk.layout(num_frames, batch, model_order=model_order)


def _rel(a, b):
  return float(jnp.linalg.norm((a - b).astype(jnp.float32))
               / (jnp.linalg.norm(b.astype(jnp.float32)) + 1e-30))


def _out_and_grads(lay, q, k, v, do, backend, **kw):
  """(out, dq, dk, dv) of jitted ``attention.attend`` over ``lay`` on ``backend``."""
  fn = lambda a, b_, c: attention.attend(a, b_, c, lay, lay, backend=backend, **kw)
  out, vjp = jax.vjp(jax.jit(fn), q, k, v)
  return (out, *vjp(do))


def _gpu_inputs(shape_q, shape_kv, dtype, seed):
  ks = jax.random.split(jax.random.key(seed), 4)
  return (jax.random.normal(ks[0], shape_q, dtype), jax.random.normal(ks[1], shape_kv, dtype),
          jax.random.normal(ks[2], shape_kv, dtype), jax.random.normal(ks[3], shape_q, dtype))


@pytest.mark.gpu
@pytest.mark.parametrize("case", GPU_CASES, ids=[c[0] for c in GPU_CASES])
def test_gpu_kernels_match_xla(case):
  _, num_frames, model_order, hq, hkv, dtype, e, tol = case
  lay = _bench_layout(num_frames, 2, model_order)
  length = lay[0].shape[1]
  q, k, v, do = _gpu_inputs((2, length, hq, e), (2, length, hkv, e), dtype, 3)
  (o1, *g1), (o2, *g2) = (_out_and_grads(lay, q, k, v, do, name) for name in ("pallas", "xla"))
  errs = [_rel(o1, o2)] + [_rel(a, b_) for a, b_ in zip(g1, g2)]
  assert max(errs) < tol, errs
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in (o1, *g1))
  assert bool(jnp.all(jnp.where((lay[1] == R.PAD)[..., None, None], o1, 0) == 0))


@pytest.mark.gpu
@pytest.mark.parametrize("hkv", [16, 4])
def test_gpu_recomputed_dq_matches_xla(hkv):
  """The dQ kernel that recomputes scores and dP (``dq_from_ds=False``; the defaults take
  dQ from the stored dS) at E=128 (bf16, K=3 frames; MHA and GQA 4:1) against XLA's dense
  attention, outputs and gradients."""
  lay = _bench_layout(3, 2)
  length = lay[0].shape[1]
  q, k, v, do = _gpu_inputs((2, length, 16, 128), (2, length, hkv, 128), jnp.bfloat16, 13)
  blocks = dataclasses.replace(block_sparse.BlockSizes.for_head_dim(128), dq_from_ds=False)
  got = _out_and_grads(lay, q, k, v, do, "pallas", block_sizes=blocks)
  for a, b_ in zip(got, _out_and_grads(lay, q, k, v, do, "xla")):
    assert _rel(a, b_) < 2e-2 and bool(jnp.all(jnp.isfinite(a)))


@pytest.mark.gpu
@pytest.mark.parametrize("field", ["dkv_group_loop", "delta_kernel"])
@pytest.mark.parametrize("e", [128, 256])
def test_gpu_backward_options_match_xla(e, field):
  """The dK/dV program per KV head (``dkv_group_loop``) and delta = rowsum(o * dO) in its
  own kernel (``delta_kernel``), each over the defaults' tiles (bf16, K=3, 8 query heads
  over 1 KV head as base): the gradients against XLA's."""
  lay = _bench_layout(3, 2)
  length = lay[0].shape[1]
  q, k, v, do = _gpu_inputs((2, length, 8, e), (2, length, 1, e), jnp.bfloat16, 7)
  blocks = dataclasses.replace(block_sparse.BlockSizes.for_head_dim(e), **{field: True})
  got_all = _out_and_grads(lay, q, k, v, do, "pallas", block_sizes=blocks)[1:]
  for got, want in zip(got_all, _out_and_grads(lay, q, k, v, do, "xla")[1:]):
    assert _rel(got, want) < 2e-2 and bool(jnp.all(jnp.isfinite(got)))


@pytest.mark.gpu
@pytest.mark.parametrize("splits", [3, 5])
def test_gpu_split_key_forward_matches_xla(splits):
  """The forward with each (query tile, head)'s keys split over ``splits`` programs
  (``fwd_key_splits``, the presets' cache passes), and the backward from its merged
  log-sum-exp, in bf16 with GQA 4:1, against XLA."""
  lay = _bench_layout(3, 2)
  length = lay[0].shape[1]
  q, k, v, do = _gpu_inputs((2, length, 8, 128), (2, length, 2, 128), jnp.bfloat16, 11)
  blocks = dataclasses.replace(block_sparse.BlockSizes.for_head_dim(128), fwd_key_splits=splits)
  got_all = _out_and_grads(lay, q, k, v, do, "pallas", block_sizes=blocks)
  for got, want in zip(got_all, _out_and_grads(lay, q, k, v, do, "xla")):
    assert _rel(got, want) < 2e-2 and bool(jnp.all(jnp.isfinite(got)))


@pytest.mark.gpu
@pytest.mark.parametrize("splits", [1, 5])
def test_gpu_cache_attention_matches_xla(splits):
  """Lq != Lk: the last frame's query slot (and some PAD) against the whole sequence."""
  lay = _bench_layout(3, 2)
  sel = np.nonzero((np.asarray(lay[1][0]) == R.QUERY) & (np.asarray(lay[0][0]) == 2))[0]
  sel = np.concatenate([sel, np.arange(lay[0].shape[1] - 6, lay[0].shape[1])])
  qlay = (lay[0][:, sel], lay[1][:, sel])
  length = lay[0].shape[1]
  q, k, v, _ = _gpu_inputs((2, length, 8, 128), (2, length, 2, 128), jnp.bfloat16, 5)
  q = q[:, sel]
  blocks = dataclasses.replace(block_sparse.BlockSizes.for_head_dim(128), fwd_key_splits=splits)
  o1 = jax.jit(lambda *a: attention.attend(*a, qlay, lay, backend="pallas",
                                           block_sizes=blocks))(q, k, v)
  o2 = jax.jit(lambda *a: attention.attend(*a, qlay, lay, backend="xla"))(q, k, v)
  assert _rel(o1, o2) < 2e-2 and bool(jnp.all(jnp.isfinite(o1)))


@pytest.mark.gpu
@pytest.mark.parametrize("e", [128, 256])
def test_gpu_decode_kernel_many_queries_matches_xla(e):
  """The decode kernel on a frame's worth of queries (several query tiles) in bf16, with
  base's grouping (8 query heads per key head), against XLA."""
  lay = _bench_layout(3, 2)
  length = lay[0].shape[1]
  qlay = tuple(x[:, length // 3:] for x in lay)
  q, k, v, _ = _gpu_inputs((2, length, 8, e), (2, length, 1, e), jnp.bfloat16, 9)
  q = q[:, length // 3:]
  o1 = jax.jit(lambda *a: attention.attend(*a, qlay, lay, backend="decode"))(q, k, v)
  o2 = jax.jit(lambda *a: attention.attend(*a, qlay, lay, backend="xla"))(q, k, v)
  assert _rel(o1, o2) < 2e-2 and bool(jnp.all(jnp.isfinite(o1)))
