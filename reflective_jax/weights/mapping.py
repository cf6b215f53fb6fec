"""Name mapping tables: which source tensors (big_vision PaliGemma ``.npz``, openpi
``Pi0`` params) become which leaf of this project's policy params, and how.

A ``Rule`` names its destination (a '/'-joined path in ``policy.policy_spec``), its
source tensors with the shapes they must have for the target config (``None`` = any
size on that axis; the built destination's shape is checked too), and a pure ``build``
from the source arrays to the destination array (jnp ops, so ``jax.eval_shape`` plans
a conversion from shapes alone). ``rules(kind, cfg, names)`` returns the table
for one source (``names``: the source's tensor names, which tell pi0 from pi0.5) and
``FRESH_ZEROS`` the destinations set to zeros so that the imported model computes what
the source does (parts this project adds that the source has no counterpart for).

Layouts (L = depth, H heads, K kv heads, E head dim, D width, F mlp dim; ViT: d, h, e):

  source                                         destination
  img/embedding/kernel [p, p, 3, d]              vit/patch [p*p*3, d] (row-major patch pixels)
  img/.../MultiHeadDotProductAttention_0/{query,key,value}/kernel [L, d, h, e]
                                                 vit/layers/qkv [L, 3, d, d]
  llm/layers/attn/q_einsum/w [L, H, D, E]        decoder/layers/vlm/q [L, D, H, E]
  llm/layers/attn/kv_einsum/w [L, 2, K, D, E]    decoder/layers/vlm/kv [L, 2, D, K, E]
  llm/layers/attn/attn_vec_einsum/w [L, H, E, D] decoder/layers/vlm/o (same layout)
  llm/layers/mlp/gating_einsum [L, 2, D, F]      decoder/layers/vlm/gate_up (same)
  ..._1 (openpi's second expert)                 decoder/layers/expert/...
  pre_*_norm_1/Dense_0/{kernel,bias} [L, D, 3D]  ada_*, ada_*_b [L, D, 3, D], [L, 3, D]
                                                 (openpi's gate g enters as x + g f(x);
                                                 here the gate is 1 + modulation, so the
                                                 gate bias maps minus 1)
  action_in_proj / action_out_proj [32, D]/[D, 32]  action_in / action_out, sliced to the
                                                 first ``action_dim`` action dims (openpi
                                                 zero-pads actions to 32)
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp

from reflective_jax.model.configs import ModelConfig

OPENPI, PALIGEMMA = "openpi", "paligemma"
KINDS = (OPENPI, PALIGEMMA)


@dataclasses.dataclass(frozen=True)
class Rule:
  dst: str
  srcs: tuple[str, ...]
  shapes: tuple[tuple[int | None, ...], ...]   # expected shape of each source
  build: Callable[..., np.ndarray]
  note: str = ""


# Destinations set to zeros on import (no counterpart in the source; zero makes them
# inert, so the imported model computes what the source computes).
FRESH_ZEROS = {
    PALIGEMMA: {"vit/camera": "per-camera embedding (PaliGemma has none)"},
    OPENPI: {"vit/camera": "per-camera embedding (PaliGemma has none)",
             "query_pos": "per-slot query embedding (openpi positions action tokens by RoPE only)"},
}
# Tensors of openpi's pi0 (not pi0.5) that this model has no place for: pi0 feeds the
# state as a continuous token and mixes time into the action tokens by an MLP.
PI0_ONLY = ("state_proj/kernel", "state_proj/bias", "action_time_mlp_in/kernel",
            "action_time_mlp_in/bias", "action_time_mlp_out/kernel", "action_time_mlp_out/bias")


def _vit_rules(cfg: ModelConfig, pre: str) -> list[Rule]:
  d, h, p, n, L = cfg.vit_width, cfg.vit_heads, cfg.patch_size, cfg.num_patches, cfg.vit_depth
  e = d // h
  blk = f"{pre}img/Transformer/encoderblock/"
  mha = blk + "MultiHeadDotProductAttention_0/"
  same = lambda x: x
  rules = [
      Rule("vit/patch", (f"{pre}img/embedding/kernel",), ((p, p, 3, d),),
           lambda k: k.reshape(p * p * 3, d)),
      Rule("vit/patch_b", (f"{pre}img/embedding/bias",), ((d,),), same),
      Rule("vit/pos", (f"{pre}img/pos_embedding",), ((1, n, d),), lambda x: x.reshape(n, d)),
      Rule("vit/layers/qkv", tuple(mha + f"{s}/kernel" for s in ("query", "key", "value")),
           ((L, d, h, e),) * 3, lambda *ws: jnp.stack([w.reshape(L, d, d) for w in ws], 1)),
      Rule("vit/layers/qkv_b", tuple(mha + f"{s}/bias" for s in ("query", "key", "value")),
           ((L, h, e),) * 3, lambda *bs: jnp.stack([b.reshape(L, d) for b in bs], 1)),
      Rule("vit/layers/o", (mha + "out/kernel",), ((L, h, e, d),), lambda w: w.reshape(L, d, d)),
      Rule("vit/layers/o_b", (mha + "out/bias",), ((L, d),), same),
      Rule("vit/ln", (f"{pre}img/Transformer/encoder_norm/scale",), ((d,),), same),
      Rule("vit/ln_b", (f"{pre}img/Transformer/encoder_norm/bias",), ((d,),), same),
      Rule("vit/proj", (f"{pre}img/head/kernel",), ((d, cfg.width),), same),
      Rule("vit/proj_b", (f"{pre}img/head/bias",), ((cfg.width,),), same),
  ]
  for dst, src, shape in (("ln1", "LayerNorm_0/scale", (L, d)), ("ln1_b", "LayerNorm_0/bias", (L, d)),
                          ("ln2", "LayerNorm_1/scale", (L, d)), ("ln2_b", "LayerNorm_1/bias", (L, d)),
                          ("fc1", "MlpBlock_0/Dense_0/kernel", (L, d, cfg.vit_mlp_dim)),
                          ("fc1_b", "MlpBlock_0/Dense_0/bias", (L, cfg.vit_mlp_dim)),
                          ("fc2", "MlpBlock_0/Dense_1/kernel", (L, cfg.vit_mlp_dim, d)),
                          ("fc2_b", "MlpBlock_0/Dense_1/bias", (L, d))):
    rules.append(Rule(f"vit/layers/{dst}", (blk + src,), (shape,), same))
  return rules


def _gemma_layer_rules(cfg: ModelConfig, pre: str, suffix: str, dst: str, width: int,
                       mlp_dim: int) -> list[Rule]:
  L, H, K, E = cfg.depth, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
  lay = f"{pre}llm/layers/"
  return [
      Rule(f"{dst}/q", (f"{lay}attn/q_einsum{suffix}/w",), ((L, H, width, E),),
           lambda w: w.transpose(0, 2, 1, 3)),
      Rule(f"{dst}/kv", (f"{lay}attn/kv_einsum{suffix}/w",), ((L, 2, K, width, E),),
           lambda w: w.transpose(0, 1, 3, 2, 4)),
      Rule(f"{dst}/o", (f"{lay}attn/attn_vec_einsum{suffix}/w",), ((L, H, E, width),), lambda w: w),
      Rule(f"{dst}/gate_up", (f"{lay}mlp{suffix}/gating_einsum",), ((L, 2, width, mlp_dim),),
           lambda w: w),
      Rule(f"{dst}/down", (f"{lay}mlp{suffix}/linear",), ((L, mlp_dim, width),), lambda w: w),
  ]


def _vlm_rules(cfg: ModelConfig, pre: str) -> list[Rule]:
  L, D = cfg.depth, cfg.width
  llm = f"{pre}llm/"
  return _vit_rules(cfg, pre) + _gemma_layer_rules(cfg, pre, "", "decoder/layers/vlm", D, cfg.mlp_dim) + [
      Rule("lang_embed", (f"{llm}embedder/input_embedding",), ((cfg.vocab_size, D),), lambda w: w),
      Rule("decoder/layers/vlm/attn_norm", (f"{llm}layers/pre_attention_norm/scale",), ((L, D),),
           lambda w: w),
      Rule("decoder/layers/vlm/mlp_norm", (f"{llm}layers/pre_ffw_norm/scale",), ((L, D),),
           lambda w: w),
      Rule("decoder/vlm_final_norm", (f"{llm}final_norm/scale",), ((D,),), lambda w: w),
  ]


def _ada_bias(bias, w: int):
  """openpi's [..., 3 w] modulation bias -> [..., 3, w] with the gate row minus 1."""
  return bias.reshape(*bias.shape[:-1], 3, w) - jnp.array([0.0, 0.0, 1.0])[:, None]


def _norm_as_ada_bias(scale):
  """A plain RMSNorm gain [..., w] as an adaRMSNorm bias [..., 3, w]: scale, no shift,
  gate 1 (bias 0, since the gate here is 1 + modulation)."""
  z = jnp.zeros_like(scale)
  return jnp.stack([scale, z, z], -2)


def _expert_rules(cfg: ModelConfig, names: set[str]) -> list[Rule]:
  L, W, A = cfg.depth, cfg.expert_width, cfg.action_dim
  lay = "PaliGemma/llm/layers/"
  rules = _gemma_layer_rules(cfg, "PaliGemma/", "_1", "decoder/layers/expert", W, cfg.expert_mlp_dim)
  pi05 = f"{lay}pre_attention_norm_1/Dense_0/kernel" in names
  for dst, norm in (("ada_attn", "pre_attention_norm_1"), ("ada_mlp", "pre_ffw_norm_1")):
    if pi05:
      rules += [
          Rule(f"decoder/layers/expert/{dst}", (f"{lay}{norm}/Dense_0/kernel",), ((L, W, 3 * W),),
               lambda k: k.reshape(L, W, 3, W)),
          Rule(f"decoder/layers/expert/{dst}_b", (f"{lay}{norm}/Dense_0/bias",), ((L, 3 * W),),
               lambda b: _ada_bias(b, W), "gate bias minus 1"),
      ]
    else:   # pi0: plain RMSNorm in the expert; the modulation kernel stays zero
      rules.append(Rule(f"decoder/layers/expert/{dst}_b", (f"{lay}{norm}/scale",), ((L, W),),
                        _norm_as_ada_bias, "pi0 RMSNorm gain as adaRMSNorm scale bias"))
  fin = "PaliGemma/llm/final_norm_1/"
  if pi05:
    rules += [
        Rule("decoder/expert_final_ada", (fin + "Dense_0/kernel",), ((W, 3 * W),),
             lambda k: k.reshape(W, 3, W)[:, :2], "scale and shift (openpi drops the gate)"),
        Rule("decoder/expert_final_ada_b", (fin + "Dense_0/bias",), ((3 * W,),),
             lambda b: b.reshape(3, W)[:2], "scale and shift (openpi drops the gate)"),
        Rule("flow_time/w1", ("time_mlp_in/kernel",), ((W, W),), lambda w: w),
        Rule("flow_time/b1", ("time_mlp_in/bias",), ((W,),), lambda w: w),
        Rule("flow_time/w2", ("time_mlp_out/kernel",), ((W, W),), lambda w: w),
        Rule("flow_time/b2", ("time_mlp_out/bias",), ((W,),), lambda w: w),
    ]
  else:
    rules.append(Rule("decoder/expert_final_norm", (fin + "scale",), ((W,),), lambda w: w))
  rules += [
      Rule("action_in", ("action_in_proj/kernel",), ((None, W),), lambda w: w[:A],
           f"first {A} action dims"),
      Rule("action_in_b", ("action_in_proj/bias",), ((W,),), lambda w: w),
      Rule("action_out", ("action_out_proj/kernel",), ((W, None),), lambda w: w[:, :A],
           f"first {A} action dims"),
      Rule("action_out_b", ("action_out_proj/bias",), ((None,),), lambda w: w[:A],
           f"first {A} action dims"),
  ]
  return rules


def rules(kind: str, cfg: ModelConfig, names: set[str]) -> list[Rule]:
  """The mapping table of a ``kind`` source (``KINDS``) onto ``cfg``'s params."""
  if kind == PALIGEMMA:
    return _vlm_rules(cfg, "")
  if kind == OPENPI:
    return _vlm_rules(cfg, "PaliGemma/") + _expert_rules(cfg, names)
  raise ValueError(f"unknown source format {kind!r}; valid: {KINDS}")


def is_pi05(names: set[str]) -> bool:
  return "PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel" in names


def expected_source(kind: str, cfg: ModelConfig, variant: str = "pi05",
                    source_action_dim: int = 32) -> dict[str, tuple[int, ...]]:
  """The source tensors (name -> shape) the table reads for ``cfg``: the layout of a
  checkpoint of this size (``variant``: 'pi05' or 'pi0' for openpi; openpi pads actions
  to ``source_action_dim``). For planning and sizing without the real weights."""
  if variant not in ("pi05", "pi0"):
    raise ValueError(f"unknown openpi variant {variant!r}; valid: ('pi05', 'pi0')")
  probe = {"PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel"} if variant == "pi05" else set()
  out = {}
  for rule in rules(kind, cfg, probe):
    for src, shape in zip(rule.srcs, rule.shapes):
      out[src] = tuple(source_action_dim if s is None else s for s in shape)
  if kind == OPENPI and variant == "pi0":
    w, a = cfg.expert_width, source_action_dim
    out.update(dict(zip(PI0_ONLY, ((a, w), (w,), (2 * w, w), (w,), (w, w), (w,)))))
  return out
