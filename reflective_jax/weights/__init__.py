"""Pretrained weights: openpi pi0 / pi0.5 and big_vision PaliGemma checkpoints into the
``base`` policy params (``mapping``: the name tables; ``sources``: the readers;
``convert``: conversion, report, writing and ``--init-from`` loading; ``command``: the
``import-weights`` CLI)."""

from reflective_jax.weights.convert import Report, import_weights, load_into, read_report

__all__ = ["Report", "import_weights", "load_into", "read_report"]
