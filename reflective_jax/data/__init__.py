"""Data: episodes on disk (store), normalisation (stats), K-frame sampling (sampler),
the grain pipeline that packs ``model.batch.Batch`` (pipeline) and the LIBERO importer.

``pipeline`` (which imports grain) is loaded on first use of its names.
"""

from reflective_jax.data.episode import CAMERAS, Episode
from reflective_jax.data.sampler import FrameIndices, sample_frames
from reflective_jax.data.stats import DimStats, NormStats, compute_stats, normalize, unnormalize
from reflective_jax.data.store import Dataset, DatasetWriter, EpisodeInfo

_PIPELINE_NAMES = ("DataConfig", "make_dataset", "make_train_iterator", "to_global_batch",
                   "save_iterator_state", "restore_iterator_state", "EpisodeSource")

__all__ = ["CAMERAS", "Episode", "FrameIndices", "sample_frames", "DimStats", "NormStats",
           "compute_stats", "normalize", "unnormalize", "Dataset", "DatasetWriter",
           "EpisodeInfo", *_PIPELINE_NAMES]


def __getattr__(name):
  if name in _PIPELINE_NAMES:
    from reflective_jax.data import pipeline  # pylint: disable=import-outside-toplevel
    return getattr(pipeline, name)
  raise AttributeError(f"module 'reflective_jax.data' has no attribute {name!r}")
