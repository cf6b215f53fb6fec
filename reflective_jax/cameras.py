"""The suite's camera names, in the order every image tuple and dataset uses them.

A leaf module (imports nothing), so the environments, the data layer and the model can
all share the one constant without importing each other.
"""

CAMERAS: tuple[str, ...] = ("third_person", "wrist")
