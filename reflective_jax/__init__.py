"""reflective_jax: a JAX/Flax implementation of Reflective VLA.

Importing the package appends XLA flags that must be set before jax is imported:
jaxlib 0.10.x on small CPUs can deadlock on the second run of a jitted
``vmap(scan(mjx.step))`` unless the concurrency-optimised CPU scheduler is off.
"""

import os

_REQUIRED_XLA_FLAGS = ("--xla_cpu_enable_concurrency_optimized_scheduler=false",)


def _append_xla_flags() -> None:
  flags = os.environ.get("XLA_FLAGS", "")
  for flag in _REQUIRED_XLA_FLAGS:
    if flag.split("=")[0] not in flags:
      flags = f"{flags} {flag}".strip()
  os.environ["XLA_FLAGS"] = flags


_append_xla_flags()

__version__ = "0.1.0"
