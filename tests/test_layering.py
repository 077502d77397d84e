"""The layering of carp_bench, read from the source with ``ast`` (nothing is imported).

Layers import downwards only: no import cycle among carp_bench modules, and every module
imports only modules of its own layer or of the layers below it in ARCHITECTURE.md's
layer table (read from that file: its order is the rule, and every module must sit in
one of its rows). An import is any of

* ``import x`` / ``from x import y`` (absolute or relative), at module level or inside a
  function or method;
* ``importlib.import_module("x")`` / ``import_module("x")`` / ``__import__("x")`` with a
  literal name;
* a string constant that is exactly a carp_bench module path, or ``"module.path:Attr"``
  (the form of registries such as the world's ``BACKENDS`` and Gymnasium entry points).
  Docstrings and other bare string statements are not imports, nor is a string naming a
  package that holds the module itself (``resources.files("carp_bench.leaderboard")`` in
  ``carp_bench.leaderboard.protocol``, the distribution name ``"carp_bench"``).

An edge goes to the most specific carp_bench module that exists (``from carp_bench.a
import b`` goes to ``carp_bench.a.b`` when that is a module, else to ``carp_bench.a``).
Importing ``carp_bench.a.b`` also runs ``carp_bench/__init__.py`` and ``carp_bench/a``;
those implicit parent edges are *not* added (every module would otherwise sit on a cycle
with its package's ``__init__``).

The scanner is test code; it is tested below on small packages written to ``tmp_path``.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "carp_bench"
SOURCE_ROOT = Path(__file__).resolve().parents[1] / PACKAGE

#: (target, modules that may import it): a target is a module and everything under it.
#: (The scanner's toy tests use these; carp_bench itself is held to ARCHITECTURE.md's
#: whole table, :func:`architecture_layers`.)
LAYER_RULES = (
    ("cli", ("cli", "__main__")),
    ("experiments", ("cli", "experiments")),
    ("leaderboard", ("cli", "experiments", "leaderboard")),
)
ARCHITECTURE = SOURCE_ROOT.parent / "ARCHITECTURE.md"


def architecture_layers(text: str) -> list[tuple[str, list[str]]]:
    """``[(layer, [module or package, ...]), ...]`` from the layer table of
    ARCHITECTURE.md, lowest layer first: each row's second column names its modules
    (``scenarios.py``) and packages (``scoring/``); what a package holds, listed in
    parentheses after it, is left out (the package covers it)."""
    layers = []
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or cells[0] in ("layer", "") or set(cells[0]) <= set("-: "):
            continue
        listed = re.sub(r"\([^()]*\)", "", cells[1])
        names = []
        for token in re.findall(r"`([^`]+)`", listed):
            token = token.strip()
            names.append(token[:-1].replace("/", ".") if token.endswith("/")
                         else token.removesuffix(".py").replace("/", "."))
        if names:
            layers.append((cells[0], names))
    return layers


def layer_of(module: str, package: str, layers) -> int | None:
    """Index of the layer that holds ``module`` (the longest match), or None."""
    best, depth = None, -1
    for i, (_, names) in enumerate(layers):
        for name in names:
            full = f"{package}.{name}"
            if _within(module, full) and full.count(".") > depth:
                best, depth = i, full.count(".")
    return best


def upward_edges(edges, package: str, layers) -> list:
    """Edges from a module to a module of a higher layer of ``layers``."""
    return [e for e in edges
            if (a := layer_of(e.source, package, layers)) is not None
            and (b := layer_of(e.target, package, layers)) is not None and b > a]


_IMPORT_FUNCTIONS = {"import_module", "__import__"}


@dataclass(frozen=True, order=True)
class Edge:
    source: str
    target: str
    path: str
    line: int
    how: str

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} ({self.path}:{self.line}: {self.how})"


# ------------------------------------------------------------------------------ scanner
def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` file under ``root``."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def _most_specific(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` (dotted) that is a module; None if none is."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def _absolute(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a relative ``from {'.' * level}{name} import ...`` names."""
    if level == 0:
        return name or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _string_target(text: str, package: str, modules: dict[str, Path]) -> str | None:
    """The module a string constant names, if it is exactly the path of a module of
    ``package`` (``"pkg.mod"``) or such a path and an attribute (``"pkg.mod:Attr"``)."""
    match = re.fullmatch(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)(?::[A-Za-z_][\w.]*)?", text)
    if not match or not _within(match.group(1), package):
        return None
    return match.group(1) if match.group(1) in modules else None


def _bare_strings(tree: ast.AST) -> set[int]:
    """ids of string constants that cannot be imports: docstrings and other bare string
    statements, and the literal pieces of f-strings."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) \
                and isinstance(node.value.value, str):
            skip.add(id(node.value))
        elif isinstance(node, ast.JoinedStr):
            skip.update(id(v) for v in node.values)
    return skip


def scan_edges(root: Path, package: str) -> list[Edge]:
    """Every import edge between modules of ``package`` (its sources under ``root``)."""
    modules = module_files(root, package)
    edges: set[Edge] = set()
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        is_package = path.name == "__init__.py"
        rel = f"{package}/{path.relative_to(root).as_posix()}"
        skip = _bare_strings(tree)

        def add(target: str | None, node: ast.AST, how: str) -> None:
            if target is not None and target != module:
                edges.add(Edge(module, target, rel, node.lineno, how))

        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if _within(alias.name, package):
                        add(_most_specific(alias.name, modules), node, f"import {alias.name}")
            elif isinstance(node, ast.ImportFrom):
                base = _absolute(module, is_package, node.level, node.module)
                if not _within(base, package):
                    continue
                names: dict[str | None, list[str]] = {}
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    target = sub if sub in modules else _most_specific(base, modules)
                    names.setdefault(target, []).append(alias.name)
                for target, imported in names.items():
                    add(target, node, f"from {'.' * node.level}{node.module or ''} import "
                                      f"{', '.join(imported)}")
            elif isinstance(node, ast.Call):
                func = node.func
                fname = func.attr if isinstance(func, ast.Attribute) else \
                    func.id if isinstance(func, ast.Name) else None
                if fname in _IMPORT_FUNCTIONS and node.args \
                        and isinstance(node.args[0], ast.Constant) \
                        and isinstance(node.args[0].value, str):
                    name = node.args[0].value
                    skip.add(id(node.args[0]))  # one edge for the call, not a second string one
                    if name.startswith("."):  # import_module(".x", package="carp_bench.y")
                        pkg = next((k.value.value for k in node.keywords if k.arg == "package"
                                    and isinstance(k.value, ast.Constant)), None)
                        if pkg is None:
                            continue
                        level = len(name) - len(name.lstrip("."))
                        name = _absolute(pkg, True, level, name.lstrip(".") or None)
                    if _within(name, package):
                        add(_most_specific(name, modules), node, f"{fname}({name!r})")
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and id(node) not in skip:
                target = _string_target(node.value, package, modules)
                # A string naming a package that holds this module (``resources.files(
                # "carp_bench.leaderboard")`` in carp_bench.leaderboard.protocol, a
                # distribution name "carp_bench") is the implicit parent edge: that
                # package is imported before this module anyway.
                if target is not None and not _within(module, target):
                    add(target, node, f"string {node.value!r}")
    return sorted(edges)


def _graph(edges: list[Edge]) -> dict[str, dict[str, Edge]]:
    graph: dict[str, dict[str, Edge]] = {}
    for e in edges:
        graph.setdefault(e.source, {}).setdefault(e.target, e)
        graph.setdefault(e.target, {})
    return graph


def import_cycles(edges: list[Edge]) -> list[tuple[list[str], list[Edge]]]:
    """``(modules, cycle)`` for every strongly connected group of two or more modules
    (Tarjan's algorithm): the group's modules, sorted, and the shortest cycle through the
    first of them, as its edges."""
    graph = _graph(edges)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def connect(v: str) -> None:  # recursion depth is bounded by the module count
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            connect(v)

    out = []
    for group in sorted(groups):
        members, start = set(group), group[0]
        previous: dict[str, str] = {}
        frontier, seen, end = [start], {start}, None
        while frontier and end is None:  # BFS back to start inside the group
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w == start:
                        end = v
                        break
                    if w in members and w not in seen:
                        seen.add(w)
                        previous[w] = v
                        nxt.append(w)
                if end is not None:
                    break
            frontier = nxt
        path = [end]
        while path[-1] != start:
            path.append(previous[path[-1]])
        path.reverse()
        out.append((group, [graph[a][b] for a, b in zip(path, path[1:] + [start])]))
    return out


def by_pair(edges: list[Edge]) -> list[str]:
    """One line per imported (source, target) pair, with every place that imports it."""
    pairs: dict[tuple[str, str], list[Edge]] = {}
    for e in sorted(edges):
        pairs.setdefault((e.source, e.target), []).append(e)
    return [f"{a} -> {b} ({'; '.join(f'{e.path}:{e.line}: {e.how}' for e in found)})"
            for (a, b), found in pairs.items()]


def _cycle_message(group: list[str], cycle: list[Edge], edges: list[Edge]) -> str:
    names = " -> ".join([cycle[0].source] + [e.target for e in cycle])
    inside = by_pair([e for e in edges if e.source in group and e.target in group])
    lines = "\n".join(f"      {line}" for line in inside)
    return (f"  {len(group)} modules on a cycle: {', '.join(group)}\n"
            f"    e.g. {names}\n    the {len(inside)} import edges among them:\n{lines}")


def layer_violations(edges: list[Edge], package: str, rules=LAYER_RULES) -> list[Edge]:
    """Edges into a guarded layer from a module that may not import it."""
    def under(name: str, layer: str) -> bool:
        return _within(name, f"{package}.{layer}")

    bad = []
    for e in edges:
        for target, allowed in rules:
            if under(e.target, target) and not any(under(e.source, a) for a in allowed):
                bad.append(e)
                break
    return bad


# --------------------------------------------------------------------- carp_bench itself
@pytest.fixture(scope="module")
def edges() -> list[Edge]:
    assert SOURCE_ROOT.is_dir(), SOURCE_ROOT
    return scan_edges(SOURCE_ROOT, PACKAGE)


def test_the_scan_sees_the_package(edges):
    modules = module_files(SOURCE_ROOT, PACKAGE)
    assert len(modules) > 20 and f"{PACKAGE}.scenarios" in modules
    assert len(edges) > 50
    # the world's BACKENDS registry is a string edge
    assert any(e.source == f"{PACKAGE}.world" and e.target == f"{PACKAGE}.world.numpy_world"
               for e in edges)


def test_no_import_cycles(edges):
    cycles = import_cycles(edges)
    assert not cycles, (f"{len(cycles)} group(s) of carp_bench modules import each other:\n"
                        + "\n".join(_cycle_message(g, c, edges) for g, c in cycles))


def test_every_module_sits_in_one_layer_of_the_architecture_table():
    layers = architecture_layers(ARCHITECTURE.read_text(encoding="utf-8"))
    assert [name for name, _ in layers][:3] == ["data", "scoring", "behaviour"]
    assert len(layers) >= 12
    # the package's own __init__ is its public face: it may import any layer (and no
    # module imports it, but through the parent edges the scan leaves out)
    modules = [m for m in module_files(SOURCE_ROOT, PACKAGE) if m != PACKAGE]
    missing = [m for m in modules if layer_of(m, PACKAGE, layers) is None]
    assert not missing, f"modules in no layer of ARCHITECTURE.md's table: {missing}"
    for _, names in layers:  # and the table names no module that is not there
        for name in names:
            assert any(_within(m, f"{PACKAGE}.{name}") for m in modules), name


def test_every_layer_imports_only_its_own_and_the_layers_below(edges):
    layers = architecture_layers(ARCHITECTURE.read_text(encoding="utf-8"))
    bad = upward_edges(edges, PACKAGE, layers)
    lines = [f"  [{layers[layer_of(e.source, PACKAGE, layers)][0]} -> "
             f"{layers[layer_of(e.target, PACKAGE, layers)][0]}] {e}" for e in bad]
    assert not bad, (f"{len(bad)} import edge(s) reach up ARCHITECTURE.md's layer table "
                     "(a layer imports only from itself and the layers above it in the "
                     "table):\n" + "\n".join(lines))


def test_architecture_rows_are_read_as_layers(tmp_path):
    text = ("| layer | modules | owns |\n|---|---|---|\n"
            "| low | `a.py`, `b/` (`x.py`, `y.py`) | stuff |\n"
            "| high | `c.py`, `d/e.py` | more |\n")
    layers = architecture_layers(text)
    assert layers == [("low", ["a", "b"]), ("high", ["c", "d.e"])]
    assert layer_of("pkg.b.x", "pkg", layers) == 0 and layer_of("pkg.d.e", "pkg", layers) == 1
    edges = [Edge("pkg.a", "pkg.c", "pkg/a.py", 1, "import pkg.c"),
             Edge("pkg.c", "pkg.b.x", "pkg/c.py", 1, "import pkg.b.x")]
    assert upward_edges(edges, "pkg", layers) == edges[:1]


def test_lower_layers_do_not_import_cli_experiments_or_leaderboard(edges):
    bad = layer_violations(edges, PACKAGE)
    rules = "; ".join(f"{PACKAGE}.{t} only from {', '.join(a)}" for t, a in LAYER_RULES)
    lines = by_pair(bad)
    assert not bad, (f"{len(lines)} import edge(s) reach up a layer ({rules}):\n"
                     + "\n".join(f"  {line}" for line in lines))


# ----------------------------------------------------------------- the scanner, on toys
def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for rel, text in {"__init__.py": "", **files}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def _pairs(edges: list[Edge]) -> set[tuple[str, str]]:
    return {(e.source, e.target) for e in edges}


def test_scanner_finds_a_cycle_made_with_importlib_and_names_it(tmp_path):
    root = _package(tmp_path, {
        "a.py": "import importlib\n\ndef load():\n    return importlib.import_module('pkg.b')\n",
        "b.py": "from pkg.c import thing\n",
        "c.py": "from pkg import a\nthing = 1\n",
        "d.py": "import pkg.a\n",  # into the cycle, not on it
    })
    edges = scan_edges(root, "pkg")
    assert _pairs(edges) == {("pkg.a", "pkg.b"), ("pkg.b", "pkg.c"), ("pkg.c", "pkg.a"),
                             ("pkg.d", "pkg.a")}
    cycles = import_cycles(edges)
    assert [group for group, _ in cycles] == [["pkg.a", "pkg.b", "pkg.c"]]
    message = _cycle_message(*cycles[0], edges)
    assert "3 modules on a cycle: pkg.a, pkg.b, pkg.c" in message
    assert "pkg.a -> pkg.b -> pkg.c -> pkg.a" in message
    assert "pkg/a.py:4: import_module('pkg.b')" in message
    assert "pkg/c.py:1: from pkg import a" in message
    assert "pkg.d" not in message


def test_scanner_finds_imports_inside_functions_and_methods(tmp_path):
    root = _package(tmp_path, {
        "low.py": ("def f():\n    from pkg.high import g\n    return g\n\n"
                   "class K:\n    def m(self):\n        import pkg.other\n"
                   "        return __import__('pkg.third')\n"),
        "high.py": "def g():\n    pass\n",
        "other.py": "", "third.py": "",
    })
    edges = scan_edges(root, "pkg")
    assert _pairs(edges) == {("pkg.low", "pkg.high"), ("pkg.low", "pkg.other"),
                             ("pkg.low", "pkg.third")}
    assert {e.line for e in edges} == {2, 7, 8}


def test_scanner_reads_docstrings_as_text_and_registry_strings_as_imports(tmp_path):
    root = _package(tmp_path, {
        "reg.py": ('"""Uses pkg.impl and "pkg.impl:Impl" (a docstring, not an import)."""\n'
                   'BACKENDS = {"x": "pkg.impl:Impl", "y": "pkg.missing:Y",\n'
                   '            "z": "pkg.impl is nice", "w": "other.impl:Impl"}\n'
                   'def f(name):\n    """pkg.plugins.one"""\n    "pkg.plugins.one"\n'
                   '    return f"pkg.plugins.{name}"\n'),
        "impl.py": "class Impl:\n    pass\n",
        "plugins/__init__.py": "", "plugins/one.py": "",
        "entry.py": 'ENTRY = "pkg.plugins.one"\n',
        # its own packages, by name: no edge (they are imported before it anyway)
        "plugins/two.py": ('from importlib import metadata, resources\n'
                           'DATA = resources.files("pkg.plugins")\nV = metadata.version("pkg")\n'
                           'OTHER = resources.files("pkg.plugins.one")\n'),
    })
    edges = scan_edges(root, "pkg")
    assert _pairs(edges) == {("pkg.reg", "pkg.impl"), ("pkg.entry", "pkg.plugins.one"),
                             ("pkg.plugins.two", "pkg.plugins.one")}
    assert [e.line for e in edges if e.source == "pkg.reg"] == [2]


def test_scanner_resolves_relative_and_submodule_imports_without_parent_edges(tmp_path):
    root = _package(tmp_path, {
        "sub/__init__.py": "from . import mod\nfrom .mod import VALUE\n",
        "sub/mod.py": "from ..top import T\nfrom .. import top\nVALUE = 1\n",
        "sub/deep/__init__.py": "", "sub/deep/leaf.py": "from ...sub import mod\n",
        "top.py": ("import pkg.sub.deep.leaf\nfrom pkg.sub import mod, VALUE\n"
                   "import importlib\nimportlib.import_module('.deep.leaf', package='pkg.sub')\n"),
    })
    edges = scan_edges(root, "pkg")
    assert _pairs(edges) == {
        ("pkg.sub", "pkg.sub.mod"),
        ("pkg.sub.mod", "pkg.top"),
        ("pkg.sub.deep.leaf", "pkg.sub.mod"),
        ("pkg.top", "pkg.sub.deep.leaf"),
        ("pkg.top", "pkg.sub.mod"),  # `mod` is a submodule
        ("pkg.top", "pkg.sub"),      # `VALUE` is not: the package itself
    }
    # no implicit edges to parents: pkg.sub.deep and pkg are never targets
    assert not {e.target for e in edges} & {"pkg", "pkg.sub.deep"}
    (group, cycle), = import_cycles(edges)
    assert group == ["pkg.sub", "pkg.sub.deep.leaf", "pkg.sub.mod", "pkg.top"]
    assert [e.source for e in cycle] == ["pkg.sub", "pkg.sub.mod", "pkg.top"]


def test_layer_rules_flag_upward_imports_and_let_the_leaves_in(tmp_path):
    root = _package(tmp_path, {
        "__main__.py": "from pkg.cli import main\n",
        "cli/__init__.py": "from pkg.experiments import run\nfrom pkg.leaderboard import board\n",
        "experiments/__init__.py": "from pkg.leaderboard import board\nrun = 1\n",
        "leaderboard/__init__.py": "", "leaderboard/board.py": "from pkg import low\n",
        "leaderboard/sub.py": "def f():\n    from pkg.cli import main\n",
        "low.py": "def f():\n    import importlib\n    importlib.import_module('pkg.experiments')\n",
        "mid.py": 'ENTRY = "pkg.leaderboard.board:Board"\n',
    })
    bad = layer_violations(scan_edges(root, "pkg"), "pkg")
    assert [str(e) for e in bad] == [
        "pkg.leaderboard.sub -> pkg.cli (pkg/leaderboard/sub.py:2: from pkg.cli import main)",
        "pkg.low -> pkg.experiments (pkg/low.py:3: import_module('pkg.experiments'))",
        "pkg.mid -> pkg.leaderboard.board (pkg/mid.py:1: string "
        "'pkg.leaderboard.board:Board')",
    ]
