"""The package's layering, checked on the source alone (AST only: nothing is imported).

* No import cycle between ``vsa_jax`` modules, counting imports at every level (module,
  function, ``if TYPE_CHECKING:``).
* Floors: every module sits on a floor of ``FLOORS`` and imports only modules on its own
  floor or below.
* No private name (``_name``, dunders excepted) of a ``vsa_jax`` module is used by a module
  outside its subpackage: neither ``from .mod import _name`` nor ``mod._name``. Applies to
  the package, ``benchmarks/*.py``, ``tests/*.py`` and the Python blocks of README.md
  (tests test the public API; a test may use the ``_`` helpers of another test module,
  ``from test_ilqr import _lq_case``, which are not ``vsa_jax``'s).
* No JAX internals: no ``jax._src``, no private attribute of a JAX object
  (``jitted._cache_size()``). Applies to the same files.

docs/architecture.md ("Layers") describes the same rules.
"""

from __future__ import annotations

import ast
import functools
import re
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "vsa_jax"

# Lowest floor first. A name "x.*" stands for the module or package x and everything under it;
# "vsa_jax" alone is the package root (vsa_jax/__init__.py). Names of modules that do not
# exist are skipped, so a module can be placed before it is written.
FLOORS: list[tuple[str, tuple[str, ...]]] = [
    ("foundations", ("vsa_jax.arraytypes", "vsa_jax.checks", "vsa_jax.integrators", "vsa_jax.smallmat",
                     "vsa_jax.xla_tuning", "vsa_jax.compilation", "vsa_jax.boxqp")),
    ("problem", ("vsa_jax.problem",)),
    ("solver", ("vsa_jax.ilqr.*", "vsa_jax.adjoint")),
    ("solver clients", ("vsa_jax.envelope", "vsa_jax.timing", "vsa_jax.outer", "vsa_jax.multistart",
                        "vsa_jax.distributed", "vsa_jax.orbit", "vsa_jax.mpc.*", "vsa_jax.joining", "vsa_jax.io")),
    ("models", ("vsa_jax.actuators", "vsa_jax.models.*")),
    ("tasks and learning", ("vsa_jax.tasks.*", "vsa_jax.learning.*")),
    ("plotting and experiments", ("vsa_jax.plotting.*", "vsa_jax.experiments.*")),
    ("entry points", ("vsa_jax.cli", "vsa_jax")),
]

# Private attributes of JAX objects (jitted functions, arrays, tracers) that code is tempted to use.
JAX_PRIVATE_ATTRIBUTES = frozenset({
    "_src", "_cache_size", "_clear_cache", "_cache_clear", "_cached_lower", "_infer_params", "_fun",
    "_jaxpr", "_trace", "_aval", "_value", "_npy_value", "_arrays", "_committed",
})
# Public NamedTuple API, underscored to stay clear of field names.
NAMEDTUPLE_API = frozenset({"_replace", "_asdict", "_fields", "_make", "_field_defaults"})
JAX_PACKAGES = ("jax", "jaxlib")


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _under(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


# --------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class Source:
    """One file to check: ``module`` is its dotted name inside vsa_jax, None outside it."""

    label: str  # path shown in messages
    tree: ast.Module
    module: str | None = None
    is_package: bool = False


def _package_sources() -> tuple[list[Source], list[str]]:
    """The package's modules, and the problems of the inventory (a module shadowed by a package)."""
    sources: dict[str, Source] = {}
    problems = []
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        rel = path.relative_to(ROOT)
        parts = list(rel.with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_package else parts)
        source = Source(str(rel), ast.parse(path.read_text(encoding="utf-8"), str(rel)), name, is_package)
        if name in sources:  # x.py beside x/__init__.py: Python imports the package
            shadowed = source if not is_package else sources[name]
            problems.append(f"{shadowed.label} is never imported: the package {name} shadows it (remove the file)")
            if not is_package:
                continue
        sources[name] = source
    return list(sources.values()), problems


def _readme_source() -> Source:
    """The README's Python blocks as one module, each line at its README line number (blank
    elsewhere), so the blocks share their imports as a reader of the page does."""
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    code = [""] * len(lines)
    fence = None
    for i, line in enumerate(lines):
        stripped = line.strip()
        if fence is None:
            m = re.fullmatch(r"(\s*)```\s*(python|py)\s*", line)
            if m:
                fence = len(m.group(1))
        elif stripped == "```":
            fence = None
        else:
            code[i] = line[fence:]
    return Source("README.md", ast.parse("\n".join(code), "README.md"))


@functools.cache
def _all_sources() -> tuple[tuple[Source, ...], tuple[Source, ...], tuple[str, ...]]:
    package, problems = _package_sources()
    paths = sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "tests").rglob("*.py"))
    others = [Source(str(p.relative_to(ROOT)), ast.parse(p.read_text(encoding="utf-8"), str(p))) for p in paths]
    return tuple(package), tuple(others + [_readme_source()]), tuple(problems)


# --------------------------------------------------------------------------- analysis


@dataclass
class Analysis:
    edges: dict[str, dict[str, list[tuple[int, str]]]] = field(default_factory=dict)  # importer -> target -> uses
    private: list[str] = field(default_factory=list)
    jax_internals: list[str] = field(default_factory=list)


def _relative_base(source: Source, level: int) -> str | None:
    """The package ``from .`` (level 1), ``from ..`` (level 2), ... names in ``source``."""
    if source.module is None:
        return None
    parts = source.module.split(".")
    if not source.is_package:
        parts = parts[:-1]
    if level - 1 >= len(parts):
        return None  # beyond the top-level package
    return ".".join(parts[: len(parts) - (level - 1)])


def _subpackage(module: str | None, packages: frozenset[str]) -> str | None:
    """``vsa_jax.x`` when ``module`` lies in the subpackage vsa_jax.x, else None."""
    if module is None or not _under(module, PACKAGE) or module == PACKAGE:
        return None
    top = ".".join(module.split(".")[:2])
    return top if top in packages else None


def _deepest_module(name: str, modules: frozenset[str]) -> str | None:
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _chain(node: ast.expr) -> list[str] | None:
    """``a.b.c`` as ["a", "b", "c"]; None unless it is names and attributes only."""
    names = []
    while isinstance(node, ast.Attribute):
        names.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    names.append(node.id)
    return names[::-1]


def analyse(sources: list[Source] | tuple[Source, ...], modules: frozenset[str],
            packages: frozenset[str]) -> Analysis:
    """Import edges between vsa_jax modules, private-name and JAX-internal uses of ``sources``.
    ``modules``: the names of every vsa_jax module (packages included); ``packages``: those
    that are packages."""
    result = Analysis()
    for source in sources:
        _analyse_one(source, modules, packages, result)
    return result


def _analyse_one(source: Source, modules, packages, result: Analysis) -> None:
    own_sub = _subpackage(source.module, packages)
    bound: dict[str, str] = {}  # local name -> vsa_jax module it is bound to
    jax_names: set[str] = set()  # local names bound to JAX modules or objects

    def where(node):
        return f"{source.label}:{node.lineno}"

    def edge(target, node):
        if source.module is not None and target != source.module:
            uses = result.edges.setdefault(source.module, {}).setdefault(target, [])
            use = (node.lineno, ast.unparse(node))
            if use not in uses:  # `from x import a, b`: one use
                uses.append(use)

    def private_use(owner: str, name: str, node):
        if not _is_private(name):
            return
        owner_sub = _subpackage(owner, packages)
        if owner_sub is not None and owner_sub == own_sub:
            return
        importer = source.module or source.label
        result.private.append(f"{where(node)}: {importer} uses the private name {name} of {owner} "
                              f"(`{ast.unparse(node)}`); "
                              "a private name may be used only inside its own subpackage: make it public "
                              "(and document it) or move the code that needs it")

    def private_components(module: str, node):
        parts = module.split(".")
        for i in range(1, len(parts)):
            private_use(".".join(parts[:i]), parts[i], node)

    def jax_internal(node, what: str):
        result.jax_internals.append(f"{where(node)}: {what}; JAX's private implementation changes without "
                                    "notice: use the public API")

    nodes = list(ast.walk(source.tree))
    # Imports (at every level of nesting).
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                if _under(alias.name, PACKAGE):
                    target = _deepest_module(alias.name, modules)
                    if target is not None:
                        edge(target, node)
                        bound[alias.asname or PACKAGE] = target if alias.asname else PACKAGE
                    private_components(alias.name, node)
                elif alias.name.split(".")[0] in JAX_PACKAGES:
                    jax_names.add(alias.asname or alias.name.split(".")[0])
                    if any(_is_private(p) for p in alias.name.split(".")):
                        jax_internal(node, f"`{ast.unparse(node)}` imports a private JAX module")
        elif isinstance(node, ast.ImportFrom):
            base = _relative_base(source, node.level) if node.level else ""
            if base is None:
                continue
            name = ".".join(p for p in (base, node.module or "") if p)
            if _under(name, PACKAGE):
                private_components(name, node)
                for alias in node.names:
                    sub = f"{name}.{alias.name}"
                    if sub in modules:  # `from . import io`: the submodule
                        edge(sub, node)
                        bound[alias.asname or alias.name] = sub
                    else:  # an attribute of the module `name`
                        target = _deepest_module(name, modules)
                        if target is not None:
                            edge(target, node)
                    if alias.name != "*":
                        private_use(name, alias.name, node)
            elif name.split(".")[0] in JAX_PACKAGES:
                for alias in node.names:
                    jax_names.add(alias.asname or alias.name)
                if any(_is_private(p) for p in name.split(".")) or any(_is_private(a.name) for a in node.names):
                    jax_internal(node, f"`{ast.unparse(node)}` imports from JAX's private modules")

    # Names bound to JAX objects: `f = jax.jit(g)`, `@jax.jit def f`, `@partial(jax.jit, ...) def f`.
    def from_jax(node) -> bool:
        while isinstance(node, (ast.Attribute, ast.Call, ast.Subscript)):
            node = node.func if isinstance(node, ast.Call) else node.value
        return isinstance(node, ast.Name) and node.id in jax_names

    for _ in range(2):  # twice: a name bound from a name bound from JAX
        for node in nodes:
            if isinstance(node, ast.Assign) and from_jax(node.value):
                jax_names.update(t.id for t in node.targets if isinstance(t, ast.Name))
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for dec in node.decorator_list:
                    if from_jax(dec) or (isinstance(dec, ast.Call) and any(from_jax(a) for a in dec.args)):
                        jax_names.add(node.name)

    # Attribute uses: `mod._name` on a vsa_jax module, `x._name` on a JAX object.
    attributes = [n for n in nodes if isinstance(n, ast.Attribute)]
    inner = {id(n.value) for n in attributes}
    for node in attributes:
        if _is_private(node.attr) and node.attr not in NAMEDTUPLE_API:
            if node.attr in JAX_PRIVATE_ATTRIBUTES or from_jax(node.value):
                jax_internal(node, f"`{ast.unparse(node)}` uses a private attribute of a JAX object")
        if id(node) in inner:
            continue  # part of a longer chain, looked at from its outermost attribute
        names = _chain(node)
        if names is None or names[0] not in bound:
            continue
        current = bound[names[0]]
        for attr in names[1:]:
            if f"{current}.{attr}" in modules:
                private_use(current, attr, node)
                current = f"{current}.{attr}"
                continue
            private_use(current, attr, node)
            break


# --------------------------------------------------------------------------- graph rules


def floor_of(module: str) -> int | None:
    for floor, (_, names) in enumerate(FLOORS):
        for name in names:
            if module == name or (name.endswith(".*") and _under(module, name[:-2])):
                return floor
    return None


def _floor_label(floor: int) -> str:
    return f"floor {floor}, {FLOORS[floor][0]}"


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def _shortest_path(graph, start, goal, allowed) -> list[str]:
    previous = {start: None}
    queue = deque([start])
    while queue:
        v = queue.popleft()
        if v == goal:
            break
        for w in sorted(graph.get(v, ())):
            if w in allowed and w not in previous:
                previous[w] = v
                queue.append(w)
    path = [goal]
    while path[-1] != start:
        path.append(previous[path[-1]])
    return path[::-1]


def find_cycles(edges: dict[str, dict[str, list]]) -> list[list[str]]:
    """Import cycles as paths [a, b, ..., a]: for every import inside a strongly connected
    set of modules, the shortest cycle through it (each cycle once)."""
    graph = {a: set(targets) for a, targets in edges.items()}
    cycles = {}
    for component in _strongly_connected(graph):
        if len(component) < 2:
            continue
        members = set(component)
        for a in component:
            for b in sorted(graph[a] & members):
                path = [a] + _shortest_path(graph, b, a, members)
                ring = path[:-1]
                k = ring.index(min(ring))
                ring = ring[k:] + ring[:k]
                cycles[tuple(ring)] = ring + [ring[0]]
    return [cycles[key] for key in sorted(cycles)]


def cycle_messages(analysis: Analysis, labels: dict[str, str]) -> list[str]:
    messages = []
    for cycle in find_cycles(analysis.edges):
        steps = []
        for a, b in zip(cycle, cycle[1:]):
            lines = ", ".join(str(line) for line, _ in analysis.edges[a][b])
            steps.append(f"    {labels.get(a, a)}:{lines} `{analysis.edges[a][b][0][1]}`")
        messages.append("import cycle: " + " -> ".join(cycle) + "\n" + "\n".join(steps))
    return messages


def floor_messages(analysis: Analysis, labels: dict[str, str]) -> list[str]:
    messages = []
    for importer, targets in sorted(analysis.edges.items()):
        mine = floor_of(importer)
        for target, uses in sorted(targets.items()):
            theirs = floor_of(target)
            if mine is None or theirs is None or theirs <= mine:
                continue
            for line, statement in uses:
                messages.append(f"{labels[importer]}:{line}: {importer} ({_floor_label(mine)}) imports {target} "
                                f"({_floor_label(theirs)}) in `{statement}`; a module may import only "
                                "modules on its own floor or below")
    return messages


# --------------------------------------------------------------------------- the tree's checks


def _names(sources) -> tuple[frozenset[str], frozenset[str]]:
    """(modules, packages) of the package's sources; a directory without ``__init__.py``
    is a package too (a namespace package), as it is to Python."""
    packages = {s.module for s in sources if s.is_package}
    for s in sources:
        parts = s.module.split(".")
        packages.update(".".join(parts[:n]) for n in range(1, len(parts)))
    return frozenset(packages | {s.module for s in sources}), frozenset(packages)


@functools.cache
def _tree() -> tuple[Analysis, Analysis, dict[str, str], tuple[str, ...]]:
    package, others, problems = _all_sources()
    modules, packages = _names(package)
    labels = {s.module: s.label for s in package}
    return (analyse(package, modules, packages), analyse(others, modules, packages), labels, problems)


def _fail(messages: list[str], rule: str) -> None:
    if messages:
        pytest.fail(f"{len(messages)} violation(s) of the rule: {rule}\n" + "\n".join(messages), pytrace=False)


def test_every_module_is_on_one_floor():
    _, _, labels, problems = _tree()
    messages = list(problems)
    names = [name for _, floor in FLOORS for name in floor]
    messages += [f"FLOORS names {name} more than once" for name in sorted({n for n in names if names.count(n) > 1})]
    messages += [f"{labels[module]}: {module} is on no floor: add it to FLOORS in tests/test_layering.py "
                 "(and to the Layers section of docs/architecture.md)"
                 for module in sorted(labels) if floor_of(module) is None]
    _fail(messages, "every module of vsa_jax is on exactly one floor")


def test_no_import_cycles():
    package, _, labels, _ = _tree()
    _fail(cycle_messages(package, labels), "no import cycle between vsa_jax modules (imports at any level)")


def test_modules_import_only_their_floor_or_below():
    package, _, labels, _ = _tree()
    _fail(floor_messages(package, labels), "a module imports only modules on its own floor or below")


def test_no_private_names_across_subpackages():
    package, others, _, _ = _tree()
    _fail(package.private + others.private,
          "a private name of a vsa_jax module is used only inside its own subpackage")


def test_no_jax_internals():
    package, others, _, _ = _tree()
    _fail(package.jax_internals + others.jax_internals, "no jax._src, no private attribute of a JAX object")


# --------------------------------------------------------------------------- the checker itself


def _fake(files: dict[str, str]) -> tuple[Analysis, dict[str, str]]:
    """Analyse a made-up package: {"vsa_jax/x.py": source, ...}."""
    sources = []
    for label, text in files.items():
        parts = label[:-3].split("/")
        is_package = parts[-1] == "__init__"
        module = ".".join(parts[:-1] if is_package else parts)
        sources.append(Source(label, ast.parse(text), module, is_package))
    return analyse(sources, *_names(sources)), {s.module: s.label for s in sources}


def test_imports_resolve_to_modules_at_every_level():
    analysis, _ = _fake({
        "vsa_jax/__init__.py": "from . import io\nfrom .ilqr import solve\n",
        "vsa_jax/io.py": "def f():\n    from . import __version__\n",
        "vsa_jax/ilqr/__init__.py": "from .core import solve\nfrom . import core\n",
        "vsa_jax/ilqr/core.py": "import vsa_jax.io as vio\nfrom .. import io\nfrom ..ilqr import helper\n",
        "vsa_jax/ilqr/helper.py": "",
        "vsa_jax/learning/sub.py": "from ..ilqr import solve\nfrom ...vsa_jax import x\n",
    })
    edges = {a: sorted(b) for a, b in analysis.edges.items()}
    assert edges == {
        "vsa_jax": ["vsa_jax.ilqr", "vsa_jax.io"],
        "vsa_jax.io": ["vsa_jax"],
        "vsa_jax.ilqr": ["vsa_jax.ilqr.core"],
        "vsa_jax.ilqr.core": ["vsa_jax.ilqr.helper", "vsa_jax.io"],
        "vsa_jax.learning.sub": ["vsa_jax.ilqr"],
    }


def test_cycles_are_reported_as_paths():
    analysis, labels = _fake({
        "vsa_jax/__init__.py": "from . import io\n",
        "vsa_jax/io.py": "def f():\n    from . import __version__\n    from .a import b\n",
        "vsa_jax/a.py": "from . import io\n",
        "vsa_jax/c.py": "from . import io\n",
    })
    assert find_cycles(analysis.edges) == [["vsa_jax", "vsa_jax.io", "vsa_jax"],
                                           ["vsa_jax.a", "vsa_jax.io", "vsa_jax.a"]]
    message = cycle_messages(analysis, labels)[0]
    assert "vsa_jax -> vsa_jax.io -> vsa_jax" in message and "vsa_jax/io.py:2 `from . import __version__`" in message


def test_floor_violations_name_the_line():
    analysis, labels = _fake({
        "vsa_jax/io.py": "x = 1\n\ndef version():\n    from . import __version__\n",
        "vsa_jax/models/arm.py": "from ..problem import Phase\nfrom .. import ilqr\n",
        "vsa_jax/problem.py": "", "vsa_jax/ilqr.py": "", "vsa_jax/__init__.py": "",
    })
    messages = floor_messages(analysis, labels)
    assert len(messages) == 1 and messages[0].startswith("vsa_jax/io.py:4: vsa_jax.io (floor 3, solver clients) "
                                                         "imports vsa_jax (floor 7, entry points)")
    assert floor_of("vsa_jax.ilqr.backward") == floor_of("vsa_jax.ilqr") == 2
    assert floor_of("vsa_jax.models") == floor_of("vsa_jax.models.acrobot") == 4
    assert floor_of("vsa_jax.ilqrx") is None


def test_private_names_stay_inside_their_subpackage():
    analysis, _ = _fake({
        "vsa_jax/ilqr/__init__.py": "from .core import _helper\n",
        "vsa_jax/ilqr/core.py": "from . import _impl\n_helper = 1\n",
        "vsa_jax/ilqr/_impl.py": "",
        "vsa_jax/adjoint.py": ("from . import ilqr\nimport vsa_jax.ilqr.core as c\nfrom . import __version__\n"
                               "ilqr._step\nilqr.core._helper\nc._helper\nilqr.__name__\nsol._replace()\n"),
        "vsa_jax/experiments/x.py": "from ..ilqr._impl import f\nfrom vsa_jax.ilqr import _impl\n",
        "vsa_jax/__init__.py": "",
    })
    uses = [m.split(": ")[0] + " " + m.split("private name ")[1].split(" (")[0] for m in analysis.private]
    assert sorted(uses) == sorted([
        "vsa_jax/adjoint.py:4 _step of vsa_jax.ilqr", "vsa_jax/adjoint.py:5 _helper of vsa_jax.ilqr.core",
        "vsa_jax/adjoint.py:6 _helper of vsa_jax.ilqr.core", "vsa_jax/experiments/x.py:1 _impl of vsa_jax.ilqr",
        "vsa_jax/experiments/x.py:2 _impl of vsa_jax.ilqr",
    ])


def test_files_outside_the_package_use_only_its_public_names():
    package = {"vsa_jax/__init__.py": "", "vsa_jax/mpc.py": "_zero = 1\n", "vsa_jax/learning/__init__.py": "",
               "vsa_jax/learning/lr.py": "_jit = 1\n"}
    sources = []
    for label, text in package.items():
        parts = label[:-3].split("/")
        is_package = parts[-1] == "__init__"
        sources.append(Source(label, ast.parse(text), ".".join(parts[:-1] if is_package else parts), is_package))
    test = Source("tests/test_x.py", ast.parse(
        "from test_ilqr import _lq_case\nimport finite_differences as fd\nfd._step\n"
        "from vsa_jax import mpc\nfrom vsa_jax.learning import lr\nmpc._zero\nlr._jit\nmpc.feedback\n"
        "from vsa_jax.mpc import _zero\n"))
    analysis = analyse([test], *_names(sources))
    lines = sorted(int(m.split(":")[1]) for m in analysis.private)
    assert lines == [6, 7, 9]  # vsa_jax's private names; another test module's helpers are allowed


def test_jax_internals_are_found():
    analysis, _ = _fake({"vsa_jax/a.py": (
        "import jax\nfrom functools import partial\nfrom jax import lax\n"
        "def f():\n    from jax._src import core\n"
        "g = jax.jit(f)\ng._cache_size()\nlax._private\njax.numpy.zeros(3)._value\n"
        "@partial(jax.jit, static_argnums=0)\ndef h(x):\n    return x\nh._fun\n"
        "sol = g(1)\nsol._replace(x=1)\nother._lock\n")})
    lines = sorted(int(m.split(":")[1]) for m in analysis.jax_internals)
    assert lines == [5, 7, 8, 9, 13]
