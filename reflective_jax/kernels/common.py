"""What the attention kernels share: input checks and padding."""

from __future__ import annotations

import jax.numpy as jnp


def pad_to(x, axis: int, size: int, value=0):
  """``x`` padded with ``value`` at the end of ``axis`` to length ``size`` (>= its length)."""
  if x.shape[axis] == size:
    return x
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, size - x.shape[axis])
  return jnp.pad(x, widths, constant_values=value)


def check_shapes(who: str, q, k, v, q_layout, k_layout) -> None:
  """Raises ValueError naming ``who`` unless q [B,Lq,Hq,E], k/v [B,Lk,Hkv,E] with Hq a
  multiple of Hkv, and the layouts are integer (frame ids, roles) [B, Lq] and [B, Lk]."""
  if q.ndim != 4 or k.ndim != 4 or k.shape != v.shape:
    raise ValueError(f"{who}: q {q.shape}, k {k.shape}, v {v.shape} must be "
                     "[B,Lq,Hq,E], [B,Lk,Hkv,E], [B,Lk,Hkv,E]")
  b, lq, hq, e = q.shape
  _, lk, hkv, ek = k.shape
  if k.shape[0] != b or ek != e or hq % hkv:
    raise ValueError(f"{who}: q {q.shape} and k {k.shape} need the same batch "
                     f"and head dim and Hq={hq} a multiple of Hkv={hkv}")
  for name, (f, r), n in (("q_layout", q_layout, lq), ("k_layout", k_layout, lk)):
    if f.shape != (b, n) or r.shape != (b, n):
      raise ValueError(f"{who}: {name} arrays {f.shape}, {r.shape} must be "
                       f"[B, L] = {(b, n)}")
    if not (jnp.issubdtype(f.dtype, jnp.integer) and jnp.issubdtype(r.dtype, jnp.integer)):
      raise ValueError(f"{who}: {name} dtypes {f.dtype}, {r.dtype} must be "
                       "integer (frame ids, roles)")
