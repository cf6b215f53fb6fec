"""Instruction tokenizers.

``WordTokenizer``: a small built-in vocabulary (tabletop words) with byte fallback,
enough for the built-in MJX suite and deterministic across machines.
``SentencePieceTokenizer``: the same interface over a SentencePiece model file (for
PaliGemma/Gemma vocabularies); needs the optional ``sentencepiece`` package.

Both return fixed-length ``(ids int32[T], mask bool[T])``; id 0 is padding.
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
  """A SentencePiece model file behind the ``Tokenizer`` interface."""

  def __init__(self, model_path: str):
    if not os.path.exists(model_path):
      raise FileNotFoundError(f"SentencePiece model file not found: {model_path}")
    try:
      import sentencepiece as spm  # pylint: disable=import-outside-toplevel
    except ImportError as e:
      raise ImportError("SentencePieceTokenizer needs `pip install sentencepiece`") from e
    self._sp = spm.SentencePieceProcessor(model_file=model_path)
    self.vocab_size = int(self._sp.get_piece_size())

  def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    # SentencePiece ids are shifted by one so that 0 stays padding.
    return _pad([i + 1 for i in self._sp.encode(text)], max_len, text)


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
  return SentencePieceTokenizer(spec)
