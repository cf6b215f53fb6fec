"""The package's import graph: no cycles, and the layers import downwards only.

Read from the source with ``ast`` (every ``import`` statement, also those inside
functions), so the test imports nothing and takes well under a second.
"""

import ast
import functools
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = "reflective_jax"

# (importer prefix, imported prefix) pairs that must never occur.
FORBIDDEN = [
    ("reflective_jax.model", "reflective_jax.train"),
    ("reflective_jax.model", "reflective_jax.eval"),
    ("reflective_jax.model", "reflective_jax.envs"),
    ("reflective_jax.model", "reflective_jax.data"),
    ("reflective_jax.envs", "reflective_jax.model"),
    ("reflective_jax.kernels", "reflective_jax.model.attention"),
    ("reflective_jax.kernels", "reflective_jax.model.configs"),
    ("reflective_jax.kernels", "reflective_jax.model.transformer"),
    ("reflective_jax.kernels", "reflective_jax.train"),
    ("reflective_jax.data.stats", "reflective_jax.data.store"),
]
LEAVES = ["reflective_jax.cameras", "reflective_jax.array_typing", "reflective_jax.model.masks"]


def _module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: pathlib.Path = ROOT / PACKAGE) -> dict[str, set[str]]:
  """``{module: {project modules it imports}}`` for every module under ``root``.

  ``from a.b import c`` counts as importing ``a.b.c`` when that is a module, else
  ``a.b``."""
  files = {_module_name(p): p for p in root.rglob("*.py")}
  graph = {}
  for name, path in files.items():
    deps = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
      if isinstance(node, ast.Import):
        deps |= {a.name for a in node.names}
      elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        for a in node.names:
          full = f"{node.module}.{a.name}"
          deps.add(full if full in files else node.module)
    graph[name] = {d for d in deps if d in files and d != name}
  return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One import cycle ``[a, b, ..., a]``, or None."""
  state, stack = {}, []

  def visit(node):
    state[node] = "open"
    stack.append(node)
    for dep in sorted(graph.get(node, ())):
      if state.get(dep) == "open":
        return stack[stack.index(dep):] + [dep]
      if dep not in state:
        found = visit(dep)
        if found:
          return found
    stack.pop()
    state[node] = "done"
    return None

  for node in sorted(graph):
    if node not in state:
      found = visit(node)
      if found:
        return found
  return None


def test_find_cycle_finds_one_and_only_one():
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) is None


def test_import_graph_reads_every_kind_of_import(tmp_path):
  pkg = tmp_path / "reflective_jax"
  (pkg / "sub").mkdir(parents=True)
  (pkg / "__init__.py").write_text("")
  (pkg / "sub" / "__init__.py").write_text("")
  (pkg / "sub" / "x.py").write_text("from reflective_jax.sub import y\n")
  (pkg / "sub" / "y.py").write_text("def f():\n  import reflective_jax.sub.x\n")
  global ROOT  # pylint: disable=global-statement
  old, ROOT = ROOT, tmp_path
  try:
    graph = import_graph(pkg)
  finally:
    ROOT = old
  assert graph["reflective_jax.sub.x"] == {"reflective_jax.sub.y"}
  assert graph["reflective_jax.sub.y"] == {"reflective_jax.sub.x"}
  assert find_cycle(graph) is not None


@functools.lru_cache(maxsize=1)
def _package_graph():
  return import_graph()


def test_no_import_cycles():
  cycle = find_cycle(_package_graph())
  assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("module", LEAVES)
def test_leaf_modules_import_no_other_layer(module):
  allowed = {"reflective_jax", "reflective_jax.array_typing"}
  assert _package_graph()[module] <= allowed, _package_graph()[module]


@pytest.mark.parametrize("importer,imported", FORBIDDEN)
def test_layers_import_downwards(importer, imported):
  graph = _package_graph()
  inside = lambda name, prefix: name == prefix or name.startswith(prefix + ".")
  bad = sorted(f"{m} imports {d}" for m, deps in graph.items() if inside(m, importer)
               for d in deps if inside(d, imported))
  assert not bad, bad
