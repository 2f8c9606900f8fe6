"""The import rule of CONTRIBUTING.md ("Layout"), checked on the source by its syntax tree.

Layers, lowest first: base (``btfscan/__init__``, ``btfscan._errors``, ``btfscan.colour``) ->
geometry -> io -> materials -> simulate, process -> reconstruct -> tile -> evaluate -> render ->
studies -> web -> the command line (``btfscan.cli``, ``btfscan.__main__``, ``btfscan.demo`` and
every subpackage's ``_cli`` module, or a part of one such as ``_gantry_cli``). A module imports
only from its own layer or lower ones (lazy imports inside functions count too), no import cycle
joins two subpackages, and outside the command line no module reaches into another subpackage's
private ``_module``. The declared dependencies are the third-party packages the library imports.
Tests, benchmarks and the demo use only the public API, and only the tests of a command (through
the ``run_cli`` fixture) call the command line.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

#: The layers, lowest first; each entry names the subpackages (or base modules) of one layer.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("btfscan", "btfscan._errors", "btfscan.colour"),
    ("geometry",),
    ("io",),
    ("materials",),
    ("simulate", "process"),
    ("reconstruct",),
    ("tile",),
    ("evaluate",),
    ("render",),
    ("studies", "batch"),
    ("web",),
)
CLI_LAYER = len(LAYERS)
#: Top-level modules and packages of the command-line layer.
CLI_TOP = ("btfscan.cli", "btfscan.__main__", "btfscan.demo")

SRC = Path(__file__).resolve().parents[1] / "src"


def _modules(src: Path, top: str = "btfscan") -> dict[str, Path]:
    """{dotted module name: file} of every ``.py`` under ``src/top`` (a package is its ``__init__``)."""
    out = {}
    for f in sorted((src / top).rglob("*.py")):
        parts = list(f.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _is_package(name: str, modules: dict[str, Path]) -> bool:
    return modules.get(name) is not None and modules[name].name == "__init__.py"


def _imports(name: str, path: Path, modules: dict[str, Path], top: str = "btfscan") -> list[tuple[int, str]]:
    """(line, imported btfscan module) of every import in the file, relative ones resolved; for
    ``from pkg import x`` the module ``pkg.x`` when it exists, else ``pkg``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name if _is_package(name, modules) else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}"
                found.append((node.lineno, sub if sub in modules else mod))
    return sorted({(ln, m) for ln, m in found if m == top or m.startswith(top + ".")})


def _subpackage(name: str, top: str = "btfscan") -> str | None:
    """The subpackage a module belongs to (``btfscan.io._store`` -> ``io``); None for top-level modules."""
    parts = name.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and name not in LAYERS[0]) else None


def _is_cli(name: str) -> bool:
    return name.split(".")[-1].endswith("_cli") or any(name == t or name.startswith(t + ".") for t in CLI_TOP)


def layer_of(name: str, modules: dict[str, Path]) -> int | None:
    """The layer index of a module (CLI_LAYER for the command line), None when it has no layer."""
    if _is_cli(name):
        return CLI_LAYER
    for i, members in enumerate(LAYERS):
        if name in members:
            return i
    sub = _subpackage(name)
    if sub is not None and _is_package(f"btfscan.{sub}", modules):
        for i, members in enumerate(LAYERS):
            if sub in members:
                return i
    return None


def check_layers(src: Path) -> list[str]:
    """Every violation of the rule in the tree under ``src`` (empty when it holds), one line each."""
    modules = _modules(src)
    problems = []
    edges: dict[str, set[str]] = {}
    for name, path in modules.items():
        rel = path.relative_to(src)
        lay = layer_of(name, modules)
        if lay is None:
            problems.append(f"{rel}: {name} is in no layer (add its package to the layer list)")
            continue
        own = _subpackage(name)
        for line, target in _imports(name, path, modules):
            tl = layer_of(target, modules)
            if tl is None:
                continue  # reported where it is defined
            if tl > lay:
                problems.append(f"{rel}:{line}: {name} (layer {lay}) imports {target} (layer {tl}, above it)")
            tsub = _subpackage(target)
            if lay != CLI_LAYER and tsub is not None and tsub != own:
                private = [p for p in target.split(".")[2:] if p.startswith("_")]
                if private:
                    problems.append(f"{rel}:{line}: {name} imports {target}, a private module of btfscan.{tsub}")
            if own is not None and tsub is not None and tsub != own and not _is_cli(name):
                edges.setdefault(own, set()).add(tsub)
    problems += [f"import cycle between subpackages: {' -> '.join(c)}" for c in _cycles(edges)]
    return problems


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a closed path) per strongly connected group of more than one subpackage."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return [g + [g[0]] for g in groups]


def test_the_source_tree_follows_the_layers():
    problems = check_layers(SRC)
    assert not problems, "\n".join(problems)


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        f = root / "btfscan" / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    return root


def test_the_checker_finds_each_kind_of_violation(tmp_path):
    src = _write(tmp_path, {
        "__init__.py": "from btfscan._errors import BtfscanError\n",
        "_errors.py": "",
        "colour.py": "import numpy\n",
        "cli.py": "import btfscan.studies._x\nfrom btfscan.web import app\n",  # the CLI may import anything
        "geometry/__init__.py": "from btfscan.colour import x\n",
        "geometry/_a.py": "def f():\n    from btfscan.io import y\n",  # lazy import of a higher layer
        "io/__init__.py": "from . import _store\nfrom ._store import z\n",
        "io/_store.py": "from ..geometry import _a\n",  # relative, private module of another subpackage
        "io/_cli.py": "from btfscan.studies import q\nfrom btfscan.process._p import w\n",
        "simulate/__init__.py": "from btfscan.process import p\n",
        "process/__init__.py": "from btfscan.simulate import s\n",  # same layer, but a cycle
        "studies/__init__.py": "from btfscan.reconstruct import r\n",
        "reconstruct/__init__.py": "",
        "web/__init__.py": "",
        "extras/__init__.py": "",  # a package in no layer
        "extras/_m.py": "",
    })
    problems = check_layers(src)
    assert problems == [
        "btfscan/extras/__init__.py: btfscan.extras is in no layer (add its package to the layer list)",
        "btfscan/extras/_m.py: btfscan.extras._m is in no layer (add its package to the layer list)",
        "btfscan/geometry/_a.py:2: btfscan.geometry._a (layer 1) imports btfscan.io (layer 2, above it)",
        "btfscan/io/_store.py:1: btfscan.io._store imports btfscan.geometry._a, a private module of btfscan.geometry",
        "import cycle between subpackages: geometry -> io -> geometry",  # the lazy import up, and io's down
        "import cycle between subpackages: process -> simulate -> process",
    ]


@pytest.mark.parametrize("text, bad", [
    ("import btfscan.evaluate\n", True),  # geometry importing a higher layer
    ("from btfscan import evaluate\n", True),  # the same, through the top package
    ("from btfscan import BtfscanError\n", False),  # a name of the base package
    ("from btfscan.geometry import _b\n", False),  # its own private module
])
def test_each_import_form_is_resolved(tmp_path, text, bad):
    src = _write(tmp_path, {"__init__.py": "", "geometry/__init__.py": "", "geometry/_b.py": "",
                            "geometry/_a.py": text, "evaluate/__init__.py": ""})
    assert bool(check_layers(src)) is bad


def _third_party_imports(root: Path) -> set[str]:
    import sys

    found = set()
    for f in root.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m != "btfscan"}


def test_dependencies_match_the_imports():
    """Every package the library imports is a declared dependency, and every declared dependency is
    imported by the library (distribution names from the installed metadata)."""
    import re
    import tomllib
    from importlib.metadata import packages_distributions

    project = tomllib.loads((SRC.parent / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()  # noqa: E731
    declared = {norm(re.match(r"[A-Za-z0-9_.-]+", d).group()) for d in project["dependencies"]}
    dists = packages_distributions()
    imported = {m: {norm(d) for d in dists.get(m, [m])} for m in _third_party_imports(SRC / "btfscan")}
    undeclared = sorted(m for m, ds in imported.items() if not ds & declared)
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"
    used = set().union(*imported.values())
    unused = sorted(declared - used)
    assert not unused, f"declared in pyproject.toml but never imported by the library: {unused}"


# --- tests, benchmarks and the demo live on the public API ----------------------------------------

ROOT = SRC.parent
#: Files that may reach ``btfscan.cli.main`` directly: the tests of the command line itself, the
#: ``run_cli`` fixture every other test of a command goes through, and the ``python -m`` entry points
#: (which are the command line).
CLI_MAIN_ALLOWED = ("tests/conftest.py", "tests/test_cli.py", "src/btfscan/demo/__main__.py")
#: Test files whose tests include tests of a command (through the ``run_cli`` fixture); every other
#: test goes through the library.
RUN_CLI_ALLOWED = (
    "tests/test_batch.py", "tests/test_check.py", "tests/test_compress.py", "tests/test_demo.py", "tests/test_design.py",
    "tests/test_errors.py", "tests/test_evaluate.py", "tests/test_formats.py", "tests/test_fuzz.py",
    "tests/test_materials.py", "tests/test_outputs.py", "tests/test_process_accuracy.py",
    "tests/test_process_pipeline.py", "tests/test_reconstruct.py", "tests/test_render.py",
    "tests/test_sparse.py", "tests/test_studies.py", "tests/test_svbrdf_export.py", "tests/test_tile.py",
    "tests/test_ubo2014.py", "tests/test_web_study.py",
)


def _dotted(node: ast.AST) -> str | None:
    """``a.b.c`` of an attribute chain on a name, else None."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        return ".".join([node.id, *reversed(parts)])
    return None


def public_api_problems(path: Path, rel: str, *, cli_main: bool = False, own: str | None = None) -> list[str]:
    """Every reach into btfscan's private parts in one file: an import of a private module or name
    (``btfscan.io._store``, ``from btfscan.process import _cache``), an attribute or a dotted string
    (a ``monkeypatch`` target) through one, and ``setattr``/``getattr`` of a private name of a btfscan
    module; with ``cli_main``, also every use of ``btfscan.cli.main``. ``own``: a package whose private
    modules the file may use (its own)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    bound: dict[str, str] = {}  # local name -> the btfscan module or object it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "btfscan" or a.name.startswith("btfscan."):
                    found.append((node.lineno, a.name))
                    bound[a.asname or "btfscan"] = a.name if a.asname else "btfscan"
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "btfscan" or node.module.startswith("btfscan."):
                for a in node.names:
                    found.append((node.lineno, f"{node.module}.{a.name}"))
                    bound[a.asname or a.name] = f"{node.module}.{a.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            d = _dotted(node)
            head = d and d.split(".")[0]
            if head in bound:
                found.append((node.lineno, bound[head] + d[len(head):]))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if re.fullmatch(r"btfscan(\.\w+)+", node.value):
                found.append((node.lineno, node.value))
        elif isinstance(node, ast.Call) and isinstance(node.func, (ast.Name, ast.Attribute)) and len(node.args) >= 2:
            fn = node.func.id if isinstance(node.func, ast.Name) else node.func.attr
            obj, name = node.args[0], node.args[1]
            d = _dotted(obj)
            if (fn in ("setattr", "getattr", "delattr") and d and d.split(".")[0] in bound
                    and isinstance(name, ast.Constant) and isinstance(name.value, str)):
                head = d.split(".")[0]
                found.append((node.lineno, f"{bound[head]}{d[len(head):]}.{name.value}"))
    problems = set()
    for line, target in found:
        parts = target.split(".")
        private = [i for i, p in enumerate(parts) if i and p.startswith("_") and not p.startswith("__")]
        if private and own and (target == own or target.startswith(own + ".")):
            continue
        if private:  # named by the way in: the first private part
            way_in = ".".join(parts[: private[0] + 1])
            problems.add((line, f"reaches {way_in}, a private part of btfscan (use the public API)"))
        elif cli_main and parts[:3] == ["btfscan", "cli", "main"]:
            problems.add((line, "calls btfscan.cli.main (a test of a command uses the run_cli fixture)"))
    return [f"{rel}:{line}: {what}" for line, what in sorted(problems)]


def _python_files(*folders: str) -> list[tuple[Path, str]]:
    return [(f, f.relative_to(ROOT).as_posix()) for d in folders for f in sorted((ROOT / d).rglob("*.py"))]


def test_tests_benchmarks_and_the_demo_use_the_public_api():
    """No test or benchmark reaches a private module or name of btfscan (imports, attributes,
    ``monkeypatch`` targets), the demo does not reach into another subpackage's private modules, and
    only the command line's own tests and the ``run_cli`` fixture call ``btfscan.cli.main``
    (CONTRIBUTING.md, "Layout")."""
    problems = []
    for f, rel in _python_files("tests", "benchmarks"):
        if rel == "tests/test_layers.py":
            continue  # its strings are fixtures of the checker
        problems += public_api_problems(f, rel, cli_main=rel not in CLI_MAIN_ALLOWED)
    for f, rel in _python_files("src/btfscan/demo"):
        problems += public_api_problems(f, rel, cli_main=rel not in CLI_MAIN_ALLOWED, own="btfscan.demo")
    assert not problems, "\n".join(problems)


def test_only_tests_of_a_command_use_the_run_cli_fixture():
    """The ``run_cli`` fixture is asked for only in the files named in RUN_CLI_ALLOWED, and each of
    them asks for it (the list names exactly the test files with tests of a command)."""
    users = set()
    for f, rel in _python_files("tests"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if "run_cli" in [a.arg for a in node.args.args + node.args.kwonlyargs]:
                    users.add(rel)
    assert sorted(users - set(RUN_CLI_ALLOWED)) == [], "tests of a command: name the file in RUN_CLI_ALLOWED"
    assert sorted(set(RUN_CLI_ALLOWED) - users) == [], "named in RUN_CLI_ALLOWED but never asks for run_cli"


def test_the_public_api_checker_finds_each_way_in(tmp_path):
    f = tmp_path / "t.py"
    f.write_text(
        "import btfscan.io._store\n"
        "from btfscan.process import _cache, StageCache\n"
        "from btfscan.process._select import scan_video\n"
        "import btfscan.process as bp\n"
        "from btfscan import __version__, BtfscanError\n"
        "from btfscan.cli import main\n"
        "x = bp._stages.fit\n"
        "y = bp.process_capture\n"
        "def t(monkeypatch):\n"
        "    monkeypatch.setattr('btfscan.reconstruct._lm.solve', None)\n"
        "    monkeypatch.setattr(bp, '_BAND', 3)\n"
        "    monkeypatch.setattr(bp, 'BAND', 3)\n"
    )
    got = public_api_problems(f, "t.py", cli_main=True)
    private = "a private part of btfscan (use the public API)"
    assert got == [
        f"t.py:1: reaches btfscan.io._store, {private}",
        f"t.py:2: reaches btfscan.process._cache, {private}",
        f"t.py:3: reaches btfscan.process._select, {private}",
        "t.py:6: calls btfscan.cli.main (a test of a command uses the run_cli fixture)",
        f"t.py:7: reaches btfscan.process._stages, {private}",
        f"t.py:10: reaches btfscan.reconstruct._lm, {private}",
        f"t.py:11: reaches btfscan.process._BAND, {private}",
    ]
    assert public_api_problems(f, "t.py", cli_main=False)[3].startswith("t.py:7:")  # the CLI allowed
    assert len(public_api_problems(f, "t.py", cli_main=True, own="btfscan.process")) == 3  # its own package
