"""The grain pipeline: records -> K-frame examples -> ``model.batch.Batch`` (numpy) -> global
``jax.Array``s on the mesh.

A *record* is one (episode, query step) pair of the dataset: every step t of every
episode whose consequence t + C lies inside it (``EpisodeSource``), so sampling is
uniform over query steps and one epoch visits each once. The pipeline is::

  MapDataset.source(records).shuffle(seed).repeat(num_epochs)      # global order
    .random_map(PackExample, seed=seed)  # gaps from a Generator seeded by (seed, index)
    [shard_index::shard_count]           # this process's share, disjoint by construction
    .batch(batch_size // shard_count)    # MapDataset: batch s is a pure function of s
  -> to_iter_dataset -> mp_prefetch(num_workers) -> Batch

With ``relative_action_dims`` set, every chunk's actions (and targets) are taken relative
to the raw proprio of their frame on those dims (``data.relative``) before normalisation,
with the statistics of ``norm_stats_for``.

Because randomness depends on the *global* record index only, the global batch at step s
does not depend on the number of processes or workers, and ``make_dataset(...)[s]``
recomputes it directly (the tests use this as the oracle).
"""

from __future__ import annotations

import dataclasses
import logging

import grain
import jax
import numpy as np

from reflective_jax import array_typing as at
from reflective_jax.data import relative
from reflective_jax.data import sampler as sampler_lib
from reflective_jax.data import stats as stats_lib
from reflective_jax.data import store
from reflective_jax.model.batch import Batch
from reflective_jax.model.tokenizer import get_tokenizer

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DataConfig:
  path: str = ""
  batch_size: int = 32            # global; each of shard_count processes gets B / shard_count
  context_frames: int | None = None  # K; None: ModelConfig.context_frames (must agree if set)
  chunk: int | None = None        # C; None: ModelConfig.chunk (must agree if set)
  max_gap: int = 15               # G: adjacent frames are C + U{0..G} apart; 0 = eval stride
  # Query steps are the multiples of this inside the episode. C: the phase a policy acts at
  # (its chunks start at steps 0, C, 2C, ...; with max_gap 0 every context frame is on that
  # grid too, as in evaluation); 1: every step.
  query_stride: int = 1
  seed: int = 0
  shuffle: bool = True
  num_epochs: int | None = None   # None: repeat forever
  normalization: str = "quantile"  # see stats.MODES
  tokenizer: str = "builtin"      # or a SentencePiece .model path
  num_workers: int = 0            # mp_prefetch processes; 0 = in the main process
  read_threads: int = 2           # grain ReadOptions.num_threads per process
  prefetch_batches: int = 4       # per-process buffer, in batches (a batch can be MBs)
  allow_short_episodes: bool = False  # allow a dataset where no episode holds K frames
  context_dropout: float = 0.0    # P(an example keeps only its query frame); 0 = never
  # Action dims the model sees and predicts relative to the same proprio dim of the chunk's
  # frame (openpi's DeltaActions; data/relative.py), e.g. (0, 1, 2): positions. () = absolute.
  relative_action_dims: tuple[int, ...] = ()

  def replace(self, **kw) -> "DataConfig":
    return dataclasses.replace(self, **kw)


class EpisodeSource(grain.sources.RandomAccessDataSource):
  """Random access over records: record r -> (episode, query step) as int64[2], the query
  steps of an episode being 0, S, 2S, ... < T - C (S = ``query_stride``).

  Episodes with no query step (T <= C) are skipped and logged by name and count.
  """

  def __init__(self, dataset: store.Dataset, chunk: int, query_stride: int = 1):
    lengths = dataset.episode_lengths
    self._stride = int(query_stride)
    n_query = -(-np.maximum(lengths - chunk, 0) // self._stride)
    short = np.flatnonzero(n_query == 0)
    if len(short):
      names = ", ".join(dataset.where(int(i)) for i in short[:5])
      log.warning("skipping %d of %d episodes with <= C=%d steps (no query step): %s%s",
                  len(short), len(dataset), chunk, names, " ..." if len(short) > 5 else "")
    if not n_query.any():
      raise ValueError(f"{dataset.root}: no episode has more than C={chunk} steps "
                       f"(longest {int(lengths.max())}); lower ModelConfig.chunk")
    self.skipped = short
    self._episodes = np.flatnonzero(n_query)
    self._ends = np.cumsum(n_query[self._episodes])

  def __len__(self) -> int:
    return int(self._ends[-1])

  def __getitem__(self, record: int) -> np.ndarray:
    j = int(np.searchsorted(self._ends, record, side="right"))
    start = int(self._ends[j - 1]) if j else 0
    return np.array([self._episodes[j], (record - start) * self._stride], np.int64)

  def __repr__(self) -> str:
    return f"EpisodeSource({len(self._episodes)} episodes, {len(self)} records)"


class PackExample(grain.transforms.RandomMap):
  """(episode, query step) + rng -> one example: a dict of ``Batch`` fields, no B axis."""

  def __init__(self, dataset: store.Dataset, model_cfg, data_cfg: DataConfig,
               norm_stats: stats_lib.NormStats):
    self.ds, self.norm, self.mode = dataset, norm_stats, data_cfg.normalization
    self.k, self.c, self.g = model_cfg.context_frames, model_cfg.chunk, data_cfg.max_gap
    self.dropout, self.rel = data_cfg.context_dropout, tuple(data_cfg.relative_action_dims)
    self.cameras, self.size = tuple(model_cfg.cameras), model_cfg.image_size
    self.p, self.a, self.t = model_cfg.proprio_dim, model_cfg.action_dim, model_cfg.max_lang_tokens
    self.ds_p, self.ds_a = dataset.spec["proprio_dim"], dataset.spec["action_dim"]
    self.tokenizer = get_tokenizer(data_cfg.tokenizer, model_cfg.vocab_size)
    self._tokens: dict[int, tuple[np.ndarray, np.ndarray]] = {}

  def _instruction(self, episode: int):
    if episode not in self._tokens:
      info = self.ds.info(episode)
      try:
        self._tokens[episode] = self.tokenizer.encode(info.instruction, self.t)
      except ValueError as e:
        raise ValueError(f"{self.ds.where(episode)}: {e}") from e
    return self._tokens[episode]

  def random_map(self, record: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    episode, query = int(record[0]), int(record[1])
    ep = self.ds.view(episode)
    fr = sampler_lib.sample_frames(ep.num_steps, self.k, self.c, self.g, rng, query_step=query)
    if self.dropout > 0 and rng.random() < self.dropout:   # drawn after the frames: p=0 streams unchanged
      fr = sampler_lib.drop_context(fr)
    k, c, n = self.k, self.c, fr.num_valid
    steps = fr.steps[k - n:].astype(np.int64)             # valid frames are slots k-n..k-1
    rows = np.concatenate([steps, steps + c])             # O_k then O'_k
    img_shape = (k, len(self.cameras), self.size, self.size, 3)
    images, conseq_images = np.zeros(img_shape, np.uint8), np.zeros(img_shape, np.uint8)
    for i, cam in enumerate(self.cameras):
      both = ep.images[cam][rows]                         # memmap: reads 2n rows only
      images[k - n:, i], conseq_images[k - n:, i] = both[:n], both[n:]
    prop = stats_lib.normalize(np.asarray(ep.proprio[rows], np.float32), self.norm.proprio,
                               self.mode)
    chunks = lambda x: stats_lib.normalize(                # [n, C, A]
        relative.chunk_windows(x, ep.proprio, c, steps, self.rel), self.norm.actions, self.mode)
    act = chunks(ep.actions)
    tgt = act if ep.targets is None else chunks(ep.targets)
    proprio = np.zeros((k, self.p), np.float32)
    conseq_proprio = np.zeros((k, self.p), np.float32)
    actions = np.zeros((k, c, self.a), np.float32)
    targets = np.zeros((k, c, self.a), np.float32)
    proprio[k - n:, :self.ds_p], conseq_proprio[k - n:, :self.ds_p] = prop[:n], prop[n:]
    actions[k - n:, :, :self.ds_a] = act
    targets[k - n:, :, :self.ds_a] = tgt
    tokens, token_mask = self._instruction(episode)
    return {
        "images": images, "proprio": proprio, "actions": actions, "targets": targets,
        "conseq_images": conseq_images, "conseq_proprio": conseq_proprio,
        "frame_valid": fr.valid.copy(), "frame_step": np.where(fr.valid, fr.steps, 0).astype(np.int32),
        "tokens": tokens, "token_mask": token_mask,
        "action_dim_mask": np.arange(self.a) < self.ds_a,
    }


def _resolve(data_cfg: DataConfig, model_cfg) -> None:
  for field, model_field in (("context_frames", "context_frames"), ("chunk", "chunk")):
    got = getattr(data_cfg, field)
    if got is not None and got != getattr(model_cfg, model_field):
      raise ValueError(f"DataConfig.{field}={got} disagrees with ModelConfig.{model_field}="
                       f"{getattr(model_cfg, model_field)}; leave DataConfig.{field}=None")
  if data_cfg.max_gap < 0:
    raise ValueError(f"DataConfig.max_gap must be >= 0, got {data_cfg.max_gap}")
  if data_cfg.query_stride < 1:
    raise ValueError(f"DataConfig.query_stride must be >= 1 (1: every step; C={model_cfg.chunk}: "
                     f"the evaluation's phase), got {data_cfg.query_stride}")
  if not 0.0 <= data_cfg.context_dropout <= 1.0:
    raise ValueError(f"DataConfig.context_dropout must be a probability in [0, 1], got "
                     f"{data_cfg.context_dropout}")
  if not isinstance(data_cfg.relative_action_dims, (tuple, list)):
    raise ValueError("DataConfig.relative_action_dims must be a tuple of ints, got "
                     f"{data_cfg.relative_action_dims!r}")
  if data_cfg.normalization not in stats_lib.MODES:
    raise ValueError(f"DataConfig.normalization={data_cfg.normalization!r}; valid: "
                     f"{stats_lib.MODES}")


def _check_dataset(ds: store.Dataset, model_cfg, data_cfg: DataConfig) -> None:
  spec, where = ds.spec, ds.root
  for cam in model_cfg.cameras:
    if cam not in spec["cameras"]:
      raise ValueError(f"{where}: ModelConfig.cameras has {cam!r}, the dataset has only "
                       f"{list(spec['cameras'])}")
    if list(spec["cameras"][cam]) != [model_cfg.image_size, model_cfg.image_size, 3]:
      raise ValueError(f"{where}: images[{cam!r}] are {spec['cameras'][cam]}, ModelConfig."
                       f"image_size={model_cfg.image_size}; re-import at that size or set it")
  for name, ds_dim, cfg_dim in (("proprio_dim", spec["proprio_dim"], model_cfg.proprio_dim),
                                ("action_dim", spec["action_dim"], model_cfg.action_dim)):
    if ds_dim > cfg_dim:
      raise ValueError(f"{where}: dataset {name}={ds_dim} exceeds ModelConfig.{name}={cfg_dim}; "
                       f"raise ModelConfig.{name} (padded dims are masked)")
  if data_cfg.relative_action_dims:
    relative.check_dims(data_cfg.relative_action_dims, spec["proprio_dim"], spec["action_dim"],
                        where)
    if ds.delta_actions:
      raise ValueError(f"{where}: its actions are already deltas (metadata delta_actions); "
                       "DataConfig.relative_action_dims applies to absolute commands: leave it empty")
  need = sampler_lib.max_span(model_cfg.context_frames, model_cfg.chunk)
  longest = int(ds.episode_lengths.max())
  if longest < need and not data_cfg.allow_short_episodes:
    i = int(ds.episode_lengths.argmax())
    raise ValueError(f"{where}: K={model_cfg.context_frames} frames at stride C="
                     f"{model_cfg.chunk} need {need} steps, but the longest episode "
                     f"({ds.where(i)}) has {longest}; lower K or C, or set "
                     "DataConfig.allow_short_episodes=True")


def norm_stats_for(data_cfg: DataConfig, model_cfg) -> stats_lib.NormStats:
  """The statistics a run on ``data_cfg.path`` trains with: the dataset's own
  (``stats.json``), their actions replaced by those of relative actions when
  ``relative_action_dims`` is set (``stats.relative_action_stats``)."""
  ds = store.Dataset(data_cfg.path)
  _check_dataset(ds, model_cfg, data_cfg)
  return _norm_stats(ds, data_cfg, model_cfg)


def _norm_stats(ds: store.Dataset, data_cfg: DataConfig, model_cfg) -> stats_lib.NormStats:
  """``norm_stats_for`` of a dataset already opened and checked."""
  if not data_cfg.relative_action_dims:
    return ds.stats
  actions = stats_lib.relative_action_stats(ds, model_cfg.chunk, data_cfg.relative_action_dims)
  return dataclasses.replace(ds.stats, actions=actions)


def make_dataset(data_cfg: DataConfig, model_cfg, *, shard_index: int | None = None,
                 shard_count: int | None = None,
                 norm_stats: stats_lib.NormStats | None = None) -> grain.MapDataset:
  """The batched MapDataset of this shard: element s is the dict of batch s's fields.

  ``shard_index/shard_count`` default to ``jax.process_index()/process_count()``;
  ``norm_stats`` defaults to ``norm_stats_for`` (pass a checkpoint's to fine-tune).
  """
  _resolve(data_cfg, model_cfg)
  shard_index = jax.process_index() if shard_index is None else shard_index
  shard_count = jax.process_count() if shard_count is None else shard_count
  if not 0 <= shard_index < shard_count:
    raise ValueError(f"shard_index={shard_index} outside 0..{shard_count - 1}")
  if data_cfg.batch_size % shard_count:
    raise ValueError(f"DataConfig.batch_size={data_cfg.batch_size} is not divisible by "
                     f"shard_count={shard_count}")
  ds = store.Dataset(data_cfg.path)
  _check_dataset(ds, model_cfg, data_cfg)
  norm_stats = _norm_stats(ds, data_cfg, model_cfg) if norm_stats is None else norm_stats
  source = EpisodeSource(ds, model_cfg.chunk, data_cfg.query_stride)
  records = grain.MapDataset.source(source)
  if data_cfg.shuffle:
    records = records.shuffle(seed=data_cfg.seed)
  records = records.repeat(data_cfg.num_epochs)
  examples = records.random_map(PackExample(ds, model_cfg, data_cfg, norm_stats),
                                seed=data_cfg.seed)
  return examples[shard_index::shard_count].batch(data_cfg.batch_size // shard_count,
                                                  drop_remainder=True)


def _to_batch(fields: dict[str, np.ndarray]) -> Batch:
  return Batch(**fields)


def _absl_workaround() -> None:
  # grain 0.2.18's mp_prefetch reads absl flags, which fail unless parsed (google/grain#1355).
  from absl import flags  # pylint: disable=import-outside-toplevel
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()


def make_train_iterator(data_cfg: DataConfig, model_cfg, *, shard_index: int | None = None,
                        shard_count: int | None = None,
                        norm_stats: stats_lib.NormStats | None = None) -> grain.DatasetIterator:
  """An iterator of numpy ``Batch``es (local batch B / shard_count) with get/set_state.

  Call ``iterator.close()`` (or let it be collected) to stop mp_prefetch workers.
  """
  ds = make_dataset(data_cfg, model_cfg, shard_index=shard_index, shard_count=shard_count,
                    norm_stats=norm_stats)
  it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=data_cfg.read_threads,
                                               prefetch_buffer_size=data_cfg.prefetch_batches))
  if data_cfg.num_workers > 0:
    _absl_workaround()
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(
        num_workers=data_cfg.num_workers,
        per_worker_buffer_size=max(1, data_cfg.prefetch_batches // data_cfg.num_workers)))
  return iter(it_ds.map(_to_batch))


def save_iterator_state(iterator: grain.DatasetIterator) -> dict:
  """A JSON-serialisable snapshot of ``iterator``'s position (for the trainer's checkpoint).

  With orbax, ``grain.checkpoint.CheckpointSave(iterator)`` does the same inside a
  ``CheckpointManager`` save (and ``CheckpointRestore(iterator)`` the reverse).
  """
  return iterator.get_state()


def restore_iterator_state(iterator: grain.DatasetIterator, state: dict) -> None:
  """Moves a freshly made iterator (same configs) to ``state``; the next batch is the one
  that followed when ``state`` was saved."""
  iterator.set_state(state)


def to_global_batch(batch: Batch, mesh: jax.sharding.Mesh,
                    data_axes: str | tuple[str, ...] = ("data",)) -> Batch:
  """Assembles each process's local ``Batch`` into global ``jax.Array``s.

  The leading (batch) axis is sharded over ``data_axes`` of ``mesh``; the others are
  replicated. The global batch is the concatenation of the processes' local batches in
  process order (local B x number of processes).
  """
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(data_axes))
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def batch_nbytes(batch: at.PyTree) -> int:
  return int(sum(np.asarray(x).nbytes for x in jax.tree.leaves(batch)))
