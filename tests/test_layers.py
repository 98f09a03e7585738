"""Import direction between the layers: every .py file under bridge/, devices/ and
sim_backends/ is parsed with `ast`, and each import (at any depth: module level, inside
functions, under `if TYPE_CHECKING:`; relative imports resolved; `importlib.import_module`
with a literal name counted too) must go to the importer's own layer or one it may import.

The rules are the one table `LAYERS` below. A module or an import target of ours that no
layer claims is a violation too, so a new package has to be placed in the table.
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("bridge", "devices", "sim_backends")
ANY = None

# layer            modules it is made of ("=" prefix: that module exactly)   may import
LAYERS: dict[str, tuple[tuple[str, ...], frozenset[str] | None]] = {
    "bridge.wire": (("bridge.wire", "=bridge"), frozenset()),
    "bridge.control": (("bridge.control",), frozenset({"bridge.wire"})),
    "devices": (("devices",), frozenset({"bridge.wire"})),
    "sim_backends": (("sim_backends",), frozenset({"devices", "bridge.wire", "bridge.control"})),
    "bridge.net": (("bridge.net",), frozenset({"bridge.wire", "bridge.control"})),
    "bridge.logs": (("bridge.logs",), frozenset({"bridge.wire", "bridge.control", "bridge.net"})),
    "bridge.sim": (
        ("bridge.sim",),
        frozenset({"bridge.wire", "bridge.control", "bridge.logs", "sim_backends", "devices"}),
    ),
    "bridge.services": (
        ("bridge.services",),
        frozenset({"bridge.wire", "bridge.control", "bridge.net", "bridge.logs", "devices"}),
    ),
    "bridge.study": (
        ("bridge.study",),
        frozenset(
            {
                "bridge.wire",
                "bridge.control",
                "bridge.logs",
                "bridge.sim",
                "sim_backends",
                "devices",
            }
        ),
    ),
    "bridge.app": (("bridge.app", "bridge.cli", "bridge.__main__"), ANY),
}


def layer_of(module: str) -> str | None:
    """The layer a module belongs to (longest matching prefix), None when no layer has it."""
    best, best_len = None, -1
    for layer, (prefixes, _) in LAYERS.items():
        for p in prefixes:
            if p.startswith("="):
                hit = module == p[1:]
                n = len(p) - 1
            else:
                hit = module == p or module.startswith(p + ".")
                n = len(p)
            if hit and n > best_len:
                best, best_len = layer, n
    return best


def may_import(importer: str, target: str) -> bool:
    if importer == target:
        return True
    allowed = LAYERS[importer][1]
    return allowed is ANY or target in allowed


@dataclass(frozen=True)
class Violation:
    path: str  # relative to the tree's root, with "/"
    line: int
    module: str  # the importing module
    target: str  # the imported module, absolute
    why: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.module} imports {self.target}: {self.why}"


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(root: Path, name: str) -> bool:
    p = root.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imports_of(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in the file, at any depth.

    `from X import n` imports X.n when that is a module or package in the tree, else X.
    Raises ValueError for a relative import that climbs out of the top-level package.
    """
    module = module_name(root, path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                if node.level - 1 > len(base) - 1 or not base:
                    raise ValueError(
                        f"{path}:{node.lineno}: relative import beyond the top-level package"
                    )
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:
                sub = f"{target}.{a.name}"
                found.append(
                    (node.lineno, sub if a.name != "*" and _is_module(root, sub) else target)
                )
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if (
                name in ("import_module", "__import__")
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
                and not node.args[0].value.startswith(".")
            ):
                found.append((node.lineno, node.args[0].value))
    return found


def check_layers(root: Path) -> list[Violation]:
    """Every import between layers under `root` that the table does not allow."""
    out: list[Violation] = []
    for top in ROOTS:
        for path in sorted((root / top).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            rel = path.relative_to(root).as_posix()
            module = module_name(root, path)
            own = layer_of(module)
            if own is None:
                out.append(Violation(rel, 1, module, module, "the module is in no layer"))
                continue
            try:
                found = imports_of(root, path)
            except ValueError as e:
                out.append(Violation(rel, 0, module, "?", str(e)))
                continue
            for line, target in sorted(set(found)):  # `from X import a, b`: X once
                if target.partition(".")[0] not in ROOTS:
                    continue  # not ours: the standard library or a dependency
                theirs = layer_of(target)
                if theirs is None:
                    out.append(Violation(rel, line, module, target, "target is in no layer"))
                elif not may_import(own, theirs):
                    out.append(
                        Violation(
                            rel, line, module, target, f"layer {own} may not import layer {theirs}"
                        )
                    )
    return out


def import_circles(root: Path) -> list[list[str]]:
    """Every set of our modules that import one another in a circle (Tarjan's strongly
    connected components of the import graph, imports at any depth counted as for the
    layers), each sorted, the sets sorted."""
    graph: dict[str, set[str]] = {}
    for top in ROOTS:
        for path in sorted((root / top).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            module = module_name(root, path)
            try:
                found = imports_of(root, path)
            except ValueError:
                found = []  # check_layers reports it
            graph[module] = {t for _, t in found if t != module}
    for module in graph:
        graph[module] &= graph.keys()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                circles.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(circles)


# ------------------------------------------------------------------ the checker itself


def write_tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


PACKAGES = {
    "bridge/__init__.py": '__version__ = "0"\n',
    "bridge/wire/__init__.py": "",
    "bridge/wire/units.py": "MM = 1e-3\n",
    "bridge/control/__init__.py": "",
    "bridge/net/__init__.py": "",
    "bridge/logs/__init__.py": "",
    "bridge/sim/__init__.py": "",
    "bridge/services/__init__.py": "",
    "bridge/app/__init__.py": "",
    "bridge/app/cli.py": "",
    "bridge/cli.py": "from bridge.app.cli import *\n",
    "devices/__init__.py": "",
    "devices/interfaces.py": "from bridge.wire.units import MM\n",
    "sim_backends/__init__.py": "",
    "sim_backends/drivers.py": "from devices.interfaces import *\n",
}


def as_tuples(vs: list[Violation]) -> set[tuple[str, int, str]]:
    return {(v.path, v.line, v.target) for v in vs}


def test_checker_reports_exactly_the_bad_imports(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/wire/x.py": """\
            import math
            from bridge.wire.units import MM
            from bridge.app import cli
            """,
            "devices/d.py": """\
            import numpy as np
            from bridge.wire import units
            from . import interfaces

            def make():
                import sim_backends.drivers
                return sim_backends.drivers
            """,
            "bridge/control/c.py": """\
            from __future__ import annotations
            from bridge.wire.units import MM
            from . import other


            def helper():
                if True:
                    from ..app import y
                return y
            """,
            "bridge/control/other.py": "from .c import helper\n",
        },
    )
    found = check_layers(tmp_path)
    assert len(found) == 3
    assert as_tuples(found) == {
        ("bridge/wire/x.py", 3, "bridge.app.cli"),
        ("devices/d.py", 6, "sim_backends.drivers"),
        ("bridge/control/c.py", 8, "bridge.app"),
    }, "\n".join(map(str, found))
    by_path = {v.path: v for v in found}
    assert by_path["bridge/control/c.py"].module == "bridge.control.c"
    assert "bridge.control may not import layer bridge.app" in str(by_path["bridge/control/c.py"])
    assert str(by_path["devices/d.py"]).startswith(
        "devices/d.py:6: devices.d imports sim_backends.drivers"
    )


def test_checker_finds_nothing_in_a_clean_tree(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/control/law.py": "from bridge.wire.units import MM\nfrom . import law\n",
            "bridge/net/t.py": "from ..control import law\nimport zenoh\n",
            "bridge/logs/w.py": "from bridge import __version__\nfrom bridge.net.t import *\n",
            "bridge/sim/s.py": "import sim_backends.drivers\nfrom devices import interfaces\n"
            "from ..logs import w\n",
            "bridge/services/m.py": "from devices.interfaces import *\nfrom bridge.logs import w\n"
            "from bridge.net import t\nfrom bridge.control import law\n",
            "bridge/app/demo.py": "import bridge.sim.s, bridge.services.m, sim_backends.drivers\n"
            "import importlib\nimportlib.import_module('sim_backends.drivers')\n",
            "bridge/__main__.py": "from bridge.app import demo\n",
            "sim_backends/standins/__init__.py": "from bridge.control import law\n",
        },
    )
    assert check_layers(tmp_path) == []


def test_checker_reports_one_violation_per_statement_and_target(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/services/s.py": "from bridge.sim import a, b as c\n"
            "import sim_backends, sim_backends.drivers\n",
        },
    )
    found = check_layers(tmp_path)
    assert [(v.line, v.target) for v in found] == [
        (1, "bridge.sim"),
        (2, "sim_backends"),
        (2, "sim_backends.drivers"),
    ]


def test_checker_relative_imports_resolve_from_a_package_init(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/control/__init__.py": "from .law import k\nfrom ..sim import s\n",
            "bridge/control/law.py": "k = 1\n",
            "bridge/sim/s.py": "",
        },
    )
    assert as_tuples(check_layers(tmp_path)) == {("bridge/control/__init__.py", 2, "bridge.sim.s")}


def test_checker_from_package_import_submodule_is_that_submodule(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            # `from bridge import app` imports the app layer; `__version__` is the root's own
            "bridge/wire/y.py": "from bridge import __version__\nfrom bridge import app\n",
        },
    )
    assert as_tuples(check_layers(tmp_path)) == {("bridge/wire/y.py", 2, "bridge.app")}


def test_checker_counts_type_checking_and_import_module(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/services/s.py": """\
            from typing import TYPE_CHECKING
            import importlib
            if TYPE_CHECKING:
                from bridge.sim import simulator
            def load():
                return importlib.import_module("sim_backends.drivers")
            """,
        },
    )
    assert as_tuples(check_layers(tmp_path)) == {
        ("bridge/services/s.py", 4, "bridge.sim"),
        ("bridge/services/s.py", 6, "sim_backends.drivers"),
    }


def test_checker_flags_modules_and_targets_in_no_layer(tmp_path):
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "bridge/extra/__init__.py": "",
            "bridge/control/z.py": "import bridge.extra\n",
        },
    )
    found = as_tuples(check_layers(tmp_path))
    assert found == {
        ("bridge/extra/__init__.py", 1, "bridge.extra"),
        ("bridge/control/z.py", 1, "bridge.extra"),
    }


def test_checker_reports_a_relative_import_above_the_top(tmp_path):
    write_tree(tmp_path, {**PACKAGES, "devices/bad.py": "from ... import nothing\n"})
    (v,) = check_layers(tmp_path)
    assert v.path == "devices/bad.py" and "beyond the top-level package" in v.why


def test_every_layer_in_the_table_may_only_name_layers_of_the_table():
    for layer, (_, allowed) in LAYERS.items():
        assert layer_of(layer) == layer
        assert allowed is ANY or allowed <= LAYERS.keys(), layer
    assert layer_of("bridge") == "bridge.wire"
    assert layer_of("bridge.cli") == layer_of("bridge.__main__") == "bridge.app"
    assert (
        layer_of("bridge.foo") is None and layer_of("sim_backends.standins.fri") == "sim_backends"
    )


# ------------------------------------------------------------------ the real tree


def test_the_source_tree_respects_the_layers():
    for top in ROOTS:
        assert (REPO / top / "__init__.py").is_file(), top
    violations = check_layers(REPO)
    assert not violations, "layer violations:\n" + "\n".join(map(str, violations))


def test_circles_are_found_within_a_layer_too(tmp_path):
    """Two modules of one layer that import each other (one of them inside a function, as
    a circle is usually hidden), and a third pair through a package's __init__."""
    write_tree(
        tmp_path,
        {
            **PACKAGES,
            "sim_backends/a.py": "from sim_backends.b import B\nA = 1\n",
            "sim_backends/b.py": "B = 2\n\n\ndef late():\n    from sim_backends import a\n",
            "bridge/app/cli.py": "from bridge.app.demo import run\n",
            "bridge/app/demo.py": "def run():\n    from bridge.app.cli import main\n",
            "bridge/control/x.py": "from bridge.wire.units import MM\n",
        },
    )
    assert check_layers(tmp_path) == []  # no layer rule is broken: only the circles
    assert import_circles(tmp_path) == [
        ["bridge.app.cli", "bridge.app.demo"],
        ["sim_backends.a", "sim_backends.b"],
    ]


def test_the_source_tree_has_no_import_circle():
    circles = import_circles(REPO)
    assert not circles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)
