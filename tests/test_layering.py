"""The floors of the import graph, read from the source (ast), function-body imports included.

- ``rtctl/protocol`` imports no other project module: every package can build on it.
- safety, perception and speech take from rtctl only ``rtctl.protocol``.
- No import cycle between the packages rtctl (its protocol floor aside), safety, perception and speech,
  counting the module-top imports of library modules.
- The real path imports nothing from the simulation (``perception.synthetic``): only the simulation itself,
  the programs (rtctl/cli, rtctl/bench) and the modules that drive a simulated session may.
- No import cycle between modules either, counting every import that runs (module top and function
  bodies): a deferred import is there for start-up time or an optional extra, never to dodge a cycle.
  Annotations under ``TYPE_CHECKING`` never run and are not counted.
- ``speech.training`` (corpora, noise, training, threshold sweeps) is offline only: outside it, only the
  programs (rtctl/cli, rtctl/bench, the demo service that synthesises its operator's speech) import it.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("rtctl", "safety", "perception", "speech")
FLOOR = "rtctl.protocol"

# programs still inside the library packages (`python -m speech.training.sweep`, offline threshold tuning):
# they may reach rtctl
PROGRAMS = (
    "speech/training/real_sweep.py",
    "speech/training/sweep.py",
)
TRAINING = "speech.training"
# programs outside speech/training that may import it
TRAINING_USERS = ("rtctl/cli/", "rtctl/bench/", "rtctl/demo_service.py")
# library modules that still reach above the floor: (module, what it imports); the root Config in
# annotations, tracking's thread promotion
REACHING_UP = (
    ("perception/tracking.py", "rtctl.rt_threads"),
    ("safety/reactions.py", "rtctl.config"),
    ("safety/supervision.py", "rtctl.config"),
)

SYNTHETIC = "perception.synthetic"
# library modules that run a simulated session, so they build the simulated patient and rig: the demo's
# service and the desk deployment of the benchmarks and tests
SIMULATION_DRIVERS = (
    "rtctl/demo_service.py",
    "rtctl/service_process.py",
)


def _modules() -> dict[str, Path]:
    return {p.relative_to(REPO).as_posix(): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _imports(path: Path, *, annotations: bool = True, names: bool = False) -> list[tuple[str, bool]]:
    """(imported module, at module top and run at import time) for every import statement of ``path``.

    ``annotations=False`` leaves out the imports under ``TYPE_CHECKING`` (they never run); ``names=True``
    also gives ``a.b`` for ``from a import b`` (a module when b is a submodule)."""
    found: list[tuple[str, bool]] = []
    package = path.relative_to(REPO).parent.parts

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.If) and ast.unparse(child.test).endswith("TYPE_CHECKING"):
                if not annotations:
                    continue
                inner = False
            if isinstance(child, ast.Import):
                found.extend((a.name, top) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = package[: len(package) - child.level + 1] if child.level else ()
                module = ".".join([*base, *([child.module] if child.module else [])])
                found.append((module, top))
                if names:
                    found.extend((f"{module}.{a.name}", top) for a in child.names)
            visit(child, inner)

    visit(ast.parse(path.read_text(), str(path)), True)
    return found


def _in(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _breaches() -> set[tuple[str, str]]:
    """(module, import) pairs that break the floor rules, before any exception."""
    out = set()
    for name, path in _modules().items():
        for module, _ in _imports(path):
            if _in(module, FLOOR):
                continue
            if name.startswith("rtctl/protocol/") and module.split(".")[0] in PACKAGES:
                out.add((name, module))
            elif not name.startswith("rtctl/") and _in(module, "rtctl"):
                out.add((name, module))
    return out


def test_floor_rules_hold_and_the_exceptions_still_apply():
    breaches = _breaches()
    allowed = {(m, i) for m, i in breaches if m in PROGRAMS} | set(REACHING_UP)
    assert not sorted(breaches - allowed), f"imports that break the floor rules: {sorted(breaches - allowed)}"
    modules = _modules()
    gone = [p for p in PROGRAMS if p not in modules]
    assert not gone, f"no longer there, drop from PROGRAMS: {gone}"
    breaching = {m for m, _ in breaches}
    within = [p for p in PROGRAMS if p not in breaching]
    assert not within, f"within the floor rules now, drop from PROGRAMS: {within}"
    unneeded = sorted(set(REACHING_UP) - breaches)
    assert not unneeded, f"no longer reaching up, drop from REACHING_UP: {unneeded}"


def test_only_programs_import_speech_training():
    offenders = sorted(
        (name, module)
        for name, path in _modules().items()
        if not name.startswith("speech/training/") and not name.startswith(TRAINING_USERS)
        for module, _ in _imports(path)
        if _in(module, TRAINING)
    )
    assert not offenders, f"runtime modules that import the offline {TRAINING}: {offenders}"
    users = {name for name, path in _modules().items() if any(_in(m, TRAINING) for m, _ in _imports(path))}
    unused = [u for u in TRAINING_USERS if not any(n.startswith(u) for n in users)]
    assert not unused, f"no longer importing {TRAINING}, drop from TRAINING_USERS: {unused}"


def _package(module: str) -> str:
    return "rtctl.protocol" if _in(module, FLOOR) else module.split(".")[0]


def test_no_cycle_between_packages():
    edges: dict[str, set[str]] = {p: set() for p in PACKAGES}
    for name, path in _modules().items():
        if name in PROGRAMS:
            continue
        src = _package(name.removesuffix(".py").replace("/", "."))
        for module, top in _imports(path):
            dst = _package(module)
            if top and src in edges and dst in edges and dst != src:
                edges[src].add(dst)

    def reaches(a: str, b: str, seen: set[str]) -> bool:
        return any(n == b or (n not in seen and reaches(n, b, seen | {n})) for n in edges[a])

    cycles = sorted(p for p in PACKAGES if reaches(p, p, set()))
    assert not cycles, f"packages on an import cycle: {cycles} (edges {edges})"


def test_real_path_imports_nothing_from_the_simulation():
    may = ("perception/synthetic/", "rtctl/cli/", "rtctl/bench/")
    importers = {
        name
        for name, path in _modules().items()
        if any(_in(module, SYNTHETIC) for module, _ in _imports(path))
    }
    breaches = sorted(
        n for n in importers if not n.startswith(may) and n not in PROGRAMS and n not in SIMULATION_DRIVERS
    )
    assert not breaches, f"real-path modules importing {SYNTHETIC}: {breaches}"
    unneeded = sorted(set(SIMULATION_DRIVERS) - importers)
    assert not unneeded, f"no longer importing {SYNTHETIC}, drop from SIMULATION_DRIVERS: {unneeded}"


def test_offline_speech_modules_import_the_project_at_module_top():
    # speech.training is loaded only by programs that need all of it (training, benchmarks), so no
    # start-up time or optional extra is saved by deferring a project import there; third-party ones
    # (torch, scipy) may still wait for the function that needs them
    inside = sorted(
        (name, module)
        for name, path in _modules().items()
        if name.startswith("speech/training/") and name not in PROGRAMS
        for module, top in _imports(path)
        if not top and module.split(".")[0] in PACKAGES
    )
    assert not inside, f"project imports inside functions of {TRAINING}: {inside}"


def test_no_import_cycle_between_modules():
    names = {
        n.removesuffix(".py").removesuffix("/__init__").replace("/", "."): p for n, p in _modules().items()
    }
    edges: dict[str, set[str]] = {}
    for name, path in names.items():
        for module, _ in _imports(path, annotations=False, names=True):  # every import that runs
            while module and module not in names:  # a name inside a module: the module
                module = module.rpartition(".")[0]
            # a package's __init__ run for one of its modules is no edge back to the module
            if module and module != name and not name.startswith(module + "."):
                edges.setdefault(name, set()).add(module)

    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def strongly_connected(v: str) -> None:  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges.get(v, ()):
            if w not in index:
                strongly_connected(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in names:
        if v not in index:
            strongly_connected(v)
    assert not cycles, f"modules on an import cycle (counting function-body imports): {cycles}"
