"""AdamW with two parameter groups, a frozen-VLM period and per-group schedules (paper App. C).

Groups (``param_labels``):
  ``vlm``     the pretrained VLM: ``vit``, ``lang_embed``, ``decoder.layers.vlm``,
              ``decoder.vlm_final_norm``; LR = ``vlm_lr_mult`` (0.1) x peak.
  ``expert``  everything else: the action expert, the projectors, the special and time
              tokens; peak LR ``lr`` (1e-4).

Schedules (``warmup_cosine``): the expert group warms up linearly over ``warmup_steps`` and then
follows a cosine decay to ``lr_end_ratio`` x peak at ``steps``. The VLM group is frozen
for the first ``freeze_vlm_steps`` steps and then runs the same shape of schedule
*started at the end of the freeze* (linear warm-up over ``warmup_steps``, cosine to the
end of training): the paper says the VLM "follows the same linear warm-up and cosine
decay schedule" after the freeze, and re-warming avoids a jump from 0 to full LR.

The optimizer is ``chain(freeze VLM grads, clip_by_global_norm, multi_transform({vlm:
AdamW(sched_vlm), expert: AdamW(sched_expert)}))`` (with a freeze, ``freeze_groups`` does
the clipping and an identity keeps the clip's place in the state): frozen gradients are
zeroed *before* clipping, so they neither move the VLM (its update is exactly 0, the
parameters stay bit-identical) nor shrink the expert's updates through the global norm
(as with ``requires_grad=False`` under DeepSpeed). Adam's bias correction counts from step
0 in both groups; the VLM's moments start from zero when the freeze ends and its warm-up
absorbs the small first steps. Weight decay (decoupled, 0.01) applies to matrices and
embeddings (ndim >= 2), not to norm gains or biases. ``mu_dtype`` sets the first moment's
storage dtype (the update itself is computed in float32).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

GROUPS = ("vlm", "expert")
MU_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  lr: float = 1e-4                 # peak LR of the action expert and projectors
  vlm_lr_mult: float = 0.1         # VLM peak LR = vlm_lr_mult * lr
  freeze_vlm_steps: int = 0        # VLM frozen (zero update) for steps [0, freeze_vlm_steps)
  warmup_steps: int = 1000
  lr_end_ratio: float = 0.0        # cosine ends at lr_end_ratio * peak
  b1: float = 0.9
  b2: float = 0.95
  eps: float = 1e-8
  weight_decay: float = 0.01
  clip_norm: float = 1.0           # global-norm gradient clipping (<= 0: off)
  # Adam's first moment is stored in this dtype (its second moment and the parameters stay
  # float32): "bfloat16" halves the moment's memory, as big_vision's and MaxText's mu_dtype.
  mu_dtype: str = "float32"

  def __post_init__(self):
    if self.mu_dtype not in MU_DTYPES:
      raise ValueError(f"OptimConfig.mu_dtype={self.mu_dtype!r}; valid: {MU_DTYPES}")

  def replace(self, **kw) -> "OptimConfig":
    return dataclasses.replace(self, **kw)


def _is_vlm(path) -> bool:
  keys = [getattr(k, "key", getattr(k, "name", None)) for k in path]
  if keys[0] in ("vit", "lang_embed"):
    return True
  if keys[0] == "decoder":
    return keys[1] == "vlm_final_norm" or (keys[1] == "layers" and keys[2] == "vlm")
  return False


def param_labels(params):
  """The group name of every leaf of a policy params tree (same structure)."""
  return jax.tree_util.tree_map_with_path(lambda p, _: "vlm" if _is_vlm(p) else "expert", params)


def warmup_cosine(peak: float, warmup: int, total: int, end_ratio: float = 0.0) -> optax.Schedule:
  """lr(s) = peak (s + 1) / warmup for s < warmup (so the first update is not wasted),
  then a cosine from peak at s = warmup to end_ratio * peak at s = total (constant after)."""
  end = peak * end_ratio

  def lr(step):
    s = jnp.asarray(step, jnp.float32)
    warm = peak * jnp.minimum(1.0, (s + 1.0) / max(warmup, 1))
    progress = jnp.clip((s - warmup) / max(total - warmup, 1), 0.0, 1.0)
    cos = end + (peak - end) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
    return jnp.where(s < warmup, warm, cos)

  return lr


def schedules(cfg: OptimConfig, total_steps: int) -> dict[str, optax.Schedule]:
  """LR of each group as a function of the step (the step whose update it scales)."""
  expert = warmup_cosine(cfg.lr, cfg.warmup_steps, total_steps, cfg.lr_end_ratio)
  n = cfg.freeze_vlm_steps
  vlm_inner = warmup_cosine(cfg.lr * cfg.vlm_lr_mult, cfg.warmup_steps,
                             max(total_steps - n, 1), cfg.lr_end_ratio)
  if n <= 0:
    return {"vlm": vlm_inner, "expert": expert}

  def vlm(step):
    step = jnp.asarray(step)
    return jnp.where(step < n, 0.0, vlm_inner(jnp.maximum(step - n, 0)))

  return {"vlm": vlm, "expert": expert}


def learning_rates(cfg: OptimConfig, total_steps: int, step) -> dict[str, jax.Array]:
  """``{"lr/vlm": ..., "lr/expert": ...}`` at ``step`` (for the metrics)."""
  return {f"lr/{g}": jnp.asarray(s(step), jnp.float32)
          for g, s in schedules(cfg, total_steps).items()}


class FreezeState(NamedTuple):
  count: jax.Array  # int32[]: updates seen so far


def _opaque_zeros(u):
  """Zeros like ``u`` that XLA cannot merge with other all-zero arrays of that shape.

  A constant zero array is the same value as the zeros the backward's layer scan starts
  its stacked gradients from; the scan overwrites those in place, so XLA kept a second,
  untouched zero buffer of every frozen stacked leaf alive through the whole backward for
  this select (base_pi05 on one H100: 7.4 GiB of the step's 71.6 GiB peak). A scalar
  zero behind an optimization barrier is not a constant, so its broadcast stays inside
  the select's fusion."""
  zero = jax.lax.optimization_barrier(jnp.zeros([], u.dtype))
  return jnp.broadcast_to(zero, u.shape)


def freeze_groups(labels, groups: tuple[str, ...], steps: int, clip_norm: float = 0.0
                  ) -> optax.GradientTransformation:
  """Zeroes the updates of leaves whose label is in ``groups`` for the first ``steps``
  updates; with ``clip_norm`` > 0, then clips what is left to that global norm, as
  ``optax.clip_by_global_norm`` after it would (frozen leaves count 0 in the norm).

  The norm sums each leaf's own sum of squares, a frozen leaf's replaced by 0, so the
  zeroed updates feed only the next transformation's elementwise pass: a norm over them
  as a separate tree would have XLA write a copy of every frozen gradient to memory."""

  def init(params):
    del params
    return FreezeState(jnp.zeros([], jnp.int32))

  def update(updates, state, params=None):
    del params
    frozen = state.count < steps
    in_groups = lambda lab: lab in groups
    if clip_norm > 0:
      sums = jax.tree.map(lambda u, lab: jnp.where(frozen, 0.0, jnp.sum(jnp.square(u)))
                          if in_groups(lab) else jnp.sum(jnp.square(u)), updates, labels)
      norm_squared = sum(jax.tree.leaves(sums))
      trigger = jnp.sqrt(norm_squared) < clip_norm
      norm = jnp.sqrt(jnp.where(trigger, 1.0, norm_squared))

    def one(u, lab):
      if in_groups(lab):
        u = jax.lax.select(jnp.broadcast_to(frozen, u.shape), _opaque_zeros(u), u)
      if clip_norm > 0:
        u = jax.lax.select(trigger, u, (u / norm.astype(u.dtype)) * clip_norm)
      return u
    return jax.tree.map(one, updates, labels), FreezeState(optax.safe_int32_increment(state.count))

  return optax.GradientTransformation(init, update)


def _decay_mask(params):
  return jax.tree.map(lambda p: p.ndim >= 2, params)


def make_optimizer(cfg: OptimConfig, total_steps: int, params) -> optax.GradientTransformation:
  """The AdamW optimizer for a policy params tree (arrays or ShapeDtypeStructs)."""
  labels = param_labels(params)
  sched = schedules(cfg, total_steps)

  def adamw(group):
    return optax.adamw(sched[group], b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                       mu_dtype=jnp.dtype(cfg.mu_dtype), weight_decay=cfg.weight_decay,
                       mask=_decay_mask)

  parts = []
  clip = max(cfg.clip_norm, 0.0)
  if cfg.freeze_vlm_steps > 0:   # the freeze clips too; identity holds the clip's empty state
    parts.append(freeze_groups(labels, ("vlm",), cfg.freeze_vlm_steps, clip_norm=clip))
    if clip > 0:                 # (so checkpoints keep the optimizer state's structure)
      parts.append(optax.identity())
  elif clip > 0:
    parts.append(optax.clip_by_global_norm(clip))
  parts.append(optax.multi_transform({g: adamw(g) for g in GROUPS}, labels))
  return optax.chain(*parts)


def ema_update(ema, params, decay: float):
  """Exponential moving average of the parameters (float32)."""
  return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
