"""``reflective-jax import-weights --from {openpi,paligemma} SRC --out DIR``.

Converts a pretrained checkpoint into this project's policy params for ``--model``
(default ``base``; ``--set FIELD=VALUE`` overrides its fields, e.g. a smaller test
model), prints the report (mapped, fresh and unused tensors) and writes ``DIR`` for
``reflective-jax train EXPERIMENT --init-from DIR``.

Examples::

  reflective-jax import-weights --from openpi ~/.cache/openpi/openpi-assets/checkpoints/pi05_base --out weights/pi05_base
  reflective-jax import-weights --from paligemma pt_224.npz --out weights/paligemma_224
"""

from __future__ import annotations

import argparse
import dataclasses

from reflective_jax.model.configs import ModelConfig, get_config
from reflective_jax.weights import convert, mapping


def parse_overrides(items: list[str]) -> dict:
  """``['width=64', 'remat=false']`` -> typed ``ModelConfig`` overrides."""
  fields = {f.name: f for f in dataclasses.fields(ModelConfig)}
  out = {}
  for item in items:
    name, sep, value = item.partition("=")
    name = name.replace("-", "_")
    if not sep or name not in fields:
      raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
    default = getattr(ModelConfig(), name)
    if isinstance(default, bool):
      if value.lower() not in ("true", "false"):
        raise ValueError(f"--set {item!r}: {name} is a bool; use true or false")
      out[name] = value.lower() == "true"
    elif isinstance(default, int):
      out[name] = int(value)
    elif isinstance(default, float):
      out[name] = float(value)
    elif isinstance(default, tuple):
      out[name] = tuple(v for v in value.split(",") if v)
    else:
      out[name] = value
  return out


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(prog="reflective-jax import-weights", description=__doc__,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--from", dest="kind", required=True, choices=mapping.KINDS,
                  help="openpi: an orbax Pi0/Pi0.5 params checkpoint; paligemma: a big_vision .npz")
  ap.add_argument("src", help="the checkpoint (openpi: its directory or its params/ directory)")
  ap.add_argument("--out", required=True, help="directory to create (for train --init-from)")
  ap.add_argument("--model", default="base", help="model preset (default: base)")
  ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                  help="ModelConfig override, repeatable")
  ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
  args = ap.parse_args(argv)
  cfg = get_config(args.model, **parse_overrides(args.set))
  report = convert.import_weights(args.kind, args.src, args.out, cfg, overwrite=args.overwrite)
  print(report.summary())
  print(f"wrote {args.out}")
