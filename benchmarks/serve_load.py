"""Load and fault benchmark of ``reflective-jax serve``: N concurrent clients, each one
session running an episode of ``--chunks`` round trips (openpi's LIBERO keys, random
images of the model's size), against a server on a local port; batched (sessions share a
compiled step) and unbatched (``--max-batch 1``: one session per step).

Per (mode, N): p50/p99 round-trip latency (client side: pack, send, queue, step, reply,
unpack), policy steps/s (replies per second of wall time, all clients together) and the
mean batch the server ran. ``--faults`` adds a run of the largest batched N with three
fault clients beside the load: one disconnects mid-episode (sends, leaves before the
reply), one sends garbage frames (expects an error frame each time), one stalls (holds
its session without sending); the row checks that every load client finished with the
right number of replies and that the server still serves a new session afterwards.

  python benchmarks/serve_load.py --clients 1 8 --chunks 8 --faults              # CPU, tiny
  python benchmarks/serve_load.py --model small --clients 1 8 64 --chunks 20 --faults  # GPU
  python benchmarks/serve_load.py --run-dir runs/reflective_k8 --clients 1 8 64       # a checkpoint

The model's parameters are random (``policy.init``) unless ``--run-dir`` names a
checkpoint: latency does not depend on the weights. Client threads share the machine with
the server; on a small CPU they compete with it for cores.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import reflective_jax  # noqa: F401,E402  (XLA flags before jax)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from reflective_jax.eval import policies  # noqa: E402
from reflective_jax.model import configs, policy as policy_lib  # noqa: E402
from reflective_jax.serve import client as client_lib  # noqa: E402
from reflective_jax.serve import protocol, server  # noqa: E402

PROMPT = "put the red cube in the bowl"


def parse(argv):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--model", default="tiny", help="model config preset (tiny, small, base)")
  p.add_argument("--run-dir", default="", help="serve this checkpoint instead of random parameters")
  p.add_argument("--context-frames", type=int, default=None, help="K (default: the preset's)")
  p.add_argument("--num-denoise-steps", type=int, default=None)
  p.add_argument("--clients", type=int, nargs="+", default=[1, 8])
  p.add_argument("--chunks", type=int, default=8, help="round trips per client")
  p.add_argument("--modes", nargs="+", default=["batched", "unbatched"], choices=["batched", "unbatched"])
  p.add_argument("--batch-window-ms", type=float, default=5.0)
  p.add_argument("--faults", action="store_true", help="add the fault clients' run")
  p.add_argument("--cache-backends", default="fastest", choices=configs.CACHE_BACKEND_CHOICES,
                 help="the KV cache's attention backends, as `reflective-jax serve --cache-backends`")
  return p.parse_args(argv)


def make_policy(args) -> policies.VLAPolicy:
  """The policy ``reflective-jax serve`` would serve: weights laid out for inference and
  the cache's backends chosen by ``--cache-backends``."""
  if args.run_dir:
    return server.load_policy(args.run_dir, num_denoise_steps=args.num_denoise_steps,
                              cache_backends=args.cache_backends)
  over = {k: v for k, v in (("context_frames", args.context_frames),
                            ("num_denoise_steps", args.num_denoise_steps)) if v is not None}
  cfg = configs.with_cache_backends(configs.get_config(args.model, **over), args.cache_backends,
                                    jax.default_backend())
  from reflective_jax.train import inputs  # pylint: disable=import-outside-toplevel
  params = jax.jit(lambda k: policy_lib.init(cfg, k))(jax.random.key(0))
  return policies.VLAPolicy.create(cfg, params, inputs.identity_stats(cfg), serving_weights=True)


def _frames(spec: protocol.ObservationSpec, n: int, seed: int) -> list[bytes]:
  rng = np.random.default_rng(seed)
  s = spec.image_size
  out = []
  for t in range(n):
    obs = {"observation/image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
           "observation/wrist_image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
           "observation/state": rng.normal(size=spec.proprio_dim).astype(np.float32)}
    if t == 0:
      obs["prompt"] = PROMPT
    out.append(protocol.packb(obs))
  return out


def _load_client(uri, frames, start: threading.Barrier, out: dict, i: int):
  with client_lib.Client(uri) as c:
    start.wait()
    lat, batch, step = [], [], []
    for f in frames:
      t0 = time.perf_counter()
      c.ws.send(f)
      reply = c.receive()
      lat.append((time.perf_counter() - t0) * 1e3)
      batch.append(reply["server_timing"]["batch_size"])
      step.append(reply["server_timing"]["infer_ms"])
    out[i] = (lat, batch, step)


def _fault_clients(uri, spec, stop: threading.Event, report: dict):
  frames = _frames(spec, 3, seed=99)

  def disconnect():
    c = client_lib.Client(uri)
    c.infer(protocol.unpackb(frames[0]))
    c.ws.send(frames[1])
    c.close()                                      # gone before the reply
    report["disconnect"] = "left mid-call"

  def garbage():
    c = client_lib.Client(uri)
    errors = 0
    rng = np.random.default_rng(1)
    while not stop.is_set():
      c.ws.send(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
      try:
        c.receive()
      except client_lib.ServerError:
        errors += 1
      time.sleep(0.01)
    c.close()
    report["garbage"] = f"{errors} error frames"

  def stall():
    c = client_lib.Client(uri)
    c.infer(protocol.unpackb(frames[0]))
    stop.wait()                                    # holds its session, sends nothing
    c.close()
    report["stall"] = "held its session"

  threads = [threading.Thread(target=f) for f in (disconnect, garbage, stall)]
  for t in threads:
    t.start()
  return threads


def run_load(uri, spec, n: int, chunks: int, faults: bool = False) -> dict:
  frames = [_frames(spec, chunks, seed=i) for i in range(n)]
  start, out, report, stop = threading.Barrier(n + 1), {}, {}, threading.Event()
  fault_threads = _fault_clients(uri, spec, stop, report) if faults else []
  time.sleep(0.5 if faults else 0)
  threads = [threading.Thread(target=_load_client, args=(uri, frames[i], start, out, i)) for i in range(n)]
  for t in threads:
    t.start()
  start.wait()
  t0 = time.perf_counter()
  for t in threads:
    t.join()
  wall = time.perf_counter() - t0
  stop.set()
  for t in fault_threads:
    t.join()
  lat = np.concatenate([np.asarray(out[i][0]) for i in out]) if out else np.zeros(0)
  batch = np.concatenate([np.asarray(out[i][1]) for i in out]) if out else np.zeros(0)
  step = np.concatenate([np.asarray(out[i][2]) for i in out]) if out else np.zeros(0)
  row = {"clients": n, "replies": int(lat.size), "complete": len(out) == n and lat.size == n * chunks,
         "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
         "steps_per_s": lat.size / wall, "mean_batch": float(batch.mean()),
         "step_ms": float(np.median(step))}
  if faults:
    with client_lib.Client(uri) as c:                # still serving afterwards
      ok = c.infer(protocol.unpackb(_frames(spec, 1, 7)[0]))["actions"].shape == (spec.action_horizon, spec.action_dim)
    row["faults"] = ", ".join(f"{k}: {v}" for k, v in sorted(report.items())) + (
        "; a new session is served afterwards" if ok else "; SERVER STOPPED SERVING")
  return row


def main(argv=None):
  args = parse(sys.argv[1:] if argv is None else argv)
  policy = make_policy(args)
  spec = protocol.ObservationSpec.from_config(policy.cfg)
  most = max(args.clients)
  rows = []
  for mode in args.modes:
    max_batch = most if mode == "batched" else 1
    sizes = tuple(sorted({1, *args.clients})) if mode == "batched" else ()
    srv = server.PolicyServer(policy, max_sessions=most + (3 if args.faults else 0) + 1,
                              max_batch=max_batch, batch_sizes=sizes,
                              batch_window_ms=args.batch_window_ms)
    t0 = time.perf_counter()
    srv.warmup()
    compile_s = time.perf_counter() - t0
    with server.Running(srv) as r:
      for n in args.clients:
        rows.append({"mode": mode, "compile_s": compile_s, **run_load(r.uri, spec, n, args.chunks)})
        print(rows[-1], flush=True)
      if args.faults and mode == "batched":
        rows.append({"mode": mode + " + 3 fault clients", "compile_s": compile_s,
                     **run_load(r.uri, spec, most, args.chunks, faults=True)})
        print(rows[-1], flush=True)
  cfg = policy.cfg
  cmd = "python benchmarks/serve_load.py " + " ".join(map(shlex.quote, sys.argv[1:] if argv is None else argv))
  print(f"\n### Serving load: {cfg.name} (K={cfg.context_frames}, H={cfg.chunk}, "
        f"{cfg.num_denoise_steps} denoising steps, {cfg.image_size}px, {len(cfg.cameras)} cameras)\n")
  print(common.header(cmd, "websockets", "msgpack"))
  print(f"- cache attention: act {cfg.act_backend}, advance {cfg.advance_backend}, ring cache "
        f"{cfg.ring_cache} (--cache-backends {args.cache_backends})")
  print(f"- {args.chunks} round trips per client; batch window {args.batch_window_ms:g} ms; "
        "latency = client-side round trip\n")
  print("| mode | clients | p50 ms | p99 ms | policy steps/s | mean batch | server step ms (median) "
        "| all replies |")
  print("|---|---:|---:|---:|---:|---:|---:|---|")
  for r in rows:
    print(f"| {r['mode']} | {r['clients']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
          f"{r['steps_per_s']:.1f} | {r['mean_batch']:.2f} | {r['step_ms']:.1f} | "
          f"{'yes' if r['complete'] else 'NO'} |")
  warm = {r["mode"].split(" ")[0]: r["compile_s"] for r in rows}
  print("\nWarm-up (compiling the batch sizes before the port opens; 0 when this process had "
        "compiled them already): " + ", ".join(f"{m} {s:.0f} s" for m, s in warm.items()) + ".")
  for r in rows:
    if "faults" in r:
      print(f"\nFaults ({r['mode']}, {r['clients']} load clients): {r['faults']}.")
  return rows


if __name__ == "__main__":
  main()
