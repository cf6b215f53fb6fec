"""``reflective-jax serve``: a trained policy behind openpi's websocket protocol, with one
KV-cached context per connection and batched inference across connections.

  reflective-jax serve --run-dir runs/reflective_k8 --port 8000 --max-sessions 16

Any openpi client drives it unmodified::

  from openpi_client import websocket_client_policy
  policy = websocket_client_policy.WebsocketClientPolicy("localhost", 8000)
  actions = policy.infer({"observation/image": img, "observation/wrist_image": wrist,
                          "observation/state": state, "prompt": "put the red cube in the bowl"})["actions"]

The protocol (frames, keys, encoding) is documented in ``reflective_jax.serve.protocol``.
Concurrency: the event loop only parses frames and moves bytes; inference runs on one
worker thread (``Batcher``), which serves every observation that arrived within
``--batch-window-ms`` of the first waiting one (or as soon as every connected session
is waiting) in one compiled step of the ``SlotPool``. Every batch size is compiled before
the port opens, so nothing blocks the loop long enough to miss a websocket ping.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import logging
import sys
import threading
import time

import reflective_jax  # noqa: F401  (XLA flags before jax)
import jax
import websockets
from websockets.asyncio import server as ws_server
from websockets.frames import CloseCode

from reflective_jax.eval import policies
from reflective_jax.model import configs
from reflective_jax.serve import protocol, sessions

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ServeArgs:
  run_dir: str = ""
  """training run directory (RUN/checkpoints) to serve"""
  host: str = "0.0.0.0"
  port: int = 8000
  """TCP port (0 = any free port)"""
  step: int | None = None
  """checkpoint step (default: the latest)"""
  max_sessions: int = 8
  """concurrent connections (one KV cache each); more are refused with an error"""
  max_batch: int = 0
  """sessions per inference step (0 = --max-sessions; 1 = unbatched)"""
  batch_sizes: tuple[int, ...] = ()
  """batch sizes compiled (default 1, 2, 4, ... up to --max-batch; the largest is always
  compiled): fewer start faster, more pad less"""
  batch_window_ms: float = 5.0
  """how long the first waiting observation waits for others to share its step"""
  eviction: str = "fast"
  """KV-cache eviction: fast or exact"""
  cache_backends: str = "fastest"
  """the KV cache's attention backends: fastest (on a GPU, those measured fastest for the
  checkpoint's model preset, ``configs.FASTEST_CACHE_BACKENDS``; elsewhere the
  checkpoint's) or checkpoint (the run config's)"""
  num_denoise_steps: int | None = None
  """Euler steps (default: the model config's)"""
  seed: int = 0
  """denoising noise of sessions that send no seed: fold_in(key(seed), session number)"""
  max_frame_mb: float = 8.0
  """larger observation frames are refused with an error (4x larger ones close the connection)"""
  idle_timeout_s: float = 600.0
  """a session that sends nothing for this long is closed, freeing its slot"""


def load_policy(run_dir: str, step: int | None = None, eviction: str = "fast",
                num_denoise_steps: int | None = None,
                cache_backends: str = "fastest") -> policies.VLAPolicy:
  """The checkpoint's policy, loaded as ``reflective-jax eval`` loads it, its weights laid
  out for inference (``VLAPolicy.create(serving_weights=True)``) and its cache's attention
  backends chosen by ``configs.with_cache_backends(cfg, cache_backends, platform)``."""
  if not run_dir:
    raise ValueError("--run-dir is required: the training run directory to serve")
  if cache_backends not in configs.CACHE_BACKEND_CHOICES:
    raise ValueError(f"--cache-backends {cache_backends!r}; valid: {configs.CACHE_BACKEND_CHOICES}")
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  tcfg, params, norm = checkpoint.load_for_inference(run_dir, step)
  model = configs.with_cache_backends(tcfg.model, cache_backends, jax.default_backend())
  log.info("cache attention: act %s, advance %s, ring cache %s (--cache-backends %s)",
           model.act_backend, model.advance_backend, model.ring_cache, cache_backends)
  return policies.VLAPolicy.from_train_config(dataclasses.replace(tcfg, model=model), params, norm,
                                              eviction=eviction, num_steps=num_denoise_steps,
                                              serving_weights=True)


@dataclasses.dataclass
class _Pending:
  request: sessions.SlotRequest
  future: asyncio.Future
  arrival: float


class Batcher:
  """Collects sessions' requests on the event loop and serves them in pool steps on one
  worker thread."""

  def __init__(self, pool: sessions.SlotPool, window_s: float):
    self.pool, self.window_s = pool, window_s
    self.connected = 0                     # sessions holding a slot (each waits on <= 1 request)
    self._pending: list[_Pending] = []
    self._wakeup: asyncio.Event | None = None
    self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="inference")

  async def submit(self, request: sessions.SlotRequest):
    """(actions f32[C, A], timing dict) for ``request``, once its step has run."""
    fut = asyncio.get_running_loop().create_future()
    self._pending.append(_Pending(request, fut, time.monotonic()))
    self._wakeup.set()
    return await fut

  async def run(self) -> None:
    self._wakeup = asyncio.Event()
    loop = asyncio.get_running_loop()
    while True:
      while not self._pending:
        self._wakeup.clear()
        await self._wakeup.wait()
      deadline = self._pending[0].arrival + self.window_s
      while len(self._pending) < min(self.pool.max_batch, max(self.connected, 1)):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
          break
        self._wakeup.clear()
        try:
          await asyncio.wait_for(self._wakeup.wait(), remaining)
        except TimeoutError:
          break
      batch = self._pending[:self.pool.max_batch]
      del self._pending[:len(batch)]
      t0 = time.monotonic()
      try:
        actions = await loop.run_in_executor(self._executor, self.pool.step,
                                             [p.request for p in batch])
      except Exception as e:  # pylint: disable=broad-except
        log.exception("inference step failed")
        for p in batch:
          if not p.future.done():
            p.future.set_exception(e)
        continue
      infer_ms = (time.monotonic() - t0) * 1e3
      for i, p in enumerate(batch):
        if not p.future.done():
          p.future.set_result((actions[i], {"infer_ms": infer_ms, "queue_ms": (t0 - p.arrival) * 1e3,
                                            "batch_size": len(batch),
                                            "bucket": self.pool.bucket(len(batch))}))

  def close(self) -> None:
    """Stops the worker thread once its current step (if any) is done."""
    self._executor.shutdown(wait=False, cancel_futures=True)


class PolicyServer:
  """The websocket server around one policy. ``warmup`` compiles every pool step; ``serve``
  opens the port (after warmup) and serves until cancelled."""

  def __init__(self, policy: policies.VLAPolicy, *, max_sessions: int = 8, max_batch: int = 0,
               batch_sizes: tuple[int, ...] = (), batch_window_ms: float = 5.0, seed: int = 0, max_frame_mb: float = 8.0,
               idle_timeout_s: float = 600.0, metadata: dict | None = None):
    if batch_window_ms < 0:
      raise ValueError(f"--batch-window-ms must be >= 0, got {batch_window_ms}")
    if max_frame_mb <= 0 or idle_timeout_s <= 0:
      raise ValueError("--max-frame-mb and --idle-timeout-s must be > 0")
    self.policy = policy
    self.spec = protocol.ObservationSpec.from_config(policy.cfg, policy.normalization)
    self.pool = sessions.SlotPool(policy, max_sessions, max_batch or max_sessions, tuple(batch_sizes))
    self.batcher = Batcher(self.pool, batch_window_ms / 1e3)
    self.tokenize = sessions.Tokenize(policy.tokenizer, policy.cfg.vocab_size,
                                      policy.cfg.max_lang_tokens)
    self.max_frame_bytes = int(max_frame_mb * 2 ** 20)
    self.idle_timeout_s = idle_timeout_s
    self.metadata = self.spec.metadata(max_sessions=max_sessions, max_batch=self.pool.max_batch,
                                       eviction=policy.eviction,
                                       num_denoise_steps=policy.num_steps or policy.cfg.num_denoise_steps,
                                       max_frame_bytes=self.max_frame_bytes, **(metadata or {}))
    self._seed_key = jax.random.key(seed)
    self._sessions_started = 0
    self.warmed_up = False

  def warmup(self) -> dict[int, float]:
    """Compiles every pool step and the per-session key derivations (which would otherwise
    compile on the event loop at the first connection); returns seconds per bucket."""
    times = self.pool.warmup()
    jax.block_until_ready(jax.random.key_data(jax.random.fold_in(self._seed_key, 0)))
    sessions.key_data(0)
    self.warmed_up = True
    return times

  def _default_key(self):
    self._sessions_started += 1
    return jax.device_get(jax.random.key_data(jax.random.fold_in(self._seed_key,
                                                                 self._sessions_started)))

  async def _error(self, ws, text: str) -> None:
    await ws.send(text)                                    # a text frame: the error

  async def _handler(self, ws) -> None:
    peer = ws.remote_address
    await ws.send(protocol.packb(self.metadata))
    try:
      slot = self.pool.acquire()
    except sessions.SessionLimitError as e:
      log.warning("refused %s: %s", peer, e)
      await self._error(ws, str(e))
      await ws.close(CloseCode.TRY_AGAIN_LATER, "server full")
      return
    self.batcher.connected += 1
    log.info("session on slot %d from %s opened", slot, peer)
    episode, default_key, prev_total_ms = sessions.EpisodeState(), self._default_key(), None
    try:
      while True:
        try:
          message = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
        except TimeoutError:
          await self._error(ws, f"session: no observation for {self.idle_timeout_s:g} s "
                                "(--idle-timeout-s); closing it")
          await ws.close(CloseCode.GOING_AWAY, "idle")
          return
        t0 = time.monotonic()
        if isinstance(message, str):
          await self._error(ws, "frame: expected a binary msgpack-numpy observation dict, got a "
                                f"text frame ({len(message)} characters)")
          continue
        if len(message) > self.max_frame_bytes:
          await self._error(ws, f"frame: expected at most {self.max_frame_bytes} bytes "
                                f"(--max-frame-mb), got {len(message)}")
          continue
        try:
          raw = protocol.unpackb(message)
        except Exception as e:  # pylint: disable=broad-except
          await self._error(ws, f"frame: expected msgpack-numpy (openpi_client.msgpack_numpy), "
                                f"could not decode {len(message)} bytes: {type(e).__name__}: {e}")
          continue
        try:
          obs = protocol.parse_observation(raw, self.spec)
          request, next_episode = sessions.plan(episode, obs, slot, self.spec, self.tokenize,
                                                default_key)
        except protocol.ObservationError as e:
          await self._error(ws, str(e))
          continue
        except Exception as e:  # pylint: disable=broad-except  (input no check foresaw)
          log.exception("could not parse an observation from %s", peer)
          await self._error(ws, f"observation: could not be read: {type(e).__name__}: {e}")
          continue
        try:
          actions, timing = await self.batcher.submit(request)
        except Exception as e:  # pylint: disable=broad-except
          await self._error(ws, f"server: inference failed: {type(e).__name__}: {e}")
          continue
        episode = next_episode
        timing = dict(timing, total_ms=(time.monotonic() - t0) * 1e3)
        if prev_total_ms is not None:
          timing["prev_total_ms"] = prev_total_ms
        await ws.send(protocol.packb({"actions": actions, "server_timing": timing,
                                      "step": request.step, "episode_start": request.start}))
        prev_total_ms = (time.monotonic() - t0) * 1e3
    except websockets.ConnectionClosed:
      pass
    finally:
      self.batcher.connected -= 1
      self.pool.release(slot)
      log.info("session on slot %d from %s closed", slot, peer)

  @staticmethod
  def _health(connection, request):
    if request.path == "/healthz":
      return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None

  async def serve(self, host: str, port: int, ready=None) -> None:
    """Opens the port (compiling first, if ``warmup`` was not called) and serves until
    cancelled (once per server); ``ready(port)`` is called once the port is open."""
    if not self.warmed_up:
      self.warmup()
    batcher = asyncio.create_task(self.batcher.run())
    try:
      async with ws_server.serve(self._handler, host, port, compression=None,
                                 max_size=4 * self.max_frame_bytes,
                                 process_request=self._health) as server:
        bound = server.sockets[0].getsockname()[1]
        if ready is not None:
          ready(bound)
        await server.serve_forever()
    finally:
      batcher.cancel()
      self.batcher.close()


class Running:
  """A server running on a background thread (tests, benchmarks, notebooks)."""

  def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
    self.server, self.host = server, host
    self._ready = threading.Event()
    self._loop: asyncio.AbstractEventLoop | None = None
    self._task = None
    self.port: int | None = None
    self.error: BaseException | None = None
    self._thread = threading.Thread(target=self._main, args=(port,), daemon=True)
    self._thread.start()
    self._ready.wait()
    if self.error is not None:
      raise self.error

  def _main(self, port: int) -> None:
    self._loop = asyncio.new_event_loop()

    def ready(bound):
      self.port = bound
      self._ready.set()

    self._task = self._loop.create_task(self.server.serve(self.host, port, ready))
    try:
      self._loop.run_until_complete(self._task)
    except asyncio.CancelledError:
      pass
    except BaseException as e:  # pylint: disable=broad-except
      self.error = e
    finally:
      self._ready.set()
      self._loop.close()

  @property
  def uri(self) -> str:
    return f"ws://{self.host}:{self.port}"

  def stop(self) -> None:
    if self._loop is not None and self._task is not None and not self._loop.is_closed():
      self._loop.call_soon_threadsafe(self._task.cancel)
    self._thread.join(timeout=30)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.stop()


def run_metadata(policy: policies.VLAPolicy, run_dir: str, cache_backends: str,
                 checkpoint_step: int | None) -> dict:
  """What the served run adds to the metadata frame: where it came from, and the
  attention backends its cache runs (``cache_attention``: act, advance, ring_cache)."""
  cfg = policy.cfg
  return {"run_dir": run_dir, "checkpoint_step": checkpoint_step, "cache_backends": cache_backends,
          "cache_attention": {"act": cfg.act_backend, "advance": cfg.advance_backend,
                              "ring_cache": cfg.ring_cache}}


def main(argv: list[str] | None = None) -> None:
  import tyro  # pylint: disable=import-outside-toplevel
  from reflective_jax.train import checkpoint  # pylint: disable=import-outside-toplevel
  args = tyro.cli(ServeArgs, args=sys.argv[1:] if argv is None else argv,
                  prog="reflective-jax serve", description=__doc__)
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
  policy = load_policy(args.run_dir, args.step, args.eviction, args.num_denoise_steps, args.cache_backends)
  server = PolicyServer(policy, max_sessions=args.max_sessions, max_batch=args.max_batch,
                        batch_sizes=args.batch_sizes, batch_window_ms=args.batch_window_ms, seed=args.seed,
                        max_frame_mb=args.max_frame_mb, idle_timeout_s=args.idle_timeout_s,
                        metadata=run_metadata(policy, args.run_dir, args.cache_backends,
                                              checkpoint.loaded_step(args.run_dir, args.step)))
  t0 = time.perf_counter()
  times = server.warmup()
  log.info("compiled and warmed up batch sizes %s in %.1f s", list(times), time.perf_counter() - t0)

  def ready(port):
    log.info("serving %s (K=%d, H=%d) on ws://%s:%d", policy.cfg.name, policy.cfg.context_frames,
             policy.cfg.chunk, args.host, port)

  try:
    asyncio.run(server.serve(args.host, args.port, ready))
  except KeyboardInterrupt:
    pass
