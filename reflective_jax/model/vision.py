"""SigLIP-style ViT image encoder (one set of weights shared by all cameras, plus a
learned per-camera embedding), and the two-layer MLP projectors.

``encode_images``: uint8[..., N, H, W, 3] -> [..., N * num_patches, D] prefix tokens
(pixels mapped to [-1, 1], patchified, pre-LN transformer, final LayerNorm, linear
projection to the VLM width; with ``cfg.vit_bias`` the patch embedding, q/k/v,
attention output and projection carry biases, as SigLIP's, so PaliGemma's ``img`` tree
imports exactly; ``reflective_jax.weights``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from reflective_jax import array_typing as at
from reflective_jax.model import attention
from reflective_jax.model import params as P
from reflective_jax.model.configs import ModelConfig


def vit_spec(cfg: ModelConfig):
  d, m, ps = cfg.vit_width, cfg.vit_mlp_dim, cfg.patch_size
  layer = {
      "ln1": P.ones((d,), (None,)), "ln1_b": P.zeros((d,), (None,)),
      "qkv": P.dense(d, (3, d, d), (None, P.EMBED, P.MLP)),
      "o": P.dense(d, (d, d), (P.MLP, P.EMBED)),
      "ln2": P.ones((d,), (None,)), "ln2_b": P.zeros((d,), (None,)),
      "fc1": P.dense(d, (d, m), (P.EMBED, P.MLP)), "fc1_b": P.zeros((m,), (None,)),
      "fc2": P.dense(m, (m, d), (P.MLP, P.EMBED)), "fc2_b": P.zeros((d,), (None,)),
  }
  if cfg.vit_bias:
    layer.update({"qkv_b": P.zeros((3, d), (None, None)), "o_b": P.zeros((d,), (None,))})
  spec = {
      "patch": P.dense(ps * ps * 3, (ps * ps * 3, d), (None, P.EMBED)),
      "pos": P.ParamSpec((cfg.num_patches, d), (None, P.EMBED), std=0.02),
      "camera": P.ParamSpec((len(cfg.cameras), d), (None, P.EMBED), std=0.02),
      "layers": P.stacked(layer, cfg.vit_depth),
      "ln": P.ones((d,), (None,)), "ln_b": P.zeros((d,), (None,)),
      "proj": P.dense(d, (d, cfg.width), (P.MLP, P.EMBED)),
  }
  if cfg.vit_bias:
    spec.update({"patch_b": P.zeros((d,), (None,)), "proj_b": P.zeros((cfg.width,), (None,))})
  return spec


def mlp_spec(d_in: int, d_hidden: int, d_out: int):
  """Two-layer MLP (GELU) projector."""
  return {"w1": P.dense(d_in, (d_in, d_hidden), (None, P.MLP)), "b1": P.zeros((d_hidden,), (None,)),
          "w2": P.dense(d_hidden, (d_hidden, d_out), (P.MLP, P.EMBED)), "b2": P.zeros((d_out,), (None,))}


def mlp(p, x):
  h = jax.nn.gelu(x @ p["w1"].astype(x.dtype) + p["b1"].astype(x.dtype), approximate=True)
  return h @ p["w2"].astype(x.dtype) + p["b2"].astype(x.dtype)


def _layer_norm(x, scale, bias, eps=1e-6):
  x32 = x.astype(jnp.float32)
  mu = jnp.mean(x32, -1, keepdims=True)
  var = jnp.mean((x32 - mu) ** 2, -1, keepdims=True)
  return ((x32 - mu) * jax.lax.rsqrt(var + eps) * scale + bias).astype(x.dtype)


def _vit_layer(cfg: ModelConfig, x, p):
  dtype = x.dtype
  h = _layer_norm(x, p["ln1"], p["ln1_b"])
  q, k, v = P.stacked_matmul(h, p["qkv"], dtype, parts=(3, p["o"].shape[0]))
  if cfg.vit_bias:
    q, k, v = (t + b.astype(dtype) for t, b in zip((q, k, v), p["qkv_b"]))
  nh = cfg.vit_heads
  split = lambda t: t.reshape(*t.shape[:2], nh, -1)
  att = attention.full_attention(split(q), split(k), split(v), cfg.vit_attention).reshape(x.shape)
  x = x + att @ p["o"].astype(dtype)
  if cfg.vit_bias:
    x = x + p["o_b"].astype(dtype)
  h = _layer_norm(x, p["ln2"], p["ln2_b"])
  h = jax.nn.gelu(h @ p["fc1"].astype(dtype) + p["fc1_b"].astype(dtype), approximate=True)
  return x + h @ p["fc2"].astype(dtype) + p["fc2_b"].astype(dtype)


def serving_layers(cfg: ModelConfig, p) -> dict:
  """The encoder's ``p`` with ``layers`` a tuple of per-layer trees, the matmul weights in
  ``cfg.dtype`` and ``qkv`` as its GEMM matrix (``params.as_gemm``): what ``encode_images``
  reads without slicing a layer's weights out of the stack at every call (the decoder's
  counterpart: ``transformer.serving_layers``)."""
  if isinstance(p["layers"], tuple):
    return p
  dtype = jnp.dtype(cfg.dtype)
  return {**p, "layers": tuple(P.inference_layer(jax.tree.map(lambda a: a[i], p["layers"]), dtype,
                                                 cast=("o", "fc1", "fc2"), gemm=("qkv",))
                               for i in range(cfg.vit_depth))}


def encode_images(cfg: ModelConfig, p, images: at.UInt8[at.Array, "*b N H W 3"]
                  ) -> at.Float[at.Array, "*b NP D"]:
  """Encodes every camera's image; returns N * num_patches tokens per leading index."""
  *lead, n, h, w, c = images.shape
  if (h, w, c) != (cfg.image_size, cfg.image_size, 3) or n != len(cfg.cameras):
    raise ValueError(f"images: expected [..., {len(cfg.cameras)}, {cfg.image_size}, "
                     f"{cfg.image_size}, 3] for config {cfg.name!r}, got {tuple(images.shape)}")
  dtype = jnp.dtype(cfg.dtype)
  ps, g = cfg.patch_size, cfg.image_size // cfg.patch_size
  x = images.reshape(-1, n, g, ps, g, ps, c).astype(jnp.float32) / 127.5 - 1.0
  x = x.transpose(0, 1, 2, 4, 3, 5, 6).reshape(-1, n, g * g, ps * ps * c).astype(dtype)
  x = x @ p["patch"].astype(dtype) + p["pos"].astype(dtype) + p["camera"][:, None].astype(dtype)
  if cfg.vit_bias:
    x = x + p["patch_b"].astype(dtype)
  x = x.reshape(-1, g * g, x.shape[-1])

  def body(x, layer_p):
    return _vit_layer(cfg, x, layer_p), None

  body = cfg.checkpointed(body)
  if isinstance(p["layers"], tuple):   # serving_layers: one by one, no weight sliced
    for layer_p in p["layers"]:
      x, _ = body(x, layer_p)
  else:
    x, _ = jax.lax.scan(body, x, p["layers"])
  x = _layer_norm(x, p["ln"], p["ln_b"]) @ p["proj"].astype(dtype)
  if cfg.vit_bias:
    x = x + p["proj_b"].astype(dtype)
  return x.reshape(*lead, n * g * g, cfg.width)
