"""The wire protocol of ``reflective-jax serve``: openpi's websocket protocol, with
per-session context.

Frames (websocket, binary unless noted):
  1. server -> client, once per connection: the metadata dict (``ObservationSpec.metadata``).
  2. client -> server: one observation dict; server -> client: one reply dict
     ``{"actions": float32[H, A] (robot units), "server_timing": {"infer_ms", "queue_ms",
     "batch_size", "bucket", "total_ms", "prev_total_ms"}, "step": int (tau used),
     "episode_start": bool (this observation started an episode)}``.
     Strictly alternating; repeat 2 for every chunk of the episode.
  A refused observation or a server-side failure is answered by one *text* frame naming
  the field and the expected value (openpi's clients raise it as an error); the session
  and its context stay as they were, so the client may fix the input and send again.

Encoding: msgpack, with numpy arrays as ``{b"__ndarray__": True, b"data": raw bytes,
b"dtype": dtype.str, b"shape": shape}`` and numpy scalars as ``{b"__npgeneric__": True,
b"data": value, b"dtype": dtype.str}``: the encoding of openpi-client's
``msgpack_numpy`` (object, void and complex dtypes are refused, as there).

Observation keys (``parse_observation``), two accepted layouts for the same fields:
  this project's   ``<camera>`` for each of ``ModelConfig.cameras`` (e.g. "third_person",
                   "wrist"), "proprio"
  openpi LIBERO    "observation/image" (the first camera), "observation/wrist_image"
                   (the second), "observation/state" (proprio)
  both             "prompt" (str: the instruction; required when an episode starts),
                   "episode_start" (bool), "step" (int: the episode step, tau; default:
                   the chunks served in this episode x H), "seed" (int, or the uint32 key
                   data of a JAX PRNG key: the episode's denoising noise; read when an
                   episode starts)
Images are uint8 [H, W, 3] (or [3, H, W]) of any size, resized with padding (aspect ratio
kept, black borders) to the model's resolution; proprio is a float vector of exactly
``proprio_dim`` values in the units the model was trained with.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import msgpack
import numpy as np
from PIL import Image

PROTOCOL_VERSION = 1
LIBERO_CAMERAS = ("observation/image", "observation/wrist_image")
LIBERO_STATE = "observation/state"
CONTROL_KEYS = ("prompt", "episode_start", "step", "seed")


class ObservationError(ValueError):
  """A refused observation: ``field`` names the offending key; the message says what was
  expected and what came."""

  def __init__(self, field: str, message: str):
    super().__init__(f"{field}: {message}")
    self.field = field


# ----------------------------------------------------------------------------- msgpack-numpy
def _pack_array(obj):
  if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
    raise ValueError(f"arrays of dtype {obj.dtype} cannot be sent (object, void and complex "
                     "dtypes are not part of the encoding)")
  if isinstance(obj, np.ndarray):
    return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str, b"shape": obj.shape}
  if isinstance(obj, np.generic):
    return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
  return obj


def _unpack_array(obj):
  if b"__ndarray__" in obj:
    dtype = np.dtype(obj[b"dtype"])
    if dtype.kind in ("V", "O", "c"):
      raise ValueError(f"arrays of dtype {dtype} are not accepted")
    return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))
  if b"__npgeneric__" in obj:
    return np.dtype(obj[b"dtype"]).type(obj[b"data"])
  return obj


def packb(obj: Any) -> bytes:
  """msgpack bytes of ``obj`` (dicts, lists, str, numbers, numpy arrays and scalars)."""
  return msgpack.packb(obj, default=_pack_array)


def unpackb(data: bytes) -> Any:
  """Inverse of ``packb``; arrays come back read-only, viewing the frame's bytes."""
  return msgpack.unpackb(data, object_hook=_unpack_array)


# ----------------------------------------------------------------------------- the spec
@dataclasses.dataclass(frozen=True)
class ObservationSpec:
  """What the served model takes and returns (from its ``ModelConfig``)."""
  cameras: tuple[str, ...]
  image_size: int
  proprio_dim: int
  action_dim: int
  action_horizon: int          # C: actions per reply
  context_frames: int          # K: the last K-1 triplets are kept per session
  context: str                 # which parts of past frames are kept ("OAO'", "OA", "O")
  max_prompt_tokens: int
  normalization: str = "quantile"
  model: str = ""

  @classmethod
  def from_config(cls, cfg, normalization: str = "quantile") -> "ObservationSpec":
    return cls(cameras=tuple(cfg.cameras), image_size=cfg.image_size, proprio_dim=cfg.proprio_dim,
               action_dim=cfg.action_dim, action_horizon=cfg.chunk,
               context_frames=cfg.context_frames, context=cfg.context,
               max_prompt_tokens=cfg.max_lang_tokens, normalization=normalization, model=cfg.name)

  @property
  def libero_keys(self) -> dict[str, str]:
    """openpi LIBERO key -> this project's key."""
    keys = dict(zip(LIBERO_CAMERAS, self.cameras))
    keys[LIBERO_STATE] = "proprio"
    return keys

  @property
  def accepted_keys(self) -> tuple[str, ...]:
    return self.cameras + ("proprio",) + tuple(self.libero_keys) + CONTROL_KEYS

  def metadata(self, **extra) -> dict:
    """The first frame of every connection."""
    s = self.image_size
    return {
        "protocol": "openpi-websocket", "protocol_version": PROTOCOL_VERSION,
        "policy": "reflective-vla", "model": self.model,
        "action_horizon": self.action_horizon, "action_dim": self.action_dim,
        "actions_units": "robot units (de-normalised with the training statistics)",
        "cameras": list(self.cameras), "image_size": [s, s],
        "image_format": "uint8 [H, W, 3] (or [3, H, W]), any size: resized with padding to "
                        f"{s}x{s}",
        "proprio_dim": self.proprio_dim, "proprio_key": "proprio",
        "libero_keys": self.libero_keys,
        "context_frames": self.context_frames, "context": self.context,
        "context_note": (f"one KV cache per connection: the last {self.context_frames - 1} "
                         "triplets (O_t, A_t, O_t+H); the returned chunk is committed with the "
                         "next observation, so execute all H actions between calls"),
        "prompt_key": "prompt", "max_prompt_tokens": self.max_prompt_tokens,
        "prompt_handling": ("required when an episode starts (new connection or "
                            "episode_start: true); may be repeated unchanged or omitted "
                            "later; a different prompt needs episode_start: true; longer "
                            f"than {self.max_prompt_tokens} tokens is refused"),
        "episode_start_key": "episode_start", "step_key": "step", "seed_key": "seed",
        "accepted_keys": list(self.accepted_keys),
        **extra,
    }


# ----------------------------------------------------------------------------- observations
@dataclasses.dataclass(frozen=True)
class Observation:
  """One parsed observation: images uint8[N, S, S, 3] in ``spec.cameras`` order, proprio
  float32[P]; the control fields are None where the client left them out."""
  images: np.ndarray
  proprio: np.ndarray
  prompt: str | None
  episode_start: bool
  step: int | None
  seed: int | np.ndarray | None


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
  """uint8[H, W, 3] -> uint8[size, size, 3]: scaled (bilinear) to fit, aspect ratio kept,
  centred on black. An image of the right size is returned as it is."""
  h, w = image.shape[:2]
  if (h, w) == (size, size):
    return image
  scale = size / max(h, w)
  nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
  resized = np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize(
      (nw, nh), resample=Image.BILINEAR))
  out = np.zeros((size, size, 3), np.uint8)
  top, left = (size - nh) // 2, (size - nw) // 2
  out[top:top + nh, left:left + nw] = resized
  return out


def _describe(value) -> str:
  if isinstance(value, np.ndarray):
    return f"{value.dtype.name}{list(value.shape)}"
  return type(value).__name__


def _image(field: str, value, size: int) -> np.ndarray:
  expected = "uint8[H, W, 3] (or [3, H, W]), any H and W"
  if not isinstance(value, np.ndarray):
    raise ObservationError(field, f"expected a numpy array {expected}, got {_describe(value)}")
  if value.dtype != np.uint8:
    raise ObservationError(field, f"expected dtype uint8 ({expected}), got {_describe(value)}")
  if value.ndim == 3 and value.shape[-1] != 3 and value.shape[0] == 3:
    value = np.moveaxis(value, 0, -1)
  if value.ndim != 3 or value.shape[-1] != 3 or min(value.shape[:2]) < 1:
    raise ObservationError(field, f"expected shape {expected}, got {_describe(value)}")
  return resize_with_pad(value, size)


def _proprio(field: str, value, dim: int) -> np.ndarray:
  if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in value):
    value = np.asarray(value, np.float64)
  if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
    raise ObservationError(field, f"expected float32[{dim}], got {_describe(value)}")
  if value.shape != (dim,):
    raise ObservationError(field, f"expected float32[{dim}] (the model's proprio_dim), got "
                                  f"{_describe(value)}")
  value = value.astype(np.float32)
  if not np.isfinite(value).all():
    raise ObservationError(field, f"expected finite values, got {value.tolist()}")
  return value


def _seed(value):
  if value is None:
    return None
  if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
    return int(value)
  if isinstance(value, np.ndarray) and value.dtype == np.uint32 and value.ndim == 1:
    return value.copy()
  raise ObservationError("seed", f"expected an int or uint32[n] PRNG key data, got {_describe(value)}")


def parse_observation(raw: Any, spec: ObservationSpec) -> Observation:
  """Validates and maps one decoded observation frame; raises ``ObservationError`` naming
  the first offending field."""
  if not isinstance(raw, dict):
    raise ObservationError("observation", f"expected a dict with keys {list(spec.accepted_keys)}, "
                                          f"got {_describe(raw)}")
  bad = [k for k in raw if not isinstance(k, str) or k not in spec.accepted_keys]
  if bad:
    raise ObservationError(str(bad[0]), f"unknown key; accepted keys: {list(spec.accepted_keys)}")
  fields: dict[str, tuple[str, Any]] = {}
  for key, value in raw.items():
    name = spec.libero_keys.get(key, key)
    if name in fields:
      raise ObservationError(key, f"given twice (as {fields[name][0]!r} and {key!r}); send one")
    fields[name] = (key, value)
  for name in spec.cameras + ("proprio",):
    if name not in fields:
      aliases = [k for k, v in spec.libero_keys.items() if v == name]
      raise ObservationError(name, "missing; expected " + " or ".join(map(repr, [name] + aliases)))
  images = np.stack([_image(fields[c][0], fields[c][1], spec.image_size) for c in spec.cameras])
  proprio = _proprio(fields["proprio"][0], fields["proprio"][1], spec.proprio_dim)
  prompt = fields.get("prompt", (None, None))[1]
  if prompt is not None and not isinstance(prompt, str):
    raise ObservationError("prompt", f"expected a str, got {_describe(prompt)}")
  start = fields.get("episode_start", (None, False))[1]
  if not isinstance(start, (bool, np.bool_)):
    raise ObservationError("episode_start", f"expected a bool, got {_describe(start)}")
  step = fields.get("step", (None, None))[1]
  if step is not None:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
      raise ObservationError("step", f"expected an int >= 0 (the episode step), got {step!r}")
    step = int(step)
  return Observation(images=images, proprio=proprio, prompt=prompt, episode_start=bool(start),
                     step=step, seed=_seed(fields.get("seed", (None, None))[1]))
