"""Training metrics on process 0: a JSONL log, TensorBoard scalars, a progress bar, and the
NaN check. FLOP accounting and MFU live in ``train.flops``.

``RUN_DIR/metrics.jsonl`` has one JSON object per logged step; ``RUN_DIR/tb`` holds the
same scalars as TensorBoard events (``tensorboardX``; ``tensorboard --logdir RUN_DIR/tb``).
"""

from __future__ import annotations

import json
import math
import os

import tensorboardX
from tqdm import tqdm


# ---------------------------------------------------------------------------- NaN check


def check_finite(step: int, metrics: dict, last_checkpoint: int | None, where: str) -> None:
  """Stops the run if the loss or grad norm is not finite, naming the step and the checkpoint."""
  bad = {k: v for k, v in metrics.items() if k in ("loss", "grad_norm") and not math.isfinite(v)}
  if bad:
    keep = (f"the last good checkpoint (step {last_checkpoint}) is kept in {where}"
            if last_checkpoint is not None else "no checkpoint was saved")
    raise FloatingPointError(f"non-finite {bad} at step {step}; {keep}. Lower --optim.lr or "
                             "check the data near this step")


# ---------------------------------------------------------------------------- logger


class Logger:
  """JSONL (``RUN_DIR/metrics.jsonl``) + TensorBoard (``RUN_DIR/tb``) + tqdm, on process 0."""

  def __init__(self, run_dir: str, total_steps: int, start_step: int, enabled: bool = True,
               progress: bool = True):
    self.enabled = enabled
    self.bar = None
    if not enabled:
      return
    os.makedirs(run_dir, exist_ok=True)
    self._jsonl = open(os.path.join(run_dir, "metrics.jsonl"), "a")
    self._tb = tensorboardX.SummaryWriter(os.path.join(run_dir, "tb"))
    if progress:
      self.bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True)

  def log(self, step: int, values: dict[str, float | None]) -> None:
    if not self.enabled:
      return
    self._jsonl.write(json.dumps({"step": step, **values}) + "\n")
    self._jsonl.flush()
    for tag, value in values.items():
      if value is not None and math.isfinite(value):
        self._tb.add_scalar(tag, value, step)
    self._tb.flush()
    if self.bar is not None:
      self.bar.set_postfix(loss=f"{values.get('loss', float('nan')):.4f}", refresh=False)

  def advance(self, n: int = 1) -> None:
    if self.bar is not None:
      self.bar.update(n)

  def close(self) -> None:
    if not self.enabled:
      return
    if self.bar is not None:
      self.bar.close()
    self._jsonl.close()
    self._tb.close()
