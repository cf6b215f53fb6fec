"""``TrainConfig``: the one frozen dataclass a training run is a function of.

Nested configs keep their own modules' meaning: ``model`` (``model.configs.ModelConfig``),
``data`` (``data.pipeline.DataConfig``; ``data.path == ""`` trains on synthetic
``fake_batch`` batches, for smoke runs and benchmarks), ``optim`` (``train.optim``).
On the command line they are ``--model.FIELD``, ``--data.FIELD``, ``--optim.FIELD``.

``to_dict``/``from_dict`` round-trip through JSON (the checkpoint stores the resolved
config; ``dacite`` rebuilds the nested dataclasses); ``diff`` names the fields in which two configs differ, ignoring those in
``RESUMABLE`` (logging, checkpoint cadence, launch and I/O knobs), which a resumed run
may change without changing the computation.
"""

from __future__ import annotations

import dataclasses

import dacite

from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model.configs import ModelConfig
from reflective_jax.train.optim import OptimConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  name: str = "tiny_demo"          # experiment name (also the default run directory)
  model: ModelConfig = ModelConfig()
  data: DataConfig = DataConfig()
  optim: OptimConfig = OptimConfig()
  steps: int = 1000
  seed: int = 0                    # parameters and per-step noise (data has data.seed)
  mesh: tuple[int, int] = (-1, 1)  # (data, fsdp) devices; one -1 = all remaining devices
  fsdp_min_bytes: int = 4 * 2 ** 20  # arrays smaller than this stay replicated
  # True: all-gather the (FSDP-split) parameters once per step before the forward pass
  # (ZeRO-2-like compute, as the paper's DeepSpeed ZeRO-2; gradients reduce-scatter back);
  # False: XLA places gathers per use (ZeRO-3-like, less memory, but XLA may re-shard
  # activations along the parameters' split axis).
  gather_params: bool = True
  grad_accum: int = 1              # micro-batches per step (scan; batch_size must divide)
  ema_decay: float = 0.0           # 0 = no EMA of the parameters
  # > 0: each frame's loss is weighted by 1 + this x (how far its first target is from the
  # last command executed before it) / (the batch's mean of that distance), so the frames
  # where continuing the context's last command is wrong count more (keyframe weighting
  # against copycat policies; ``policy.continuation_weights``). 0 = unweighted.
  keyframe_weight: float = 0.0
  # A directory from `reflective-jax import-weights`: its params replace the fresh ones
  # at step 0 (the rest, e.g. frame tokens and projectors, stay freshly initialised).
  init_from: str = ""
  # Logging and checkpoints.
  run_dir: str = ""                # "" = runs/<name>
  log_every: int = 10
  ckpt_every: int = 1000
  keep: int = 3                    # checkpoints kept (the newest)
  async_checkpoints: bool = True
  progress: bool = True            # tqdm progress bar on process 0
  resume: bool = False             # continue from the latest checkpoint in run_dir
  # > 0: stop after this many seconds of training steps (the clock starts when the first,
  # compiling step has finished), saving a checkpoint at the step reached; a later --resume
  # continues to ``steps``.
  time_limit_s: float = 0.0
  overwrite: bool = False          # delete a previous run in run_dir and start over
  # Multi-host: jax.distributed.initialize(); empty/None values are auto-detected
  # (SLURM, Open MPI, TPU pods, GKE) or read from the launcher's environment.
  distributed: bool = False
  coordinator_address: str = ""
  num_processes: int | None = None
  process_id: int | None = None

  @property
  def resolved_run_dir(self) -> str:
    return self.run_dir or f"runs/{self.name}"

  def replace(self, **kw) -> "TrainConfig":
    return dataclasses.replace(self, **kw)


RESUMABLE = frozenset({
    "run_dir", "log_every", "ckpt_every", "keep", "async_checkpoints", "progress", "resume",
    "time_limit_s",
    "overwrite", "distributed", "coordinator_address", "num_processes", "process_id",
    "data.num_workers", "data.read_threads", "data.prefetch_batches"})


def to_dict(cfg) -> dict:
  return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
  """The dataclass ``cls`` from its ``to_dict`` JSON form (nested dataclasses; lists back
  to tuples). Unknown fields are an error naming them (``dacite``, strict)."""
  try:
    return dacite.from_dict(cls, d, config=dacite.Config(cast=[tuple], type_hooks={float: float}, strict=True))
  except dacite.UnexpectedDataError as e:
    names = sorted(f.name for f in dataclasses.fields(cls))
    raise ValueError(f"{cls.__name__}: unknown fields {sorted(e.keys)} in a stored config; "
                     f"valid: {names}") from None


def _flatten(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flatten(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
  return out


def diff(a: dict, b: dict, ignore=RESUMABLE) -> list[str]:
  """Dotted names of the fields where config dicts ``a`` and ``b`` differ: 'field: a -> b'."""
  fa, fb = _flatten(a), _flatten(b)
  out = []
  for k in sorted(set(fa) | set(fb)):
    if k in ignore:
      continue
    if fa.get(k, "<missing>") != fb.get(k, "<missing>"):
      out.append(f"{k}: {fa.get(k, '<missing>')!r} -> {fb.get(k, '<missing>')!r}")
  return out
