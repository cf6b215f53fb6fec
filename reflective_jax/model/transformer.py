"""Gemma-style Mixture-of-Transformers decoder: two experts, one attention per layer.

Prefix tokens (language, time, images, proprio, past actions, consequences) run
through the VLM expert's weights; query tokens (the noisy action chunk being
denoised) through the action expert's weights, which are narrower and carry
adaRMSNorm time conditioning (pi0.5). In every layer both streams' queries, keys
and values are concatenated and attend jointly under the block-causal mask, after
the keys/values of an optional external cache (the KV cache at inference).

Shapes: prefix stream xp [B, Lp, D], query stream xq [B, Lq, Dq], cond [B, Lq, Dq],
external cache keys/values [X, B, S, Hkv, E] stored *before* RoPE, so that a cache
window can be re-positioned without recomputation. RMSNorm, RoPE and softmax run in
float32; matmuls in ``cfg.dtype``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from reflective_jax import array_typing as at
from reflective_jax.kernels import decode as decode_kernel
from reflective_jax.model import attention, layer_loop
from reflective_jax.model import params as P
from reflective_jax.model.configs import MLP_GATE_UP, ModelConfig


class Tokens(NamedTuple):
  """Layout of a group of tokens: frame ids, roles and RoPE positions, each int32[B, n]."""
  frame: at.Int[at.Array, "B n"]
  role: at.Int[at.Array, "B n"]
  pos: at.Int[at.Array, "B n"]


def concat_tokens(*groups: Tokens | None) -> Tokens:
  groups = [g for g in groups if g is not None]
  return Tokens(*(jnp.concatenate(parts, axis=1) for parts in zip(*groups)))


# ----------------------------------------------------------------------------- specs


def _expert_layer_spec(cfg: ModelConfig, width: int, mlp_dim: int, ada: bool):
  h, kv, e = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
  spec = {
      "q": P.dense(width, (width, h, e), (P.EMBED, P.HEADS, P.HEAD_DIM)),
      "kv": P.dense(width, (2, width, kv, e), (None, P.EMBED, P.KV_HEADS, P.HEAD_DIM)),
      "o": P.dense(h * e, (h, e, width), (P.HEADS, P.HEAD_DIM, P.EMBED)),
      "gate_up": P.dense(width, (2, width, mlp_dim), (None, P.EMBED, P.MLP)),
      "down": P.dense(mlp_dim, (mlp_dim, width), (P.MLP, P.EMBED)),
  }
  if ada:  # adaRMSNorm: scale, shift, gate for attention and MLP from the time condition.
    spec["ada_attn"] = P.zeros((width, 3, width), (None, None, P.EMBED))
    spec["ada_mlp"] = P.zeros((width, 3, width), (None, None, P.EMBED))
    if cfg.ada_bias:  # openpi pi0.5's Dense biases (its gate is the bias + 1, see ada_rms_norm)
      spec["ada_attn_b"] = P.zeros((3, width), (None, P.EMBED))
      spec["ada_mlp_b"] = P.zeros((3, width), (None, P.EMBED))
  else:  # RMSNorm gains
    spec["attn_norm"] = P.zeros((width,), (P.EMBED,))
    spec["mlp_norm"] = P.zeros((width,), (P.EMBED,))
  return spec


def decoder_spec(cfg: ModelConfig):
  layer = {"vlm": _expert_layer_spec(cfg, cfg.width, cfg.mlp_dim, ada=False),
           "expert": _expert_layer_spec(cfg, cfg.expert_width, cfg.expert_mlp_dim, ada=True)}
  spec = {"layers": P.stacked(layer, cfg.depth),
          "vlm_final_norm": P.zeros((cfg.width,), (P.EMBED,)),
          "expert_final_norm": P.zeros((cfg.expert_width,), (None,)),
          "expert_final_ada": P.zeros((cfg.expert_width, 2, cfg.expert_width), (None, None, None))}
  if cfg.ada_bias:
    spec["expert_final_ada_b"] = P.zeros((2, cfg.expert_width), (None, None))
  return spec


# ----------------------------------------------------------------------------- pieces


def rms_norm(x, scale, eps: float = 1e-6):
  """Gemma RMSNorm with a (1 + scale) gain, in float32."""
  x32 = x.astype(jnp.float32)
  y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + eps)
  return (y * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)


def ada_modulation(cond: at.Float[at.Array, "*B Dc"], w: at.Float[at.Array, "Dc S D"], b=None
                   ) -> at.Float[at.Array, "*B S D"]:
  """adaRMSNorm's modulation float32[..., S, D] (S=3: scale, shift, gate; S=2 for the final
  norm) of ``cond [..., Dc]`` through ``w [Dc, S, D]`` (+ bias ``b [S, D]``): the products of
  ``cond``'s and ``w``'s values summed in float32."""
  mod = jnp.einsum("...D,DSE->...SE", cond, w, preferred_element_type=jnp.float32)
  return mod if b is None else mod + b.astype(jnp.float32)


def ada_apply(x: at.Float[at.Array, "*B L D"], mod: at.Float[at.Array, "*B L S D"], gain=None):
  """RMSNorm of ``x`` (with ``rms_norm``'s ``gain``, none by default), scaled and shifted by
  ``mod`` (``ada_modulation``, S >= 2, broadcast over ``x``'s leading axes); returns (y in
  ``x``'s dtype, residual gate float32 = 1 + mod[..., 2, :], or None for S=2)."""
  gain = jnp.zeros(x.shape[-1], jnp.float32) if gain is None else gain
  y = rms_norm(x, gain).astype(jnp.float32)
  y = (y * (1.0 + mod[..., 0, :]) + mod[..., 1, :]).astype(x.dtype)
  return y, (1.0 + mod[..., 2, :] if mod.shape[-2] > 2 else None)


def ada_rms_norm(x, cond, w, b=None):
  """adaRMSNorm: RMSNorm without gain, modulated by ``cond`` [B, L, Dc] through ``w``
  [Dc, 3, D] (+ bias ``b`` [3, D]); returns (y, residual gate), gate = 1 + modulation.

  The modulation is zero-initialised, so at init y is a plain RMSNorm and the gate is 1.
  (openpi's gate is the modulation itself, x + gate * f(x); its bias maps here minus 1.)
  """
  return ada_apply(x, ada_modulation(cond, w, b))


def _qkv(cfg: ModelConfig, p, x, dtype):
  q = jnp.einsum("BLD,DHE->BLHE", x, p["q"].astype(dtype))
  k, v = P.stacked_matmul(x, p["kv"], dtype, parts=(2, cfg.num_kv_heads, cfg.head_dim))
  return q, k, v


def _geglu(p, x, dtype, gate_up=None):
  """The gated MLP of one expert. A stacked ``gate_up`` [2, D, M] (training) runs as two
  GEMMs over its contiguous halves: their cotangents are then two arrays that the GELU's
  backward writes in one pass, where one [D, 2M] GEMM's cotangent is their interleaved
  concatenation, which XLA builds in a pass of its own with the GELU recomputed for each
  half. The GEMM form of ``serving_layers`` ([D, 2M]) runs as one GEMM. ``gate_up``:
  ``(x, w_gate, w_up) -> (gate, up)`` in place of the two GEMMs (x and the halves in
  ``dtype``; the stacked form only), for ``layer_loop``'s taps."""
  w = p["gate_up"]
  if w.ndim == 3:
    x = x.astype(dtype)
    w_gate, w_up = w[0].astype(dtype), w[1].astype(dtype)
    halves = (x @ w_gate, x @ w_up) if gate_up is None else gate_up(x, w_gate, w_up)
  else:
    halves = P.stacked_matmul(x, w, dtype, parts=(2, p["down"].shape[0]))
  gate, up = (checkpoint_name(a, MLP_GATE_UP) for a in halves)   # kept by "attention_mlp_saveable"
  return jnp.einsum("BLM,MD->BLD", jax.nn.gelu(gate, approximate=True) * up,
                    p["down"].astype(dtype))


def modulations(params, cond: at.Float[at.Array, "*B Dq"]) -> dict:
  """Every adaRMSNorm modulation of the action expert for the time condition ``cond``:
  {"layers": {"attn", "mlp": float32[X, ..., 3, Dq]}, "final": float32[..., 2, Dq]}, what
  ``decode(..., modulation=)`` takes instead of computing them from ``cond`` per layer.
  They depend on ``cond`` and the weights alone: a caller that runs ``decode`` several
  times for conditions known in advance (the Euler steps of ``cache.act``) computes them
  all at once, outside its loop. ``params``: the decoder's, stacked or ``serving_layers``."""
  layers = params["layers"]

  def of(name):
    if isinstance(layers, tuple):
      return jnp.stack([ada_modulation(cond, l["expert"][f"ada_{name}"], l["expert"].get(f"ada_{name}_b"))
                        for l in layers])
    e = layers["expert"]
    mod = jnp.einsum("...D,XDSE->X...SE", cond, e[f"ada_{name}"], preferred_element_type=jnp.float32)
    b = e.get(f"ada_{name}_b")
    if b is not None:   # [X, S, E] against mod [X, ..., S, E]
      mod = mod + b.astype(jnp.float32).reshape(b.shape[:1] + (1,) * (cond.ndim - 1) + b.shape[1:])
    return mod

  return {"layers": {"attn": of("attn"), "mlp": of("mlp")},
          "final": ada_modulation(cond, params["expert_final_ada"], params.get("expert_final_ada_b"))}


def serving_layers(cfg: ModelConfig, params) -> dict:
  """The decoder's ``params`` in the form inference reads without copying a weight per
  layer or per denoising step: ``layers`` a tuple of ``cfg.depth`` per-layer trees (each
  layer's weights their own buffers, where slicing the stacked ones inside a loop makes
  XLA copy them at every iteration), the projections in ``cfg.dtype`` and the stacked
  ones (``kv``, ``gate_up``) as the GEMM matrices ``params.as_gemm`` makes. ``decode``
  runs this form layer by layer, as with ``scan_layers`` False, with the same values.
  Built once, outside the jitted step (``cache.serving_params``)."""
  layers = params["layers"]
  if isinstance(layers, tuple):
    return params
  dtype = jnp.dtype(cfg.dtype)
  per_layer = tuple({name: P.inference_layer(jax.tree.map(lambda a: a[i], sub), dtype,
                                             cast=("q", "o", "down"), gemm=("kv", "gate_up"))
                     for name, sub in layers.items()} for i in range(cfg.depth))
  return {**params, "layers": per_layer}


# ----------------------------------------------------------------------------- layer


def _layer(cfg: ModelConfig, p, xp, xq, cond, tokens: Tokens, ext_kv, n_ext: int, static=None,
           prepared=None, ext_rotated: bool = False, backend: str = "xla", mod=None,
           taps=None, prefix_out: bool = True):
  """One MoT layer. ``tokens`` lays out [ext (n_ext) | prefix | query]; returns the new
  streams and the prefix stream's (pre-RoPE keys, values) for writing into a cache.
  ``static``: numpy (frame ids, roles) of the same tokens with nothing PAD (``splash``);
  ``prepared``: ``attention.prepare``'s keyword arguments, built once per ``decode``;
  ``ext_rotated``: the external keys already carry RoPE (``rotate_cache_keys``);
  ``backend``: the attention backend (``transformer.decode`` resolves it from the config);
  ``mod``: this layer's {"attn", "mlp"} modulations (``modulations``), or None to compute
  them from ``cond``; ``taps``: ``layer_loop``'s stand-ins for the pallas attention call
  (``taps.attend``, ``block_sparse.attend``'s arguments) and the prefix stream's gate/up
  GEMMs (``taps.gate_up``, as ``_geglu``'s), or None; ``prefix_out`` False: the prefix
  stream's queries, outputs and MLP are not computed (its keys and values are) and the
  prefix stream comes back unchanged, for a last layer whose prefix outputs nothing reads
  (``prepared`` then made for the query stream's queries alone)."""
  dtype = jnp.dtype(cfg.dtype)
  qs, ks, vs, gates = [], [], [], {}
  if xp is not None:
    hp = rms_norm(xp, p["vlm"]["attn_norm"])
    q, k, v = _qkv(cfg, p["vlm"], hp, dtype)
    if prefix_out:
      qs.append(q)
    ks.append(k), vs.append(v)
  if xq is not None:
    hq, gates["attn"] = ada_apply(xq, _layer_modulation(p, cond, mod, "attn"))
    q, k, v = _qkv(cfg, p["expert"], hq, dtype)
    qs.append(q), ks.append(k), vs.append(v)
  new_prefix_kv = (ks[0], vs[0]) if xp is not None else None
  lp = 0 if xp is None else xp.shape[1]
  q_first = n_ext if prefix_out else n_ext + lp     # the first token whose query is computed
  q_tok = Tokens(*(a[:, q_first:] for a in tokens))
  q = attention.apply_rope(jnp.concatenate(qs, axis=1), q_tok.pos)
  k = attention.apply_rope(jnp.concatenate(ks, axis=1), tokens.pos[:, n_ext:])
  v = jnp.concatenate(vs, axis=1)
  kw = dict(prepared or {})
  split = ext_kv is not None and cfg.split_cache_attention and backend == "xla"
  if ext_kv is not None:
    ext_k = ext_kv[0].astype(dtype)
    if not ext_rotated:
      ext_k = attention.apply_rope(ext_k, tokens.pos[:, :n_ext])
    ext_v = ext_kv[1].astype(dtype)
    if not split:
      k, v = jnp.concatenate([ext_k, k], axis=1), jnp.concatenate([ext_v, v], axis=1)
  if backend == "splash" and static is not None:   # attend refuses 'splash' without them
    kw = {"static_q_layout": (static[0][n_ext:], static[1][n_ext:]), "static_k_layout": static}
  if split:   # one softmax over [cache | new] keys, without concatenating them
    mask = kw["mask"]
    out = attention.dense_attention_parts(
        q, [(ext_k, ext_v, mask[..., :n_ext]), (k, v, mask[..., n_ext:])])
  elif taps is not None:
    if backend != "pallas":
      raise ValueError(f"layer taps stand in for the pallas attention call, not {backend!r}")
    out = taps.attend(q, k, v, (q_tok.frame, q_tok.role), (tokens.frame, tokens.role), **kw)
  else:
    out = attention.attend(q, k, v, (q_tok.frame, q_tok.role), (tokens.frame, tokens.role),
                           backend=backend, **kw)
  lp_out = lp if prefix_out else 0                  # prefix rows in ``out``
  if xp is not None and prefix_out:
    xp = xp + jnp.einsum("BLHE,HED->BLD", out[:, :lp], p["vlm"]["o"].astype(dtype))
    xp = xp + _geglu(p["vlm"], rms_norm(xp, p["vlm"]["mlp_norm"]), dtype,
                     None if taps is None else taps.gate_up)
  if xq is not None:
    attn_q = jnp.einsum("BLHE,HED->BLD", out[:, lp_out:], p["expert"]["o"].astype(dtype))
    xq = xq + (gates["attn"] * attn_q).astype(xq.dtype)
    hq, gate = ada_apply(xq, _layer_modulation(p, cond, mod, "mlp"))
    xq = xq + (gate * _geglu(p["expert"], hq, dtype)).astype(xq.dtype)
  return xp, xq, new_prefix_kv


def _layer_modulation(p, cond, mod, name: str):
  if mod is not None:
    return mod[name]
  return ada_modulation(cond, p["expert"][f"ada_{name}"], p["expert"].get(f"ada_{name}_b"))


def decode(
    cfg: ModelConfig,
    params,
    xp: at.Float[at.Array, "B Lp D"] | None,
    xq: at.Float[at.Array, "B Lq Dq"] | None,
    cond: at.Float[at.Array, "B Lq Dq"] | None,
    tokens: Tokens,
    ext_kv: tuple[at.Float[at.Array, "X B S Hkv E"], at.Float[at.Array, "X B S Hkv E"]] | None = None,
    static: tuple[np.ndarray, np.ndarray] | None = None,
    ext_rotated: bool = False,
    backend: str | None = None,
    prepared: dict | None = None,
    modulation: dict | None = None,
    site: str = "packed",
    prefix_output: bool = True,
):
  """Runs all layers. ``tokens`` covers [ext cache (S) | prefix (Lp) | query (Lq)];
  ``static`` is their numpy (frame ids, roles) before PAD is applied (read by ``splash``);
  ``ext_rotated``: ``ext_kv``'s keys already carry RoPE at ``tokens.pos[:, :S]``
  (``rotate_cache_keys``), so the layers rotate only the new keys; ``backend``: the
  attention backend, ``cfg.attention`` if None (``cfg.act_attention`` for the cached
  denoising step, where ``decode`` is valid too). What the backend derives from the
  layouts alone (the dense mask of ``xla`` and ``cudnn``, the ``pallas`` kernel's plan) is
  built once here, not once per layer (``attention.prepare``), unless the caller passes it
  as ``prepared`` (built once for several calls over the same layouts); ``site``: which
  call this is (``configs.ATTENTION_SITES``), for the kernels' tiles. ``modulation``:
  the query stream's adaRMSNorm modulations (``modulations``), used instead of ``cond``.
  ``params``: stacked (``cfg.scan_layers`` says whether a loop runs them) or
  ``serving_layers`` (always run layer by layer). ``prefix_output`` False: the caller
  reads only the query stream (training's loss), so with ``cfg.layer_loop`` "explicit"
  the layers run through ``layer_loop.run`` (no cache, both streams), whose last layer
  skips the prefix stream's queries, outputs and MLP, and the first and third values
  returned are None.

  Returns (final-normed prefix stream or None, final-normed query stream or None,
  prefix keys/values per layer [X, B, Lp, Hkv, E] (pre-RoPE) or None).
  """
  n_ext = 0 if ext_kv is None else ext_kv[0].shape[2]
  dtype = jnp.dtype(cfg.dtype)
  xp = None if xp is None else xp.astype(dtype)
  xq = None if xq is None else xq.astype(dtype)

  backend = backend or cfg.attention
  if prepared is None:
    prepared = prepare(cfg, tokens, n_ext, backend, site, static)

  def body(carry, layer_in):
    xp_, xq_ = carry
    p, ext, mod = layer_in
    xp_, xq_, kv = _layer(cfg, p, xp_, xq_, cond, tokens, ext, n_ext, static, prepared,
                          ext_rotated, backend, mod)
    return (xp_, xq_), kv

  body = cfg.checkpointed(body)
  layers = params["layers"]
  layer_mods = None if modulation is None else modulation["layers"]
  if (not prefix_output and cfg.layer_loop == "explicit" and backend == "pallas"
      and ext_kv is None and modulation is None and xp is not None and xq is not None
      and not isinstance(layers, tuple)):
    xq = _explicit_loop(cfg, layers, xp, xq, cond, tokens, prepared, static, site)
    final = ada_modulation(cond, params["expert_final_ada"], params.get("expert_final_ada_b"))
    return None, ada_apply(xq, final, params["expert_final_norm"])[0], None
  if cfg.scan_layers and not isinstance(layers, tuple):
    (xp, xq), kv = jax.lax.scan(body, (xp, xq), (layers, ext_kv, layer_mods))
  else:
    kvs = []
    for i in range(cfg.depth):
      p_i = layers[i] if isinstance(layers, tuple) else jax.tree.map(lambda a: a[i], layers)
      (xp, xq), kv_i = body((xp, xq), (p_i, *jax.tree.map(lambda a: a[i], (ext_kv, layer_mods))))
      kvs.append(kv_i)
    kv = None if xp is None else jax.tree.map(lambda *a: jnp.stack(a), *kvs)
  if xp is not None:
    xp = rms_norm(xp, params["vlm_final_norm"])
  if xq is not None:
    final = (modulation["final"] if modulation is not None else
             ada_modulation(cond, params["expert_final_ada"], params.get("expert_final_ada_b")))
    xq, _ = ada_apply(xq, final, params["expert_final_norm"])
  return xp, xq, kv


def _explicit_loop(cfg: ModelConfig, layers, xp, xq, cond, tokens: Tokens, prepared: dict,
                   static, site: str):
  """The query stream after every layer, through ``layer_loop.run``: the scanned layers
  with ``prepared``'s plan, the last with a plan for the query stream's queries alone
  (its prefix outputs are not computed); the last ``cfg.keep_mlp_layers`` scanned layers
  keep their prefix gate and up."""
  lp = xp.shape[1]
  last_plan = prepare(cfg, tokens, lp, "pallas", site, static)["plan"]
  blocks = prepared["block_sizes"]

  def one(prefix_out):
    def layer(p, xp_, xq_, cond_, aux, taps):
      tokens_, plan = aux[0], aux[1 + (not prefix_out)]
      xp_, xq_, _ = _layer(cfg, p, xp_, xq_, cond_, tokens_, None, 0,
                           prepared={"plan": plan, "block_sizes": blocks}, backend="pallas",
                           taps=taps, prefix_out=prefix_out)
      return xp_, xq_
    return layer

  aux = (tokens, prepared["plan"], last_plan)
  return layer_loop.run(one(True), one(False), layers, xp, xq, cond, aux, cfg.keep_mlp_layers)[1]


def prepare(cfg: ModelConfig, tokens: Tokens, n_ext: int, backend: str, site: str = "packed",
            static: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
  """``attention.prepare`` for ``decode``'s layouts: queries are ``tokens`` after the first
  ``n_ext`` (the external cache), keys all of them; with the tiles of ``site``
  (``configs.ATTENTION_SITES``): for ``pallas`` ``cfg.blocks(site)`` (the plan is made
  for them, and they go with it), for ``decode`` ``cfg.decode_tiles(site)`` ("act" or
  "advance" only). ``static``: as ``decode``'s, numpy (frame ids, roles) of ``tokens``
  before PAD (the plan skips the permutations of a side known to be in range order)."""
  blocks = cfg.blocks(site)
  static_q = None if static is None else (static[0][n_ext:], static[1][n_ext:])
  kw = attention.prepare(backend, (tokens.frame[:, n_ext:], tokens.role[:, n_ext:]),
                         (tokens.frame, tokens.role), blocks, static_q, static)
  if backend == "pallas":
    kw["block_sizes"] = blocks
  if backend == "decode":
    if site == "packed":
      raise ValueError("attention backend 'decode' serves the cache's calls only (site 'act' or "
                       "'advance'), not a packed sequence; use another backend there")
    kw["blocks"] = decode_kernel.DecodeBlocks().with_tiles(*cfg.decode_tiles(site))
  return kw


def rotate_cache_keys(k: at.Float[at.Array, "X B S Hkv E"], pos: at.Int[at.Array, "B S"]
                      ) -> at.Float[at.Array, "X B S Hkv E"]:
  """Pre-RoPE cache keys rotated to ``pos``, for ``decode(..., ext_rotated=True)``: the
  same values ``decode`` computes per layer, hoisted out of a loop that reuses them."""
  return jax.vmap(attention.apply_rope, in_axes=(0, None))(k, pos)
