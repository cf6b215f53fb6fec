"""The Reflective VLA policy: parameters, packed K-frame forward, flow-matching loss.

Flow matching follows openpi's convention: x_t = t * eps + (1 - t) * A, target velocity
u = eps - A, t ~ Beta(1.5, 1) * 0.999 + 0.001; sampling integrates dx/dt = v from
t = 1 (noise) to t = 0 (actions) with Euler steps (``cache.act``).

All K targets of an example are supervised in one forward pass under the
block-causal mask; the loss sums the per-target losses over valid frames (averaged
over the batch), ignoring padded action dims.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from reflective_jax import array_typing as at
from reflective_jax.model import layout as layout_lib
from reflective_jax.model import masks
from reflective_jax.model import params as P
from reflective_jax.model import transformer, vision
from reflective_jax.model.batch import Batch, check_batch
from reflective_jax.model.configs import ModelConfig
from reflective_jax.model.masks import Role


def policy_spec(cfg: ModelConfig):
  d, dq = cfg.width, cfg.expert_width
  return {
      "vit": vision.vit_spec(cfg),
      "lang_embed": P.ParamSpec((cfg.vocab_size, d), (P.VOCAB, P.EMBED), std=d ** -0.5),
      "special": P.ParamSpec((len(layout_lib.SPECIAL_TOKENS), d), (None, P.EMBED), std=0.02),
      "time_token": vision.mlp_spec(d, d, d),
      "proprio_proj": vision.mlp_spec(cfg.proprio_dim, d, d),
      "action_proj": vision.mlp_spec(cfg.chunk * cfg.action_dim, d, cfg.num_action_tokens * d),
      **({"conseq_command_proj": vision.mlp_spec(cfg.proprio_dim + cfg.action_dim, d, d)}
         if cfg.conseq_command else {}),
      "decoder": transformer.decoder_spec(cfg),
      "action_in": P.dense(cfg.action_dim, (cfg.action_dim, dq), (None, None)),
      "query_pos": P.ParamSpec((cfg.chunk, dq), (None, None), std=0.02),
      "flow_time": vision.mlp_spec(dq, dq, dq),
      "action_out": P.dense(dq, (dq, cfg.action_dim), (None, None)),
  } | ({"action_in_b": P.zeros((dq,), (None,)), "action_out_b": P.zeros((cfg.action_dim,), (None,))}
       if cfg.openpi_time else {})


def init(cfg: ModelConfig, key: jax.Array):
  """Parameters of ``cfg`` (float32 master weights)."""
  return P.init_params(policy_spec(cfg), key)


def param_count(cfg: ModelConfig) -> int:
  return P.count(policy_spec(cfg))


def sinusoidal(x: at.Float[at.Array, "*b"], dim: int, max_period: float = 10_000.0):
  """[..., dim] sin/cos features of a scalar per element."""
  half = dim // 2
  freq = jnp.exp(-jnp.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  ang = x.astype(jnp.float32)[..., None] * freq
  return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], -1)


def openpi_sincos(t: at.Float[at.Array, "*b"], dim: int, min_period: float = 4e-3,
                  max_period: float = 4.0) -> at.Float[at.Array, "*b dim"]:
  """openpi's flow-time features: [sin, cos](2 pi t / period), periods geometric from
  ``min_period`` to ``max_period`` over dim // 2 (both ends included)."""
  period = min_period * (max_period / min_period) ** jnp.linspace(0.0, 1.0, dim // 2)
  ang = t.astype(jnp.float32)[..., None] * (2 * jnp.pi / period)
  return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], -1)


# ---------------------------------------------------------------------------- embeddings


class ObsTokens(NamedTuple):
  """One observation's embeddings: ``images`` [..., N*Np, D], ``proprio`` [..., 1, D], and
  the (normalised) proprio vector ``state`` f32[..., P] it was made from, which a
  consequence token with ``cfg.conseq_command`` pairs with its chunk's last command."""
  images: at.Array
  proprio: at.Array
  state: at.Array


def encode_observation(cfg: ModelConfig, params, images, proprio) -> ObsTokens:
  """Observation tokens: images uint8[..., N, H, W, 3] -> [..., N*Np, D] and proprio
  f32[..., P] -> [..., 1, D]. Encoded once per image and reused (e.g. as consequence).
  With ``cfg.use_proprio`` False the proprio token is computed from zeros, so it carries
  no state (the layout is unchanged), and so is ``state``."""
  if proprio.shape[-1] != cfg.proprio_dim:
    raise ValueError(f"proprio: expected last dim {cfg.proprio_dim} for config {cfg.name!r}, "
                     f"got shape {tuple(proprio.shape)}")
  dtype = jnp.dtype(cfg.dtype)
  img = vision.encode_images(cfg, params["vit"], images)
  if not cfg.use_proprio:
    proprio = jnp.zeros_like(proprio)
  prop = vision.mlp(params["proprio_proj"], proprio.astype(dtype))[..., None, :]
  return ObsTokens(img, prop, proprio.astype(jnp.float32))


def _special(cfg, params, name, lead):
  tok = params["special"][layout_lib.SPECIAL_TOKENS.index(name)].astype(jnp.dtype(cfg.dtype))
  return jnp.broadcast_to(tok, (*lead, 1, tok.shape[-1]))


def level0_parts(cfg: ModelConfig, params, obs_tokens, tokens, frame_step):
  """Embeddings of (L, tau, O): tokens int32[B, T] (shared by all frames of an example),
  frame_step int32[B, ...]; obs_tokens from ``encode_observation`` with the same lead."""
  dtype = jnp.dtype(cfg.dtype)
  img, prop = obs_tokens.images, obs_tokens.proprio
  lead = img.shape[:-2]
  lang = jnp.take(params["lang_embed"], tokens, axis=0).astype(dtype) * np.sqrt(cfg.width)
  lang = jnp.broadcast_to(lang.reshape(lang.shape[0], *([1] * (len(lead) - 1)), *lang.shape[1:]),
                          (*lead, *lang.shape[1:]))
  time = vision.mlp(params["time_token"], sinusoidal(frame_step, cfg.width).astype(dtype))
  return {"lang": lang, "time": time[..., None, :], "frame_start": _special(cfg, params, "frame_start", lead),
          "obs_images": img, "obs_proprio": prop}


def triplet_parts(cfg: ModelConfig, params, actions, conseq_tokens: ObsTokens | None):
  """Embeddings of (A, O', closing tokens): actions f32[..., C, A] (normalised);
  ``conseq_tokens`` from ``encode_observation`` of the consequence (None: no O')."""
  dtype = jnp.dtype(cfg.dtype)
  lead = actions.shape[:-2]
  a = vision.mlp(params["action_proj"], actions.reshape(*lead, -1).astype(dtype))
  parts = {"action_start": _special(cfg, params, "action_start", lead),
           "action": a.reshape(*lead, cfg.num_action_tokens, cfg.width),
           "action_end": _special(cfg, params, "action_end", lead),
           "frame_end": _special(cfg, params, "frame_end", lead),
           "frame_sep": _special(cfg, params, "frame_sep", lead)}
  if conseq_tokens is not None:
    prop = conseq_tokens.proprio
    if cfg.conseq_command:
      pair = jnp.concatenate([conseq_tokens.state, actions[..., -1, :].astype(jnp.float32)], -1)
      prop = prop + vision.mlp(params["conseq_command_proj"], pair.astype(dtype))[..., None, :]
    parts["conseq_images"], parts["conseq_proprio"] = conseq_tokens.images, prop
  return parts


def time_condition(cfg: ModelConfig, params, t: at.Float[at.Array, "*B"]) -> at.Float[at.Array, "*B Dq"]:
  """The action expert's time condition (adaRMSNorm's input) for flow time ``t``."""
  dtype = jnp.dtype(cfg.dtype)
  if cfg.openpi_time:   # openpi pi0.5: swish(Linear(swish(Linear(sincos(t, periods 4e-3..4)))))
    f = params["flow_time"]
    h = jax.nn.silu(openpi_sincos(t, cfg.expert_width).astype(dtype) @ f["w1"].astype(dtype)
                    + f["b1"].astype(dtype))
    cond = h @ f["w2"].astype(dtype) + f["b2"].astype(dtype)
  else:
    cond = vision.mlp(params["flow_time"], sinusoidal(t * 1000.0, cfg.expert_width).astype(dtype))
  return jax.nn.silu(cond)


def query_stream(cfg: ModelConfig, params, noisy_actions, t):
  """Query-slot inputs and time condition: noisy_actions f32[..., C, A], t f32[...]
  -> x [..., C, Dq], cond [..., C, Dq]."""
  dtype = jnp.dtype(cfg.dtype)
  x = noisy_actions.astype(dtype) @ params["action_in"].astype(dtype) + params["query_pos"].astype(dtype)
  if "action_in_b" in params:
    x = x + params["action_in_b"].astype(dtype)
  cond = time_condition(cfg, params, t)
  return x, jnp.broadcast_to(cond[..., None, :], x.shape)


def velocity_head(params, yq):
  v = yq.astype(jnp.float32) @ params["action_out"]
  if "action_out_b" in params:
    v = v + params["action_out_b"]
  return v.astype(jnp.float32)


# ---------------------------------------------------------------------------- packed forward


def prefix_embeddings(cfg: ModelConfig, params, batch: Batch):
  """Prefix embeddings of a packed example: past triplets [B, K-1, F, D] (None for K=1)
  and the last frame's level 0 (L, tau, O) [B, F0, D]."""
  lay = layout_lib.make_layout(cfg)
  k = batch.frame_valid.shape[1]
  conseq = None
  if k > 1 and cfg.context == "OAO'":   # one ViT pass: the K frames' and K-1 consequences' images
    both = encode_observation(cfg, params,
                              jnp.concatenate([batch.images, batch.conseq_images[:, :k - 1]], 1),
                              jnp.concatenate([batch.proprio, batch.conseq_proprio[:, :k - 1]], 1))
    obs, conseq = (jax.tree.map(lambda a, s=s: a[:, s], both) for s in (slice(k), slice(k, None)))
  else:
    obs = encode_observation(cfg, params, batch.images, batch.proprio)
  parts = level0_parts(cfg, params, obs, batch.tokens, batch.frame_step)
  current = layout_lib.assemble(lay, jax.tree.map(lambda a: a[:, -1], parts), past=False)
  if k == 1:
    return None, current
  past = jax.tree.map(lambda a: a[:, :k - 1], parts)
  past.update(triplet_parts(cfg, params, batch.actions[:, :k - 1], conseq))
  return layout_lib.assemble(lay, past, past=True), current


def predict_velocity(cfg: ModelConfig, params, batch: Batch,
                     noisy_actions: at.Float[at.Array, "B K C A"],
                     t: at.Float[at.Array, "B K"]) -> at.Float[at.Array, "B K C A"]:
  """Velocity for every frame's query slot in one block-causal forward pass."""
  lay = layout_lib.make_layout(cfg)
  b, k = batch.frame_valid.shape
  past, current = prefix_embeddings(cfg, params, batch)
  xp = current if past is None else jnp.concatenate([past.reshape(b, -1, cfg.width), current], 1)
  xp = jnp.pad(xp, ((0, 0), (0, lay.prefix_padding), (0, 0)))    # PAD tokens (static role)
  frame_p, role_p, lang_p = lay.train_prefix
  roles_p = layout_lib.dynamic_roles(role_p, frame_p, lang_p, batch.token_mask, batch.frame_valid)
  xq, cond = query_stream(cfg, params, noisy_actions, t)
  xq, cond = xq.reshape(b, k * cfg.chunk, -1), cond.reshape(b, k * cfg.chunk, -1)
  frame_q = lay.query_frame
  roles_q = jnp.where(jnp.take(batch.frame_valid, frame_q, axis=1), int(Role.QUERY), int(Role.PAD))
  static = lay.training_sequence
  frame = jnp.broadcast_to(jnp.asarray(static[0]), (b, static[0].size))
  role = jnp.concatenate([roles_p, roles_q.astype(jnp.int32)], axis=1)
  tokens = transformer.Tokens(frame, role, masks.positions(frame, role, k))
  _, yq, _ = transformer.decode(cfg, params["decoder"], xp, xq, cond, tokens, static=static,
                               prefix_output=False)
  return velocity_head(params, yq).reshape(b, k, cfg.chunk, cfg.action_dim)


def sample_time(key: jax.Array, shape) -> jax.Array:
  return jax.random.beta(key, 1.5, 1.0, shape) * 0.999 + 0.001


def continuation_weights(batch: Batch, keyframe_weight: float) -> at.Float[at.Array, "B K"]:
  """Per-frame loss weights 1 + w * e / mean(e) (keyframe weighting against copycat
  policies): e[b, k] is the rms over real action dims of frame k's first target minus the
  last command of frame k-1's executed chunk (the command just before frame k when
  ``max_gap`` is 0), both in the model's normalised action space; the mean is over the
  frames of the batch that have a valid previous frame. A frame whose target continuing
  that command gets right has weight 1; one without a valid previous frame (frame 0 among
  them) counts as the mean (1 + w), so uniform e leaves the normalised loss unchanged.
  Weights are constants (no gradient)."""
  if keyframe_weight < 0:
    raise ValueError(f"keyframe_weight={keyframe_weight} is negative; use 0 (unweighted) or a "
                     "positive weight, e.g. --keyframe-weight 1")
  b, k = batch.frame_valid.shape
  if keyframe_weight == 0 or k == 1:
    return jnp.ones((b, k), jnp.float32)
  dims = batch.action_dim_mask[:, None, :].astype(jnp.float32)                  # [B, 1, A]
  gap = batch.targets[:, 1:, 0] - batch.actions[:, :-1, -1]                     # [B, K-1, A]
  e = jnp.sqrt(jnp.sum(gap ** 2 * dims, -1) / jnp.maximum(jnp.sum(dims, -1), 1.0))
  has_prev = batch.frame_valid[:, 1:] & batch.frame_valid[:, :-1]
  mean = jnp.maximum(jnp.sum(jnp.where(has_prev, e, 0.0)) / jnp.maximum(jnp.sum(has_prev), 1), 1e-6)
  ratio = jnp.concatenate([jnp.ones((b, 1), jnp.float32), jnp.where(has_prev, e / mean, 1.0)], 1)
  return jax.lax.stop_gradient(1.0 + keyframe_weight * ratio)


def loss(cfg: ModelConfig, params, batch: Batch, rng: jax.Array, keyframe_weight: float = 0.0):
  """Flow-matching loss summed over the K targets (``batch.targets``; the context's
  actions are ``batch.actions``); returns (scalar, metrics).

  With ``keyframe_weight`` > 0 the scalar weights each frame by ``continuation_weights``,
  normalised by their mean over valid frames (the loss keeps its scale).

  metrics: ``loss`` (the unweighted total), ``loss_k{i}`` (mean over examples where frame
  i is valid), ``valid_frames`` (mean count per example).
  """
  check_batch(cfg, batch)
  noise_key, time_key = jax.random.split(rng)
  actions = batch.targets.astype(jnp.float32)
  noise = jax.random.normal(noise_key, actions.shape, jnp.float32)
  t = sample_time(time_key, batch.frame_valid.shape)
  x_t = t[..., None, None] * noise + (1 - t[..., None, None]) * actions
  u = noise - actions
  v = predict_velocity(cfg, params, batch, x_t, t)
  dim_mask = batch.action_dim_mask[:, None, None, :].astype(jnp.float32)
  per_frame = jnp.sum((v - u) ** 2 * dim_mask, axis=(-1, -2)) / (
      cfg.chunk * jnp.maximum(jnp.sum(dim_mask, axis=(-1, -2)), 1.0))     # [B, K]
  valid = batch.frame_valid.astype(jnp.float32)
  total = jnp.mean(jnp.sum(per_frame * valid, axis=1))
  per_k = jnp.sum(per_frame * valid, axis=0) / jnp.maximum(jnp.sum(valid, axis=0), 1.0)
  metrics = {"loss": total, "valid_frames": jnp.mean(jnp.sum(valid, axis=1))}
  metrics.update({f"loss_k{i}": per_k[i] for i in range(per_k.shape[0])})
  if keyframe_weight == 0:
    return total, metrics
  w = continuation_weights(batch, keyframe_weight) * valid
  w = w / jnp.maximum(jnp.sum(w) / jnp.maximum(jnp.sum(valid), 1.0), 1e-6)
  return jnp.mean(jnp.sum(per_frame * w, axis=1)), metrics


def sample_actions_uncached(cfg: ModelConfig, params, batch: Batch, noise: at.Float[at.Array, "B C A"],
                            num_steps: int) -> at.Float[at.Array, "B C A"]:
  """Euler sampling of the last frame's chunk by full recomputation of the packed
  sequence at every step (the reference for the cached path)."""
  b, k = batch.frame_valid.shape

  def step(i, x):
    t = 1.0 - i / num_steps
    noisy = jnp.zeros(batch.actions.shape, jnp.float32).at[:, -1].set(x)
    v = predict_velocity(cfg, params, batch, noisy, jnp.full((b, k), t, jnp.float32))
    return x - v[:, -1] / num_steps

  return jax.lax.fori_loop(0, num_steps, step, noise.astype(jnp.float32))
