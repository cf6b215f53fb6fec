"""Tile shapes and launch parameters of the block-sparse attention kernels.

``BlockSizes`` is plain data: a model's ``ModelConfig.attention_blocks`` holds one as its
``repr`` and passes it through ``attention.prepare`` / ``block_sparse.attend``
(``block_sizes=``); ``BlockSizes.for_head_dim`` gives the measured defaults, and
``BlockSizes.parse`` reads the ``repr`` a tuner run logs (benchmarks/mask_kernels.py) back.
"""

from __future__ import annotations

import dataclasses


def padded_head_dim(e: int) -> int:
  """E as the kernels see it: the next power of two, at least 16."""
  return max(16, 1 << (e - 1).bit_length())


@dataclasses.dataclass(frozen=True)
class BlockSizes:
  """Tile shapes (powers of two, >= 16) and Triton launch parameters per kernel.

  fwd: (block_q x block_k) tiles; dq: (block_q_dq x block_k_dq); dkv: (block_q_dkv x
  block_k_dkv). Queries are padded to a multiple of the largest query-side tile
  (``q_multiple``), keys to one of the largest key-side tile (``k_multiple``). The backward
  kernels launch with ``num_warps_bwd`` / ``num_stages_bwd``; ``num_warps_dkv`` /
  ``num_stages_dkv`` (0 = the same) give the dK/dV kernel its own. ``dkv_splits`` = S > 1
  splits the head dim of dK/dV over S programs per key tile: each holds two
  [block_k_dkv, E / S] accumulators instead of [block_k_dkv, E] (registers, at E=256)
  and recomputes the scores and dP over the whole E, so the kernel does (2S + 2) / 4
  times the matmul work of S=1 (1.5x at S=2). ``dkv_key_major`` computes that kernel's
  scores as [block_k_dkv, block_q_dkv] (k q^T), so all four of its matmuls have the key
  tile as M (Hopper's wgmma needs M >= 64 per warp group) and none takes a transposed
  register operand; False: [block_q_dkv, block_k_dkv] (q k^T), P^T dO and dS^T Q.
  ``dkv_group_loop`` (GQA only): one dK/dV program per KV head loops over its query
  heads and sums their contributions in registers, instead of one program per query
  head writing a float32 partial that XLA sums (Hq / Hkv times fewer programs, no partials).
  ``fwd_key_splits`` = S > 1 gives each (q tile, head) of the forward S programs, each
  over an even share of its active k tiles, whose float32 outputs and log-sum-exps one
  softmax merges (flash-decoding's split over keys): for calls with fewer (q tile, head)
  pairs than the GPU has SMs, such as one frame's queries against the cache.
  ``dq_from_ds``: the dK/dV kernel also stores each tile's dS^T (in the inputs' dtype, one
  slot per pair of tiles), and dQ is then one matmul per tile over those (dS K), instead of
  a dQ kernel that recomputes the scores and dP: two matmuls and the exponentials less per
  tile for the traffic of writing and reading dS. The dQ kernel then takes the dK/dV
  kernel's tiling and launch (``block_*_dq``, ``num_*_bwd`` unused) and delta = rowsum(o *
  dO) comes from XLA. It applies where that kernel can store dS: key-major, ``dkv_splits``
  = 1 (``takes_dq_from_ds``; with ``dkv_group_loop`` each program stores its query heads'
  tiles); elsewhere the dQ kernel recomputes, as with False. Memory: B x Hq x (Lq /
  block_q_dkv) x (Lk / block_k_dkv) slots of block_k_dkv x block_q_dkv values, during the
  backward.
  ``dk_from_ds`` (where ``takes_dq_from_ds``): dK, too, comes from the stored dS tiles, in
  its own kernel (grid over k tiles and KV heads: dK = sum of dS^T Q over the k tile's list
  and the KV head's query heads, so no float32 partials for GQA), and the dK/dV kernel
  keeps one float32 accumulator (dV) instead of two, for one matmul a tile pair less.
  ``num_warps_dq_ds`` / ``num_stages_dq_ds`` and ``num_warps_dk_ds`` / ``num_stages_dk_ds``
  (0 = the dK/dV kernel's launch) launch the two kernels that read the stored dS tiles
  (dQ, and dK with ``dk_from_ds``). ``dk_ds_head_splits`` = S > 1 gives each (k tile, KV
  head) of that dK kernel S programs, each over an even share of the KV head's query heads,
  whose float32 partials XLA sums (S times the programs, for a grid too small for the GPU),
  where S divides the query heads per KV head; else 1 program.
  ``delta_kernel`` (where ``takes_dq_from_ds``): delta = rowsum(o * dO) comes from a
  kernel of its own (one program per q tile, batch and query head, written in the
  [B, Hq, Lq] order the dK/dV kernel reads) instead of XLA's reduction, which at base's
  shape on an H100 writes that transposed order at about a sixth of the card's bandwidth
  (0.71 ms a layer); on by default at E=256 (``for_head_dim``).
  """
  block_q: int = 128
  block_k: int = 64
  block_q_dq: int = 128
  block_k_dq: int = 32
  block_q_dkv: int = 32
  block_k_dkv: int = 128
  num_warps: int = 8
  num_warps_bwd: int = 8
  num_stages: int = 3
  num_stages_bwd: int = 2
  num_warps_dkv: int = 0
  num_stages_dkv: int = 0
  dkv_splits: int = 1
  dkv_key_major: bool = False
  dkv_group_loop: bool = False
  fwd_key_splits: int = 1
  dq_from_ds: bool = False
  dk_from_ds: bool = False
  num_warps_dq_ds: int = 0
  num_stages_dq_ds: int = 0
  num_warps_dk_ds: int = 0
  num_stages_dk_ds: int = 0
  dk_ds_head_splits: int = 1
  delta_kernel: bool = False

  @property
  def takes_dq_from_ds(self) -> bool:
    """Whether the backward takes dQ from the dK/dV kernel's stored dS tiles: ``dq_from_ds``
    with a dK/dV kernel that can store them (key-major, unsplit)."""
    return self.dq_from_ds and self.dkv_key_major and self.dkv_splits == 1

  @property
  def takes_dk_from_ds(self) -> bool:
    """Whether dK, too, comes from the stored dS tiles: ``dk_from_ds`` where
    ``takes_dq_from_ds``."""
    return self.dk_from_ds and self.takes_dq_from_ds

  @classmethod
  def for_head_dim(cls, head_dim: int) -> "BlockSizes":
    """Defaults per head dim, the fastest of the tuner's candidates on an H100 at K=8,
    L=2304 (benchmarks/RESULTS.md).
    E <= 128: fwd+bwd 1.78 ms against 2.46 ms for the class defaults (2026-12-12); the
    key-major dK/dV kernel at the same 64x64 tiles took 1.278-1.288 ms against 1.340-1.342
    ms query-major in both rounds of one tuner run (H100, 2026-12-24); 128x64 dQ tiles with
    8 warps (the dK/dV kernel keeps 4), 1.234 against 1.278 ms with 64x64 dQ tiles, 1.185
    against 1.247 ms with the layout-derived inputs prepared (H200, 2026-12-24; 1.271
    against 1.321 ms in an earlier tuner run on another H200); 1.200 ms on an H100 (same
    day). Both head dims take dQ from the dK/dV kernel's dS tiles (``dq_from_ds``): 1.072
    against 1.191 ms at E=128, 14.97 against 16.75 ms at base's E=256 shape (one H100,
    2026-12-24)."""
    if head_dim <= 128:
      return cls(block_q=64, block_k=64, block_q_dq=128, block_k_dq=64, block_q_dkv=64,
                 block_k_dkv=64, num_warps=4, num_warps_bwd=8, num_stages=3, num_stages_bwd=3,
                 num_warps_dkv=4, num_stages_dkv=3, dkv_key_major=True, dq_from_ds=True)
    # E = 256 (the base model's head dim): the tuner's two sweep rounds at base's own
    # training shape (H100s, 2026-12-13; L=8259, Hq=8, Hkv=1): fwd+bwd 17.1-17.2 ms against
    # 23.4 ms for the earlier default (query-major 32x32 dK/dV tiles, 4 warps; dq 32x64).
    # dK from the dS tiles too (``dk_from_ds``), with the dK/dV kernel's one accumulator at
    # 4 warps: 12.47 against 14.97 ms for 8 warps and dK in that kernel (one H100,
    # 2026-12-25; at E=128 ``dk_from_ds`` lost, 1.20 against 1.05 ms). That dK kernel's
    # 8 query heads over 4 programs (``dk_ds_head_splits``): 12.08 against 12.47 ms (one
    # H100, 2026-12-25). delta = rowsum(o * dO) from its own kernel (``delta_kernel``):
    # base_pi05's step 1,311.8 and 1,313.2 ms against 1,321.4 and 1,321.1 ms for XLA's
    # reduction, in two calls on one H100 in either order (2026-12-25). At E=128 it changed
    # nothing (small's K=8 step, one H200: 68.4 against 68.2 ms), so XLA's reduction stays.
    return cls(block_q=128, block_k=64, block_q_dq=64, block_k_dq=64, block_q_dkv=64,
               block_k_dkv=64, num_warps=8, num_warps_bwd=4, num_stages=2, num_stages_bwd=2,
               num_warps_dkv=4, num_stages_dkv=3, dkv_key_major=True, dq_from_ds=True,
               dk_from_ds=True, dk_ds_head_splits=4, delta_kernel=True)

  @classmethod
  def parse(cls, text: str, defaults: "BlockSizes | None" = None) -> "BlockSizes":
    """The inverse of ``repr``: ``BlockSizes(block_q=128, ..., dkv_key_major=True)`` (as
    the tuner logs and benchmarks/mask_kernels.py's JSON store it); fields left out keep
    ``defaults``' values, or the class defaults."""
    names = [f.name for f in dataclasses.fields(cls)]
    body = text.strip()
    if body.startswith(f"{cls.__name__}(") and body.endswith(")"):
      body = body[len(cls.__name__) + 1:-1]
    kwargs = {}
    for item in filter(None, (part.strip() for part in body.split(","))):
      name, _, value = (x.strip() for x in item.partition("="))
      if name not in names:
        raise ValueError(f"BlockSizes.parse: unknown field {name!r} in {text!r}; "
                         f"valid: {tuple(names)}")
      if value in ("True", "False"):
        kwargs[name] = value == "True"
      elif value.isdigit():
        kwargs[name] = int(value)
      else:
        raise ValueError(f"BlockSizes.parse: {name}={value!r} in {text!r} is not an int "
                         "or True/False")
    return dataclasses.replace(defaults, **kwargs) if defaults is not None else cls(**kwargs)

  @property
  def dkv_launch(self) -> tuple[int, int]:
    """(warps, stages) of the dK/dV kernel."""
    return self.num_warps_dkv or self.num_warps_bwd, self.num_stages_dkv or self.num_stages_bwd

  @property
  def dq_ds_launch(self) -> tuple[int, int]:
    """(warps, stages) of the kernel that takes dQ from the stored dS tiles."""
    warps, stages = self.dkv_launch
    return self.num_warps_dq_ds or warps, self.num_stages_dq_ds or stages

  @property
  def dk_ds_launch(self) -> tuple[int, int]:
    """(warps, stages) of the kernel that takes dK from the stored dS tiles."""
    warps, stages = self.dkv_launch
    return self.num_warps_dk_ds or warps, self.num_stages_dk_ds or stages

  def dk_ds_splits(self, groups: int) -> int:
    """The programs per (k tile, KV head) of the dK-from-dS kernel for ``groups`` query
    heads per KV head: ``dk_ds_head_splits`` where it is positive and divides ``groups``,
    else 1."""
    splits = self.dk_ds_head_splits
    return splits if splits > 0 and groups % splits == 0 else 1

  @property
  def q_multiple(self) -> int:
    """What the query length is padded to a multiple of: every kernel's query tile."""
    return max(self.block_q, self.block_q_dq, self.block_q_dkv)

  @property
  def k_multiple(self) -> int:
    """What the key length is padded to a multiple of: every kernel's key tile."""
    return max(self.block_k, self.block_k_dq, self.block_k_dkv)

