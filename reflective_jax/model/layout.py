"""Static token layouts of a packed K-frame training example and of the inference cache.

A frame's prefix tokens, in range order (DESIGN.md §2)::

  lang[T] time frame_start obs_images[N*Np] obs_proprio | action_start action[8]
  action_end | conseq_images[N*Np] conseq_proprio | frame_end frame_sep

Past frames carry the parts their context ablation keeps ("O": level 0 only; "OA":
+ action; "OAO'": + action + consequence); the closing tokens take the role of the
last part present, and are absent when only level 0 is. The query frame (the last of
a training example, and the current frame of the cache) has level 0 only. Query
slots (C tokens per frame) form a separate stream.

Training prefix = K-1 past frames + the query frame's level 0 (+ ``prefix_padding`` PAD
tokens of the last frame up to a multiple of ``cfg.pad_prefix_to``); cache = K slots with
the past-frame layout (slot K-1 is filled by ``observe`` then ``commit``). Roles
become PAD dynamically for padded instruction tokens and invalid frames.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from reflective_jax import array_typing as at
from reflective_jax.model.configs import ModelConfig
from reflective_jax.model.masks import Role

SPECIAL_TOKENS = ("frame_start", "frame_end", "frame_sep", "action_start", "action_end")


@dataclasses.dataclass(frozen=True)
class Segment:
  name: str
  length: int
  role: Role


def frame_segments(cfg: ModelConfig, past: bool) -> tuple[Segment, ...]:
  n_img = len(cfg.cameras) * cfg.num_patches
  segs = [Segment("lang", cfg.max_lang_tokens, Role.LANG), Segment("time", 1, Role.TIME),
          Segment("frame_start", 1, Role.OBS), Segment("obs_images", n_img, Role.OBS),
          Segment("obs_proprio", 1, Role.OBS)]
  if past and cfg.context in ("OA", "OAO'"):
    segs += [Segment("action_start", 1, Role.ACTION),
             Segment("action", cfg.num_action_tokens, Role.ACTION),
             Segment("action_end", 1, Role.ACTION)]
  if past and cfg.context == "OAO'":
    segs += [Segment("conseq_images", n_img, Role.CONSEQ),
             Segment("conseq_proprio", 1, Role.CONSEQ)]
  if segs[-1].role != Role.OBS:
    segs += [Segment("frame_end", 1, segs[-1].role), Segment("frame_sep", 1, segs[-1].role)]
  return tuple(segs)


@dataclasses.dataclass(frozen=True)
class Layout:
  """Static (numpy) layout for one config; ``F`` past-frame length, ``F0`` level-0 length."""
  cfg: ModelConfig
  past: tuple[Segment, ...]
  level0: tuple[Segment, ...]

  @property
  def F(self) -> int:
    return sum(s.length for s in self.past)

  @property
  def F0(self) -> int:
    return sum(s.length for s in self.level0)

  @property
  def K(self) -> int:
    return self.cfg.context_frames

  def frame_arrays(self, segs):
    roles = np.concatenate([np.full(s.length, int(s.role), np.int32) for s in segs])
    lang_index = np.concatenate([np.arange(s.length) if s.name == "lang"
                                 else np.full(s.length, -1) for s in segs]).astype(np.int32)
    return roles, lang_index

  def _sequence(self, blocks):
    """Concatenates per-frame (roles, lang_index) blocks: returns frame, role, lang_index."""
    frame = np.concatenate([np.full(len(r), k, np.int32) for k, (r, _) in enumerate(blocks)])
    role = np.concatenate([r for r, _ in blocks])
    lang = np.concatenate([li for _, li in blocks])
    return frame, role, lang

  @property
  def prefix_padding(self) -> int:
    """PAD tokens closing the training prefix: (K-1)F + F0 up to a multiple of
    ``cfg.pad_prefix_to``."""
    return -((self.K - 1) * self.F + self.F0) % self.cfg.pad_prefix_to

  @functools.cached_property
  def train_prefix(self):
    """(frame, static role, lang index) of the training prefix, each
    int32[(K-1)F + F0 + prefix_padding]; the padding is PAD in the last frame."""
    last = self.frame_arrays(self.level0)
    pad = self.prefix_padding
    last = (np.concatenate([last[0], np.full(pad, int(Role.PAD), np.int32)]),
            np.concatenate([last[1], np.full(pad, -1, np.int32)]))
    return self._sequence([self.frame_arrays(self.past)] * (self.K - 1) + [last])

  @functools.cached_property
  def cache(self):
    """(frame, static role, lang index) of the K cache slots, each int32[K*F]."""
    return self._sequence([self.frame_arrays(self.past)] * self.K)

  @functools.cached_property
  def query_frame(self) -> np.ndarray:
    """Frame id of each query token of a training example, int32[K*C]."""
    return np.repeat(np.arange(self.K, dtype=np.int32), self.cfg.chunk)

  @functools.cached_property
  def training_sequence(self) -> tuple[np.ndarray, np.ndarray]:
    """(frame ids, static roles) of a whole training example in the decoder's memory
    order, [prefix | query], each int32[(K-1)F + F0 + prefix_padding + K*C] (every frame
    valid)."""
    frame_p, role_p, _ = self.train_prefix
    return (np.concatenate([frame_p, self.query_frame]),
            np.concatenate([role_p, np.full(self.query_frame.size, int(Role.QUERY), np.int32)]))


@functools.lru_cache(maxsize=None)
def make_layout(cfg: ModelConfig) -> Layout:
  return Layout(cfg, frame_segments(cfg, past=True), frame_segments(cfg, past=False))


def dynamic_roles(
    static_role: np.ndarray,
    frame: np.ndarray,
    lang_index: np.ndarray,
    token_mask: at.Bool[at.Array, "B T"],
    frame_valid: at.Bool[at.Array, "B K"],
) -> at.Int[at.Array, "B L"]:
  """Static roles with padded instruction tokens and invalid frames set to PAD."""
  lang_ok = jnp.take(token_mask, np.maximum(lang_index, 0), axis=1) | (lang_index < 0)
  valid = jnp.take(frame_valid, frame, axis=1) & lang_ok
  return jnp.where(valid, jnp.asarray(static_role)[None], int(Role.PAD)).astype(jnp.int32)


def assemble(layout: Layout, parts: dict[str, at.Array], past: bool) -> at.Array:
  """Concatenates per-segment embeddings ``parts[name]: [..., length, D]`` in layout order."""
  segs = layout.past if past else layout.level0
  missing = [s.name for s in segs if s.name not in parts]
  if missing:
    raise KeyError(f"assemble: no embeddings for segments {missing}")
  return jnp.concatenate([parts[s.name] for s in segs], axis=-2)
