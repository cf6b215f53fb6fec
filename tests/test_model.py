"""Model-core invariants (docs/DESIGN.md §2-4) on the `tiny` config, float32."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax.model import attention, batch as batch_lib, cache as cache_lib
from reflective_jax.model import configs, layout as layout_lib, masks, policy
from reflective_jax.model.masks import Role
from reflective_jax.kernels.block_sizes import BlockSizes
from reflective_jax.model import params as params_lib, transformer, vision

K = 3
CFG = configs.get_config("tiny", context_frames=K, max_lang_tokens=6, image_size=32, patch_size=16)


# ----------------------------------------------------------------------------- masks


def _brute_mask(f, r):
  lvl = {1: 0, 2: 0, 3: 0, 4: 1, 5: 2}
  n = len(f)
  m = np.zeros((n, n), bool)
  for i in range(n):
    for j in range(n):
      if r[i] == Role.PAD or r[j] == Role.PAD:
        continue
      k_prefix = r[j] != Role.QUERY
      if r[i] != Role.QUERY:
        m[i, j] = k_prefix and (f[j] < f[i] or (f[j] == f[i] and lvl[r[j]] <= lvl[r[i]]))
      else:
        m[i, j] = ((k_prefix and (f[j] < f[i] or (f[j] == f[i] and lvl[r[j]] == 0)))
                   or (r[j] == Role.QUERY and f[j] == f[i]))
  return m


def _random_layout(rng, queries_last: bool):
  k = int(rng.integers(1, 5))
  groups = [(0, [Role.LANG, Role.TIME, Role.OBS]), (1, [Role.QUERY]), (2, [Role.ACTION]),
            (3, [Role.CONSEQ])]
  frames, roles, qf, qr = [], [], [], []
  for fr in range(k):
    for g, choices in groups:
      for _ in range(int(rng.integers(0, 4))):
        role = Role.PAD if rng.random() < 0.2 else choices[int(rng.integers(len(choices)))]
        if g == 1 and queries_last:
          qf.append(fr), qr.append(role)
        else:
          frames.append(fr), roles.append(role)
  return np.array(frames + qf, np.int32), np.array(roles + qr, np.int32), k


@pytest.mark.parametrize("queries_last", [False, True])
def test_mask_equals_rule_table(queries_last):
  """30 random layouts against the brute-force loop, in one batched call: each is padded
  with PAD to the longest (PAD is part of the random layouts anyway)."""
  rng = np.random.default_rng(0)
  layouts = [_random_layout(rng, queries_last)[:2] for _ in range(30)]
  n = max(len(r) for _, r in layouts)
  pad = lambda x, fill: np.concatenate([x, np.full(n - len(x), fill, np.int32)])
  f = np.stack([pad(f, 0) for f, _ in layouts])
  r = np.stack([pad(r, int(Role.PAD)) for _, r in layouts])
  want = np.stack([_brute_mask(fb, rb) for fb, rb in zip(f, r)])
  np.testing.assert_array_equal(np.asarray(jax.jit(masks.block_causal_mask)(f, r)), want)
  if not queries_last:
    # A range-ordered layout keeps its order in the range form (PAD takes the key of the
    # token before it), and its ranges are the rule table.
    q_perm, _, *ranges = jax.jit(masks.range_form)((f, r), (f, r))
    np.testing.assert_array_equal(np.asarray(q_perm), np.tile(np.arange(n), (len(layouts), 1)))
    np.testing.assert_array_equal(np.asarray(masks.ranges_to_mask(*ranges)), want)


def test_mask_batched_and_rectangular():
  rng = np.random.default_rng(1)
  f1, r1, _ = _random_layout(rng, False)
  r2 = r1.copy()
  r2[::2] = Role.PAD
  f, r = np.stack([f1, f1]), np.stack([r1, r2])
  m = np.asarray(masks.block_causal_mask(f, r))
  np.testing.assert_array_equal(m[1], _brute_mask(f1, r2))
  rect = np.asarray(masks.block_causal_mask(f[:, :3], r[:, :3], f, r))
  np.testing.assert_array_equal(rect, m[:, :3])


def test_role_values_and_positions():
  assert [(x.name, x.value) for x in Role] == [
      ("PAD", 0), ("LANG", 1), ("TIME", 2), ("OBS", 3), ("ACTION", 4), ("CONSEQ", 5), ("QUERY", 6)]
  f = np.array([0, 0, 0, 0, 0, 1, 1, 1])
  r = np.array([Role.OBS, Role.PAD, Role.QUERY, Role.ACTION, Role.CONSEQ, Role.OBS, Role.QUERY,
                Role.QUERY])
  # PAD does not advance; Q_0 and A_0 both continue from the end of O_0.
  np.testing.assert_array_equal(np.asarray(masks.positions(f, r, 2)), [0, 0, 1, 1, 2, 3, 4, 5])


def test_layout_training_and_cache_agree():
  lay = layout_lib.make_layout(CFG)
  frame, role, _ = lay.train_prefix
  assert frame.size == (K - 1) * lay.F + lay.F0
  assert set(role[frame == K - 1]) <= {Role.LANG, Role.TIME, Role.OBS}
  cframe, crole, _ = lay.cache
  np.testing.assert_array_equal(crole[:frame.size - lay.F0], role[:frame.size - lay.F0])
  ablated = layout_lib.make_layout(configs.with_context(CFG, "O"))
  assert ablated.F == ablated.F0


# ----------------------------------------------------------------------------- packed forward


@pytest.fixture(scope="module")
def params():
  return policy.init(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def velocity_fn():
  return jax.jit(lambda p, b, x, t: policy.predict_velocity(CFG, p, b, x, t))


def _noise(batch, seed=1):
  rng = np.random.default_rng(seed)
  x = rng.normal(size=batch.actions.shape).astype(np.float32)
  t = rng.uniform(0.1, 0.9, size=batch.frame_valid.shape).astype(np.float32)
  return x, t


def test_no_leakage(params, velocity_fn):
  batch = batch_lib.fake_batch(CFG, 2, seed=3)
  x, t = _noise(batch)
  base = np.asarray(velocity_fn(params, batch, x, t))
  k = 1  # the middle frame
  changes = {
      "own action": dict(actions=batch.actions.copy()),
      "own consequence": dict(conseq_images=batch.conseq_images.copy(),
                              conseq_proprio=batch.conseq_proprio.copy()),
      "later frame": dict(images=batch.images.copy(), proprio=batch.proprio.copy()),
  }
  changes["own action"]["actions"][:, k] += 1.0
  changes["own consequence"]["conseq_images"][:, k] = 255 - batch.conseq_images[:, k]
  changes["own consequence"]["conseq_proprio"][:, k] += 1.0
  changes["later frame"]["images"][:, k + 1] = 255 - batch.images[:, k + 1]
  changes["later frame"]["proprio"][:, k + 1] += 1.0
  for name, fields in changes.items():
    out = np.asarray(velocity_fn(params, batch.replace(**fields), x, t))
    np.testing.assert_allclose(out[:, k], base[:, k], atol=1e-6, err_msg=name)
  # Another frame's query slot (its noisy actions and time).
  x2, t2 = x.copy(), t.copy()
  x2[:, k + 1] += 1.0
  x2[:, k - 1] -= 1.0
  t2[:, k + 1] = 0.5
  out = np.asarray(velocity_fn(params, batch, x2, t2))
  np.testing.assert_allclose(out[:, k], base[:, k], atol=1e-6, err_msg="sibling query")
  # A token of an earlier frame *does* change Q_k.
  imgs = batch.images.copy()
  imgs[:, k - 1] = 255 - imgs[:, k - 1]
  out = np.asarray(velocity_fn(params, batch.replace(images=imgs), x, t))
  assert np.max(np.abs(out[:, k] - base[:, k])) > 1e-4


def _truncate(batch, k):
  return batch.replace(**{f: getattr(batch, f)[:, :k] for f in (
      "images", "proprio", "actions", "conseq_images", "conseq_proprio", "frame_valid", "frame_step")})


def test_packed_equals_separate_passes(params, velocity_fn):
  batch = batch_lib.fake_batch(CFG, 2, seed=4)
  x, t = _noise(batch)
  packed = np.asarray(velocity_fn(params, batch, x, t))
  for k in range(1, K):
    cfg_k = dataclasses.replace(CFG, context_frames=k)
    sep = np.asarray(jax.jit(lambda p, b, x_, t_: policy.predict_velocity(cfg_k, p, b, x_, t_))(
        params, _truncate(batch, k), x[:, :k], t[:, :k]))
    np.testing.assert_allclose(packed[:, k - 1], sep[:, k - 1], atol=1e-5)


def test_invalid_frames_are_ignored(params, velocity_fn):
  batch = batch_lib.fake_batch(CFG, 2, seed=5)
  valid = batch.frame_valid.copy()
  valid[:, 0] = False
  x, t = _noise(batch)
  a = np.asarray(velocity_fn(params, batch.replace(frame_valid=valid), x, t))
  imgs = batch.images.copy()
  imgs[:, 0] = 0
  b = np.asarray(velocity_fn(params, batch.replace(frame_valid=valid, images=imgs), x, t))
  np.testing.assert_allclose(a[:, 1:], b[:, 1:], atol=1e-6)
  assert np.all(np.isfinite(a))
  # And an example whose first frame is invalid equals the same frames packed with K-1.
  cfg2 = dataclasses.replace(CFG, context_frames=K - 1)
  sub = batch.replace(**{f: getattr(batch, f)[:, 1:] for f in (
      "images", "proprio", "actions", "conseq_images", "conseq_proprio", "frame_valid", "frame_step")})
  c = np.asarray(jax.jit(lambda p, bb, x_, t_: policy.predict_velocity(cfg2, p, bb, x_, t_))(
      params, sub, x[:, 1:], t[:, 1:]))
  np.testing.assert_allclose(a[:, 1:], c, atol=1e-5)


# ----------------------------------------------------------------------------- KV cache


def _episode(cfg, n_steps, batch_size=2, seed=6):
  rng = np.random.default_rng(seed)
  s, n = cfg.image_size, len(cfg.cameras)
  return dict(
      images=rng.integers(0, 256, (n_steps + 1, batch_size, n, s, s, 3), dtype=np.uint8),
      proprio=rng.normal(size=(n_steps + 1, batch_size, cfg.proprio_dim)).astype(np.float32),
      actions=rng.normal(size=(n_steps, batch_size, cfg.chunk, cfg.action_dim)).astype(np.float32),
      noise=rng.normal(size=(batch_size, cfg.chunk, cfg.action_dim)).astype(np.float32),
      t=np.full((batch_size,), 0.7, np.float32),
      **dict(zip(("tokens", "token_mask"), (lambda tm: (
          np.where(tm, rng.integers(1, cfg.vocab_size, tm.shape), 0).astype(np.int32), tm))(
              np.arange(cfg.max_lang_tokens)[None] < np.array([[4], [6]])[:batch_size])))
  )


def _packed_batch(cfg, ep, i):
  """The training example whose last frame is step i (stride C, consequence = next obs)."""
  k = cfg.context_frames
  steps = [i - (k - 1 - j) for j in range(k)]
  idx = [max(s, 0) for s in steps]
  take = lambda a, off=0: np.stack([a[j + off] for j in idx], axis=1)
  actions = np.stack([ep["actions"][j] for j in idx], axis=1)
  return batch_lib.Batch(
      images=take(ep["images"]), proprio=take(ep["proprio"]), actions=actions, targets=actions,
      conseq_images=take(ep["images"], 1), conseq_proprio=take(ep["proprio"], 1),
      frame_valid=np.broadcast_to(np.array(steps) >= 0, (ep["noise"].shape[0], k)).copy(),
      frame_step=np.broadcast_to(np.array(idx, np.int32) * cfg.chunk, (ep["noise"].shape[0], k)).copy(),
      tokens=ep["tokens"], token_mask=ep["token_mask"],
      action_dim_mask=np.ones((ep["noise"].shape[0], cfg.action_dim), bool))


@pytest.fixture(scope="module")
def cache_fns():
  cfg = CFG
  enc = jax.jit(lambda p, im, pr: policy.encode_observation(cfg, p, im, pr))
  obs = {m: jax.jit(lambda p, c, o, tk, tm, st, m=m: cache_lib.observe(cfg, p, c, o, tk, tm, st, m))
         for m in ("exact", "fast")}
  com = jax.jit(lambda p, c, a, o: cache_lib.commit(cfg, p, c, a, o))
  vel = jax.jit(lambda p, c, x, t: cache_lib.velocity(cfg, p, c, x, t))
  return enc, obs, com, vel


def test_cached_equals_uncached_and_training(params, velocity_fn, cache_fns):
  enc, obs, com, vel = cache_fns
  n_steps = K + 2  # two evictions
  ep = _episode(CFG, n_steps)
  caches = {m: cache_lib.reset(CFG, 2) for m in ("exact", "fast")}
  for i in range(n_steps):
    tokens_i = enc(params, ep["images"][i], ep["proprio"][i])
    step = np.full((2,), i * CFG.chunk, np.int32)
    caches = {m: obs[m](params, c, tokens_i, ep["tokens"], ep["token_mask"], step)
              for m, c in caches.items()}
    v = {m: np.asarray(vel(params, c, ep["noise"], ep["t"])) for m, c in caches.items()}
    batch = _packed_batch(CFG, ep, i)
    x = np.zeros(batch.actions.shape, np.float32)
    x[:, -1] = ep["noise"]
    t = np.broadcast_to(ep["t"][:, None], (2, K)).copy()
    ref = np.asarray(velocity_fn(params, batch, x, t))[:, -1]
    np.testing.assert_allclose(v["exact"], ref, atol=1e-5, err_msg=f"exact, step {i}")
    if i < K:  # no eviction yet
      np.testing.assert_allclose(v["fast"], v["exact"], atol=1e-6, err_msg=f"fast, step {i}")
    nxt = enc(params, ep["images"][i + 1], ep["proprio"][i + 1])
    caches = {m: com(params, c, ep["actions"][i], nxt) for m, c in caches.items()}
  assert np.max(np.abs(v["fast"] - v["exact"])) > 0  # fast drifts after eviction


def test_act_equals_uncached_sampling(params, cache_fns):
  enc, obs, com, _ = cache_fns
  ep = _episode(CFG, 2)
  c = cache_lib.reset(CFG, 2)
  for i in range(2):
    tok = enc(params, ep["images"][i], ep["proprio"][i])
    c = obs["exact"](params, c, tok, ep["tokens"], ep["token_mask"], np.full((2,), i * CFG.chunk, np.int32))
    if i == 0:
      c = com(params, c, ep["actions"][0], enc(params, ep["images"][1], ep["proprio"][1]))
  cached = jax.jit(lambda p, c_, n: cache_lib.act(CFG, p, c_, n, num_steps=3))(params, c, ep["noise"])
  ref = jax.jit(lambda p, b, n: policy.sample_actions_uncached(CFG, p, b, n, 3))(
      params, _packed_batch(CFG, ep, 1), ep["noise"])
  np.testing.assert_allclose(np.asarray(cached), np.asarray(ref), atol=1e-5)
  # Unrolled (no loop over Euler steps or layers): the same actions.
  flat = dataclasses.replace(CFG, scan_layers=False)
  unrolled = jax.jit(lambda p, c_, n: cache_lib.act(flat, p, c_, n, num_steps=3, unroll=True))(
      params, c, ep["noise"])
  np.testing.assert_allclose(np.asarray(unrolled), np.asarray(cached), atol=1e-5)
  # The split-key decode kernel as the denoising steps' attention: the same actions.
  split = dataclasses.replace(CFG, act_attention="decode")
  decoded = jax.jit(lambda p, c_, n: cache_lib.act(split, p, c_, n, num_steps=3))(
      params, c, ep["noise"])
  np.testing.assert_allclose(np.asarray(decoded), np.asarray(cached), atol=1e-5)


def _two_writes(cfg, p, c, actions, has_prev, tok, tokens, token_mask, step, eviction):
  """``advance``'s cache built with two decoder passes: shift, write the previous frame's
  tail at the end of slot K-2, then write the new frame's head into slot K-1."""
  lay = layout_lib.make_layout(cfg)
  c = cache_lib._shift(cfg, p, c, eviction)
  tail, tail_roles = cache_lib._commit_parts(cfg, p, actions, tok)
  tail_roles = jnp.where(has_prev[:, None], tail_roles, int(Role.PAD))
  c = cache_lib._write(cfg, p, c, tail, tail_roles, (lay.K - 2) * lay.F + lay.F0)
  head, head_roles = cache_lib._observe_parts(cfg, p, tok, tokens, token_mask, step)
  return cache_lib._write(cfg, p, c, head, head_roles, (lay.K - 1) * lay.F)


def test_advance_is_commit_then_observe(params, cache_fns):
  """``cache.advance`` (one decoder pass) leaves the cache of two passes over the same
  window, through two evictions. With ``exact`` eviction that is the cache ``commit``
  then ``observe`` leave. With ``fast`` eviction it is too until the first eviction;
  after it the tail is encoded in the shifted window (it no longer sees the evicted
  frame), where ``commit`` encoded it before the shift. At an episode's first step (no
  previous chunk) ``advance`` is ``observe`` alone."""
  enc, obs, com, vel = cache_fns
  adv = {m: jax.jit(lambda p, c, a, h, o, tk, tm, st, m=m: cache_lib.advance(CFG, p, c, a, h, o, tk, tm, st, m))
         for m in ("exact", "fast")}
  two = jax.jit(lambda p, c, a, h, o, tk, tm, st: _two_writes(CFG, p, c, a, h, o, tk, tm, st, "fast"))
  ep = _episode(CFG, K + 2)
  seq = {m: cache_lib.reset(CFG, 2) for m in adv}
  fused = dict(seq)

  def assert_same(c, ref, what):
    roles = np.asarray(ref.roles)
    np.testing.assert_array_equal(np.asarray(c.roles), roles, err_msg=what)
    live = (roles != Role.PAD)[None, :, :, None, None]       # PAD slots may hold anything
    for name in ("k", "v"):
      a, b = (np.where(live, np.asarray(getattr(x, name), np.float32), 0) for x in (c, ref))
      np.testing.assert_allclose(a, b, atol=1e-5, err_msg=f"{what}: {name}")
    np.testing.assert_allclose(np.asarray(vel(params, c, ep["noise"], ep["t"])),
                               np.asarray(vel(params, ref, ep["noise"], ep["t"])), atol=1e-5, err_msg=what)

  for i in range(K + 2):
    tok = enc(params, ep["images"][i], ep["proprio"][i])
    args = (ep["actions"][max(i - 1, 0)], np.full((2,), i > 0), tok, ep["tokens"], ep["token_mask"],
            np.full((2,), i * CFG.chunk, np.int32))
    for m in adv:
      if i:
        seq[m] = com(params, seq[m], ep["actions"][i - 1], tok)
      seq[m] = obs[m](params, seq[m], tok, *args[3:])
      before, fused[m] = fused[m], adv[m](params, fused[m], *args)
      if m == "exact" or i < K:
        assert_same(fused[m], seq[m], f"{m}, step {i}: advance vs commit + observe")
      else:
        assert_same(fused[m], two(params, before, *args), f"fast, step {i}: advance vs two writes")
        assert not np.allclose(np.asarray(fused[m].k), np.asarray(seq[m].k), atol=1e-3)


def test_ring_cache_computes_what_the_fifo_cache_does(params, cache_fns):
  """``ring_cache``: through two evictions, with exact and fast eviction, ``advance`` leaves
  a ring whose slots read from ``head`` are the FIFO cache's (roles, and keys and values
  where live), whose velocity and ``act`` equal the FIFO's, and whose head has moved one
  slot per shift (every step); ``observe`` + ``commit`` on the ring give the same velocities."""
  enc = cache_fns[0]
  ring_cfg = dataclasses.replace(CFG, ring_cache=True)
  lay = layout_lib.make_layout(CFG)

  def fns(cfg):
    return (jax.jit(lambda p, c, a, h, o, tk, tm, st, m: cache_lib.advance(cfg, p, c, a, h, o, tk, tm, st, m),
                    static_argnums=8),
            jax.jit(lambda p, c, o, tk, tm, st, m: cache_lib.observe(cfg, p, c, o, tk, tm, st, m),
                    static_argnums=6),
            jax.jit(lambda p, c, a, o: cache_lib.commit(cfg, p, c, a, o)),
            jax.jit(lambda p, c, x, t: cache_lib.velocity(cfg, p, c, x, t)),
            jax.jit(lambda p, c, n: cache_lib.act(cfg, p, c, n, num_steps=2)))
  fifo, ring = fns(CFG), fns(ring_cfg)
  ep = _episode(CFG, K + 2)
  for m in ("exact", "fast"):
    c_fifo, c_ring, c_two = cache_lib.reset(CFG, 2), cache_lib.reset(ring_cfg, 2), cache_lib.reset(ring_cfg, 2)
    for i in range(K + 2):
      tok = enc(params, ep["images"][i], ep["proprio"][i])
      args = (ep["actions"][max(i - 1, 0)], np.full((2,), i > 0), tok, ep["tokens"], ep["token_mask"],
              np.full((2,), i * CFG.chunk, np.int32))
      c_fifo, c_ring = fifo[0](params, c_fifo, *args, m), ring[0](params, c_ring, *args, m)
      if i:
        c_two = ring[2](params, c_two, ep["actions"][i - 1], tok)
      c_two = ring[1](params, c_two, tok, *args[3:], m)
      head = int(c_ring.head[0])
      assert head == (i + 1) % K, f"{m}, step {i}: head {head}"       # one slot per observe
      roll = lambda a, axis: np.roll(np.asarray(a, np.float32), -head * lay.F, axis=axis)
      np.testing.assert_array_equal(roll(c_ring.roles, 1), np.asarray(c_fifo.roles), err_msg=f"{m}, {i}")
      live = (np.asarray(c_fifo.roles) != Role.PAD)[None, :, :, None, None]
      for name in ("k", "v"):
        np.testing.assert_allclose(np.where(live, roll(getattr(c_ring, name), 2), 0),
                                   np.where(live, np.asarray(getattr(c_fifo, name), np.float32), 0),
                                   atol=1e-5, err_msg=f"{m}, step {i}: {name}")
      v_fifo = np.asarray(fifo[3](params, c_fifo, ep["noise"], ep["t"]))
      np.testing.assert_allclose(np.asarray(ring[3](params, c_ring, ep["noise"], ep["t"])), v_fifo,
                                 atol=1e-5, err_msg=f"{m}, step {i}: velocity")
      if m == "exact" or i < K:      # fast: advance and commit + observe differ after eviction
        np.testing.assert_allclose(np.asarray(ring[3](params, c_two, ep["noise"], ep["t"])), v_fifo,
                                   atol=1e-5, err_msg=f"{m}, step {i}: observe + commit on the ring")
    np.testing.assert_allclose(np.asarray(ring[4](params, c_ring, ep["noise"])),
                               np.asarray(fifo[4](params, c_fifo, ep["noise"])), atol=1e-5, err_msg=f"{m}: act")
  with pytest.raises(ValueError, match="ring_cache"):
    dataclasses.replace(CFG, ring_cache=True, attention="splash")


def test_fastest_cache_backends_by_preset_and_platform():
  """``with_cache_backends``: on a GPU, "fastest" gives a measured preset its table's
  backends (every one a valid config) and leaves the rest of the config alone; other
  presets, other platforms and "checkpoint" keep the config; a bad choice is refused."""
  for name, fields in configs.FASTEST_CACHE_BACKENDS.items():
    cfg = configs.get_config(name, context_frames=4)
    fast = configs.with_cache_backends(cfg, "fastest", "gpu")
    assert {f: getattr(fast, f) for f in fields} == fields
    assert fast.replace(**{f: getattr(cfg, f) for f in fields}) == cfg
    assert configs.with_cache_backends(cfg, "fastest", "cpu") == cfg
    assert configs.with_cache_backends(cfg, "checkpoint", "gpu") == cfg
  small = configs.with_cache_backends(configs.get_config("small"), "fastest", "gpu")
  assert (small.act_backend, small.advance_backend, small.ring_cache) == ("decode", "decode", True)
  assert configs.with_cache_backends(CFG, "fastest", "gpu") == CFG           # tiny: not measured
  with pytest.raises(ValueError, match="unknown cache backends 'gpu'; valid: .*'checkpoint'"):
    configs.with_cache_backends(CFG, "gpu", "gpu")


def test_ring_cache_rows_at_different_points_of_their_episodes(params, cache_fns):
  """A ring cache of two rows whose episodes started two steps apart (so their heads
  differ, as in the server's pool), each row's cache reset when its episode starts: every
  ``advance``, velocity and ``act`` of each row equals its episode run alone at batch 1,
  with the ring (one dynamic slice per write) and with the FIFO cache."""
  enc = cache_fns[0]
  ring_cfg = CFG.replace(ring_cache=True)
  fns = {n: (jax.jit(lambda p, c, a, h, o, tk, tm, st, cfg=cfg: cache_lib.advance(cfg, p, c, a, h, o, tk, tm, st, "fast")),
             jax.jit(lambda p, c, x, t, cfg=cfg: cache_lib.velocity(cfg, p, c, x, t)),
             jax.jit(lambda p, c, n_, cfg=cfg: cache_lib.act(cfg, p, c, n_, num_steps=2)))
         for n, cfg in (("ring", ring_cfg), ("fifo", CFG))}
  n_steps, late = K + 3, 2
  ep = _episode(CFG, n_steps)
  rows = lambda a, idx: np.stack([a[j][r] for r, j in enumerate(idx)])

  def inputs(idx, has_prev, steps, sl=slice(None)):
    tok = enc(params, rows(ep["images"], idx)[sl], rows(ep["proprio"], idx)[sl])
    return (rows(ep["actions"], [max(j - 1, 0) for j in idx])[sl], np.asarray(has_prev)[sl], tok,
            ep["tokens"][sl], ep["token_mask"][sl], np.asarray(steps, np.int32)[sl])

  def fresh_row(cache, r):
    new = cache_lib.reset(ring_cfg, 1)
    return cache.replace(k=cache.k.at[:, r].set(new.k[:, 0]), v=cache.v.at[:, r].set(new.v[:, 0]),
                         roles=cache.roles.at[r].set(new.roles[0]), embeds=cache.embeds.at[r].set(new.embeds[0]),
                         head=cache.head.at[r].set(new.head[0]))

  batched = cache_lib.reset(ring_cfg, 2)
  alone = {(n, r): cache_lib.reset(CFG, 1) for n in fns for r in range(2)}
  for i in range(n_steps):
    if i == late:
      batched = fresh_row(batched, 1)
    local = [i, i - late if i >= late else i]           # row 1 runs other frames before its episode
    batched = fns["ring"][0](params, batched, *inputs(local, [i > 0, local[1] > 0],
                                                       [j * CFG.chunk for j in local]))
    got_v = np.asarray(fns["ring"][1](params, batched, ep["noise"], ep["t"]))
    got_a = np.asarray(fns["ring"][2](params, batched, ep["noise"]))
    for r in (0, 1) if i >= late else (0,):
      j = local[r]
      for n in fns:
        alone[n, r] = fns[n][0](params, alone[n, r], *inputs([j, j], [j > 0] * 2, [j * CFG.chunk] * 2, slice(r, r + 1)))
        msg = f"step {i}, row {r}, {n} alone"
        np.testing.assert_allclose(got_v[r:r + 1], np.asarray(fns[n][1](params, alone[n, r], ep["noise"][r:r + 1],
                                                                         ep["t"][r:r + 1])), atol=1e-5, err_msg=msg)
        np.testing.assert_allclose(got_a[r:r + 1], np.asarray(fns[n][2](params, alone[n, r], ep["noise"][r:r + 1])),
                                   atol=1e-5, err_msg=msg)
    if i >= late:
      assert int(batched.head[0]) != int(batched.head[1])   # the rows' rings are out of phase


def test_decode_kernel_writes_the_cache_xla_writes(params, cache_fns):
  """``advance_attention='decode'``: the split-key kernel (interpret mode) in the passes
  that write the cache gives, through two evictions of either mode, the keys and values
  the xla backend gives where live, and the same actions; so does a ring cache with the
  kernel in every cache pass (the training backend left at 'pallas', which the ring
  alone would refuse); so does the block-sparse kernel with its keys split over 3 programs
  per query tile (``advance_attention_blocks``)."""
  enc = cache_fns[0]
  cfgs = {"xla": CFG, "decode": CFG.replace(advance_attention="decode"),
          "ring": CFG.replace(ring_cache=True, attention="pallas", advance_attention="decode",
                              act_attention="decode"),
          "split keys": CFG.replace(attention="pallas", act_attention="xla",
                                    advance_attention_blocks="fwd_key_splits=3")}
  adv = {n: jax.jit(lambda p, c, a, h, o, tk, tm, st, m, cfg=cfg: cache_lib.advance(cfg, p, c, a, h, o, tk, tm, st, m),
                    static_argnums=8) for n, cfg in cfgs.items()}
  act = {n: jax.jit(lambda p, c, n_, cfg=cfg: cache_lib.act(cfg, p, c, n_, num_steps=2)) for n, cfg in cfgs.items()}
  ep = _episode(CFG, K + 2)
  for m in ("exact", "fast"):
    caches = {n: cache_lib.reset(cfg, 2) for n, cfg in cfgs.items()}
    for i in range(K + 2):
      tok = enc(params, ep["images"][i], ep["proprio"][i])
      args = (ep["actions"][max(i - 1, 0)], np.full((2,), i > 0), tok, ep["tokens"], ep["token_mask"],
              np.full((2,), i * CFG.chunk, np.int32))
      caches = {n: adv[n](params, c, *args, m) for n, c in caches.items()}
      live = (np.asarray(caches["xla"].roles) != Role.PAD)[None, :, :, None, None]
      for n in ("decode", "split keys"):
        np.testing.assert_array_equal(np.asarray(caches[n].roles), np.asarray(caches["xla"].roles))
        for name in ("k", "v"):
          np.testing.assert_allclose(np.where(live, np.asarray(getattr(caches[n], name), np.float32), 0),
                                     np.where(live, np.asarray(getattr(caches["xla"], name), np.float32), 0),
                                     atol=1e-5, err_msg=f"{m}, step {i}: {name}, {n}")
    want = np.asarray(act["xla"](params, caches["xla"], ep["noise"]))
    for n in ("decode", "ring", "split keys"):
      np.testing.assert_allclose(np.asarray(act[n](params, caches[n], ep["noise"])), want,
                                 atol=1e-5, err_msg=f"{m}: act, {n}")
  with pytest.raises(ValueError, match="ring_cache.*advance_attention='pallas'"):
    CFG.replace(ring_cache=True, advance_attention="pallas")
  with pytest.raises(ValueError, match="advance_attention='flash'; valid: None or .*'decode'"):
    CFG.replace(advance_attention="flash")
  assert CFG.advance_backend == "xla" and cfgs["decode"].advance_backend == "decode"


def test_block_sparse_kernel_takes_each_call_sites_tiles(params, monkeypatch):
  """With the pallas backend, the cache-writing pass runs the kernel with
  ``advance_attention_blocks`` over ``attention_blocks`` (fields left out kept) and the
  packed training pass with ``attention_blocks`` alone; a bad field is refused when the
  config is made."""
  from reflective_jax.kernels import block_sparse  # pylint: disable=import-outside-toplevel
  cfg = CFG.replace(attention="pallas", attention_blocks="BlockSizes(block_q=32, block_k=16)",
                    advance_attention_blocks="fwd_key_splits=3, block_k=32")
  seen = []
  real = block_sparse.attend

  def record(*a, block_sizes=None, **kw):
    seen.append(block_sizes)
    return real(*a, block_sizes=block_sizes, **kw)

  monkeypatch.setattr(block_sparse, "attend", record)
  ep = _episode(cfg, 1)
  tok = policy.encode_observation(cfg, params, ep["images"][0], ep["proprio"][0])
  jax.make_jaxpr(lambda p, c_: cache_lib.advance(cfg, p, c_, ep["actions"][0], np.zeros((2,), bool), tok,
                                                 ep["tokens"], ep["token_mask"], np.zeros((2,), np.int32),
                                                 "fast"))(params, cache_lib.reset(cfg, 2))
  assert set(seen) == {BlockSizes(block_q=32, block_k=32, fwd_key_splits=3)}
  seen.clear()
  jax.make_jaxpr(lambda p: policy.loss(cfg, p, batch_lib.fake_batch(cfg, 2), jax.random.key(0)))(params)
  assert set(seen) == {BlockSizes(block_q=32, block_k=16)}
  with pytest.raises(ValueError, match="advance_attention_blocks: .*unknown field 'splits'"):
    CFG.replace(advance_attention_blocks="splits=2")
  with pytest.raises(ValueError, match="unknown site 'prefix'"):
    CFG.blocks("prefix")


def test_decode_kernel_takes_each_call_sites_tiles(params, monkeypatch):
  """With the decode backend at both call sites, the cache-writing pass runs the kernel
  with ``advance_decode_tiles`` and the denoising steps with ``act_decode_tiles``; a bad
  tile string is refused when the config is made."""
  from reflective_jax.kernels import decode as decode_kernel  # pylint: disable=import-outside-toplevel
  cfg = CFG.replace(act_attention="decode", advance_attention="decode",
                    act_decode_tiles="16,32,16,4", advance_decode_tiles="32,64")
  seen = []
  real = decode_kernel.attend

  def record(*a, blocks=None, **kw):
    seen.append((a[0].shape[1], blocks.tiles()))
    return real(*a, blocks=blocks, **kw)

  monkeypatch.setattr(decode_kernel, "attend", record)
  ep = _episode(cfg, 1)
  tok = policy.encode_observation(cfg, params, ep["images"][0], ep["proprio"][0])
  c = cache_lib.reset(cfg, 2)
  jax.make_jaxpr(lambda p, c_: cache_lib.advance(cfg, p, c_, ep["actions"][0], np.zeros((2,), bool), tok,
                                                 ep["tokens"], ep["token_mask"], np.zeros((2,), np.int32),
                                                 "fast"))(params, c)
  advance_calls, seen[:] = list(seen), []
  jax.make_jaxpr(lambda p, c_: cache_lib.act(cfg, p, c_, ep["noise"], num_steps=2))(params, c)
  default = decode_kernel.DecodeBlocks()
  assert {t for _, t in advance_calls} == {(32, 64, default.rows_per_tile, default.num_warps)}
  assert {t for _, t in seen} == {(16, 32, 16, 4)} and {n for n, _ in seen} == {CFG.chunk}
  with pytest.raises(ValueError, match=r"act_decode_tiles='64,x'.*1 to 4 positive integers"):
    CFG.replace(act_decode_tiles="64,x")
  ids = jnp.zeros((1, 8), jnp.int32)   # a packed pass has no cache for the kernel to split
  with pytest.raises(ValueError, match="backend 'decode' serves the cache's calls only"):
    transformer.prepare(cfg, transformer.Tokens(ids, ids, ids), 0, "decode")


def test_serving_params_give_the_cache_and_actions_of_the_stacked_params(params, cache_fns):
  """``cache.serving_params`` (a tuple of per-layer weights, kv, gate_up and the image
  encoder's qkv as GEMM matrices) encodes the same observation tokens, writes, through two evictions, the cache the stacked params write and gives
  the same actions: run by ``scan_layers`` True (serving runs its layers one by one
  regardless) and False."""
  serving = cache_lib.serving_params(CFG, params)
  layers = serving["decoder"]["layers"]
  assert isinstance(layers, tuple) and len(layers) == CFG.depth
  assert layers[0]["expert"]["kv"].ndim == 2 and layers[0]["vlm"]["gate_up"].ndim == 2
  assert isinstance(serving["vit"]["layers"], tuple) and serving["vit"]["layers"][0]["qkv"].ndim == 2
  assert cache_lib.serving_params(CFG, serving)["decoder"]["layers"] is layers
  enc = cache_fns[0]
  ep0 = _episode(CFG, 1)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5),
               enc(serving, ep0["images"][0], ep0["proprio"][0]),
               enc(params, ep0["images"][0], ep0["proprio"][0]))
  cfgs = {"scan": CFG, "flat": CFG.replace(scan_layers=False)}
  adv = jax.jit(lambda p, c, a, h, o, tk, tm, st: cache_lib.advance(CFG, p, c, a, h, o, tk, tm, st, "fast"))
  act = {n: jax.jit(lambda p, c, n_, cfg=cfg: cache_lib.act(cfg, p, c, n_, num_steps=2)) for n, cfg in cfgs.items()}
  ep = _episode(CFG, K + 2)
  stacked, flat = cache_lib.reset(CFG, 2), cache_lib.reset(CFG, 2)
  for i in range(K + 2):
    tok = enc(params, ep["images"][i], ep["proprio"][i])
    args = (ep["actions"][max(i - 1, 0)], np.full((2,), i > 0), tok, ep["tokens"], ep["token_mask"],
            np.full((2,), i * CFG.chunk, np.int32))
    stacked, flat = adv(params, stacked, *args), adv(serving, flat, *args)
    for name in ("k", "v"):
      np.testing.assert_allclose(np.asarray(getattr(flat, name), np.float32),
                                 np.asarray(getattr(stacked, name), np.float32), atol=1e-5,
                                 err_msg=f"step {i}: {name}")
  want = np.asarray(act["scan"](params, stacked, ep["noise"]))
  for n in cfgs:
    np.testing.assert_allclose(np.asarray(act[n](serving, flat, ep["noise"])), want, atol=1e-5, err_msg=n)


_RELAYOUT = {"slice", "dynamic_slice", "squeeze", "transpose", "concatenate", "convert_element_type",
             "reshape", "gather"}


def _sub_jaxprs(eqn):
  from jax.extend import core  # pylint: disable=import-outside-toplevel
  for v in eqn.params.values():
    for x in v if isinstance(v, (list, tuple)) else [v]:
      if isinstance(x, core.ClosedJaxpr):
        yield x.jaxpr
      elif isinstance(x, core.Jaxpr):
        yield x


def _ops_on(jaxpr, shapes, prims, out):
  """(primitive, operand shape) of every equation (sub-jaxprs included) in ``prims`` with
  an operand of one of ``shapes``."""
  for eqn in jaxpr.eqns:
    if eqn.primitive.name in prims:
      out += [(eqn.primitive.name, tuple(v.aval.shape)) for v in eqn.invars
              if hasattr(v, "aval") and tuple(v.aval.shape) in shapes]
    for sub in _sub_jaxprs(eqn):
      _ops_on(sub, shapes, prims, out)
  return out


def test_serving_params_leave_no_weight_to_re_lay_out_in_the_cached_step(params):
  """The cached step (encode, advance, act) on ``serving_params`` slices, transposes,
  converts or concatenates no weight anywhere, and its denoising loop multiplies by no
  adaRMSNorm weight (the modulations come from before the loop). On the stacked params,
  with the layers unrolled or scanned, the same checks find such ops."""
  serving = cache_lib.serving_params(CFG, params)
  weights = {tuple(a.shape) for t in (params, serving) for name in ("vit", "decoder")
             for a in jax.tree.leaves(t[name]) if a.ndim >= 2 and a.shape[0] > 1}  # batch 1 below
  ada = {tuple(a.shape) for l in serving["decoder"]["layers"] for n, a in l["expert"].items()
         if n.startswith("ada_") and a.ndim >= 2}
  ep = _episode(CFG, 1, batch_size=1)

  def found(cfg, p):
    def step(p_, c_):
      obs = policy.encode_observation(cfg, p_, ep["images"][0], ep["proprio"][0])
      c_ = cache_lib.advance(cfg, p_, c_, ep["actions"][0], np.ones((1,), bool), obs,
                             ep["tokens"], ep["token_mask"], np.zeros((1,), np.int32), "fast")
      return cache_lib.act(cfg, p_, c_, ep["noise"], num_steps=3)
    jaxpr = jax.make_jaxpr(step)(p, cache_lib.reset(cfg, 1)).jaxpr
    euler = [e for e in jaxpr.eqns if e.primitive.name in ("scan", "while")][-1]
    body = next(_sub_jaxprs(euler))
    return _ops_on(jaxpr, weights, _RELAYOUT, []), _ops_on(body, ada, {"dot_general"}, [])

  relaid, ada_dots = found(CFG, serving)
  assert relaid == [] and ada_dots == [], (relaid, ada_dots)
  for cfg in (CFG, CFG.replace(scan_layers=False)):
    relaid, _ = found(cfg, params)
    assert relaid, cfg.scan_layers


def test_act_computes_every_steps_modulation_once(params, monkeypatch):
  """``act`` computes the adaRMSNorm modulations of all its Euler steps before the loop
  (one ``transformer.modulations`` call, none per layer), and each step's equal what the
  per-layer path computes from that step's time condition."""
  calls = {"all": 0, "one": 0}
  real_all, real_one = transformer.modulations, transformer.ada_modulation

  def count_all(*a, **kw):
    calls["all"] += 1
    return real_all(*a, **kw)

  def count_one(*a, **kw):
    calls["one"] += 1
    return real_one(*a, **kw)

  monkeypatch.setattr(transformer, "modulations", count_all)
  monkeypatch.setattr(transformer, "ada_modulation", count_one)
  c = cache_lib.reset(CFG, 1)
  jax.make_jaxpr(lambda p, c_, n: cache_lib.act(CFG, p, c_, n, num_steps=3))(
      params, c, jnp.zeros((1, CFG.chunk, CFG.action_dim)))
  assert calls["all"] == 1 and calls["one"] == 1   # the one: the final norm's, inside modulations
  monkeypatch.undo()
  t = jnp.asarray([0.3, 0.9], jnp.float32)
  cond = policy.time_condition(CFG, params, t)[:, None, :]
  mods = transformer.modulations(params["decoder"], cond)
  dec = params["decoder"]["layers"]["expert"]
  for i in (0, CFG.depth - 1):
    for name in ("attn", "mlp"):
      b = dec.get(f"ada_{name}_b")
      one = transformer.ada_modulation(cond, dec[f"ada_{name}"][i], None if b is None else b[i])
      np.testing.assert_allclose(np.asarray(mods["layers"][name][i]), np.asarray(one),
                                 rtol=1e-6, atol=1e-6, err_msg=f"layer {i} {name}")


# ----------------------------------------------------------------------------- backends, training


def test_attention_backends_agree():
  rng = np.random.default_rng(7)
  f, r, _ = _random_layout(rng, queries_last=True)
  n = f.size
  q = jnp.asarray(rng.normal(size=(2, n, 4, 16)), jnp.float32)
  k = jnp.asarray(rng.normal(size=(2, n, 2, 16)), jnp.float32)
  v = jnp.asarray(rng.normal(size=(2, n, 2, 16)), jnp.float32)
  lay = (jnp.asarray(np.stack([f, f])), jnp.asarray(np.stack([r, r])))
  ref = attention.attend(q, k, v, lay, lay, backend="xla")
  pad_rows = np.asarray(r == Role.PAD)
  assert np.all(np.asarray(ref)[:, pad_rows] == 0) and np.all(np.isfinite(np.asarray(ref)))
  backends = ["chunked"]
  if jax.default_backend() == "gpu":
    backends.append("cudnn")
  for name in backends:
    out = attention.attend(q, k, v, lay, lay, backend=name, **({"block_q": 5} if name == "chunked" else {}))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5, err_msg=name)
  with pytest.raises(ValueError, match="valid"):
    attention.attend(q, k, v, lay, lay, backend="nope")
  # cudnn's padding to even lengths (its masked training kernels refuse odd ones) keeps the
  # first rows: checked here with the dense reference, on odd Lq and Lk.
  m = n - 1 + n % 2
  mask = masks.block_causal_mask(*lay, *lay)[:, :m, :m]
  padded = attention.pad_to_even(q[:, :m], k[:, :m], v[:, :m], mask)
  assert [a.shape[1] % 2 for a in padded[:3]] == [0, 0, 0] and padded[3].shape[1:] == (m + 1, m + 1)
  np.testing.assert_array_equal(np.asarray(attention.dense_attention(*padded))[:, :m],
                                np.asarray(attention.dense_attention(q[:, :m], k[:, :m], v[:, :m], mask)))


def test_stacked_matmul_equals_its_einsum():
  from reflective_jax.model import params as P  # pylint: disable=import-outside-toplevel
  x = jax.random.normal(jax.random.key(0), (2, 5, 8))
  w = jax.random.normal(jax.random.key(1), (3, 8, 4, 6))
  out = P.stacked_matmul(x, w, jnp.float32)
  ref = jnp.einsum("BLD,SDKE->SBLKE", x, w)
  assert len(out) == 3
  np.testing.assert_allclose(np.stack(out), np.asarray(ref), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match=r"x \(2, 5, 7\) ends in 7 features .* D=8"):
    P.stacked_matmul(x[..., :7], w, jnp.float32)
  gemm = P.as_gemm(w, jnp.float32)            # the serving form: [D, S * prod(N)]
  assert gemm.shape == (8, 3 * 4 * 6)
  for a, b in zip(P.stacked_matmul(x, gemm, jnp.float32, parts=(3, 4, 6)), out):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  with pytest.raises(ValueError, match=r"GEMM-form weight \(8, 72\) needs parts"):
    P.stacked_matmul(x, gemm, jnp.float32)
  kept = x[1]
  layer = P.inference_layer({"w": w, "m": x[0], "n": kept}, jnp.bfloat16, cast=("m",), gemm=("w",))
  assert layer["w"].shape == (8, 72) and layer["w"].dtype == jnp.bfloat16
  np.testing.assert_array_equal(np.asarray(layer["w"]), np.asarray(P.as_gemm(w, jnp.bfloat16)))
  assert layer["m"].dtype == jnp.bfloat16 and layer["n"] is kept


def test_loss_supervises_targets_and_reads_actions_as_context(params):
  """The loss regresses ``targets``; ``actions`` enter only as the context's A: the last
  frame's executed chunk is context of no frame, frame 0's is context of the later ones."""
  batch = batch_lib.fake_batch(CFG, 2, seed=5)
  loss = jax.jit(lambda b: policy.loss(CFG, params, b, jax.random.key(1))[0])
  base = float(loss(batch))
  bumped = lambda a, k: np.asarray(a).copy() + 1.0 * (np.arange(a.shape[1]) == k)[None, :, None, None]
  np.testing.assert_allclose(float(loss(batch.replace(actions=bumped(batch.actions, K - 1)))), base,
                             rtol=1e-6)
  assert abs(float(loss(batch.replace(targets=bumped(batch.targets, K - 1)))) - base) > 1e-3
  assert abs(float(loss(batch.replace(actions=bumped(batch.actions, 0)))) - base) > 1e-6


def test_continuation_weights_count_the_frames_continuing_gets_wrong():
  """Frame 1's target continues frame 0's last command (e = 0: weight 1), frame 2's is off
  by 0.3 on every real dim (the batch mean of e is 0.15: weight 1 + w * 2); frame 0 and
  frames after an invalid one count as the mean (1 + w); padded action dims do not count."""
  batch = batch_lib.fake_batch(CFG, 2, seed=5)
  acts, tgts = np.asarray(batch.actions).copy(), np.asarray(batch.targets).copy()
  dims = np.ones((2, CFG.action_dim), bool)
  dims[:, -1] = False
  tgts[:, 1, 0] = acts[:, 0, -1]
  tgts[:, 2, 0] = acts[:, 1, -1] + 0.3
  tgts[:, 1:, 0, -1] += 5.0                                          # a padded dim
  valid = np.ones((2, K), bool)
  b = batch.replace(actions=acts, targets=tgts, action_dim_mask=dims, frame_valid=valid)
  np.testing.assert_allclose(policy.continuation_weights(b, 0.5), [[1.5, 1, 2]] * 2, rtol=1e-5)
  np.testing.assert_array_equal(policy.continuation_weights(b, 0.0), np.ones((2, K)))
  valid[1, 1] = False                                                # example 1: no frame 1
  w = np.asarray(policy.continuation_weights(b.replace(frame_valid=valid), 0.5))
  np.testing.assert_allclose(w, [[1.5, 1, 1 + 0.5 * 0.3 / (0.3 / 2)], [1.5, 1.5, 1.5]], rtol=1e-5)
  with pytest.raises(ValueError, match=r"keyframe_weight=-1.0 is negative; use 0"):
    policy.continuation_weights(b, -1.0)


def test_keyframe_weighted_loss_keeps_equal_weights_unchanged_and_moves_with_the_weights(params):
  batch = batch_lib.fake_batch(CFG, 2, seed=5)
  loss = jax.jit(lambda b, w: policy.loss(CFG, params, b, jax.random.key(1), keyframe_weight=w)[0],
                 static_argnums=1)
  acts, tgts = np.asarray(batch.actions), np.asarray(batch.targets).copy()
  tgts[:, 1:, 0] = acts[:, :-1, -1] + 0.2                            # every e equal
  even = batch.replace(targets=tgts)
  np.testing.assert_allclose(float(loss(even, 1.0)), float(loss(even, 0.0)), rtol=1e-5)
  # Unequal e: a different objective, while the logged loss stays the unweighted one.
  tgts[:, 2, 0] = acts[:, 1, -1]
  uneven = batch.replace(targets=tgts)
  assert abs(float(loss(uneven, 1.0)) - float(loss(uneven, 0.0))) > 1e-4
  metrics = policy.loss(CFG, params, uneven, jax.random.key(1), keyframe_weight=1.0)[1]
  np.testing.assert_allclose(float(metrics["loss"]), float(loss(uneven, 0.0)), rtol=1e-5)


@pytest.mark.slow
def test_training_lowers_loss(params):
  import optax  # pylint: disable=import-outside-toplevel
  batch = batch_lib.fake_batch(CFG, 2, seed=8)
  tx = optax.adam(3e-3)
  loss_fn = lambda p, r: policy.loss(CFG, p, batch, r)[0]

  @jax.jit
  def step(p, s, r):
    l, g = jax.value_and_grad(loss_fn)(p, r)
    u, s = tx.update(g, s, p)
    return optax.apply_updates(p, u), s, l, optax.tree.norm(g)

  p, s = params, tx.init(params)
  losses = []
  for _ in range(8):
    p, s, l, gn = step(p, s, jax.random.key(0))  # fixed rng: a fixed objective
    assert np.isfinite(float(gn))
    losses.append(float(l))
  assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.slow
def test_remat_policies_change_memory_not_values(params):
  batch = batch_lib.fake_batch(CFG, 1, seed=3)
  grads = {}
  for remat, pol in ((False, "nothing_saveable"), (True, "dots_saveable")):
    cfg = dataclasses.replace(CFG, remat=remat, remat_policy=pol)
    grads[remat] = jax.jit(jax.grad(lambda p: policy.loss(cfg, p, batch, jax.random.key(0))[0]))(params)
  for a, b in zip(jax.tree.leaves(grads[False]), jax.tree.leaves(grads[True])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------- configs


def test_config_errors_and_base_param_count():
  with pytest.raises(KeyError, match="valid"):
    configs.get_config("huge")
  with pytest.raises(KeyError, match="valid"):
    configs.get_config("tiny", widht=3)
  with pytest.raises(ValueError, match="context"):
    configs.with_context(CFG, "OAX")
  with pytest.raises(ValueError, match="conseq_command .* context='OA' keeps no O'; use context"):
    configs.with_context(CFG.replace(conseq_command=True), "OA")
  with pytest.raises(ValueError, match="remat_policy='dots'; valid: \\('nothing_saveable'"):
    dataclasses.replace(CFG, remat_policy="dots")
  with pytest.raises(ValueError, match="attention='decode'; valid: \\('xla'"):
    dataclasses.replace(CFG, attention="decode")   # forward-only: act_attention, not attention
  with pytest.raises(ValueError, match="act_attention='flash'; valid: None or .*'decode'"):
    dataclasses.replace(CFG, act_attention="flash")
  assert CFG.act_attention is None and CFG.act_backend == CFG.attention == "xla"
  with pytest.raises(ValueError, match="unknown field 'block_z'"):
    CFG.replace(attention_blocks="BlockSizes(block_z=16)")
  assert CFG.blocks() == BlockSizes.for_head_dim(CFG.head_dim)
  tuned = CFG.replace(attention="pallas", attention_blocks="BlockSizes(block_q=32, block_k=16)")
  assert tuned.blocks() == BlockSizes(block_q=32, block_k=16)
  ids = jnp.zeros((1, 24), jnp.int32)   # the config's blocks reach the kernel's plan
  prepared = transformer.prepare(tuned, transformer.Tokens(ids, ids, ids), 0, "pallas")
  assert tuned.blocks() != CFG.blocks()
  assert prepared["plan"].fwd_rows.shape[1] == 128 // 32   # padded to 128 (block_q_dq's class default)
  assert CFG.replace(act_attention="decode").act_backend == "decode"
  with pytest.raises(ValueError, match="images"):
    bad = batch_lib.fake_batch(dataclasses.replace(CFG, image_size=48, patch_size=16), 1)
    policy.loss(CFG, None, bad, jax.random.key(0))
  with pytest.raises(ValueError, match="actions"):
    bad = batch_lib.fake_batch(dataclasses.replace(CFG, action_dim=5), 1)
    policy.loss(CFG, None, bad, jax.random.key(0))
  base = configs.get_config("base")
  shapes = jax.eval_shape(lambda: policy.init(base, jax.random.key(0)))
  n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
  assert n == policy.param_count(base)
  assert 3.0e9 < n < 3.6e9, n
  assert policy.param_count(configs.get_config("tiny")) < 1_000_000


def test_use_proprio_false_makes_the_proprio_token_constant(params):
  # The no-proprio ablation (experiments/RESULTS.md): images must be the only state.
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.integers(0, 255, (2, len(CFG.cameras), 32, 32, 3)), jnp.uint8)
  p1 = jnp.asarray(rng.normal(size=(2, CFG.proprio_dim)), jnp.float32)
  p2 = p1 + 1.0
  on = [policy.encode_observation(CFG, params, images, p) for p in (p1, p2)]
  off_cfg = dataclasses.replace(CFG, use_proprio=False)
  off = [policy.encode_observation(off_cfg, params, images, p) for p in (p1, p2)]
  assert not np.allclose(on[0][1], on[1][1])           # proprio reaches its token ...
  np.testing.assert_array_equal(off[0][1], off[1][1])  # ... unless switched off
  np.testing.assert_array_equal(off[0][0], on[0][0])   # image tokens untouched


def test_prefill_equals_incremental(params, cache_fns):
  enc, obs, com, vel = cache_fns
  ep = _episode(CFG, K + 1)
  c = cache_lib.reset(CFG, 2)
  for i in range(K + 1):  # one eviction, exact
    tok = enc(params, ep["images"][i], ep["proprio"][i])
    c = obs["exact"](params, c, tok, ep["tokens"], ep["token_mask"], np.full((2,), i * CFG.chunk, np.int32))
    if i < K:
      c = com(params, c, ep["actions"][i], enc(params, ep["images"][i + 1], ep["proprio"][i + 1]))
  pre = jax.jit(lambda p, b: cache_lib.prefill(CFG, p, b))(params, _packed_batch(CFG, ep, K))
  np.testing.assert_array_equal(np.asarray(pre.roles), np.asarray(c.roles))
  np.testing.assert_allclose(np.asarray(vel(params, pre, ep["noise"], ep["t"])),
                             np.asarray(vel(params, c, ep["noise"], ep["t"])), atol=1e-5)


def test_conseq_command_pairs_the_consequence_with_its_last_command():
  """``conseq_command``: the consequence's proprio token changes with the chunk's last
  command (off: it does not), and the cached path (observe/commit, with an eviction)
  still equals the packed training forward."""
  cfg = CFG.replace(conseq_command=True)
  p = policy.init(cfg, jax.random.key(5))
  assert "conseq_command_proj" in p and "conseq_command_proj" not in policy.init(CFG, jax.random.key(5))
  ep = _episode(cfg, K + 2)
  tok = policy.encode_observation(cfg, p, ep["images"][1], ep["proprio"][1])
  a = jnp.asarray(ep["actions"][0])
  moved = a.at[:, -1, 0].add(0.5)                  # the last command only
  for c, want_change in ((cfg, True), (CFG, False)):
    before, after = (policy.triplet_parts(c, p, x, tok)["conseq_proprio"] for x in (a, moved))
    assert bool(np.any(np.asarray(before) != np.asarray(after))) == want_change, c.conseq_command
  enc = jax.jit(lambda pp, im, pr: policy.encode_observation(cfg, pp, im, pr))
  obs = jax.jit(lambda pp, c, o, tk, tm, st: cache_lib.observe(cfg, pp, c, o, tk, tm, st, "exact"))
  com = jax.jit(lambda pp, c, x, o: cache_lib.commit(cfg, pp, c, x, o))
  vel = jax.jit(lambda pp, c, x, t: cache_lib.velocity(cfg, pp, c, x, t))
  packed = jax.jit(lambda pp, b, x, t: policy.predict_velocity(cfg, pp, b, x, t))
  c = cache_lib.reset(cfg, 2)
  for i in range(K + 2):
    c = obs(p, c, enc(p, ep["images"][i], ep["proprio"][i]), ep["tokens"], ep["token_mask"],
            np.full((2,), i * cfg.chunk, np.int32))
    batch = _packed_batch(cfg, ep, i)
    x = np.zeros(batch.actions.shape, np.float32)
    x[:, -1] = ep["noise"]
    t = np.broadcast_to(ep["t"][:, None], (2, K)).copy()
    np.testing.assert_allclose(np.asarray(vel(p, c, ep["noise"], ep["t"])),
                               np.asarray(packed(p, batch, x, t))[:, -1], atol=1e-5, err_msg=f"step {i}")
    c = com(p, c, ep["actions"][i], enc(p, ep["images"][i + 1], ep["proprio"][i + 1]))


@pytest.mark.slow
def test_splash_backend_in_the_model(params):
  """attention='splash' (TPU kernel, interpret mode here) gives the xla backend's packed
  velocities, with invalid frames, and its cached velocities after observe/commit, with
  one eviction (every decode call site passes its static layout)."""
  sp = CFG.replace(attention="splash")
  ep = _episode(CFG, K + 1)
  batch = _packed_batch(CFG, ep, 1)               # frame 0 invalid: the episode starts at step 0
  assert not np.asarray(batch.frame_valid).all()
  x = np.asarray(jax.random.normal(jax.random.key(3), batch.actions.shape))
  t = np.full(batch.frame_valid.shape, 0.4, np.float32)
  vel = lambda cfg: jax.jit(lambda p, b, x, t: policy.predict_velocity(cfg, p, b, x, t))
  np.testing.assert_allclose(vel(sp)(params, batch, x, t), vel(CFG)(params, batch, x, t), atol=1e-5)

  def rollout(cfg):
    @jax.jit
    def run(p):
      c = cache_lib.reset(cfg, 2)
      out = []
      for i in range(K + 1):                      # K+1 observations: one eviction
        tok = policy.encode_observation(cfg, p, ep["images"][i], ep["proprio"][i])
        c = cache_lib.observe(cfg, p, c, tok, ep["tokens"], ep["token_mask"],
                              np.full((2,), i * cfg.chunk, np.int32), "exact")
        out.append(cache_lib.velocity(cfg, p, c, ep["noise"], ep["t"]))
        nxt = policy.encode_observation(cfg, p, ep["images"][i + 1], ep["proprio"][i + 1])
        c = cache_lib.commit(cfg, p, c, ep["actions"][i], nxt)
      return jnp.stack(out)
    return run(params)

  np.testing.assert_allclose(rollout(sp), rollout(CFG), atol=1e-5)


@pytest.mark.slow
def test_pallas_backend_in_the_model(params):
  """attention='pallas' (interpret mode here), with the kernel's plan built once per
  decode call and shared by every layer, gives the xla backend's loss and gradients
  through the layer scan with remat, on a batch with an invalid frame; with the
  training prefix padded (``pad_prefix_to``) as well, since PAD tokens change nothing."""
  ep = _episode(CFG, K + 1)
  batch = _packed_batch(CFG, ep, 1)
  assert not np.asarray(batch.frame_valid).all()

  def loss_and_grads(cfg):
    fn = jax.jit(jax.value_and_grad(lambda p: policy.loss(cfg, p, batch, jax.random.key(4))[0]))
    return fn(params)

  ref = loss_and_grads(CFG.replace(remat=True))
  padded = CFG.replace(remat=True, attention="pallas", pad_prefix_to=16)
  assert layout_lib.make_layout(padded).prefix_padding > 0
  got = loss_and_grads(padded)
  np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)
  for g, r in zip(jax.tree.leaves(got[1]), jax.tree.leaves(ref[1])):
    np.testing.assert_allclose(g, r, atol=2e-5, rtol=2e-4)
  # Tiles from the config (``attention_blocks``), not the head dim's defaults: same loss.
  tiles = CFG.replace(attention="pallas", attention_blocks="BlockSizes(block_q=16, block_k=32, "
                      "block_q_dq=16, block_k_dq=16, block_q_dkv=16, block_k_dkv=32)")
  loss = jax.jit(lambda p: policy.loss(tiles, p, batch, jax.random.key(4))[0])(params)
  np.testing.assert_allclose(loss, ref[0], rtol=1e-5)


def test_pallas_plan_is_built_once_per_decode_call(params, monkeypatch):
  """The kernel's plan (sorts and searches over the layouts) is built once per decoder
  call, not once per layer: with scan_layers off, tracing one forward builds one plan."""
  from reflective_jax.kernels import block_sparse
  calls = []
  real = block_sparse.make_plan
  monkeypatch.setattr(block_sparse, "make_plan", lambda *a, **kw: calls.append(1) or real(*a, **kw))
  cfg = CFG.replace(attention="pallas", scan_layers=False)
  assert cfg.depth > 1
  batch = _packed_batch(CFG, _episode(CFG, K + 1), 1)
  x = jnp.zeros(batch.actions.shape)
  t = jnp.full(batch.frame_valid.shape, 0.5)
  jax.eval_shape(lambda p: policy.predict_velocity(cfg, p, batch, x, t), params)
  assert len(calls) == 1


def test_act_builds_the_plan_once_for_all_denoising_steps(params, monkeypatch):
  """act's query layout depends on the cache only, so the mask (here: the kernel's plan) is
  built once per act, not once per Euler step (steps unrolled, so each would trace one)."""
  from reflective_jax.kernels import block_sparse
  calls = []
  real = block_sparse.make_plan
  monkeypatch.setattr(block_sparse, "make_plan", lambda *a, **kw: calls.append(1) or real(*a, **kw))
  cfg = CFG.replace(attention="pallas")
  noise = jnp.zeros((1, cfg.chunk, cfg.action_dim))
  jax.eval_shape(lambda p: cache_lib.act(cfg, p, cache_lib.reset(cfg, 1), noise, 3, unroll=True), params)
  assert len(calls) == 1


@pytest.mark.slow
def test_split_cache_attention_gives_the_same_cache_and_actions(params, cache_fns):
  """``split_cache_attention`` (cache keys and new keys as two parts under one softmax)
  leaves advance's cache and act's actions as concatenating them does, through an
  eviction; and the parts helper equals dense attention on random inputs, PAD rows too."""
  ks = jax.random.split(jax.random.key(7), 3)
  q = jax.random.normal(ks[0], (2, 5, 4, 8))
  k = jax.random.normal(ks[1], (2, 9, 2, 8))
  v = jax.random.normal(ks[2], (2, 9, 2, 8))
  mask = jax.random.bernoulli(jax.random.key(8), 0.5, (2, 5, 9)).at[1, 2].set(False)
  np.testing.assert_allclose(
      attention.dense_attention_parts(q, [(k[:, :6], v[:, :6], mask[..., :6]),
                                          (k[:, 6:], v[:, 6:], mask[..., 6:])]),
      attention.dense_attention(q, k, v, mask), atol=1e-5)
  split = CFG.replace(split_cache_attention=True)
  ep = _episode(CFG, K + 1)

  def run(cfg):
    @jax.jit
    def go(p):
      c = cache_lib.reset(cfg, 2)
      acts = []
      for i in range(K + 1):                      # K+1 frames: one eviction
        tok = policy.encode_observation(cfg, p, ep["images"][i], ep["proprio"][i])
        c = cache_lib.advance(cfg, p, c, ep["actions"][max(i - 1, 0)], jnp.full((2,), i > 0), tok,
                              ep["tokens"], ep["token_mask"], np.full((2,), i * cfg.chunk, np.int32))
        acts.append(cache_lib.act(cfg, p, c, ep["noise"], num_steps=2))
      return c, jnp.stack(acts)
    return go(params)

  (c_split, a_split), (c_ref, a_ref) = run(split), run(CFG)
  np.testing.assert_allclose(np.asarray(c_split.k), np.asarray(c_ref.k), atol=1e-5)
  np.testing.assert_allclose(np.asarray(a_split), np.asarray(a_ref), atol=1e-5)


@pytest.mark.slow
def test_attention_saveable_remat_runs_the_kernel_forward_once(params):
  """remat_policy='attention_saveable' keeps the block-sparse kernel's residuals: after
  XLA's dead-code elimination the gradient runs the forward kernel once per layer
  (nothing_saveable: twice, the recomputation), with the same gradients;
  'attention_q_saveable' keeps the kernel's queries too, so the gradient has fewer
  matmuls (no query projection recomputed), and 'attention_mlp_saveable' the MLPs' gate
  and up projections as well (fewer still); other backends refuse all three policies."""
  batch = _packed_batch(CFG, _episode(CFG, K + 1), 1)
  grads, fwd_loops, dots = {}, {}, {}
  named = ("attention_saveable", "attention_q_saveable", "attention_mlp_saveable")
  for pol in ("nothing_saveable", *named):
    cfg = CFG.replace(remat=True, attention="pallas", remat_policy=pol)
    fn = jax.jit(jax.grad(lambda p, c=cfg: policy.loss(c, p, batch, jax.random.key(4))[0]))
    compiled = fn.lower(params).compile()
    # Interpret mode lowers each kernel to while loops named after it in their metadata.
    fwd_loops[pol] = sum(" while(" in line and "block_sparse_fwd" in line
                         for line in compiled.as_text().splitlines())
    dots[pol] = sum(" dot(" in line for line in compiled.as_text().splitlines())
    grads[pol] = compiled(params)
  assert fwd_loops["nothing_saveable"] == 2 * fwd_loops["attention_saveable"] > 0, fwd_loops
  assert fwd_loops["attention_q_saveable"] == fwd_loops["attention_saveable"], fwd_loops
  assert fwd_loops["attention_mlp_saveable"] == fwd_loops["attention_saveable"], fwd_loops
  assert dots["attention_mlp_saveable"] < dots["attention_q_saveable"] < dots["attention_saveable"], dots
  for pol in named:
    for g, r in zip(jax.tree.leaves(grads[pol]), jax.tree.leaves(grads["nothing_saveable"])):
      np.testing.assert_allclose(g, r, atol=1e-6, rtol=1e-5)
  for pol in named:
    with pytest.raises(ValueError, match=f"{pol}.*set attention='pallas'"):
      CFG.replace(remat=True, remat_policy=pol)


def _kernel_forwards(compiled) -> int:
  """Forward-kernel loops in a compiled program (interpret mode lowers each kernel to
  while loops named after it in their metadata)."""
  return sum(" while(" in line and "block_sparse_fwd" in line
             for line in compiled.as_text().splitlines())


@pytest.mark.slow
def test_explicit_layer_loop_is_the_remat_scan():
  """``layer_loop='explicit'`` (``model.layer_loop``) gives the loss and gradients of the
  scan under remat policy 'attention_q_saveable', with and without layers keeping their
  prefix gate/up, on a 3-layer model (a plain scan, a kept scan and the last layer); its
  backward runs no forward kernel for the scanned layers (the saved arrays are replayed;
  only the last layer is recomputed), and a kept layer's backward two GEMMs fewer (its
  gate and up are read, not recomputed)."""
  cfg0 = CFG.replace(depth=3, remat=True, attention="pallas", remat_policy="attention_q_saveable")
  p0 = policy.init(cfg0, jax.random.key(0))
  batch = _packed_batch(cfg0, _episode(cfg0, K + 1), 1)
  out, fwd_loops, dots = {}, {}, {}
  for name, over in [("scan", {}), ("explicit", dict(layer_loop="explicit")),
                     ("keep1", dict(layer_loop="explicit", keep_mlp_layers=1)),
                     ("keep2", dict(layer_loop="explicit", keep_mlp_layers=2))]:
    cfg = cfg0.replace(**over)
    loss = lambda p, c=cfg: policy.loss(c, p, batch, jax.random.key(4))[0]
    compiled = jax.jit(jax.value_and_grad(loss)).lower(p0).compile()
    fwd_loops[name] = (_kernel_forwards(compiled), _kernel_forwards(jax.jit(loss).lower(p0).compile()))
    dots[name] = sum(" dot(" in line for line in compiled.as_text().splitlines())
    out[name] = compiled(p0)
  for name in ("explicit", "keep1", "keep2"):
    assert float(out[name][0]) == pytest.approx(float(out["scan"][0]), rel=1e-6)
    for g, r in zip(jax.tree.leaves(out[name][1]), jax.tree.leaves(out["scan"][1])):
      np.testing.assert_allclose(g, r, atol=1e-6, rtol=1e-5)
  # The forward: one kernel per scan and the last layer's; the gradient adds one, the
  # last layer's recomputation. (The scan's gradient reads its kernel's saved arrays.)
  per_kernel = fwd_loops["scan"][1]
  assert fwd_loops["scan"][0] == per_kernel > 0
  assert fwd_loops["explicit"] == (3 * per_kernel, 2 * per_kernel), fwd_loops
  assert fwd_loops["keep1"] == (4 * per_kernel, 3 * per_kernel), fwd_loops
  assert fwd_loops["keep2"] == (3 * per_kernel, 2 * per_kernel), fwd_loops   # no plain scan
  assert dots["keep2"] == dots["explicit"] - 2, dots   # the same loops; kept: no gate/up GEMMs


@pytest.mark.gpu
def test_gpu_explicit_layer_loop_matches_the_scan():
  """On the GPU, in bf16 at a ``small``-shaped model (E=64, 8 query heads over 1 KV head,
  3 layers, the last keeping its gate and up): the explicit loop's loss and every
  weight's gradient against the remat scan's, within bf16 rounding of two differently
  fused programs."""
  cfg0 = configs.get_config("small", depth=3, context_frames=K, max_lang_tokens=6, image_size=32,
                            patch_size=16, remat=True, attention="pallas",
                            remat_policy="attention_q_saveable")
  p0 = policy.init(cfg0, jax.random.key(0))
  batch = _packed_batch(cfg0, _episode(cfg0, K + 1), 1)
  out = {}
  for name, over in [("scan", {}), ("explicit", dict(layer_loop="explicit", keep_mlp_layers=1))]:
    cfg = cfg0.replace(**over)
    out[name] = jax.jit(jax.value_and_grad(
        lambda p, c=cfg: policy.loss(c, p, batch, jax.random.key(4))[0]))(p0)
  assert float(out["explicit"][0]) == pytest.approx(float(out["scan"][0]), rel=1e-2)
  for g, r in zip(jax.tree.leaves(out["explicit"][1]), jax.tree.leaves(out["scan"][1])):
    g, r = np.asarray(g, np.float32), np.asarray(r, np.float32)
    err = float(np.linalg.norm(g - r) / (np.linalg.norm(r) + 1e-30))
    assert err < 3e-2 and np.isfinite(g).all(), err


def test_explicit_layer_loop_refuses_what_it_does_not_keep():
  """``layer_loop='explicit'`` keeps what 'attention_q_saveable' keeps around the pallas
  kernel, so other settings fail at config time naming the fix; ``keep_mlp_layers``
  needs it and a value below ``depth``."""
  with pytest.raises(ValueError, match="layer_loop='explicit'.*attention_q_saveable"):
    CFG.replace(layer_loop="explicit", remat=True, attention="pallas")
  with pytest.raises(ValueError, match="layer_loop='scan'"):
    CFG.replace(layer_loop="explicit")
  with pytest.raises(ValueError, match="keep_mlp_layers=1 needs layer_loop='explicit'"):
    CFG.replace(keep_mlp_layers=1)
  ok = dict(layer_loop="explicit", remat=True, attention="pallas",
            remat_policy="attention_q_saveable")
  with pytest.raises(ValueError, match=r"keep_mlp_layers=2 .*\[0, depth - 1 = 1\]"):
    CFG.replace(keep_mlp_layers=2, **ok)
  with pytest.raises(ValueError, match="layer_loop='fast'; valid"):
    CFG.replace(layer_loop="fast")
  assert CFG.replace(keep_mlp_layers=1, **ok).keep_mlp_layers == 1


# ----------------------------------------------------------------------------- ViT attention


def _vit_cfg(vit_attention: str, dtype: str = "float32"):
  # Two heads of 72 dims (So400m's head width), 16 patches per image.
  return configs.get_config("tiny", image_size=32, patch_size=8, vit_width=144, vit_heads=2,
                            vit_mlp_dim=96, vit_depth=2, dtype=dtype, vit_attention=vit_attention)


def _vit_out_and_grads(cfg, images, cot):
  """The encoded tokens of ``images`` and the weights' gradient of <tokens, cot>."""
  p = params_lib.init_params(vision.vit_spec(cfg), jax.random.key(0))
  out, vjp = jax.vjp(jax.jit(lambda p_: vision.encode_images(cfg, p_, images)), p)
  return out, vjp(cot.astype(out.dtype))[0]


def test_vit_full_attention_is_unmasked_dense_attention_and_cudnn_refuses_cpu():
  """``full_attention``'s "xla" form equals dense attention with every key allowed; a bad
  ``vit_attention`` name fails at config time, and "cudnn" off a GPU with the field named."""
  ks = jax.random.split(jax.random.key(1), 3)
  q, k, v = (jax.random.normal(key, (2, 6, 2, 8)) for key in ks)
  want = attention.dense_attention(q, k, v, jnp.ones((2, 6, 6), bool))
  np.testing.assert_allclose(attention.full_attention(q, k, v), want, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match="vit_attention='flash'"):
    _vit_cfg("flash")
  with pytest.raises(ValueError, match="unknown backend 'flash'; valid: \\('xla', 'cudnn'\\)"):
    attention.full_attention(q, k, v, "flash")
  if jax.default_backend() != "gpu":
    images = jnp.zeros((1, len(CFG.cameras), 32, 32, 3), jnp.uint8)
    with pytest.raises(ValueError, match="vit_attention='cudnn' needs a GPU"):
      _vit_out_and_grads(_vit_cfg("cudnn", "bfloat16"), images, jnp.zeros((1, 1, 1)))


@pytest.mark.gpu
def test_gpu_vit_cudnn_attention_matches_xla():
  """The ViT with cuDNN's fused attention against its XLA attention (bf16, head dim 72):
  the encoded tokens and every weight's gradient."""
  images = jax.random.randint(jax.random.key(2), (3, len(CFG.cameras), 32, 32, 3), 0, 256
                              ).astype(jnp.uint8)
  n_tokens = len(CFG.cameras) * 16
  cot = jax.random.normal(jax.random.key(3), (3, n_tokens, CFG.width))
  (out_c, g_c), (out_x, g_x) = (_vit_out_and_grads(_vit_cfg(b, "bfloat16"), images, cot)
                                for b in ("cudnn", "xla"))
  for a, b in zip([out_c, *jax.tree.leaves(g_c)], [out_x, *jax.tree.leaves(g_x)]):
    a, b = a.astype(jnp.float32), b.astype(jnp.float32)
    err = float(jnp.linalg.norm(a - b) / (jnp.linalg.norm(b) + 1e-30))
    assert err < 3e-2 and bool(jnp.all(jnp.isfinite(a))), err

