"""SentencePieceTokenizer on a tiny SentencePiece model trained here (Gemma's special ids:
pad 0, eos 1, bos 2, unk 3), in PaliGemma's prompt format."""

import io

import numpy as np
import pytest
import sentencepiece as spm

from reflective_jax.model import tokenizer as tok

SENTENCES = [
    "pick up the red cube and place it in the bowl", "push the blue block to the left",
    "put the green cylinder on the plate", "stack the yellow cube on the red cube",
    "move the mug next to the basket", "slide the tray to the right side of the table",
] * 20


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
  buf = io.BytesIO()
  spm.SentencePieceTrainer.train(
      sentence_iterator=iter(SENTENCES), model_writer=buf, vocab_size=80, model_type="bpe",
      pad_id=0, eos_id=1, bos_id=2, unk_id=3, user_defined_symbols=["\n"],
      normalization_rule_name="identity", add_dummy_prefix=False, minloglevel=2)  # as Gemma
  path = tmp_path_factory.mktemp("sp") / "tiny.model"
  path.write_bytes(buf.getvalue())
  return str(path)


def test_paligemma_prompt_format(sp_model):
  sp = spm.SentencePieceProcessor(model_file=sp_model)
  t = tok.get_tokenizer(sp_model, vocab_size=128)
  assert isinstance(t, tok.SentencePieceTokenizer) and t.vocab_size == 80
  text = "pick up the red cube"
  ids, mask = t.encode(text, 24)
  expected = [2, *sp.encode(text), *sp.encode("\n")]
  assert sp.encode("\n") == [sp.piece_to_id("\n")]         # the separator is one piece
  n = len(expected)
  assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == mask.shape == (24,)
  assert ids[:n].tolist() == expected and mask[:n].all()
  assert not mask[n:].any() and (ids[n:] == 0).all()        # pad: id 0, mask False
  assert t.decode(ids[1:n - 1]) == text
  # Newlines inside the prefix become spaces, so the separator stays unique; ends stripped.
  assert t.prompt_ids(" pick up\nthe red cube \n") == expected


def test_sentencepiece_bad_input(sp_model, tmp_path):
  t = tok.SentencePieceTokenizer(sp_model)
  with pytest.raises(ValueError, match="max_lang_tokens"):
    t.encode("pick up the red cube and place it in the bowl", 4)
  with pytest.raises(ValueError, match="80 pieces, more than the model's vocab_size=64"):
    tok.get_tokenizer(sp_model, vocab_size=64)
  bogus = tmp_path / "tokenizer.json"
  bogus.write_text('{"model": {"type": "BPE"}}')
  with pytest.raises(ValueError, match=r"tokenizer.json is not a SentencePiece model file"):
    tok.get_tokenizer(str(bogus), vocab_size=512)
  with pytest.raises(FileNotFoundError, match="not found"):
    tok.get_tokenizer(str(tmp_path / "missing.model"))
