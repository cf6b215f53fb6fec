"""Model configurations: frozen dataclasses, named presets, and the context ablations.

Presets (DESIGN.md §3):
  tiny   CPU tests and the README demo (well under 1M parameters).
  small  GPU experiments on the built-in MJX suite (tens of M parameters).
  base   the paper's scale: Gemma-2B-shaped VLM (width 2048, 18 layers, 8 heads,
         1 KV head, head dim 256) + SigLIP So400m/14 at 224 + a width-1024 action expert.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from reflective_jax.cameras import CAMERAS
from reflective_jax.kernels.block_sizes import BlockSizes

Context = Literal["none", "O", "OA", "OAO'"]
CONTEXTS: tuple[str, ...] = ("none", "O", "OA", "OAO'")
ATTENTION_BACKENDS: tuple[str, ...] = ("xla", "cudnn", "chunked", "pallas", "splash")
# The ViT's attention (every patch of an image attends to every other, no mask): "xla"
# materialises the float32 scores [B, heads, P, P]; "cudnn" is cuDNN's fused attention
# (GPU only, bfloat16).
VIT_ATTENTION_BACKENDS: tuple[str, ...] = ("xla", "cudnn")
# The cache's inference passes (forward only) may also use the split-key kernel.
ACT_ATTENTION_BACKENDS: tuple[str, ...] = ATTENTION_BACKENDS + ("decode",)
EVICTION_MODES: tuple[str, ...] = ("exact", "fast")
# Where the decoder attends: over a whole packed sequence (training, the uncached
# policy), in the passes that write the KV cache, or in act's denoising steps.
ATTENTION_SITES: tuple[str, ...] = ("packed", "advance", "act")
# jax.checkpoint_policies by name: from least memory (recompute all) to most, and
# "attention_saveable": keep only the block-sparse kernel's forward residuals (its k, v,
# output and logsumexp, ``ATTENTION_RESIDUAL``), so the backward recomputes the layer's
# matmuls but never the attention forward; "attention_q_saveable": those and the kernel's
# queries (``ATTENTION_QUERY``; with grouped KV heads the largest of them), so the
# backward does not recompute the query projection either (``attention="pallas"`` only);
# "attention_mlp_saveable": those and each decoder MLP's gate and up projections
# (``MLP_GATE_UP``), so the backward recomputes no GEMM of the MLP (at base's training
# shape 2.2 GB a layer: more memory than one 80 GB card has beside the train state).
REMAT_POLICIES: tuple[str, ...] = ("nothing_saveable", "attention_saveable",
                                   "attention_q_saveable", "attention_mlp_saveable",
                                   "dots_with_no_batch_dims_saveable", "dots_saveable",
                                   "everything_saveable")
ATTENTION_RESIDUAL = "attention_residual"   # checkpoint_name of the kernel's residuals
ATTENTION_QUERY = "attention_query"         # checkpoint_name of the kernel's queries
LAYER_LOOPS: tuple[str, ...] = ("scan", "explicit")   # ModelConfig.layer_loop
MLP_GATE_UP = "mlp_gate_up"                 # checkpoint_name of a decoder MLP's gate, up
_NAMED_POLICIES = {"attention_saveable": (ATTENTION_RESIDUAL,),
                   "attention_q_saveable": (ATTENTION_RESIDUAL, ATTENTION_QUERY),
                   "attention_mlp_saveable": (ATTENTION_RESIDUAL, ATTENTION_QUERY, MLP_GATE_UP)}


def explicit_layer_loop_runs(*, remat: bool, remat_policy: str, attention: str,
                             scan_layers: bool) -> bool:
  """Whether ``ModelConfig.layer_loop="explicit"`` can run with these fields: it keeps what
  remat policy "attention_q_saveable" keeps around the pallas kernel, over stacked layers."""
  return remat and remat_policy == "attention_q_saveable" and attention == "pallas" and scan_layers


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  name: str = "tiny"
  # Inputs.
  cameras: tuple[str, ...] = CAMERAS
  image_size: int = 64
  proprio_dim: int = 7          # EE position (3, m), rotation (3, axis-angle rad), gripper (1)
  action_dim: int = 7           # absolute EE command, same layout as proprio
  use_proprio: bool = True      # False: proprio inputs are zeroed (images are the only state)
  chunk: int = 10               # C: action-chunk horizon
  num_action_tokens: int = 8    # an action chunk becomes this many prefix tokens
  max_lang_tokens: int = 16
  vocab_size: int = 512
  max_episode_steps: int = 1024  # tau embedding table size
  # Context.
  context_frames: int = 8       # K
  context: str = "OAO'"         # which parts of past frames enter the prefix
  # OAO': the consequence's proprio token also encodes the last command of its chunk
  # (an MLP of [O', A_last], both normalised, added to the token), so the residual
  # O' - A is a function of one token's input instead of two tokens'.
  conseq_command: bool = False
  # Vision (SigLIP-style ViT, one per camera; weights shared across cameras).
  patch_size: int = 16
  vit_width: int = 64
  vit_depth: int = 1
  vit_heads: int = 2
  vit_mlp_dim: int = 128
  # VLM expert (Gemma-style decoder).
  width: int = 64
  depth: int = 2
  num_heads: int = 2
  num_kv_heads: int = 1
  head_dim: int = 32
  mlp_dim: int = 128
  # Action expert: same depth and attention shape, narrower width.
  expert_width: int = 32
  expert_mlp_dim: int = 64
  # Flow matching.
  num_denoise_steps: int = 10
  # Pretrained-weight compatibility (``base`` sets all three; ``reflective_jax.weights``):
  # vit_bias: biases on the ViT's patch embedding, q/k/v, attention output and projection
  # (SigLIP / PaliGemma's ``img`` tree). ada_bias: biases on the action expert's
  # adaRMSNorm modulations (openpi pi0.5's ``Dense_0/bias``). openpi_time: the flow time
  # enters as openpi's sin/cos of t with periods 4e-3..4 through Linear-swish-Linear-swish
  # (pi0.5's ``time_mlp_in/out``), instead of sin/cos of 1000 t through a GELU MLP.
  vit_bias: bool = False
  ada_bias: bool = False
  openpi_time: bool = False
  # Performance knobs.
  attention: str = "xla"
  vit_attention: str = "xla"        # VIT_ATTENTION_BACKENDS
  act_attention: str | None = None  # backend of the cached denoising steps; None: attention
  # Backend of the passes that write the KV cache at inference (advance, commit, observe,
  # recompute: one frame's tokens against the window); None: attention.
  advance_attention: str | None = None
  # With a KV cache and the xla backend: attend to the cache's keys and the new
  # tokens' keys as two parts under one softmax, instead of concatenating them per layer.
  split_cache_attention: bool = False
  # The KV cache as a ring of K slots: eviction moves the index of the oldest slot
  # instead of copying the window one slot left, and the frame ids of the mask and RoPE
  # follow that index (backends that read the layout from the ids: xla, cudnn, decode).
  ring_cache: bool = False
  dtype: str = "float32"        # compute dtype; params, softmax and norms stay float32
  scan_layers: bool = True
  remat: bool = False
  remat_policy: str = "nothing_saveable"  # with remat: what each layer keeps (REMAT_POLICIES)
  # The training loss's decoder layers: "scan" (lax.scan under remat_policy) or
  # "explicit" (``model.layer_loop``: a backward of its own that keeps what
  # "attention_q_saveable" keeps and skips the last layer's unread prefix outputs).
  layer_loop: str = "scan"
  # With layer_loop "explicit": how many of the last scanned layers keep their prefix
  # MLP's gate and up instead of recomputing them (~2 GiB a layer for base at batch 4).
  keep_mlp_layers: int = 0
  # Training prefix padded with PAD tokens (invisible to every mask rule) to a multiple of
  # this, so the VLM's GEMMs see a round token count (1 = no padding; values unchanged).
  pad_prefix_to: int = 1
  # Tile shapes of the pallas kernels as ``repr(BlockSizes)`` (fields left out keep their
  # class defaults; ``benchmarks/mask_kernels.py --tune`` prints one); "" =
  # ``BlockSizes.for_head_dim(head_dim)``, the measured defaults.
  attention_blocks: str = ""
  # The pallas tiles of the passes that write the cache (advance, commit, observe,
  # recompute) as ``repr(BlockSizes)`` fields; those left out keep ``attention_blocks``'
  # (e.g. "fwd_key_splits=4": one frame's queries fill few (q tile, head) programs, and
  # splitting their keys fills the GPU). "" = ``attention_blocks``.
  advance_attention_blocks: str = ""
  # Tiles of the split-key kernel (``kernels/decode.py``) where ``act_attention`` or
  # ``advance_attention`` is "decode", as "BLOCK_K,KEYS_PER_SPLIT,ROWS_PER_TILE,NUM_WARPS"
  # (``DecodeBlocks.TILE_FIELDS``; trailing fields may be left out). act's 10-odd queries
  # want many small programs (16 rows, 64 keys each); a frame's ~1k queries in advance
  # fewer, larger ones (benchmarks/decode_kernel.py; RESULTS.md, KV cache).
  act_decode_tiles: str = "64,64,16,4"
  advance_decode_tiles: str = "64,256,32,4"

  def __post_init__(self):
    if self.context not in CONTEXTS:
      raise ValueError(f"ModelConfig.context={self.context!r}; valid: {CONTEXTS}")
    if self.context == "none" and self.context_frames != 1:
      raise ValueError("ModelConfig.context='none' is the reactive baseline and needs "
                       f"context_frames=1, got {self.context_frames}")
    if self.conseq_command and self.context != "OAO'":
      raise ValueError(f"ModelConfig.conseq_command pairs the consequence O' with its command, "
                       f"and context={self.context!r} keeps no O'; use context \"OAO'\" or "
                       "leave conseq_command off")
    if self.context_frames < 1:
      raise ValueError(f"ModelConfig.context_frames must be >= 1, got {self.context_frames}")
    if self.attention not in ATTENTION_BACKENDS:
      raise ValueError(f"ModelConfig.attention={self.attention!r}; valid: {ATTENTION_BACKENDS}")
    if self.vit_attention not in VIT_ATTENTION_BACKENDS:
      raise ValueError(f"ModelConfig.vit_attention={self.vit_attention!r}; valid: "
                       f"{VIT_ATTENTION_BACKENDS}")
    for field in ("act_attention", "advance_attention"):
      if getattr(self, field) not in (None, *ACT_ATTENTION_BACKENDS):
        raise ValueError(f"ModelConfig.{field}={getattr(self, field)!r}; valid: None or "
                         f"{ACT_ATTENTION_BACKENDS}")
    if self.ring_cache and {self.advance_backend, self.act_backend} - {"xla", "cudnn", "decode"}:
      raise ValueError(f"ModelConfig.ring_cache needs cache attention backends that take the "
                       f"layout from the frame ids (xla, cudnn, decode), got attention="
                       f"{self.attention!r}, advance_attention={self.advance_attention!r}, "
                       f"act_attention={self.act_attention!r}; turn ring_cache off")
    if self.image_size % self.patch_size:
      raise ValueError(f"ModelConfig.image_size={self.image_size} is not divisible by "
                       f"patch_size={self.patch_size}")
    if self.num_heads % self.num_kv_heads:
      raise ValueError(f"ModelConfig.num_heads={self.num_heads} must be a multiple of "
                       f"num_kv_heads={self.num_kv_heads}")
    if self.dtype not in ("float32", "bfloat16"):
      raise ValueError(f"ModelConfig.dtype={self.dtype!r}; valid: ('float32', 'bfloat16')")
    if self.pad_prefix_to < 1:
      raise ValueError(f"ModelConfig.pad_prefix_to must be >= 1 (1 = no padding), got "
                       f"{self.pad_prefix_to}")
    for site in ("packed", "advance"):
      self.blocks(site)   # raises a ValueError naming the bad field
    for site in ("act", "advance"):
      self.decode_tiles(site)   # raises a ValueError naming the bad field
    if self.remat_policy not in REMAT_POLICIES:
      raise ValueError(f"ModelConfig.remat_policy={self.remat_policy!r}; valid: {REMAT_POLICIES}")
    if self.remat_policy in _NAMED_POLICIES and self.attention != "pallas":
      raise ValueError(f"ModelConfig.remat_policy={self.remat_policy!r} names the residuals of the "
                       f"block-sparse kernel, which attention={self.attention!r} does not run; "
                       "set attention='pallas' or choose another remat_policy")

    if self.layer_loop not in LAYER_LOOPS:
      raise ValueError(f"ModelConfig.layer_loop={self.layer_loop!r}; valid: {LAYER_LOOPS}")
    if self.layer_loop == "explicit" and not explicit_layer_loop_runs(
        remat=self.remat, remat_policy=self.remat_policy, attention=self.attention,
        scan_layers=self.scan_layers):
      raise ValueError("ModelConfig.layer_loop='explicit' keeps what remat policy "
                       "'attention_q_saveable' keeps around the pallas kernel: set remat=True, "
                       "remat_policy='attention_q_saveable', attention='pallas' and "
                       f"scan_layers=True (got remat={self.remat}, remat_policy="
                       f"{self.remat_policy!r}, attention={self.attention!r}, scan_layers="
                       f"{self.scan_layers}), or layer_loop='scan'")
    if self.keep_mlp_layers and (self.layer_loop != "explicit"
                                 or not 0 < self.keep_mlp_layers < self.depth):
      raise ValueError(f"ModelConfig.keep_mlp_layers={self.keep_mlp_layers} needs "
                       f"layer_loop='explicit' (got {self.layer_loop!r}) and a value in "
                       f"[0, depth - 1 = {self.depth - 1}]")

  def blocks(self, site: str = "packed") -> BlockSizes:
    """The pallas kernels' tile shapes at ``site``: "packed" (training and every pass over
    a whole packed sequence) ``attention_blocks`` parsed, or the defaults for
    ``head_dim``; "advance" (the cache-writing passes) those with
    ``advance_attention_blocks``' fields; "act" as "packed"."""
    if site not in ATTENTION_SITES:
      raise ValueError(f"ModelConfig.blocks: unknown site {site!r}; valid: {ATTENTION_SITES}")
    packed = (BlockSizes.parse(self.attention_blocks) if self.attention_blocks
              else BlockSizes.for_head_dim(self.head_dim))
    if site == "advance" and self.advance_attention_blocks:
      try:
        return BlockSizes.parse(self.advance_attention_blocks, defaults=packed)
      except ValueError as e:
        raise ValueError(f"ModelConfig.advance_attention_blocks: {e}") from None
    return packed

  def decode_tiles(self, site: str) -> tuple[int, ...]:
    """``act_decode_tiles`` (``site`` "act") or ``advance_decode_tiles`` ("advance") as ints,
    for ``DecodeBlocks.with_tiles``."""
    field = f"{site}_decode_tiles"
    text = getattr(self, field)
    parts = [p.strip() for p in text.split(",")]
    if not 1 <= len(parts) <= 4 or not all(p.isdigit() and int(p) > 0 for p in parts):
      raise ValueError(f"ModelConfig.{field}={text!r}: give 1 to 4 positive integers "
                       "BLOCK_K,KEYS_PER_SPLIT,ROWS_PER_TILE,NUM_WARPS, e.g. '64,64,16,4'")
    return tuple(int(p) for p in parts)

  def checkpointed(self, fn):
    """``fn`` under ``jax.checkpoint`` with ``remat_policy`` if ``remat``, else ``fn``.
    The policy changes what the backward pass recomputes, never the values."""
    if not self.remat:
      return fn
    import jax  # pylint: disable=import-outside-toplevel
    if self.remat_policy in _NAMED_POLICIES:
      policy = jax.checkpoint_policies.save_only_these_names(*_NAMED_POLICIES[self.remat_policy])
    else:
      policy = getattr(jax.checkpoint_policies, self.remat_policy)
    return jax.checkpoint(fn, policy=policy)

  @property
  def act_backend(self) -> str:
    """The attention backend of the cached denoising steps: ``act_attention``, else ``attention``."""
    return self.act_attention or self.attention

  @property
  def advance_backend(self) -> str:
    """The attention backend of the cache-writing passes: ``advance_attention``, else
    ``attention``."""
    return self.advance_attention or self.attention

  @property
  def num_patches(self) -> int:
    return (self.image_size // self.patch_size) ** 2

  def replace(self, **overrides) -> "ModelConfig":
    return dataclasses.replace(self, **overrides)


_PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(),
    "small": ModelConfig(
        name="small", image_size=64, patch_size=8, vit_width=256, vit_depth=4, vit_heads=4,
        vit_mlp_dim=1024, width=512, depth=6, num_heads=8, num_kv_heads=1, head_dim=64,
        mlp_dim=2048, expert_width=256, expert_mlp_dim=1024, dtype="bfloat16",
        advance_attention_blocks="fwd_key_splits=3"),
    # Gemma-2B VLM + SigLIP So400m/14 @224 + a width-1024 action expert (~300M).
    # advance_attention_blocks of both: the fastest key split of the cache step's
    # block-sparse advance (base: on an H200 and an H100; small: of 1, 3 and 5 in the step on
    # an H200; 2026-12-24, benchmarks/RESULTS.md, KV cache).
    "base": ModelConfig(
        name="base", image_size=224, patch_size=14, vit_width=1152, vit_depth=27, vit_heads=16,
        vit_mlp_dim=4304, width=2048, depth=18, num_heads=8, num_kv_heads=1, head_dim=256,
        mlp_dim=16384, expert_width=1024, expert_mlp_dim=4096, vocab_size=257152,
        max_lang_tokens=48, dtype="bfloat16", remat=True, vit_bias=True, ada_bias=True,
        openpi_time=True, advance_attention_blocks="fwd_key_splits=5"),
}


def get_config(name: str, **overrides) -> ModelConfig:
  """Returns preset ``name`` with ``overrides`` applied; unknown names list the valid ones."""
  if name not in _PRESETS:
    raise KeyError(f"unknown model config {name!r}; valid: {sorted(_PRESETS)}")
  cfg = _PRESETS[name]
  bad = set(overrides) - {f.name for f in dataclasses.fields(ModelConfig)}
  if bad:
    raise KeyError(f"unknown ModelConfig fields {sorted(bad)}; valid: "
                   f"{sorted(f.name for f in dataclasses.fields(ModelConfig))}")
  return dataclasses.replace(cfg, **overrides)


def with_context(cfg: ModelConfig, context: str, context_frames: int | None = None) -> ModelConfig:
  """The ablation ``context`` of ``cfg`` ('none' forces K=1)."""
  if context not in CONTEXTS:
    raise ValueError(f"unknown context ablation {context!r}; valid: {CONTEXTS}")
  k = 1 if context == "none" else (context_frames or cfg.context_frames)
  return dataclasses.replace(cfg, context=context, context_frames=k)


# The KV cache's attention backends measured fastest on one GPU at batch 1, by preset
# (benchmarks/RESULTS.md, KV cache, 2026-12-24): `small` with the ring cache and the
# decode kernel at both call sites (K=8 3.92 ms, 1.07x K=1, on an H100), `base` with the
# decode kernel for act and the block-sparse kernel for the cache-writing passes (K=8
# 33.2 ms on an H100; the decode kernel there is slower at base's 1,088 queries x E=256).
FASTEST_CACHE_BACKENDS: dict[str, dict] = {
    "small": dict(act_attention="decode", advance_attention="decode", ring_cache=True),
    "base": dict(act_attention="decode", advance_attention="pallas", ring_cache=False),
}
CACHE_BACKEND_CHOICES: tuple[str, ...] = ("fastest", "checkpoint")


def with_cache_backends(cfg: ModelConfig, choice: str, platform: str) -> ModelConfig:
  """The config to run the KV cache's inference passes with. ``choice`` "fastest": on a
  GPU (``platform`` "gpu"), ``cfg`` with ``FASTEST_CACHE_BACKENDS[cfg.name]``, and ``cfg``
  unchanged for presets without a measurement and on other platforms (where the Pallas
  kernels would run in interpret mode); "checkpoint": ``cfg``. The fields replaced choose
  kernels and the cache's storage order only: the weights, and the values the policy
  computes up to float rounding, are the same (cached = recompute holds for each)."""
  if choice not in CACHE_BACKEND_CHOICES:
    raise ValueError(f"unknown cache backends {choice!r}; valid: {CACHE_BACKEND_CHOICES}")
  if choice == "checkpoint" or platform != "gpu" or cfg.name not in FASTEST_CACHE_BACKENDS:
    return cfg
  return dataclasses.replace(cfg, **FASTEST_CACHE_BACKENDS[cfg.name])
