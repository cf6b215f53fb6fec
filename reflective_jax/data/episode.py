"""One demonstration episode in memory: the contract between generators (MJX suite,
LIBERO importer) and the dataset store.

Step ``t`` holds the observation *before* action ``t`` is executed, so the
consequence of the chunk that starts at ``t`` is the observation at ``t + C``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from reflective_jax.cameras import CAMERAS


@dataclasses.dataclass
class Episode:
  """A demonstration of ``T`` steps.

  Attributes:
    images: camera name -> uint8[T, H, W, 3]; every camera has the same T.
    proprio: float32[T, P]: the end-effector pose (position in metres, rotation,
      gripper opening) in the suite's proprio frame: believed (consistent with the
      commands) or achieved (``SuiteConfig.proprio_frame``).
    actions: float32[T, A]: the absolute end-effector command issued at step t
      (before any hidden calibration bias is applied by the environment).
    targets: float32[T, A] or None: the command to learn at step t where it differs
      from the executed one (demonstrations with exploration noise on the executed
      commands: ``generate --action-noise``); None = ``actions``.
    instruction: the language instruction.
    task_id: index of the task in its suite.
    task_name: the task's registry name.
    perturbation: flat, JSON-serialisable description of the hidden perturbation
      (family name and parameter values); metadata only, never shown to a policy.
    success: whether the episode ended in success.
  """

  images: dict[str, np.ndarray]
  proprio: np.ndarray
  actions: np.ndarray
  instruction: str
  task_id: int = 0
  task_name: str = ""
  perturbation: dict[str, Any] = dataclasses.field(default_factory=dict)
  success: bool = True
  targets: np.ndarray | None = None

  @property
  def num_steps(self) -> int:
    return int(self.actions.shape[0])

  @property
  def target_actions(self) -> np.ndarray:
    """float32[T, A]: the commands to learn, ``targets`` where given, else ``actions``."""
    return self.actions if self.targets is None else self.targets

  def validate(self, where: str = "episode") -> None:
    """Raises ValueError naming ``where`` and the field if shapes or values are off."""
    t = self.num_steps
    if self.actions.ndim != 2:
      raise ValueError(f"{where}: actions must be [T, A], got shape {self.actions.shape}")
    if self.proprio.shape[:1] != (t,) or self.proprio.ndim != 2:
      raise ValueError(f"{where}: proprio must be [T={t}, P], got shape {self.proprio.shape}")
    if not self.images:
      raise ValueError(f"{where}: no camera images")
    for cam, img in self.images.items():
      if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != t or img.shape[-1] != 3:
        raise ValueError(
            f"{where}: images[{cam!r}] must be uint8[T={t}, H, W, 3], got {img.dtype}{list(img.shape)}")
    if self.targets is not None:
      if self.targets.shape != self.actions.shape:
        raise ValueError(f"{where}: targets must have the shape of actions {self.actions.shape}, "
                         f"got {self.targets.shape}")
      if not np.all(np.isfinite(self.targets)):
        bad = int(np.argwhere(~np.isfinite(self.targets))[0, 0])
        raise ValueError(f"{where}: NaN or inf in targets at step {bad}")
    if not np.all(np.isfinite(self.actions)):
      bad = int(np.argwhere(~np.isfinite(self.actions))[0, 0])
      raise ValueError(f"{where}: NaN or inf in actions at step {bad}")
    if not np.all(np.isfinite(self.proprio)):
      bad = int(np.argwhere(~np.isfinite(self.proprio))[0, 0])
      raise ValueError(f"{where}: NaN or inf in proprio at step {bad}")
