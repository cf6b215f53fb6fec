"""Line plots as PNG with PIL alone (no plotting dependency): benchmarks and experiment curves.

``line_panels(panels, path)``: one panel per ``Panel``, side by side; each series is a list
of (x, y) points drawn as a polyline with dots (dots only when ``markers`` and few points).
Axes are linear (``log_x`` puts x on a log2 scale, for K = 1, 2, 4, 8).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127))


@dataclasses.dataclass(frozen=True)
class Panel:
  title: str
  series: dict[str, Sequence[tuple[float, float]]]   # legend label -> [(x, y), ...]
  x_ticks: Sequence[float] = ()                        # () = 5 evenly spaced ticks
  log_x: bool = False


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
  return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


def _fmt(v: float) -> str:
  a = abs(v)
  return f"{v:.0f}" if a >= 100 or v == int(v) else (f"{v:.1f}" if a >= 10 else f"{v:.2g}")


def line_panels(panels: Sequence[Panel], path: str, size: tuple[int, int] = (460, 340)) -> None:
  """Draws ``panels`` side by side into a PNG at ``path``. Empty series are skipped."""
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel
  w, h = size
  pad_l, pad_r, pad_t, pad_b = 52, 20, 30, 40
  img = Image.new("RGB", (w * len(panels), h), "white")
  d = ImageDraw.Draw(img)
  for i, panel in enumerate(panels):
    x0 = i * w
    pts = [p for s in panel.series.values() for p in s]
    if not pts:
      d.text((x0 + pad_l, pad_t), f"{panel.title}: no data", fill="black")
      continue
    fx = (lambda x: math.log2(x)) if panel.log_x else (lambda x: x)
    xs, ys = [fx(p[0]) for p in pts], [p[1] for p in pts]
    xlo, xhi = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    ylo, yhi = min(0.0, min(ys)), max(ys) * 1.08 if max(ys) > 0 else 1.0
    sx = lambda x: x0 + pad_l + (w - pad_l - pad_r) * (fx(x) - xlo) / (xhi - xlo)
    sy = lambda y: h - pad_b - (h - pad_t - pad_b) * (y - ylo) / (yhi - ylo)
    d.line([(x0 + pad_l, h - pad_b), (x0 + w - pad_r, h - pad_b)], fill="black")
    d.line([(x0 + pad_l, pad_t), (x0 + pad_l, h - pad_b)], fill="black")
    d.text((x0 + pad_l, 8), panel.title, fill="black")
    x_ticks = list(panel.x_ticks) or ([2 ** t for t in _ticks(xlo, xhi)] if panel.log_x
                                      else _ticks(xlo, xhi))
    for t in x_ticks:
      d.text((sx(t) - 6, h - pad_b + 6), _fmt(t), fill="black")
    for t in _ticks(ylo, yhi / 1.08 if yhi > 0 else yhi, 3):
      d.text((x0 + 4, sy(t) - 5), _fmt(t), fill="black")
    for j, (label, series) in enumerate(panel.series.items()):
      colour = PALETTE[j % len(PALETTE)]
      line = [(sx(x), sy(y)) for x, y in series]
      if len(line) > 1:
        d.line(line, fill=colour, width=2)
      if len(line) <= 24:
        for p in line:
          d.ellipse([p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3], fill=colour)
      if line:
        d.text((x0 + w - pad_r - 130, pad_t + 14 * j), label, fill=colour)
  img.save(path)
