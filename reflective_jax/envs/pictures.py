"""``reflective-jax pictures``: a contact sheet (PNG) of both cameras under each
perturbation family, and a GIF of an expert episode.

  reflective-jax pictures --out docs --task put_red_cube_in_bowl --image-size 128
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import reflective_jax  # noqa: F401
import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import tyro
from PIL import Image, ImageDraw

from reflective_jax.envs import expert, perturb, suite as suite_lib, tasks


@dataclasses.dataclass(frozen=True)
class PicturesArgs:
  out: Path = Path("docs")
  task: str = "put_red_cube_in_bowl"
  level: str = "heldout"
  """perturbation level shown on the sheet (held-out shows the larger shifts)"""
  image_size: int = 96
  steps: int = 90
  """expert steps rolled out (the GIF shows all; the sheet shows step ``sheet_step``)"""
  sheet_step: int = 24
  rollout_id: int = 0
  gif_stride: int = 2


def _label(img: np.ndarray, text: str) -> np.ndarray:
  bar = Image.new("RGB", (img.shape[1], 14), (255, 255, 255))
  ImageDraw.Draw(bar).text((2, 1), text, fill=(0, 0, 0))
  return np.concatenate([np.asarray(bar), img], axis=0)


def pictures(args: PicturesArgs) -> tuple[Path, Path]:
  """Writes ``perturbations.png`` and ``expert_<task>.gif`` under ``args.out``."""
  task = tasks.get_task(args.task)
  tid = tasks.TASK_NAMES.index(task.name)
  families = ("none",) + perturb.FAMILIES
  su = suite_lib.make(args.image_size)
  perts = [perturb.nominal() if f == "none" else
           perturb.for_episode("pictures", tid, args.rollout_id, f, args.level) for f in families]
  keys = jnp.stack([jax.random.fold_in(perturb.episode_key("pictures", tid, args.rollout_id), 0)] *
                   len(families))
  run = jax.jit(jax.vmap(lambda k, p: expert.rollout(su, k, task.spec(), p, args.steps,
                                                      render=False)))
  draw = jax.jit(jax.vmap(lambda fr, p, k: jax.lax.map(lambda f: su.render(f, p, k), fr)))
  perts = jax.tree.map(lambda *a: jnp.stack(a), *perts)
  r = run(keys, perts)
  obs, success, final = r.obs, r.success, r.state
  third, wrist = draw(obs["frame"], perts, final.noise_key)
  obs = {"third_person": np.asarray(third), "wrist": np.asarray(wrist)}
  cols = []
  for i, fam in enumerate(families):
    t = min(args.sheet_step, args.steps - 1)
    col = np.concatenate([obs["third_person"][i, t], np.full((2, args.image_size, 3), 255, np.uint8),
                          obs["wrist"][i, t]], axis=0)
    cols.append(_label(col, fam.replace("_dagger", "+")[:16]))
    cols.append(np.full((cols[-1].shape[0], 2, 3), 255, np.uint8))
  args.out.mkdir(parents=True, exist_ok=True)
  sheet_path = args.out / "perturbations.png"
  Image.fromarray(np.concatenate(cols[:-1], axis=1)).save(sheet_path, optimize=True)
  frames = [np.concatenate([obs["third_person"][0, t], obs["wrist"][0, t]], axis=1)
            for t in range(0, args.steps, args.gif_stride)]
  gif_path = args.out / f"expert_{task.name}.gif"
  imageio.mimsave(gif_path, frames, duration=0.1 * args.gif_stride, loop=0)
  print(f"pictures: {sheet_path} ({len(families)} families, {args.level}), {gif_path} "
        f"({len(frames)} frames; success={bool(success[0].any())}: {task.instruction()!r})")
  return sheet_path, gif_path


def main(argv: list[str] | None = None) -> None:
  pictures(tyro.cli(PicturesArgs, args=argv, description=__doc__))
