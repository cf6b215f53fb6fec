"""Builds tests/fixtures/paligemma_tiny.npz: a tiny random-weight PaliGemma in Hugging Face
``transformers`` (an implementation independent of this project), its weights in the two
source layouts that ``reflective-jax import-weights`` reads, and its outputs.

Run it in its own environment (it needs torch and transformers, the project does not)::

  python3.11 -m venv /tmp/refvenv
  /tmp/refvenv/bin/pip install torch==2.13.0 transformers==4.57.1 numpy==2.2.6   # CPU torch
  /tmp/refvenv/bin/python tools/reference_fixture.py tests/fixtures/paligemma_tiny.npz

Pinned versions the committed fixture was made with: python 3.11.7, torch 2.13.0+cpu,
transformers 4.57.1, numpy 2.2.6.

The fixture holds, as float32 (keys are flat, '/'-separated):

* ``paligemma/...``  the weights in big_vision's PaliGemma ``.npz`` layout (``img/...``,
  ``llm/...``, scanned layers stacked on a leading axis), as the HF conversion script
  reads them;
* ``openpi/...``     the same VLM weights in openpi's ``Pi0`` params layout
  (``PaliGemma/img/...``, ``PaliGemma/llm/...``) plus a random pi0.5 action expert as
  the second expert (``..._1`` names, adaRMSNorm ``Dense_0``), ``action_in_proj``,
  ``time_mlp_in/out`` and ``action_out_proj``;
* ``config/...``     the model dimensions (int32 scalars);
* ``inputs/images``  uint8 [N, H, W, 3] (one image per camera), ``inputs/ids`` int32 [T];
* ``ref/vision``     [N * patches, width]: SigLIP tower + projector per image (what
  PaliGemma places in its prefix, before Gemma's sqrt(width) input scaling);
* ``ref/prefix_hidden`` [L, width] and ``ref/logits`` [L, vocab]: Gemma's final-normed
  hidden states and tied-embedding logits over the prefix [image tokens | text tokens]
  with full (prefix-LM) attention and positions 0..L-1;
* ``ref/causal_hidden`` [T, width]: the text tokens alone under causal attention.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from transformers import GemmaConfig, PaliGemmaConfig, PaliGemmaForConditionalGeneration
from transformers import SiglipVisionConfig

DIMS = dict(image_size=32, patch_size=8, cameras=2, vit_width=32, vit_depth=2, vit_heads=2,
            vit_mlp_dim=64, width=64, depth=2, num_heads=4, num_kv_heads=1, head_dim=16,
            mlp_dim=128, vocab_size=256, expert_width=32, expert_mlp_dim=48, action_dim=32,
            text_tokens=8)


def build_model(seed: int = 0) -> PaliGemmaForConditionalGeneration:
  d = DIMS
  vision = SiglipVisionConfig(hidden_size=d["vit_width"], intermediate_size=d["vit_mlp_dim"],
                              num_hidden_layers=d["vit_depth"], num_attention_heads=d["vit_heads"],
                              image_size=d["image_size"], patch_size=d["patch_size"],
                              hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
                              vision_use_head=False)
  text = GemmaConfig(vocab_size=d["vocab_size"], hidden_size=d["width"],
                     intermediate_size=d["mlp_dim"], num_hidden_layers=d["depth"],
                     num_attention_heads=d["num_heads"], num_key_value_heads=d["num_kv_heads"],
                     head_dim=d["head_dim"], hidden_activation="gelu_pytorch_tanh",
                     rms_norm_eps=1e-6, rope_theta=10_000.0, max_position_embeddings=512)
  cfg = PaliGemmaConfig(vision_config=vision.to_dict(), text_config=text.to_dict(),
                        projection_dim=d["width"], image_token_index=d["vocab_size"] - 1,
                        vocab_size=d["vocab_size"])
  cfg._attn_implementation = "eager"  # pylint: disable=protected-access
  torch.manual_seed(seed)
  model = PaliGemmaForConditionalGeneration(cfg).eval()
  gen = torch.Generator().manual_seed(seed)
  with torch.no_grad():   # every tensor random (norm gains and biases too), so any mix-up shows
    for _, p in model.named_parameters():
      std = 0.3 if p.ndim == 1 else p.shape[-1] ** -0.5
      p.copy_(torch.randn(p.shape, generator=gen) * std)
  return model


def _np(t: torch.Tensor) -> np.ndarray:
  return t.detach().to(torch.float32).numpy().copy()


def big_vision_tree(model) -> dict[str, np.ndarray]:
  """The HF model's weights under big_vision's PaliGemma names and layouts."""
  d = DIMS
  vt = model.model.vision_tower.vision_model
  lm = model.model.language_model
  hv, dv = d["vit_heads"], d["vit_width"]
  out = {
      "img/embedding/kernel": _np(vt.embeddings.patch_embedding.weight).transpose(2, 3, 1, 0),
      "img/embedding/bias": _np(vt.embeddings.patch_embedding.bias),
      "img/pos_embedding": _np(vt.embeddings.position_embedding.weight)[None],
      "img/Transformer/encoder_norm/scale": _np(vt.post_layernorm.weight),
      "img/Transformer/encoder_norm/bias": _np(vt.post_layernorm.bias),
      "img/head/kernel": _np(model.model.multi_modal_projector.linear.weight).T,
      "img/head/bias": _np(model.model.multi_modal_projector.linear.bias),
      "llm/embedder/input_embedding": _np(lm.embed_tokens.weight),
      "llm/final_norm/scale": _np(lm.norm.weight),
  }
  blocks: dict[str, list[np.ndarray]] = {}
  add = lambda k, v: blocks.setdefault(k, []).append(v)
  enc = "img/Transformer/encoderblock/"
  for layer in vt.encoder.layers:
    add(enc + "LayerNorm_0/scale", _np(layer.layer_norm1.weight))
    add(enc + "LayerNorm_0/bias", _np(layer.layer_norm1.bias))
    add(enc + "LayerNorm_1/scale", _np(layer.layer_norm2.weight))
    add(enc + "LayerNorm_1/bias", _np(layer.layer_norm2.bias))
    add(enc + "MlpBlock_0/Dense_0/kernel", _np(layer.mlp.fc1.weight).T)
    add(enc + "MlpBlock_0/Dense_0/bias", _np(layer.mlp.fc1.bias))
    add(enc + "MlpBlock_0/Dense_1/kernel", _np(layer.mlp.fc2.weight).T)
    add(enc + "MlpBlock_0/Dense_1/bias", _np(layer.mlp.fc2.bias))
    att = layer.self_attn
    for name, lin in (("query", att.q_proj), ("key", att.k_proj), ("value", att.v_proj)):
      add(enc + f"MultiHeadDotProductAttention_0/{name}/kernel",
          _np(lin.weight).T.reshape(dv, hv, dv // hv))
      add(enc + f"MultiHeadDotProductAttention_0/{name}/bias", _np(lin.bias).reshape(hv, dv // hv))
    add(enc + "MultiHeadDotProductAttention_0/out/kernel",
        _np(att.out_proj.weight).T.reshape(hv, dv // hv, dv))
    add(enc + "MultiHeadDotProductAttention_0/out/bias", _np(att.out_proj.bias))
  h, k, e, w = d["num_heads"], d["num_kv_heads"], d["head_dim"], d["width"]
  for layer in lm.layers:
    att = layer.self_attn
    add("llm/layers/attn/q_einsum/w", _np(att.q_proj.weight).reshape(h, e, w).transpose(0, 2, 1))
    add("llm/layers/attn/kv_einsum/w", np.stack([
        _np(att.k_proj.weight).reshape(k, e, w).transpose(0, 2, 1),
        _np(att.v_proj.weight).reshape(k, e, w).transpose(0, 2, 1)]))
    add("llm/layers/attn/attn_vec_einsum/w", _np(att.o_proj.weight).T.reshape(h, e, w))
    add("llm/layers/mlp/gating_einsum", np.stack([_np(layer.mlp.gate_proj.weight).T,
                                                  _np(layer.mlp.up_proj.weight).T]))
    add("llm/layers/mlp/linear", _np(layer.mlp.down_proj.weight).T)
    add("llm/layers/pre_attention_norm/scale", _np(layer.input_layernorm.weight))
    add("llm/layers/pre_ffw_norm/scale", _np(layer.post_attention_layernorm.weight))
  out.update({name: np.stack(v) for name, v in blocks.items()})
  return out


def openpi_expert_tree(seed: int = 1) -> dict[str, np.ndarray]:
  """A random pi0.5 action expert and its projections under openpi's names."""
  d = DIMS
  rng = np.random.default_rng(seed)
  L, h, k, e = d["depth"], d["num_heads"], d["num_kv_heads"], d["head_dim"]
  w, m, a = d["expert_width"], d["expert_mlp_dim"], d["action_dim"]
  r = lambda *s: (rng.standard_normal(s) * s[-1] ** -0.5).astype(np.float32)
  llm = "PaliGemma/llm/"
  return {
      llm + "layers/attn/q_einsum_1/w": r(L, h, w, e),
      llm + "layers/attn/kv_einsum_1/w": r(L, 2, k, w, e),
      llm + "layers/attn/attn_vec_einsum_1/w": r(L, h, e, w),
      llm + "layers/mlp_1/gating_einsum": r(L, 2, w, m),
      llm + "layers/mlp_1/linear": r(L, m, w),
      llm + "layers/pre_attention_norm_1/Dense_0/kernel": r(L, w, 3 * w),
      llm + "layers/pre_attention_norm_1/Dense_0/bias": r(L, 3 * w),
      llm + "layers/pre_ffw_norm_1/Dense_0/kernel": r(L, w, 3 * w),
      llm + "layers/pre_ffw_norm_1/Dense_0/bias": r(L, 3 * w),
      llm + "final_norm_1/Dense_0/kernel": r(w, 3 * w),
      llm + "final_norm_1/Dense_0/bias": r(3 * w),
      "action_in_proj/kernel": r(a, w), "action_in_proj/bias": r(w),
      "time_mlp_in/kernel": r(w, w), "time_mlp_in/bias": r(w),
      "time_mlp_out/kernel": r(w, w), "time_mlp_out/bias": r(w),
      "action_out_proj/kernel": r(w, a), "action_out_proj/bias": r(a),
  }


@torch.no_grad()
def reference_outputs(model, images: np.ndarray, ids: np.ndarray) -> dict[str, np.ndarray]:
  """PaliGemma's own modules, composed as its forward composes them."""
  pixels = torch.from_numpy(images.astype(np.float32) / 127.5 - 1.0).permute(0, 3, 1, 2)
  feats = model.model.vision_tower(pixel_values=pixels).last_hidden_state
  feats = model.model.multi_modal_projector(feats)                      # [N, P, width]
  lm = model.model.language_model
  width = DIMS["width"]
  text = lm.embed_tokens(torch.from_numpy(ids)[None].long())           # Gemma scales inside
  img = feats.reshape(1, -1, width) / width ** 0.5                     # as PaliGemma does
  embeds = torch.cat([img, text], 1)
  n = embeds.shape[1]
  full = torch.zeros(1, 1, n, n)                                       # prefix-LM: all visible
  out = lm(inputs_embeds=embeds, attention_mask=full, position_ids=torch.arange(n)[None]).last_hidden_state
  logits = model.lm_head(out)
  t = text.shape[1]
  causal = torch.triu(torch.full((t, t), torch.finfo(torch.float32).min), 1)[None, None]
  causal_out = lm(inputs_embeds=text, attention_mask=causal,
                  position_ids=torch.arange(t)[None]).last_hidden_state
  return {"ref/vision": _np(feats.reshape(-1, width)), "ref/prefix_hidden": _np(out[0]),
          "ref/logits": _np(logits[0]), "ref/causal_hidden": _np(causal_out[0])}


def main(argv: list[str]) -> None:
  if len(argv) != 1:
    raise SystemExit("usage: reference_fixture.py OUT.npz")
  model = build_model()
  rng = np.random.default_rng(0)
  d = DIMS
  images = rng.integers(0, 256, (d["cameras"], d["image_size"], d["image_size"], 3), dtype=np.uint8)
  ids = rng.integers(1, d["vocab_size"] - 1, (d["text_tokens"],)).astype(np.int32)
  bv = big_vision_tree(model)
  arrays = {f"paligemma/{k}": v for k, v in bv.items()}
  arrays.update({f"openpi/PaliGemma/{k}": v for k, v in bv.items()})
  arrays.update({f"openpi/{k}": v for k, v in openpi_expert_tree().items()})
  arrays.update({f"config/{k}": np.int32(v) for k, v in d.items()})
  arrays.update({"inputs/images": images, "inputs/ids": ids})
  arrays.update(reference_outputs(model, images, ids))
  arrays = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in arrays.items()}
  np.savez_compressed(argv[0], **arrays)
  print(f"wrote {argv[0]}: {len(arrays)} arrays, {sum(v.nbytes for v in arrays.values())} bytes")


if __name__ == "__main__":
  main(sys.argv[1:])
