"""Instruction tokenizers.

``WordTokenizer``: a small built-in vocabulary (tabletop words) with byte fallback,
enough for the built-in MJX suite and deterministic across machines.
``SentencePieceTokenizer``: the same interface over a SentencePiece model file (Gemma's
for PaliGemma / pi0 checkpoints) in PaliGemma's prompt format.

Both return fixed-length ``(ids int32[T], mask bool[T])``; padded slots hold id 0 and
mask False (for Gemma id 0 is its pad piece).
"""

from __future__ import annotations

import os
import re
from typing import Protocol

import numpy as np

PAD_ID, UNK_ID = 0, 1
_BYTE_OFFSET = 2  # ids 2..257 are raw bytes
_WORDS = """
a an the and then of to in on onto into inside top from at by with near next left right
front back behind middle center centre corner side up down over under
pick place put move push slide lift drop stack set grab grasp take bring carry
cube block box bowl plate cylinder can ball sphere cup mug basket tray region target
area zone mark marked square circle table object objects one it them
red green blue yellow orange purple pink white black gray grey brown cyan magenta
small large big tiny tall short first second
""".split()


class Tokenizer(Protocol):
  vocab_size: int

  def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]: ...


class WordTokenizer:
  """Lower-cased words from a fixed list; other words fall back to their UTF-8 bytes."""

  def __init__(self, vocab_size: int = 512):
    self.words = tuple(dict.fromkeys(_WORDS))
    needed = _BYTE_OFFSET + 256 + len(self.words)
    if vocab_size < needed:
      raise ValueError(f"WordTokenizer needs vocab_size >= {needed}, got {vocab_size}")
    self.vocab_size = vocab_size
    self._ids = {w: _BYTE_OFFSET + 256 + i for i, w in enumerate(self.words)}

  def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns ``(ids int32[max_len], mask bool[max_len])``; raises if ``text`` is too long."""
    ids: list[int] = []
    for word in re.findall(r"[a-z0-9']+|[^\sa-z0-9']", text.lower()):
      if word in self._ids:
        ids.append(self._ids[word])
      else:
        ids.extend(_BYTE_OFFSET + b for b in word.encode("utf-8"))
    return _pad(ids, max_len, text)

  def decode(self, ids) -> str:
    inv = {v: k for k, v in self._ids.items()}
    out, pending = [], bytearray()
    for i in map(int, ids):
      if _BYTE_OFFSET <= i < _BYTE_OFFSET + 256:
        pending.append(i - _BYTE_OFFSET)
        continue
      if pending:
        out.append(pending.decode("utf-8", "replace"))
        pending = bytearray()
      if i in inv:
        out.append(inv[i])
    if pending:
      out.append(pending.decode("utf-8", "replace"))
    return " ".join(out)


class SentencePieceTokenizer:
  """A SentencePiece model file (Gemma's, for PaliGemma / pi0 checkpoints) behind the
  ``Tokenizer`` interface, in PaliGemma's prompt format: ``[BOS] prefix "\n"``.

  Ids are the model's own (Gemma: pad 0, eos 1, bos 2), so they index a pretrained
  embedding table directly; the returned mask, not the id, marks padding. The prefix is
  stripped and its newlines become spaces (the separator stays unique), as openpi does.
  ``vocab_size``: the model's embedding rows; a larger vocabulary is refused.
  """

  def __init__(self, model_path: str, vocab_size: int | None = None):
    if not os.path.exists(model_path):
      raise FileNotFoundError(f"SentencePiece model file not found: {model_path}")
    try:
      import sentencepiece as spm  # pylint: disable=import-outside-toplevel
    except ImportError as e:
      raise ImportError("SentencePieceTokenizer needs `pip install sentencepiece`") from e
    try:
      self._sp = spm.SentencePieceProcessor(model_file=model_path)
    except (RuntimeError, OSError) as e:
      raise ValueError(f"{model_path} is not a SentencePiece model file (expected a .model "
                       f"protobuf such as Gemma's tokenizer.model): {e}") from None
    self.vocab_size = int(self._sp.get_piece_size())
    if vocab_size is not None and self.vocab_size > vocab_size:
      raise ValueError(f"SentencePiece model {model_path} has {self.vocab_size} pieces, more than "
                       f"the model's vocab_size={vocab_size}; set ModelConfig.vocab_size >= "
                       f"{self.vocab_size}")
    self.bos_id = int(self._sp.bos_id())
    if self.bos_id < 0:
      raise ValueError(f"SentencePiece model {model_path} has no BOS piece; PaliGemma's prompt "
                       "format starts with BOS (train it with bos_id >= 0)")
    self._sep = list(self._sp.encode("\n"))

  def prompt_ids(self, text: str) -> list[int]:
    """PaliGemma's prefix: BOS, the cleaned text's pieces, the ``\n`` separator's."""
    clean = " ".join(text.strip().splitlines())
    return [self.bos_id, *self._sp.encode(clean), *self._sep]

  def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    return _pad(self.prompt_ids(text), max_len, text)

  def decode(self, ids) -> str:
    return self._sp.decode([int(i) for i in ids])


def _pad(ids: list[int], max_len: int, text: str) -> tuple[np.ndarray, np.ndarray]:
  if len(ids) > max_len:
    raise ValueError(f"instruction {text!r} is {len(ids)} tokens, more than max_lang_tokens="
                     f"{max_len}; raise ModelConfig.max_lang_tokens or shorten it")
  out = np.zeros((max_len,), np.int32)
  out[:len(ids)] = ids
  return out, np.arange(max_len) < len(ids)


def get_tokenizer(spec: str = "builtin", vocab_size: int = 512) -> Tokenizer:
  """``'builtin'`` or a path to a SentencePiece ``.model`` file."""
  if spec == "builtin":
    return WordTokenizer(vocab_size)
  return SentencePieceTokenizer(spec, vocab_size)
