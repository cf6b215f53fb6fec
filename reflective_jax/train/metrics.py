"""Training metrics: FLOP accounting and MFU, a JSONL log, TensorBoard events, a progress bar.

FLOPs (MaxText's convention): a training step costs 3x its forward pass (forward +
two backward matmuls); remat recomputation is not counted. Per example:

  dense      6 x sum over weight matrices of (parameters x tokens the matrix is applied to):
             ViT weights x image tokens, VLM-expert weights x prefix tokens, action-expert
             weights x query tokens, projectors x their inputs; embedding lookups, norms
             and biases are not matmuls and are left out.
  attention  3 x 4 x (allowed (q, k) pairs of the static layout, from
             ``masks.allowed_pairs``) x heads x head_dim per decoder layer (QK^T and PV),
             plus 3 x 4 x (image tokens)^2 x vit_width per ViT layer and image.

The layout is the static training one with every frame and instruction token valid, so
PAD tokens are not credited (nor the prefix's ``pad_prefix_to`` padding). ``tokens/s``
counts decoder tokens (prefix + query slots).
Peak FLOP/s per device come from ``PEAK_FLOPS`` (dense bf16); on CPU MFU is n/a.

TensorBoard: ``tensorboardX`` is not a dependency, so ``EventWriter`` writes scalar
event files itself (TFRecord framing with masked CRC32C around hand-encoded ``Event``
protos); ``tensorboard --logdir RUN_DIR/tb`` reads them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import time

from reflective_jax.model import layout as layout_lib
from reflective_jax.model import masks
from reflective_jax.model.configs import ModelConfig

# Dense bf16 peak FLOP/s per device, by a substring of ``jax.Device.device_kind``.
PEAK_FLOPS = (("H100", 989e12), ("H200", 989e12), ("H20", 148e12), ("A100", 312e12),
              ("L40S", 362e12), ("RTX 4090", 165e12), ("TPU v4", 275e12), ("TPU v5 lite", 197e12),
              ("TPU v5p", 459e12), ("TPU v5", 459e12), ("TPU v6", 918e12))


def peak_flops(device) -> float | None:
  """Peak dense bf16 FLOP/s of ``device``, None if unknown (CPU)."""
  if device.platform == "cpu":
    return None
  for key, value in PEAK_FLOPS:
    if key in device.device_kind:
      return value
  return None


def sequence_lengths(cfg: ModelConfig) -> dict[str, int]:
  lay = layout_lib.make_layout(cfg)
  k, n_img = cfg.context_frames, len(cfg.cameras) * cfg.num_patches
  images = len(cfg.cameras) * (k + (k - 1 if cfg.context == "OAO'" else 0))
  return {"prefix": int(lay.train_prefix[0].size) - lay.prefix_padding, "query": k * cfg.chunk,
          "images": images, "image_tokens": images * cfg.num_patches, "n_img_per_frame": n_img}


def allowed_pairs(cfg: ModelConfig) -> int:
  """Allowed (q, k) pairs of one example's decoder sequence, all frames valid."""
  return int(masks.allowed_pairs(*layout_lib.make_layout(cfg).training_sequence))


def _matmul_params(tree) -> int:
  names = {"qkv", "o", "fc1", "fc2", "patch", "proj", "q", "kv", "gate_up", "down", "w1", "w2",
           "ada_attn", "ada_mlp", "expert_final_ada", "action_in", "action_out"}
  total = 0
  for key, value in tree.items():
    if isinstance(value, dict):
      total += _matmul_params(value)
    elif key in names:
      total += math.prod(value.shape)
  return total


def train_flops_per_example(cfg: ModelConfig) -> dict[str, float]:
  """{'dense', 'attention', 'total'} training FLOPs of one example (see module docstring)."""
  from reflective_jax.model import policy  # pylint: disable=import-outside-toplevel
  spec = policy.policy_spec(cfg)
  n = sequence_lengths(cfg)
  k, past = cfg.context_frames, cfg.context_frames - 1
  dec = spec["decoder"]
  uses = [  # (params, tokens the matrices see)
      (_matmul_params(spec["vit"]), n["image_tokens"]),
      (_matmul_params(dec["layers"]["vlm"]), n["prefix"]),
      (_matmul_params(dec["layers"]["expert"]) + _matmul_params({"expert_final_ada": dec["expert_final_ada"]})
       + _matmul_params({"action_in": spec["action_in"], "action_out": spec["action_out"]}), n["query"]),
      (_matmul_params(spec["flow_time"]), k),
      (_matmul_params(spec["time_token"]), k),
      (_matmul_params(spec["proprio_proj"]), k + (past if cfg.context == "OAO'" else 0)),
      (_matmul_params(spec["action_proj"]), past if cfg.context in ("OA", "OAO'") else 0),
  ]
  dense = 6.0 * sum(p * t for p, t in uses)
  attn = 12.0 * allowed_pairs(cfg) * cfg.num_heads * cfg.head_dim * cfg.depth
  attn += 12.0 * n["images"] * cfg.num_patches ** 2 * cfg.vit_width * cfg.vit_depth
  return {"dense": dense, "attention": attn, "total": dense + attn}


def tokens_per_example(cfg: ModelConfig) -> int:
  n = sequence_lengths(cfg)
  return n["prefix"] + n["query"]


def throughput(cfg: ModelConfig, batch_size: int, seconds_per_step: float, devices) -> dict:
  """examples/s, tokens/s, achieved TFLOP/s per device and MFU (None where unknown)."""
  flops = train_flops_per_example(cfg)["total"] * batch_size
  peak = peak_flops(devices[0])
  per_dev = flops / seconds_per_step / len(devices)
  return {"examples_per_s": batch_size / seconds_per_step,
          "tokens_per_s": batch_size * tokens_per_example(cfg) / seconds_per_step,
          "tflops_per_device": per_dev / 1e12,
          "mfu": None if peak is None else per_dev / peak}


# ---------------------------------------------------------------------------- NaN check


def check_finite(step: int, metrics: dict, last_checkpoint: int | None, where: str) -> None:
  """Stops the run if the loss or grad norm is not finite, naming the step and the checkpoint."""
  bad = {k: v for k, v in metrics.items() if k in ("loss", "grad_norm") and not math.isfinite(v)}
  if bad:
    keep = (f"the last good checkpoint (step {last_checkpoint}) is kept in {where}"
            if last_checkpoint is not None else "no checkpoint was saved")
    raise FloatingPointError(f"non-finite {bad} at step {step}; {keep}. Lower --optim.lr or "
                             "check the data near this step")


# ---------------------------------------------------------------------------- TensorBoard


def _crc32c_table():
  table = []
  for i in range(256):
    c = i
    for _ in range(8):
      c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
    table.append(c)
  return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
  c = 0xFFFFFFFF
  for b in data:
    c = _CRC_TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
  return c ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
  c = crc32c(data)
  return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
  out = bytearray()
  while True:
    b, n = n & 0x7F, n >> 7
    out.append(b | (0x80 if n else 0))
    if not n:
      return bytes(out)


def _field(num: int, wire: int, payload: bytes) -> bytes:
  return _varint(num << 3 | wire) + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None,
           scalars: dict[str, float] | None = None) -> bytes:
  """Event{wall_time=1 (double), step=2 (int64), file_version=3, summary=5{value=1{tag=1,
  simple_value=2 (float)}}}."""
  msg = _field(1, 1, struct.pack("<d", wall_time)) + _field(2, 0, _varint(int(step)))
  if file_version is not None:
    v = file_version.encode()
    msg += _field(3, 2, _varint(len(v)) + v)
  if scalars:
    summary = b""
    for tag, value in scalars.items():
      t = tag.encode()
      val = _field(1, 2, _varint(len(t)) + t) + _field(2, 5, struct.pack("<f", float(value)))
      summary += _field(1, 2, _varint(len(val)) + val)
    msg += _field(5, 2, _varint(len(summary)) + summary)
  return msg


def _record(data: bytes) -> bytes:
  header = struct.pack("<Q", len(data))
  return header + struct.pack("<I", _masked_crc(header)) + data + struct.pack("<I", _masked_crc(data))


class EventWriter:
  """A minimal TensorBoard scalar writer (one events file per writer)."""

  def __init__(self, logdir: str):
    os.makedirs(logdir, exist_ok=True)
    name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
    self.path = os.path.join(logdir, name)
    self._f = open(self.path, "ab")
    self._f.write(_record(_event(time.time(), 0, file_version="brain.Event:2")))

  def scalars(self, step: int, values: dict[str, float]) -> None:
    finite = {k: v for k, v in values.items() if v is not None and math.isfinite(v)}
    self._f.write(_record(_event(time.time(), step, scalars=finite)))
    self._f.flush()

  def close(self) -> None:
    self._f.close()


def read_events(path: str) -> list[tuple[int, dict[str, float]]]:
  """(step, scalars) of each scalar event of a file written by ``EventWriter`` (for tests)."""
  out, data = [], open(path, "rb").read()
  pos = 0
  while pos < len(data):
    (n,), pos = struct.unpack("<Q", data[pos:pos + 8]), pos + 12
    rec, pos = data[pos:pos + n], pos + n + 4
    step, scalars, i = 0, {}, 0
    while i < len(rec):
      key, i = _read_varint(rec, i)
      num, wire = key >> 3, key & 7
      if wire == 1:
        i += 8
      elif wire == 0:
        step, i = _read_varint(rec, i)
      else:
        ln, i = _read_varint(rec, i)
        if num == 5:
          scalars.update(_read_summary(rec[i:i + ln]))
        i += ln
    if scalars:
      out.append((step, scalars))
  return out


def _read_varint(b: bytes, i: int):
  shift = n = 0
  while True:
    n |= (b[i] & 0x7F) << shift
    shift += 7
    i += 1
    if not b[i - 1] & 0x80:
      return n, i


def _read_summary(b: bytes) -> dict[str, float]:
  out, i = {}, 0
  while i < len(b):
    _, i = _read_varint(b, i)
    ln, i = _read_varint(b, i)
    val, i = b[i:i + ln], i + ln
    j, tag, value = 0, "", None
    while j < len(val):
      key, j = _read_varint(val, j)
      if key >> 3 == 1:
        tl, j = _read_varint(val, j)
        tag, j = val[j:j + tl].decode(), j + tl
      else:
        value, j = struct.unpack("<f", val[j:j + 4])[0], j + 4
    out[tag] = value
  return out


# ---------------------------------------------------------------------------- logger


class Logger:
  """JSONL (``RUN_DIR/metrics.jsonl``) + TensorBoard (``RUN_DIR/tb``) + tqdm, on process 0."""

  def __init__(self, run_dir: str, total_steps: int, start_step: int, enabled: bool = True,
               progress: bool = True):
    self.enabled = enabled
    self.bar = None
    if not enabled:
      return
    os.makedirs(run_dir, exist_ok=True)
    self._jsonl = open(os.path.join(run_dir, "metrics.jsonl"), "a")
    self._tb = EventWriter(os.path.join(run_dir, "tb"))
    if progress:
      from tqdm import tqdm  # pylint: disable=import-outside-toplevel
      self.bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True)

  def log(self, step: int, values: dict[str, float | None]) -> None:
    if not self.enabled:
      return
    self._jsonl.write(json.dumps({"step": step, **values}) + "\n")
    self._jsonl.flush()
    self._tb.scalars(step, values)
    if self.bar is not None:
      self.bar.set_postfix(loss=f"{values.get('loss', float('nan')):.4f}", refresh=False)

  def advance(self, n: int = 1) -> None:
    if self.bar is not None:
      self.bar.update(n)

  def close(self) -> None:
    if not self.enabled:
      return
    if self.bar is not None:
      self.bar.close()
    self._jsonl.close()
    self._tb.close()
