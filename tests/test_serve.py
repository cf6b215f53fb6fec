"""Serving: the openpi wire encoding, observation mapping, episode logic, and a server on a
free local port (tiny config, a run directory written by the trainer's checkpointer)
driven by openpi-client (when installed) and by the project's client: two interleaved
sessions each equal their own in-process rollout, served = in-process MJX episodes,
every bad input refused without disturbing other sessions."""

import threading
import time
import urllib.request

import reflective_jax  # noqa: F401
import jax
import msgpack
import numpy as np
import pytest
from websockets.sync import client as ws_client

from reflective_jax import cli
from reflective_jax.data import stats as stats_lib
from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import get_config
from reflective_jax.serve import client as client_lib
from reflective_jax.serve import protocol, server, sessions
from reflective_jax.train import checkpoint as ckpt_lib
from reflective_jax.train import config as config_lib
from reflective_jax.train import inputs, mesh as mesh_lib, step as step_lib
from reflective_jax.train.config import TrainConfig

pytestmark = pytest.mark.filterwarnings(   # openpi-client 0.1.2 connects without a context manager
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

MODEL = get_config("tiny", image_size=32, patch_size=16, context_frames=3, num_denoise_steps=2,
                   max_lang_tokens=8)
SPEC = protocol.ObservationSpec.from_config(MODEL)
MAX_FRAME_MB = 0.05          # two 32x32 images fit; a 200x200 one does not


def _norm():
  lo = np.array([-0.05, -0.05, 0.27, -0.05, -0.05, -0.05, 0.4], np.float32)
  hi = np.array([0.05, 0.05, 0.33, 0.05, 0.05, 0.05, 0.6], np.float32)
  d = stats_lib.DimStats((lo + hi) / 2, (hi - lo) / 4, lo, hi)
  return stats_lib.NormStats(d, d)


def write_run_dir(run_dir: str) -> None:
  """A run directory as the trainer writes it (config, norm stats, an orbax checkpoint of
  a fresh train state), without spending time on gradient steps."""
  cfg = TrainConfig(name="serve_test", model=MODEL, data=DataConfig(path="", batch_size=1),
                    mesh=(1, 1), run_dir=run_dir, progress=False)
  mesh = mesh_lib.make_mesh(cfg.mesh)
  tx = step_lib.make_optimizer(cfg)
  state = step_lib.init_state(cfg, mesh, tx)
  ckpt_lib.prepare_run_dir(run_dir, resume=False, overwrite=False)
  cfg_dict = config_lib.to_dict(cfg)
  ckpt_lib.write_run_files(run_dir, cfg_dict, _norm())
  with ckpt_lib.Checkpointer(run_dir, async_save=False) as ckpt:
    ckpt.save(1, state, inputs.SyntheticIterator(MODEL, 1, 0, 0), cfg_dict, _norm())


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
  run_dir = str(tmp_path_factory.mktemp("serve") / "run")
  write_run_dir(run_dir)
  return server.load_policy(run_dir)


@pytest.fixture(scope="module")
def server_running(policy):
  srv = server.PolicyServer(policy, max_sessions=2, batch_window_ms=200, max_frame_mb=MAX_FRAME_MB)
  with server.Running(srv) as r:
    yield r


def _wait_for_free_slots(srv, n: int, timeout_s: float = 10.0) -> None:
  """Closed sessions free their slots shortly after the client's close returns."""
  deadline = time.time() + timeout_s
  while srv.pool.free_slots < n and time.time() < deadline:
    time.sleep(0.02)
  assert srv.pool.free_slots == n


@pytest.fixture
def running(server_running):
  """The module's server with every slot free (the previous test's sessions closed)."""
  _wait_for_free_slots(server_running.server, 2)
  return server_running


def _frames(seed: int, n: int, libero: bool, size=(32, 32)):
  """n random observations in one of the two key layouts."""
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(n):
    cams = [rng.integers(0, 256, size + (3,), dtype=np.uint8) for _ in SPEC.cameras]
    prop = (rng.normal(size=7) * 0.02).astype(np.float32)
    keys = (list(protocol.LIBERO_CAMERAS) + [protocol.LIBERO_STATE] if libero
            else list(SPEC.cameras) + ["proprio"])
    out.append(dict(zip(keys, cams + [prop])))
  return out


class Reference:
  """The policy's own init_state / act / commit, jitted, as the in-process rollout runs
  them for one episode: chunk t's noise is fold_in(episode key, t)."""

  def __init__(self, policy):
    self.policy = policy
    self._first = jax.jit(lambda prep, obs, key: policy.act(policy.init_state(prep, obs, None),
                                                            obs, None, key))
    self._next = jax.jit(lambda state, a, obs, key: policy.act(policy.commit(state, a, obs),
                                                               obs, None, key))

  def episode(self, prompt: str, frames, seed: int):
    prep = {k: v[0] for k, v in self.policy.prepare([prompt]).items() if k != "truncated"}
    key = jax.random.key(seed)
    out, state, a = [], None, None
    for t, f in enumerate(frames):
      p = protocol.parse_observation(f, SPEC)
      obs = {c: p.images[i] for i, c in enumerate(SPEC.cameras)}
      obs.update(proprio=p.proprio, step=np.int32(t * MODEL.chunk))
      k = jax.random.fold_in(key, t)
      a, state = self._first(prep, obs, k) if t == 0 else self._next(state, a, obs, k)
      out.append(np.asarray(a))
    return np.stack(out)


@pytest.fixture(scope="module")
def reference(policy):
  return Reference(policy)


# ----------------------------------------------------------------------------- encoding
def test_encoding_is_openpis_msgpack_numpy():
  a = np.arange(6, dtype=np.float32).reshape(2, 3)
  obj = {"a": a, "s": np.int64(3), "prompt": "pick"}
  documented = msgpack.packb({"a": {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4",
                                    b"shape": [2, 3]},
                              "s": {b"__npgeneric__": True, b"data": 3, b"dtype": "<i8"},
                              "prompt": "pick"})
  assert protocol.packb(obj) == documented
  back = protocol.unpackb(documented)
  np.testing.assert_array_equal(back["a"], a)
  assert back["a"].dtype == np.float32 and back["s"] == np.int64(3) and back["prompt"] == "pick"
  with pytest.raises(ValueError, match="object"):
    protocol.packb({"x": np.array([None], object)})
  try:
    from openpi_client import msgpack_numpy
  except ImportError:
    return
  assert msgpack_numpy.packb(obj) == protocol.packb(obj)
  np.testing.assert_array_equal(msgpack_numpy.unpackb(protocol.packb(obj))["a"], a)


# ----------------------------------------------------------------------------- observations
def test_observation_layouts_resize_and_refusals():
  f = _frames(0, 1, libero=False)[0]
  mine = protocol.parse_observation({**f, "prompt": "pick"}, SPEC)
  libero = protocol.parse_observation({"observation/image": f["third_person"],
                                       "observation/wrist_image": f["wrist"],
                                       "observation/state": f["proprio"].astype(np.float64),
                                       "prompt": "pick"}, SPEC)
  np.testing.assert_array_equal(mine.images, libero.images)
  np.testing.assert_array_equal(mine.proprio, libero.proprio)
  assert mine.images.shape == (2, 32, 32, 3) and mine.prompt == "pick" and mine.step is None

  # Any size, resized with padding (aspect kept, black borders); CHW accepted.
  wide = np.full((40, 80, 3), 200, np.uint8)
  out = protocol.resize_with_pad(wide, 32)
  assert out.shape == (32, 32, 3) and (out[:8] == 0).all() and (out[-8:] == 0).all()
  assert (out[8:24] == 200).all()
  chw = protocol.parse_observation({**f, "wrist": np.moveaxis(wide, -1, 0)}, SPEC)
  np.testing.assert_array_equal(chw.images[1], out)

  bad = [({**f, "observation/images": f["wrist"]}, "observation/images: unknown key"),
         ({k: v for k, v in f.items() if k != "wrist"}, "wrist: missing"),
         ({**f, "wrist": f["wrist"].astype(np.float32)}, "wrist: expected dtype uint8"),
         ({**f, "wrist": f["wrist"][..., :2]}, r"wrist: expected shape uint8\[H, W, 3\]"),
         ({**f, "proprio": np.zeros(8, np.float32)}, r"proprio: expected float32\[7\].*got float32\[8\]"),
         ({**f, "proprio": "up"}, r"proprio: expected float32\[7\]"),
         ({**f, "proprio": np.full(7, np.nan, np.float32)}, "proprio: expected finite"),
         ({**f, "observation/state": f["proprio"]}, "observation/state: given twice"),
         ({**f, "prompt": 3}, "prompt: expected a str"),
         ({**f, "episode_start": "yes"}, "episode_start: expected a bool"),
         ({**f, "step": -1}, "step: expected an int >= 0"),
         ({**f, "seed": 1.5}, "seed: expected an int or uint32"),
         ([1, 2], "observation: expected a dict")]
  for raw, match in bad:
    with pytest.raises(protocol.ObservationError, match=match):
      protocol.parse_observation(raw, SPEC)
  meta = SPEC.metadata()
  assert meta["action_horizon"] == 10 and meta["action_dim"] == 7 and meta["image_size"] == [32, 32]
  assert meta["cameras"] == ["third_person", "wrist"] and meta["context_frames"] == 3
  assert meta["protocol_version"] == protocol.PROTOCOL_VERSION and meta["max_prompt_tokens"] == 8


def test_episode_plan_prompt_step_and_seed():
  tok = sessions.Tokenize("builtin", MODEL.vocab_size, MODEL.max_lang_tokens)
  key = sessions.key_data(7)
  f = _frames(1, 1, libero=True)[0]
  obs = lambda **kw: protocol.parse_observation({**f, **kw}, SPEC)
  ep = sessions.EpisodeState()
  with pytest.raises(protocol.ObservationError, match="prompt: missing"):
    sessions.plan(ep, obs(), 0, SPEC, tok, key)
  with pytest.raises(protocol.ObservationError, match="prompt: expected at most 8 tokens.*got 10"):
    sessions.plan(ep, obs(prompt="pick up the red cube and put it in bowl"), 0, SPEC, tok, key)
  req, ep = sessions.plan(ep, obs(prompt="pick the red cube"), 3, SPEC, tok, key)
  assert req.start and req.slot == 3 and req.step == 0 and req.chunk_index == 0
  np.testing.assert_array_equal(req.key_data, key)
  req, ep2 = sessions.plan(ep, obs(), 3, SPEC, tok, key)                      # prompt omitted
  assert not req.start and req.step == 10 and req.chunk_index == 1 and ep2.chunks == 2
  req, _ = sessions.plan(ep2, obs(prompt="pick the red cube", step=17), 3, SPEC, tok, key)
  assert not req.start and req.step == 17
  with pytest.raises(protocol.ObservationError, match="prompt: expected 'pick the red cube'"):
    sessions.plan(ep2, obs(prompt="push the cube"), 3, SPEC, tok, key)
  req, ep3 = sessions.plan(ep2, obs(prompt="push the cube", episode_start=True, seed=5), 3, SPEC,
                           tok, key)
  assert req.start and req.step == 0 and ep3.prompt == "push the cube" and ep3.chunks == 1
  np.testing.assert_array_equal(req.key_data, sessions.key_data(5))
  with pytest.raises(protocol.ObservationError, match=r"seed: expected uint32\[2\]"):
    sessions.plan(ep2, obs(prompt="a", episode_start=True, seed=np.zeros(3, np.uint32)), 3, SPEC,
                  tok, key)
  assert sessions.buckets(5) == (1, 2, 4, 5) and sessions.buckets(1) == (1,)
  assert sessions.buckets(64, (8, 1)) == (1, 8, 64)
  with pytest.raises(ValueError, match=r"--batch-sizes \[0, 9\] must lie in \[1, --max-batch=8\]"):
    sessions.buckets(8, (0, 9))


# ----------------------------------------------------------------------------- the server
def _openpi_or_own(uri):
  try:
    from openpi_client import websocket_client_policy
  except ImportError:
    return client_lib.Client(uri)
  return websocket_client_policy.WebsocketClientPolicy(uri)


def _close(c):
  c._ws.close() if hasattr(c, "_ws") else c.close()


@pytest.mark.slow
def test_two_interleaved_sessions_each_equal_their_own_rollout(running, reference):
  """Session A (openpi-client, LIBERO keys) and B (project keys) interleave chunk by chunk,
  alone and concurrently (one batched step); B then starts a new episode on the same
  connection. Every reply equals the in-process episode of that session alone."""
  a_frames, b_frames = _frames(10, 4, libero=True), _frames(11, 6, libero=False)
  want_a = reference.episode("pick the red cube", a_frames, seed=1)
  want_b = reference.episode("push the blue cube", b_frames[:3], seed=2)
  want_b2 = reference.episode("stack the cube", b_frames[3:], seed=3)
  a, b = _openpi_or_own(running.uri), client_lib.Client(running.uri)
  try:
    meta = a.get_server_metadata()
    assert meta["action_horizon"] == MODEL.chunk and meta["context_frames"] == 3
    assert meta["libero_keys"]["observation/image"] == "third_person"
    got_a, got_b, batch_sizes = [], [], []

    def infer(c, frame, out):
      r = c.infer(frame)
      assert r["actions"].dtype == np.float32 and r["actions"].shape == (MODEL.chunk, 7)
      assert {"infer_ms", "queue_ms", "batch_size"} <= set(r["server_timing"])
      out.append(r["actions"])
      batch_sizes.append(r["server_timing"]["batch_size"])

    infer(a, {**a_frames[0], "prompt": "pick the red cube", "seed": 1}, got_a)
    infer(b, {**b_frames[0], "prompt": "push the blue cube", "seed": 2}, got_b)
    infer(b, b_frames[1], got_b)
    infer(a, {**a_frames[1], "prompt": "pick the red cube"}, got_a)
    threads = [threading.Thread(target=infer, args=(a, a_frames[2], got_a)),
               threading.Thread(target=infer, args=(b, b_frames[2], got_b))]
    running.server.batcher.window_s = 10.0   # the first to arrive waits for the other (a loaded CPU)
    try:
      for t in threads:
        t.start()
      for t in threads:
        t.join()
    finally:
      running.server.batcher.window_s = 0.2
    assert batch_sizes[-2:] == [2, 2]                       # served together in one step
    infer(b, {**b_frames[3], "prompt": "stack the cube", "episode_start": True, "seed": 3}, got_b)
    infer(a, a_frames[3], got_a)
    for f in b_frames[4:]:
      infer(b, f, got_b)
  finally:
    _close(a), b.close()
  np.testing.assert_allclose(np.stack(got_a), want_a, atol=1e-5)
  np.testing.assert_allclose(np.stack(got_b[:3]), want_b, atol=1e-5)
  np.testing.assert_allclose(np.stack(got_b[3:]), want_b2, atol=1e-5)
  # The actions are de-normalised: inside the training statistics' range, not [-1, 1].
  assert np.abs(np.stack(got_a)[..., 2] - 0.3).max() < 0.1
  # Every batch size was compiled before the port opened; serving compiled nothing more.
  pool = running.server.pool
  assert running.server.warmed_up and pool._step._cache_size() == len(pool.buckets) == 2


@pytest.mark.slow
def test_bad_input_refused_others_keep_their_context(running, reference):
  frames_a, frames_b = _frames(20, 3, libero=True, size=(48, 64)), _frames(21, 3, libero=False)
  want_a = reference.episode("pick the red cube", frames_a, seed=4)
  want_b = reference.episode("push the blue cube", frames_b, seed=5)
  a, b = client_lib.Client(running.uri), client_lib.Client(running.uri)
  got_a = [a.infer({**frames_a[0], "prompt": "pick the red cube", "seed": 4})["actions"]]
  got_b = [b.infer({**frames_b[0], "prompt": "push the blue cube", "seed": 5})["actions"]]

  # A third session while both slots are taken: refused, named, the connection closed.
  c = client_lib.Client(running.uri)
  with pytest.raises(client_lib.ServerError, match="server full.*2 sessions"):
    c.receive()
  c.close()

  f = frames_b[1]
  bad = [({**f, "camera": f["wrist"]}, b"", "camera: unknown key"),
         ({**f, "wrist": f["wrist"].astype(np.int16)}, b"", "wrist: expected dtype uint8"),
         ({**f, "wrist": f["wrist"][None]}, b"", r"wrist: expected shape uint8\[H, W, 3\]"),
         ({**f, "proprio": np.zeros(8, np.float32)}, b"", r"proprio: expected float32\[7\]"),
         ({**f, "prompt": "push the cube"}, b"", "prompt: expected 'push the blue cube'"),
         ({**f, "prompt": "stack the big red cube onto the small blue one", "episode_start": True},
          b"", "prompt: expected at most 8 tokens"),
         (None, b"\xc1\x00garbage", "frame: expected msgpack-numpy"),
         (None, "hello", "frame: expected a binary msgpack-numpy observation"),
         ({**f, "wrist": np.zeros((200, 200, 3), np.uint8)}, b"", "frame: expected at most 52428 bytes")]
  for obs, raw, match in bad:
    b.ws.send(raw if obs is None else protocol.packb(obs))
    with pytest.raises(client_lib.ServerError, match=match):
      b.receive()
    # ...while A keeps being served (its own context) between B's failures.
  got_a.append(a.infer(frames_a[1])["actions"])

  got_b.append(b.infer(frames_b[1])["actions"])        # B's context survived every refusal
  got_b.append(b.infer(frames_b[2])["actions"])
  b.close()
  # A client that vanishes mid-call: the step runs, the reply has nowhere to go, the slot
  # is freed; the server keeps serving.
  v = ws_client.connect(running.uri, compression=None, max_size=None, legacy=True)
  v.recv()
  v.send(protocol.packb({**frames_b[0], "prompt": "push"}))
  v.close()                                             # gone before the reply
  got_a.append(a.infer(frames_a[2])["actions"])
  a.close()
  np.testing.assert_allclose(np.stack(got_a), want_a, atol=1e-5)
  np.testing.assert_allclose(np.stack(got_b), want_b, atol=1e-5)
  _wait_for_free_slots(running.server, 2)
  with client_lib.Client(running.uri) as d:                # still serving
    assert d.infer({**frames_a[0], "prompt": "pick"})["actions"].shape == (MODEL.chunk, 7)


def test_run_metadata_names_the_cache_backends(policy):
  """On this CPU "fastest" keeps the checkpoint's backends; the metadata says which run."""
  meta = server.run_metadata(policy, "runs/x", "fastest", 1)
  assert meta["cache_attention"] == {"act": MODEL.act_backend, "advance": MODEL.advance_backend,
                                     "ring_cache": False}
  frame = protocol.unpackb(protocol.packb(SPEC.metadata(**meta)))     # as the server sends it
  assert frame["cache_backends"] == "fastest" and frame["checkpoint_step"] == 1


def test_bad_server_arguments(policy):
  with pytest.raises(ValueError, match="--max-batch must be in"):
    sessions.SlotPool(policy, 2, 3)
  with pytest.raises(ValueError, match="--max-sessions must be >= 1"):
    sessions.SlotPool(policy, 0)
  with pytest.raises(ValueError, match="--batch-window-ms must be >= 0"):
    server.PolicyServer(policy, batch_window_ms=-1)
  with pytest.raises(ValueError, match="--run-dir is required"):
    server.load_policy("")
  with pytest.raises(ValueError, match="--cache-backends 'nope'; valid: .*'fastest'"):
    server.load_policy("/nonexistent/run", cache_backends="nope")
  with pytest.raises(FileNotFoundError, match="no checkpoints"):
    server.load_policy("/nonexistent/run")
  with pytest.raises(SystemExit, match="reflective-jax serve: error: no checkpoints in"):
    cli.main(["serve", "--run-dir", "/nonexistent/run"])


@pytest.mark.slow
def test_idle_session_is_closed(policy):
  srv = server.PolicyServer(policy, max_sessions=2, idle_timeout_s=0.5)
  with server.Running(srv) as r, client_lib.Client(r.uri) as c:
    with urllib.request.urlopen(f"http://127.0.0.1:{r.port}/healthz", timeout=10) as health:
      assert health.read() == b"OK\n"
    with pytest.raises(client_lib.ServerError, match=r"session: no observation for 0.5 s"):
      c.receive()
    _wait_for_free_slots(srv, 2)


@pytest.mark.slow
def test_served_equals_in_process_on_suite_episodes(running, policy):
  """The same MJX episodes run in-process (``rollout.rollout``, what ``reflective-jax
  eval`` runs) and through the server (``suite_client``: the environment here, one session
  per episode, the episode's noise key sent as its seed): the same actions and outcomes."""
  from reflective_jax.envs import suite as suite_lib
  from reflective_jax.eval import rollout, suites
  from reflective_jax.serve import suite_client
  su = suite_lib.make(MODEL.image_size)
  ev = suites.get_suite("nominal", horizon=20)
  batch = suites.instances(ev, (0, 6), 1)
  served = suite_client.run(running.uri, su, ev, batch)
  local = jax.device_get(rollout.rollout(su, policy, suites.make_episodes(ev, batch, policy), ev.horizon))
  np.testing.assert_array_equal(served.steps, local.steps)
  np.testing.assert_array_equal(served.success, local.success)
  np.testing.assert_allclose(served.actions[:, 0], local.actions[:, 0], atol=1e-5)
  np.testing.assert_allclose(served.actions, local.actions, atol=1e-3)
  assert served.latency_ms.shape == (4,) and (served.latency_ms > 0).all()


@pytest.mark.slow
def test_load_benchmark_rows(running):
  """``benchmarks/serve_load.py``'s load clients against the running server."""
  import importlib.util
  import pathlib
  import sys
  path = pathlib.Path(__file__).parent.parent / "benchmarks" / "serve_load.py"
  spec = importlib.util.spec_from_file_location("benchmarks_serve_load", path)
  script = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = script
  spec.loader.exec_module(script)
  row = script.run_load(running.uri, SPEC, 2, 3)
  assert row["complete"] and row["replies"] == 6 and 1 <= row["mean_batch"] <= 2
  assert 0 < row["p50_ms"] <= row["p99_ms"] and row["steps_per_s"] > 0 and row["step_ms"] > 0
