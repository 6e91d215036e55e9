"""The package's shape, checked from its source (issue 10, deliverable 2).

Every import of every module of ``tracelab`` is read from the AST (module level, inside
functions and classes, under ``if``/``try``, and ``importlib.import_module("...")`` /
``__import__("...")`` calls with a literal name), then five rules are checked:

(a) **no cycle** among tracelab modules (all imports count, lazy ones included: a lazy import
    hides a cycle, it does not remove it);
(b) **imports only go down** the layer order (docs: BRIEF / ``docs/development.md``)::

        errors -> data -> {ingest, method} -> {synth, session} -> sinks -> pipeline
               -> experiments -> {api, cli, tracelab/stages.py, classify.py, simulate.py,
                                  tracelab/__init__.py, tracelab/__main__.py}

    A module may import its own layer package (``tracelab.method.x`` -> ``tracelab.method.y``);
    two different packages of the same rank (``ingest`` and ``method``, ``synth`` and
    ``session``) are independent: an import between them is a violation too, since it is not
    *down*. The top rank (api, cli, aliases) may import each other: they are all entry points.
(c) **every import at module level**, except heavy optional libraries listed in
    ``LAZY_ALLOWED`` (sklearn, rerun, cv2, numba, matplotlib, dask, the mcap/rosbags readers
    and their decompressors, and the scipy submodules that take about a second or more to
    import: stats, optimize, ndimage, interpolate, signal, spatial — *not* ``scipy.linalg``,
    which the GP core needs on every path, nor any stdlib or tracelab module); each such lazy
    import carries a ``# lazy: <why>`` comment on its line or the line above. The one
    tracelab-internal exception is the PEP 562 ``__getattr__`` of ``tracelab/__init__.py``
    (``import tracelab`` must stay cheap and must not pull the package in above every module).
(d) **no private name** (``_x``, not dunder) imported from another module, nor read as an
    attribute of an imported tracelab module (``core._ctx``), nor a private module imported
    from outside its package;
(e) **size**: every module at most 600 lines, every class at most 250 lines.

The checker itself is tested on a small synthetic package (``test_checker_*``) so each rule is
known to be able to fail.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "tracelab"

MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 250

#: layer rank of each first-level name under ``tracelab`` (``tracelab`` itself = the package __init__)
LAYERS = {
    "errors": 0,
    "version": 0,  # where ``__version__`` may live so that lower layers need not import the root package
    "defaults": 0,  # the defaults the command line's help shows (imports nothing)
    "data": 1,
    "ingest": 2,
    "method": 2,
    "synth": 3,
    "session": 3,
    "sinks": 4,
    "pipeline": 5,
    "experiments": 6,
    "api": 7,
    "cli": 7,
    "stages": 7,
    "classify": 7,
    "simulate": 7,
    "__init__": 7,
    "__main__": 7,
}
TOP = 7

#: top-level distributions (and dotted prefixes) that may be imported inside a function
LAZY_ALLOWED = (
    "sklearn",
    "rerun",
    "rerun_bindings",
    "cv2",
    "numba",
    "matplotlib",
    "dask",
    "distributed",
    "mcap",
    "mcap_ros2",
    "mcap_protobuf",
    "foxglove_schemas_protobuf",
    "google.protobuf",
    "rosbags",
    "zstandard",
    "lz4",
    "scipy.stats",
    "scipy.optimize",
    "scipy.ndimage",
    "scipy.interpolate",
    "scipy.signal",
    "scipy.spatial",
    # tracelab modules that exist only to hold code compiled by a heavy optional library
    # (importing them imports and compiles it): lazy like the library itself
    "tracelab.method.gp.numba_kernels",
    "tracelab.method.align.online_kernels",
    "tracelab.method.gp.gp_aot",
    "tracelab.method.align.online_aot",
    "tracelab.method.predict.predict_aot",
)
# compiled extension modules inside the package (built at install, no .py source, importing
# nothing of tracelab): leaves of the import graph, like external libraries
EXTENSIONS = ("tracelab.method.gp.gp_aot", "tracelab.method.align.online_aot", "tracelab.method.predict.predict_aot")


@dataclasses.dataclass(frozen=True)
class Imp:
    src: str  # importing module
    target: str  # imported module (resolved to the most specific module of the package we know)
    names: tuple[str, ...]  # names taken from it (``from x import a, b``), empty for ``import x``
    line: int
    lazy: bool  # inside a function body
    in_getattr: bool  # inside a module-level ``__getattr__`` of a package __init__
    commented: bool  # ``# lazy:`` on this line or the one above
    kind: str  # "import", "from", "call"

    def where(self, files):
        return f"{files[self.src]}:{self.line}"


def module_files(root: Path, package: str) -> dict[str, Path]:
    """``{dotted module name: path}`` for every .py file of the package."""
    out = {}
    for p in sorted((root / package).rglob("*.py")):
        rel = p.relative_to(root).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _is_package(name: str, files: dict[str, Path]) -> bool:
    return files[name].name == "__init__.py"


def _resolve(base: str, names: tuple[str, ...], known: set[str]) -> list[tuple[str, tuple[str, ...]]]:
    """``from base import names``: each name that is a submodule becomes its own edge."""
    out, rest = [], []
    for n in names:
        if f"{base}.{n}" in known:
            out.append((f"{base}.{n}", ()))
        else:
            rest.append(n)
    if rest or not names:
        out.append((base, tuple(rest)))
    return out


def collect_imports(files: dict[str, Path], package: str) -> list[Imp]:
    known = set(files)
    imps = []
    for mod, path in files.items():
        src = path.read_text()
        lines = src.splitlines()
        tree = ast.parse(src, filename=str(path))
        is_pkg = _is_package(mod, files)

        def commented(line, lines=lines):
            """``# lazy:`` on the import's line, or on the line above the block of consecutive
            import lines it belongs to (one comment may explain a group of imports)."""
            if "# lazy:" in lines[line - 1]:
                return True
            i = line - 2
            while i >= 0 and lines[i].strip().startswith(("import ", "from ")):
                i -= 1
            return i >= 0 and lines[i].strip().startswith("# lazy:")

        def visit(node, lazy, in_getattr):
            for child in ast.iter_child_nodes(node):
                c_lazy, c_getattr = lazy, in_getattr
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                    c_lazy = True
                    if (
                        is_pkg
                        and node is tree
                        and isinstance(child, ast.FunctionDef)
                        and child.name == "__getattr__"
                    ):
                        c_getattr = True
                if isinstance(child, ast.Import):
                    for a in child.names:
                        imps.append(
                            Imp(mod, a.name, (), child.lineno, c_lazy, c_getattr, commented(child.lineno), "import")
                        )
                elif isinstance(child, ast.ImportFrom):
                    if child.level:
                        parts = mod.split(".") if is_pkg else mod.split(".")[:-1]
                        parts = parts[: len(parts) - (child.level - 1)]
                        base = ".".join(parts + ([child.module] if child.module else []))
                    else:
                        base = child.module or ""
                    names = tuple(a.name for a in child.names)
                    for target, ns in _resolve(base, names, known):
                        imps.append(
                            Imp(mod, target, ns, child.lineno, c_lazy, c_getattr, commented(child.lineno), "from")
                        )
                elif isinstance(child, ast.Call):
                    f = child.func
                    fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
                    if (
                        fname in ("import_module", "__import__")
                        and child.args
                        and isinstance(child.args[0], ast.Constant)
                        and isinstance(child.args[0].value, str)
                    ):
                        imps.append(
                            Imp(
                                mod,
                                child.args[0].value,
                                (),
                                child.lineno,
                                c_lazy,
                                c_getattr,
                                commented(child.lineno),
                                "call",
                            )
                        )
                visit(child, c_lazy, c_getattr)

        visit(tree, False, False)
    return imps


def _internal(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def layer_of(mod: str, package: str) -> tuple[int, str]:
    """(rank, layer package) of a tracelab module: ``tracelab.method.gp.fit`` -> (2, "method")."""
    parts = mod.split(".")
    first = parts[1] if len(parts) > 1 else "__init__"
    if first not in LAYERS:
        raise KeyError(f"{mod}: not in the layer table of tests/test_layers.py")
    return LAYERS[first], first


def _internal_target(imp: Imp, files, package: str = PACKAGE) -> str | None:
    """The tracelab module an import lands on (longest known prefix), or None if external."""
    if not _internal(imp.target, package) or imp.target in EXTENSIONS:
        return None
    t = imp.target
    while t and t not in files:
        t = t.rpartition(".")[0]
    return t or None



def cycles(files, imps, package) -> list[list[str]]:
    graph = {m: set() for m in files}
    for imp in imps:
        t = _internal_target(imp, files, package)
        if t is not None and t != imp.src:
            graph[imp.src].add(t)
    # Tarjan's strongly connected components
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(out)


def cycle_violations(files, imps, package):
    out = []
    for comp in cycles(files, imps, package):
        members = set(comp)
        edges = sorted(
            {
                f"{imp.src} -> {_internal_target(imp, files, package)} ({imp.where(files)})"
                for imp in imps
                if imp.src in members and _internal_target(imp, files, package) in members and _internal_target(imp, files, package) != imp.src
            }
        )
        out.append("cycle among " + ", ".join(comp) + ":\n      " + "\n      ".join(edges))
    return out


def upward_violations(files, imps, package):
    out = []
    for imp in imps:
        t = _internal_target(imp, files, package)
        if t is None or t == imp.src:
            continue
        (rs, ls), (rt, lt) = layer_of(imp.src, package), layer_of(t, package)
        if ls == lt or rt < rs or (rs == rt == TOP):
            continue
        how = "upward" if rt > rs else "sideways"
        out.append(f"{imp.where(files)}: {imp.src} [{ls}] imports {t} [{lt}] ({how})")
    return out


def _lazy_ok(name: str) -> bool:
    return any(name == a or name.startswith(a + ".") for a in LAZY_ALLOWED)


def lazy_violations(files, imps, package):
    out = []
    for imp in imps:
        if not imp.lazy:
            continue
        if imp.in_getattr and _internal(imp.target, package):
            continue
        if not _lazy_ok(imp.target):
            out.append(f"{imp.where(files)}: {imp.src} imports {imp.target} inside a function")
        elif not imp.commented:
            out.append(f"{imp.where(files)}: lazy import of {imp.target} without a '# lazy: <why>' comment")
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_violations(files, imps, package):
    out = []
    for imp in imps:
        for n in imp.names:
            if _private(n):
                out.append(f"{imp.where(files)}: {imp.src} imports private name {n!r} from {imp.target}")
        # a private module (``pkg._util``) imported from outside ``pkg``
        parts = imp.target.split(".")
        for i, p in enumerate(parts):
            if _private(p):
                owner = ".".join(parts[:i])
                if not (imp.src == owner or imp.src.startswith(owner + ".")):
                    out.append(f"{imp.where(files)}: {imp.src} imports private module {imp.target}")
                break
    # ``module._name`` read from a module bound by an import in this file
    for mod, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        bound = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if _internal(a.name, package):
                        if a.asname:
                            bound[a.asname] = a.name
                        else:
                            bound[a.name.split(".")[0]] = a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    if full in files:
                        bound[a.asname or a.name] = full
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                chain, v = [node.attr], node.value
                while isinstance(v, ast.Attribute):
                    chain.append(v.attr)
                    v = v.value
                if isinstance(v, ast.Name) and v.id in bound:
                    owner = ".".join([bound[v.id]] + list(reversed(chain[1:])))
                    if owner != mod and owner in files:
                        out.append(f"{files[mod]}:{node.lineno}: {mod} reads private {owner}.{node.attr}")
    return sorted(set(out))


def size_violations(files, package):
    out = []
    for mod, path in files.items():
        src = path.read_text()
        n = len(src.splitlines())
        if n > MAX_MODULE_LINES:
            out.append(f"{path}: module has {n} lines (max {MAX_MODULE_LINES})")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.ClassDef):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                size = node.end_lineno - first + 1
                if size > MAX_CLASS_LINES:
                    out.append(f"{path}:{node.lineno}: class {node.name} has {size} lines (max {MAX_CLASS_LINES})")
    return out


def _report(what, violations):
    rel = [v.replace(str(ROOT) + "/", "") for v in violations]
    return f"{len(rel)} {what}:\n  " + "\n  ".join(rel)


# --------------------------------------------------------------------------- the package


@pytest.fixture(scope="module")
def tree():
    files = module_files(ROOT, PACKAGE)
    return files, collect_imports(files, PACKAGE)


def test_every_module_has_a_layer(tree):
    files, _ = tree
    for mod in files:
        layer_of(mod, PACKAGE)


def test_no_import_cycle(tree):
    files, imps = tree
    v = cycle_violations(files, imps, PACKAGE)
    assert not v, _report("import cycle(s)", v)


def test_imports_only_go_down(tree):
    files, imps = tree
    v = upward_violations(files, imps, PACKAGE)
    assert not v, _report("import(s) against the layer order", v)


def test_imports_at_module_level(tree):
    files, imps = tree
    v = lazy_violations(files, imps, PACKAGE)
    assert not v, _report("import(s) inside functions that are not allowed heavy optional libraries", v)


def test_no_private_name_across_modules(tree):
    files, imps = tree
    v = private_violations(files, imps, PACKAGE)
    assert not v, _report("private name(s) used across modules", v)


def test_module_and_class_sizes(tree):
    files, _ = tree
    v = size_violations(files, PACKAGE)
    assert not v, _report("module(s)/class(es) over the size limit", v)


# --------------------------------------------------------------------------- the checker


def _write(root: Path, rel: str, text: str):
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


@pytest.fixture
def fake(tmp_path):
    """A small package named tracelab with one violation of each rule."""
    w = lambda rel, text: _write(tmp_path, rel, text)  # noqa: E731
    w("tracelab/__init__.py", "def __getattr__(name):\n    from tracelab import api\n    return api\n")
    w("tracelab/errors.py", "class E(Exception):\n    pass\n")
    w("tracelab/api.py", "import tracelab.pipeline.core\n")
    w("tracelab/data/__init__.py", "")
    w("tracelab/data/grid.py", "from tracelab.errors import E\nfrom tracelab.method import model\n")  # upward
    w("tracelab/method/__init__.py", "")
    w(
        "tracelab/method/model.py",
        "from tracelab.data.grid import E\n"  # cycle data.grid <-> method.model
        "from tracelab.ingest.mcap import read\n"  # sideways
        "import numpy as np\n"
        "def f():\n"
        "    import cv2\n"  # allowed library, no comment
        "    import sklearn  # lazy: heavy\n"
        "    # lazy: both readers are heavy\n"
        "    import rosbags.rosbag1\n"
        "    from rosbags.rosbag2 import Reader\n"
        "    import json\n"  # stdlib inside a function
        "    from tracelab.errors import E\n"  # internal lazy
        "    return importlib.import_module('tracelab.session.x')\n"  # internal lazy, upward
        + "x = 1\n" * 600,  # too long
    )
    w("tracelab/ingest/__init__.py", "")
    w("tracelab/ingest/mcap.py", "from ._util import helper\nfrom tracelab.data.grid import _private\ndef read(): pass\n")
    w("tracelab/ingest/_util.py", "def helper(): pass\n")
    w("tracelab/session/__init__.py", "")
    w("tracelab/session/x.py", "from tracelab.ingest import _util\nfrom tracelab.ingest import mcap\nmcap._hidden()\n")
    w("tracelab/pipeline/__init__.py", "")
    w("tracelab/pipeline/core.py", "class Big:\n" + "    a = 1\n" * 250 + "\nclass Small:\n    pass\n")
    files = module_files(tmp_path, "tracelab")
    return tmp_path, files, collect_imports(files, "tracelab")


def test_checker_finds_cycle(fake):
    _, files, imps = fake
    # data.grid -> method.model -> ingest.mcap -> data.grid, and method.model -> session.x (via
    # import_module) -> ingest.mcap: one strongly connected component of four modules
    assert cycles(files, imps, "tracelab") == [
        ["tracelab.data.grid", "tracelab.ingest.mcap", "tracelab.method.model", "tracelab.session.x"]
    ]


def test_checker_finds_upward_and_sideways(fake):
    _, files, imps = fake
    v = upward_violations(files, imps, "tracelab")
    assert len(v) == 3, v
    assert any("tracelab.data.grid [data] imports tracelab.method.model [method] (upward)" in s for s in v)
    assert any("imports tracelab.ingest.mcap [ingest] (sideways)" in s for s in v)
    assert any("tracelab.method.model [method] imports tracelab.session.x [session] (upward)" in s for s in v)


def test_checker_finds_lazy_imports(fake):
    _, files, imps = fake
    v = lazy_violations(files, imps, "tracelab")
    assert len(v) == 4, v  # cv2 without comment, json, tracelab.errors, import_module(tracelab.session.x)
    assert any("cv2 without" in s for s in v)
    assert any("imports json inside" in s for s in v)
    assert any("imports tracelab.errors inside" in s for s in v)
    assert any("imports tracelab.session.x inside" in s for s in v)
    assert not any("sklearn" in s or "rosbags" in s or "api" in s for s in v)  # commented / the root's __getattr__


def test_checker_finds_private_names(fake):
    _, files, imps = fake
    v = private_violations(files, imps, "tracelab")
    assert len(v) == 3, v
    assert any("private name '_private' from tracelab.data.grid" in s for s in v)
    assert any("tracelab.session.x imports private module tracelab.ingest._util" in s for s in v)
    assert any("reads private tracelab.ingest.mcap._hidden" in s for s in v)
    # ``from ._util import helper`` inside tracelab.ingest is the package's own business


def test_checker_finds_sizes(fake):
    _, files, _ = fake
    v = size_violations(files, "tracelab")
    assert len(v) == 2, v
    assert any("model.py: module has 612 lines" in s for s in v)
    assert any("class Big has 251 lines" in s for s in v)
