"""The package's layout rules, read from its source with ``ast``:

- imports go one way, from a pipeline stage to the stages below it (``STAGE_RANK``),
  and the module graph has no cycle;
- no module imports a private name (``_x``) from another module;
- no module imports a module of the package inside a function;
- no module is much longer than 500 lines;
- every public module declares ``__all__`` and every name in it exists.
"""

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import ovs_jax

PACKAGE_DIR = Path(ovs_jax.__file__).parent
STAGE_RANK = {
    "validation": 0,
    "runtime": 1,
    "compilation": 1,
    "cli_args": 1,
    "geometry": 1,
    "vehicles": 2,
    "planning": 3,
    "perception": 3,
    "world": 3,
    "servoing": 3,
    "simulation": 4,
    "robot": 5,
    "experiments": 5,
    "commands": 6,
    "cli": 7,
    "": 8,  # the top-level __init__
}
LOCAL_IMPORTS_ALLOWED = {("ovs_jax.cli", "ovs_jax.commands")}
"""The command line loads the library only after installing its interrupt handling."""
MAX_LINES = 550


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str):
    """``(target module, imported name or None, node, inside a function)`` per import."""
    tree = ast.parse(MODULES[module].read_text())
    parents = {}
    for parent in ast.walk(tree):
        for child in ast.iter_child_nodes(parent):
            parents[child] = parent

    def in_function(node):
        while node in parents:
            node = parents[node]
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                return True
        return False

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node, in_function(node)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in MODULES:
                    yield sub, None, node, in_function(node)
                else:
                    yield target, alias.name, node, in_function(node)


def _stage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _internal_edges():
    for module in MODULES:
        for target, name, node, local in _imports(module):
            if target == "ovs_jax" or target.startswith("ovs_jax."):
                yield module, target, name, node, local


def test_imports_go_from_a_stage_to_the_stages_below_it():
    upward = []
    for module, target, _, node, _ in _internal_edges():
        src, dst = _stage(module), _stage(target)
        if src == dst:
            continue
        if STAGE_RANK[dst] >= STAGE_RANK[src]:
            upward.append(f"{module}:{node.lineno} imports {target}")
    assert not upward, "\n".join(upward)


def test_the_module_graph_has_no_cycle():
    graph = {m: set() for m in MODULES}
    for module, target, _, _, _ in _internal_edges():
        if target in graph and target != module:
            graph[module].add(target)
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                cycles.append(" -> ".join(stack[stack.index(n) :] + [n]))
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_no_private_name_crosses_modules():
    crossing = [
        f"{module}:{node.lineno} imports {name} from {target}"
        for module, target, name, node, _ in _internal_edges()
        if name is not None and name.startswith("_") and not name.startswith("__")
    ]
    for module in MODULES:
        for node in ast.walk(ast.parse(MODULES[module].read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if any(part.startswith("_") for part in node.module.split(".")[1:]):
                    if node.module.startswith("ovs_jax"):
                        crossing.append(f"{module}:{node.lineno} imports {node.module}")
    assert not crossing, "\n".join(crossing)


def test_no_function_imports_a_module_of_the_package():
    local = [
        f"{module}:{node.lineno} imports {target} inside a function"
        for module, target, _, node, is_local in _internal_edges()
        if is_local and (module, target) not in LOCAL_IMPORTS_ALLOWED
    ]
    assert not local, "\n".join(local)


def test_the_command_line_and_the_top_level_start_without_jax():
    """``import ovs_jax`` and ``ovs --help`` import no JAX (the names load on first use)."""
    code = (
        "import sys, ovs_jax, ovs_jax.cli; "
        "assert 'jax' not in sys.modules, 'jax'; "
        "ovs_jax.Camera; assert 'jax' in sys.modules"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_no_module_is_much_longer_than_500_lines():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


@pytest.mark.parametrize("name", sorted(MODULES))
def test_public_modules_declare_all(name):
    module = importlib.import_module(name)
    if name.split(".")[-1].startswith("_"):
        pytest.skip("private module")
    assert hasattr(module, "__all__"), f"{name} has no __all__"
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert not missing, missing
    assert len(set(module.__all__)) == len(module.__all__)


def test_the_top_level_is_curated():
    """About 20 names for the main jobs plus the stage namespaces; the version comes from
    the installed package's metadata."""
    names = [n for n in ovs_jax.__all__ if n != "__version__"]
    stages = [n for n in names if n in STAGE_RANK]
    assert set(stages) == {
        "experiments",
        "geometry",
        "perception",
        "planning",
        "robot",
        "servoing",
        "simulation",
        "vehicles",
        "world",
    }
    assert len(names) - len(stages) <= 23
    assert ovs_jax.__version__ == importlib.metadata.version("ovs_jax")
