"""``import-lerobot`` throughput (frames/s) on LeRobot datasets shaped like openpi's LIBERO
(two 256x256 cameras, state 8, actions 7, 10 fps), resized to 224x224.

Writes the source datasets with the test fixture writer (``tests/lerobot_fixture.py``) to a
temporary directory: v2.1 with PNG images in the parquet (openpi's LIBERO layout), and v3.0
with AV1 MP4s (LeRobot's default codec: libsvtav1, crf 30, GOP 2; decoded with libdav1d).
Frames are a textured scene with moving squares and sensor noise, so PNG and AV1 sizes are
those of rendered images, not of flat colours. Only the import is timed.

  python benchmarks/lerobot_import.py                    # 10 episodes x 100 frames each
  python benchmarks/lerobot_import.py --episodes 4 --codec libx264
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
import time

import numpy as np
import tyro

os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1: errors only (its encoder banner is long)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (benchmarks/common.py)
from lerobot_fixture import FixtureEpisode, write_dataset  # noqa: E402

from reflective_jax.data import lerobot  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
  episodes: int = 10
  frames: int = 100
  source_size: int = 256
  image_size: int = 224
  codec: str = "libsvtav1"


def scene(rng, t: int, size: int, seed: int) -> np.ndarray:
  """uint8[t, size, size, 3]: a smooth textured background, two moving squares, noise."""
  yy, xx = np.mgrid[:size, :size] / size
  base = np.stack([128 + 60 * np.sin(6 * xx + seed), 128 + 60 * np.cos(5 * yy),
                   100 + 80 * xx * yy], -1)
  out = np.empty((t, size, size, 3), np.uint8)
  for i in range(t):
    im = base.copy()
    for k, colour in enumerate(((220, 40, 40), (40, 40, 220))):
      x = int((0.2 + 0.6 * ((i / t + 0.3 * k) % 1)) * size)
      y = int((0.3 + 0.3 * k) * size)
      im[y:y + size // 8, x - size // 16:x + size // 16] = colour
    out[i] = np.clip(im + rng.normal(0, 3, im.shape), 0, 255)
  return out


def main() -> None:
  args = tyro.cli(Args)
  rng = np.random.default_rng(0)
  eps = [FixtureEpisode(
      cameras={"image": scene(rng, args.frames, args.source_size, e),
               "wrist_image": scene(rng, args.frames, args.source_size, e + 100)},
      numbers={"state": rng.normal(size=(args.frames, 8)).astype(np.float32),
               "actions": rng.uniform(-1, 1, (args.frames, 7)).astype(np.float32)},
      task=f"put the bowl {e % 3} on the plate") for e in range(args.episodes)]
  total = args.episodes * args.frames
  print(common.header("python benchmarks/lerobot_import.py " + " ".join(sys.argv[1:]),
                      "pyarrow", "av", "pillow"))
  print(f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.2f} before the runs")
  print(f"| layout | cameras | frames | {args.source_size}->{args.image_size} import s | frames/s |")
  print("|---|---|---|---|---|")
  with tempfile.TemporaryDirectory() as tmp:
    for version, video in (("v2.1", False), ("v3.0", True)):
      src = write_dataset(os.path.join(tmp, f"src-{version}"), eps, version=version,
                          video=video, episodes_per_file=5, episodes_per_video=5,
                          codec=args.codec)
      t0 = time.perf_counter()
      lerobot.import_lerobot(lerobot.ImportArgs(
          src=src, out=os.path.join(tmp, f"out-{version}"), action_space="delta",
          image_size=args.image_size, progress=False))
      dt = time.perf_counter() - t0
      kind = f"MP4 ({args.codec})" if video else "PNG in parquet"
      print(f"| {version} | 2 x {kind} | {total} | {dt:.1f} | {total / dt:.0f} |", flush=True)


if __name__ == "__main__":
  main()
