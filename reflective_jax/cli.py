"""The one entry point: ``reflective-jax COMMAND [--flag value ...]``.

Each command lives in its own module as ``main(argv)`` and parses its own flags
(tyro over a frozen dataclass), so ``reflective-jax COMMAND --help`` lists them.
"""

from __future__ import annotations

import importlib
import os
import sys

# Errors that mean "bad input": shown as one line naming the problem (their messages
# say what to change); anything else is a bug and keeps its traceback.
# REFLECTIVE_JAX_DEBUG=1 shows tracebacks for these too.
USER_ERRORS = (ValueError, KeyError, FileExistsError, FileNotFoundError)

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("reflective_jax.demo:main", "tiny CPU run of the whole loop: generate, train, evaluate, report"),
    "generate": ("reflective_jax.generate:main", "generate expert demonstrations in the MJX suite"),
    "pictures": ("reflective_jax.envs.pictures:main", "contact sheets and GIFs of the suite"),
    "stats": ("reflective_jax.data.stats_command:main", "compute a dataset's normalisation statistics"),
    "import-libero": ("reflective_jax.data.libero:main", "import LIBERO HDF5 demonstrations"),
    "import-lerobot": ("reflective_jax.data.lerobot:main", "import a local LeRobot dataset (v2.x or v3.0)"),
    "import-weights": ("reflective_jax.weights.command:main", "convert an openpi or PaliGemma checkpoint for train --init-from"),
    "train": ("reflective_jax.train.loop:main", "train a named experiment"),
    "eval": ("reflective_jax.eval.run:main", "evaluate a checkpoint on a perturbation suite"),
    "compare": ("reflective_jax.eval.report:compare_main", "compare several evaluations side by side"),
    "serve": ("reflective_jax.serve.server:main", "serve a checkpoint over openpi's websocket protocol"),
    "probe": ("reflective_jax.eval.probe:main", "does a checkpoint read its context? intervention slopes and a bias switch"),
}


def _usage() -> str:
  width = max(map(len, COMMANDS))
  lines = ["usage: reflective-jax COMMAND [--flag value ...]", "", "commands:"]
  lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else list(argv)
  if not argv or argv[0] in ("-h", "--help"):
    print(_usage())
    return
  name, rest = argv[0], argv[1:]
  if name not in COMMANDS:
    raise SystemExit(f"unknown command {name!r}; valid: {', '.join(COMMANDS)}\n\n{_usage()}")
  module_name, fn_name = COMMANDS[name][0].split(":")
  command = getattr(importlib.import_module(module_name), fn_name)
  try:
    command(rest)
  except USER_ERRORS as e:
    if os.environ.get("REFLECTIVE_JAX_DEBUG"):
      raise
    message = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise SystemExit(f"reflective-jax {name}: error: {message}") from None


if __name__ == "__main__":
  main()
