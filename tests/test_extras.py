"""Core dependencies and extras: the control service runs without the extras, a feature used without its
extra says what to install, and pyproject.toml agrees with the import graph and the tree.

The control-only checks run the real commands in a subprocess in which every module of an extra is made
unimportable (a sys.meta_path finder installed by a sitecustomize.py on PYTHONPATH), as on a machine
where only the core was installed.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rtctl.protocol.extras import EXTRAS, INCLUDES, MissingExtra, missing_modules, require_extra

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("rtctl", "safety", "perception", "speech")
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())

# third-party modules of the core -> the distribution in [project] dependencies that installs them
CORE = {
    "numpy": "numpy",
    "scipy": "scipy",
    "pydantic": "pydantic",
    "annotated_types": "pydantic",  # pydantic's own dependency, imported for its constraint types
    "rtde_control": "ur-rtde",
    "rtde_receive": "ur-rtde",
    "rtde_io": "ur-rtde",
    "dashboard_client": "ur-rtde",
    "ruckig": "ruckig",
    "filterpy": "filterpy",
    "transitions": "transitions",
    "zenoh": "eclipse-zenoh",
}
EXTRA_MODULES = sorted({m for table in EXTRAS.values() for m in table})
# what the control service, its consoles and the simulator are: every module these reach must import
CONTROL_COMMANDS = ("run", "console", "send", "sim", "config", "audit", "credentials", "router", "register")

BLOCKER = f"""
import sys

_NOT_INSTALLED = {set(EXTRA_MODULES)!r}


class _NotInstalled:
    \"\"\"An install with the core only: the extras' modules are not found.\"\"\"

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name.partition(".")[0] in _NOT_INSTALLED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, _NotInstalled)
"""


def _name(requirement: str) -> str:
    """The normalised distribution name of a requirement string ("torch==2.13.0" -> "torch")."""
    return re.split(r"[\[<>=!~; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def _imports(path: Path) -> list[tuple[str, int]]:
    """(absolute module name, level 0) for every import of ``path``, function bodies included."""
    package = path.relative_to(REPO).parent.parts
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            module = ".".join([*base, *([node.module] if node.module else [])])
            found += [module, *(f"{module}.{a.name}" for a in node.names)]
    return found


def _source(module: str) -> Path | None:
    p = REPO.joinpath(*module.split("."))
    for candidate in (p.with_suffix(".py"), p / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _project_closure(starts) -> set[str]:
    """Every project module reachable from ``starts`` through any import statement (static, generous)."""
    seen: set[str] = set()
    stack = list(starts)
    while stack:
        module = stack.pop()
        if module in seen or module.partition(".")[0] not in PACKAGES or _source(module) is None:
            continue
        seen.add(module)
        stack += _imports(_source(module))
    return seen


def _third_party(modules) -> set[str]:
    tops = {i.partition(".")[0] for m in modules for i in _imports(_source(m))}
    return {t for t in tops if t not in sys.stdlib_module_names and t not in PACKAGES and t != "__future__"}


def test_pyproject_extras_name_the_distributions_of_the_table():
    extras = PYPROJECT["project"]["optional-dependencies"]
    for extra, table in EXTRAS.items():
        listed = {_name(r) for r in extras[extra] if not r.startswith("rtctl[")}
        assert listed == {d.lower() for d in table.values()}, extra
        included = {e for r in extras[extra] if r.startswith("rtctl[") for e in r[6:-1].split(",")}
        assert included == set(INCLUDES.get(extra, ())), extra
    assert extras["all"] == [f"rtctl[{','.join(EXTRAS)}]"]
    assert set(extras) == {*EXTRAS, "all", "test"}
    assert {_name(r) for r in PYPROJECT["project"]["dependencies"]} == set(CORE.values())
    assert "torch==2.13.0" in extras["speech"]  # exact: a looser pin pulls a CUDA build


def test_every_third_party_import_is_core_or_in_an_extra():
    everything = {
        p.relative_to(REPO).with_suffix("").as_posix().replace("/", ".")
        for pkg in PACKAGES
        for p in (REPO / pkg).rglob("*.py")
    }
    unknown = _third_party(everything) - set(CORE) - set(EXTRA_MODULES)
    assert not unknown, f"imported but neither core nor in an extra (rtctl/protocol/extras.py): {unknown}"


def test_the_control_commands_reach_only_core_modules():
    """Statically, through every import of every function: `rtctl run` and the consoles need no extra."""
    reached = _project_closure(f"rtctl.cli.{c}" for c in CONTROL_COMMANDS)
    assert (
        "rtctl.service" in reached and "safety.supervision" in reached and "perception.breathing" in reached
    )
    assert _third_party(reached) <= set(CORE), _third_party(reached) - set(CORE)


def test_wheel_packages_are_the_tree_and_carry_the_shipped_config():
    setuptools = PYPROJECT["tool"]["setuptools"]
    tree = {
        ".".join(d.relative_to(REPO).parts)
        for pkg in PACKAGES
        for d in [REPO / pkg, *(REPO / pkg).rglob("*")]
        if d.is_dir() and d.name.isidentifier() and d.name != "__pycache__"
    }
    shipped = {p for p in setuptools["packages"] if p.startswith("rtctl._shipped_config")}
    assert set(setuptools["packages"]) - shipped == tree
    assert setuptools["package-dir"] == {"rtctl._shipped_config": "config"}
    data = setuptools["package-data"]
    from rtctl.config import SHIPPED_CONFIGS

    for path in SHIPPED_CONFIGS:
        assert path.name in data["rtctl._shipped_config"]
    assert not any("*" in pattern for pattern in data["rtctl._shipped_config"])  # never credentials.toml


def test_require_extra_names_the_feature_and_the_install_command(monkeypatch):
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None if name == "torch" else object())
    assert missing_modules("speech") == ["torch"]
    with pytest.raises(
        MissingExtra, match=r"speech recognition needs the optional speech .*torch.*rtctl\[speech\]"
    ):
        require_extra("speech recognition", "speech")
    require_extra("a chart", "camera")  # present: no error
    with pytest.raises(KeyError, match="no extra"):
        missing_modules("nosuch")


@pytest.fixture(scope="module")
def control_only(tmp_path_factory):
    """Run ``rtctl ...`` or ``python -c`` as on a core-only install; returns a runner."""
    site = tmp_path_factory.mktemp("control-only")
    (site / "sitecustomize.py").write_text(BLOCKER)
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")]))
    )

    def run(*args: str, code: str | None = None) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "rtctl.cli", *args]
        return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=site, timeout=120)

    return run


def test_the_blocker_takes_effect(control_only):
    done = control_only(code="import torch")
    assert done.returncode == 1 and "No module named 'torch'" in done.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["run", "--help"],
        ["sim", "--help"],
        ["console", "--help"],
        ["send", "--help"],
        ["recognize", "--help"],
        ["config", "--section", "loop"],
    ],
)
def test_control_commands_run_without_the_extras(control_only, args):
    done = control_only(*args)
    assert done.returncode == 0, done.stderr[-2000:]


def test_service_modules_import_without_the_extras(control_only):
    modules = sorted(_project_closure(f"rtctl.cli.{c}" for c in CONTROL_COMMANDS))
    code = "import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules)
    code += f"leaked = sorted(set(sys.modules) & {set(EXTRA_MODULES)!r})\nassert not leaked, leaked\n"
    code += "from rtctl.config import load_config\nload_config()\nprint('ok')\n"
    done = control_only(code=code)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


@pytest.mark.parametrize(
    "args,extra",
    [
        (["recognize", "x.wav"], "speech"),
        (["listen"], "speech"),
        (["images", "phantom"], "imaging"),
        (["track", "--simulated"], "camera"),
        (["ar"], "ar"),
        (["bench", "speech"], "speech"),
    ],
)
def test_a_feature_without_its_extra_says_what_to_install(control_only, args, extra):
    done = control_only(*args)
    assert done.returncode == 2, (done.stdout, done.stderr[-2000:])
    assert "Traceback" not in done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1, line
    assert line.startswith(
        f"rtctl {' '.join(args[:2] if args[0] == 'bench' else args[:1])} needs the optional"
    )
    assert f"pip install 'rtctl[{extra}]'" in line


def test_the_extras_check_finds_the_subcommand_whose_arguments_take_command(monkeypatch):
    """`rtctl send ROLE WORDS...` parses its words into args.command: the check must still run, by name."""
    import rtctl.cli.send
    from rtctl.cli.__main__ import main

    seen = []
    monkeypatch.setattr(rtctl.cli.send, "run", lambda args: seen.append(args.command) or 0)
    assert main(["send", "safety", "reset"]) == 0
    assert seen == [["reset"]]


def test_a_wheel_carries_the_shipped_config_and_reads_it_there(tmp_path):
    """A non-editable install: the wheel holds config/ as rtctl/_shipped_config, and the loader reads it."""
    import shutil
    import zipfile

    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "credentials.toml", "secrets")
    for name in (*PACKAGES, "config"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    (src / "config" / "credentials.toml").write_text("# a secret that must stay out of the wheel\n")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    built = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            ".",
        ],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = tmp_path.glob("rtctl-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        z.extractall(tmp_path / "site")
    for path in ("default.toml", "simulator.toml", "training.toml", "plans/demo_plan.toml"):
        assert f"rtctl/_shipped_config/{path}" in names, path
    assert not any(n.endswith("credentials.toml") for n in names)
    assert "perception/ar/static/index.html" in names and "speech/weights/embedding_classifier.pt" in names
    code = (
        "from rtctl.config import CONFIG_DIR, load_config\n"
        "cfg = load_config()\n"
        "print(CONFIG_DIR, cfg.simulator.realtime_priority, cfg.speech.training.recognizer_steps,\n"
        "      cfg.loop.cpu_affinity)"
    )
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "site"))
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    config_dir, *values = done.stdout.split()
    assert Path(config_dir) == tmp_path / "site" / "rtctl" / "_shipped_config"
    assert values == ["70", "8500", "1"]
