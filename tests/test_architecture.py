"""The boundaries of design.md 2, read from every module's imports with ``ast``: imports run one way,
``models`` <- ``estimation`` <- ``controllers`` <- ``spa``; the estimator never imports the twin (nor do
the physics models, which the twin is built on; the controllers may, they drive its plant); no module
reads another module's private (``_name``) names, and no test does."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("models", "estimation", "controllers", "spa")  # each may import only itself and those before it
TWIN = "models.twin"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for layer in LAYERS for p in sorted((ROOT / layer).rglob("*.py"))}
TESTS = {module_name(p): p for p in sorted((ROOT / "tests").rglob("*.py"))}  # they read no private names either


def is_package(name: str) -> bool:
    return name in MODULES and MODULES[name].name == "__init__.py"


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def resolved(module: str, node: ast.ImportFrom) -> str:
    """The module ``from <...> import`` names, a relative one resolved against ``module``."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package(module) else module.split(".")[:-1]
    package = package[:len(package) - node.level + 1]
    return ".".join(package + ([node.module] if node.module else []))


def imported(module: str, tree: ast.AST) -> list[tuple[int, str, str | None]]:
    """Every import in ``tree`` (lazy ones in functions too) as (line, module, name or None)."""
    out: list[tuple[int, str, str | None]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            out += [(node.lineno, resolved(module, node), alias.name) for alias in node.names]
    return out


def module_names(module: str, tree: ast.AST) -> dict[str, str]:
    """The names bound to project modules: ``import a.b`` binds a, ``import a.b as m`` and
    ``from a import b [as m]`` (a module a.b) bind b or m."""
    bound = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                top = alias.name.split(".")[0]
                bound[alias.asname or top] = alias.name if alias.asname else top
        elif isinstance(node, ast.ImportFrom):
            base = resolved(module, node)
            bound |= {alias.asname or alias.name: f"{base}.{alias.name}" for alias in node.names
                      if f"{base}.{alias.name}" in MODULES}
    return {name: to for name, to in bound.items() if to.split(".")[0] in LAYERS}


def target(base: str, name: str | None) -> str:
    """The module an import binds: ``from a import b`` is module ``a.b`` when that is a module."""
    return f"{base}.{name}" if name is not None and f"{base}.{name}" in MODULES else base


def direction_violations(module: str, tree: ast.AST) -> list[str]:
    """Imports against the layer order, and imports of the twin from where it must not be read."""
    layer = LAYERS.index(module.split(".")[0])
    out = []
    for line, base, name in imported(module, tree):
        to = target(base, name)
        top = to.split(".")[0]
        if top in LAYERS and LAYERS.index(top) > layer:
            out.append(f"{module}:{line} imports {to} (a later layer)")
        reads_twin = to == TWIN or to.startswith(TWIN + ".")
        if reads_twin and (module.startswith("estimation") or (module.startswith("models")
                                                               and not module.startswith(TWIN))):
            out.append(f"{module}:{line} imports the twin ({to})")
    return out


def private_violations(module: str, tree: ast.AST) -> list[str]:
    """``from x import _name`` and ``x._name`` where ``x`` is a name bound to another project module."""
    out = [f"{module}:{line} imports {base}.{name}" for line, base, name in imported(module, tree)
           if base.split(".")[0] in LAYERS and name is not None and is_private(name)]
    bound = module_names(module, tree)
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and is_private(node.attr)):
            continue
        chain, value = [], node.value
        while isinstance(value, ast.Attribute):
            chain.insert(0, value.attr)
            value = value.value
        if isinstance(value, ast.Name) and value.id in bound:
            owner = ".".join([bound[value.id], *chain])
            if owner in MODULES and owner != module:
                out.append(f"{module}:{node.lineno} reads {owner}.{node.attr}")
    return out


def parsed(module: str) -> ast.AST:
    path = MODULES.get(module) or TESTS[module]
    return ast.parse(path.read_text(encoding="utf-8"), str(path))


def test_every_layer_has_modules():
    assert {m.split(".")[0] for m in MODULES} == set(LAYERS)
    assert TWIN in MODULES and "estimation.factors.custom" in MODULES


def test_imports_run_one_way_and_the_estimator_never_imports_the_twin():
    assert [v for m in MODULES for v in direction_violations(m, parsed(m))] == []


def test_no_module_reads_another_modules_private_names():
    assert [v for m in [*MODULES, *TESTS] for v in private_violations(m, parsed(m))] == []


# The checks themselves, on sources that break each rule once (and on sources that do not).
@pytest.mark.parametrize("module, source, found", [
    ("models.pcc", "from estimation.factors import keys\n", True),
    ("models.pcc", "import spa.io\n", True),
    ("estimation.factors.graph", "def f():\n    from controllers import pid\n", True),
    ("estimation.factors.graph", "from models.twin import bench\n", True),
    ("estimation.factors.graph", "from models import twin\n", True),
    ("estimation.factors.graph", "import models.twin.sensors\n", True),
    ("estimation.factors.graph", "from ...models.twin import bench\n", True),
    ("models.system", "from models.twin.scenarios import Scenario\n", True),
    ("estimation.factors.graph", "from models import pcc\nfrom estimation.factors import keys\n", False),
    ("controllers.pid", "from models.twin.scenarios import Scenario\nfrom estimation import estimate\n", False),
    ("spa.cli", "from controllers import pid\nfrom models.twin import bench\n", False),
])
def test_the_direction_check_finds_a_wrong_import(module, source, found):
    assert bool(direction_violations(module, ast.parse(source))) == found


@pytest.mark.parametrize("source, found", [
    ("from estimation.factors.custom import _diagonal\n", True),
    ("from estimation.factors import custom\ncustom._diagonal([1.0])\n", True),
    ("from estimation.factors import custom as fac\nfac._diagonal([1.0])\n", True),
    ("import estimation.factors.custom\nestimation.factors.custom._diagonal([1.0])\n", True),
    ("import estimation.factors.custom as c\nc._diagonal([1.0])\n", True),
    ("from estimation.factors import custom\ncustom.Context.__name__\n", False),
    ("from estimation.factors import custom\nclass A:\n    def f(self):\n        return self._x\n", False),
    ("from estimation.factors.custom import Context\nContext._private\n", False),  # not a module
])
def test_the_private_check_finds_a_read_private_name(source, found):
    assert bool(private_violations("spa.cli", ast.parse(source))) == found
