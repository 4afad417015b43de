"""teleview as a package: the declared dependencies are the imports, optional parts name their extra, the
command line has --version and --log-level, the wheel carries three.js and the C RTP gate, and a wheel installed
into a fresh venv runs the demo and serves the immersive page's three.js from the installed package."""

from __future__ import annotations

import ast
import importlib.metadata
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest
import typer
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from typer.testing import CliRunner

import teleview
from teleview.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"
VENDOR = ROOT / "src" / "teleview" / "console" / "static" / "immersive" / "vendor"

#: import names of declared distributions that are not installed here (so importlib.metadata cannot say);
#: an installed distribution's import names always come from its own metadata
NOT_INSTALLED_IMPORTS = {
    "opencv-python-headless": {"cv2"},  # this venv may still hold the contrib build, which also provides cv2
    "cupy-cuda12x": {"cupy", "cupyx"},
}


# -- declared dependencies equal the imports --------------------------------------------------------------------
def third_party_imports(src: Path) -> dict[str, set[str]]:
    """Every absolute import under ``src`` outside the standard library and teleview: top-level module -> the
    files importing it (imports inside functions included: a command's lazy import is still a dependency)."""
    found: dict[str, set[str]] = {}
    for path in sorted(src.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.partition(".")[0]
                if top not in sys.stdlib_module_names and top != "teleview":
                    found.setdefault(top, set()).add(str(path.relative_to(src)))
    return found


def import_names(dist: str, provided: dict[str, list[str]]) -> set[str]:
    """The top-level modules distribution ``dist`` provides (``provided``: packages_distributions())."""
    names = {m for m, dists in provided.items() if dist in {canonicalize_name(d) for d in dists}}
    if not names:
        names = NOT_INSTALLED_IMPORTS.get(dist, set())
    return names


def dependency_problems(
    pyproject: dict, imports: dict[str, set[str]], provided: dict[str, list[str]]
) -> list[str]:
    """What differs between the declared dependencies and the imports: an import no declared distribution
    provides, a core dependency nothing imports, a declared distribution whose import names are unknown."""
    project = pyproject["project"]
    core = [canonicalize_name(Requirement(r).name) for r in project["dependencies"]]
    extras = {
        name: [canonicalize_name(Requirement(r).name) for r in reqs]
        for name, reqs in project.get("optional-dependencies", {}).items()
        if name != "dev"  # the test tools: never imported by src/
    }
    problems = []
    declared: dict[str, str] = {}  # import name -> "core" or the extra that provides it
    for where, dists in [("core", core), *extras.items()]:
        for dist in dists:
            names = import_names(dist, provided)
            if not names:
                problems.append(f"{dist} ({where}): not installed here and its import names are unknown")
            for name in names:
                declared.setdefault(name, where)
    for name, files in sorted(imports.items()):
        if name not in declared:
            dists = ", ".join(provided.get(name, [])) or "no installed distribution"
            problems.append(f"{name} is imported ({', '.join(sorted(files)[:3])}) but not declared ({dists})")
    for dist in core:
        if not import_names(dist, provided) & set(imports):
            problems.append(f"{dist} is a declared dependency that src/ never imports")
    return problems


def test_declared_dependencies_equal_the_imports():
    pyproject = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))
    problems = dependency_problems(
        pyproject, third_party_imports(ROOT / "src"), importlib.metadata.packages_distributions()
    )
    assert problems == []


def test_the_dependency_check_finds_undeclared_and_unused(tmp_path):
    """The check above, on a made-up package: its one undeclared import and its one unused dependency."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("import numpy\n\ndef f():\n    import yaml.constructor\n")
    pyproject = {"project": {"dependencies": ["numpy>=2", "tomli-w>=1"]}}
    provided = {"numpy": ["numpy"], "yaml": ["PyYAML"], "tomli_w": ["tomli_w"]}
    problems = dependency_problems(pyproject, third_party_imports(tmp_path), provided)
    assert problems == [
        "yaml is imported (pkg/a.py) but not declared (PyYAML)",
        "tomli-w is a declared dependency that src/ never imports",
    ]


def test_every_optional_module_is_an_extra_and_imported_only_where_used():
    """Each module of cli.main.EXTRAS is what its extra installs, and src/ imports it only inside functions, so
    the core imports and runs without it."""
    project = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]
    provided = importlib.metadata.packages_distributions()
    for module, extra in cli_main.EXTRAS.items():
        dists = [canonicalize_name(Requirement(r).name) for r in project["optional-dependencies"][extra]]
        assert any(module in import_names(d, provided) for d in dists), (module, extra)
        assert not any(
            module in import_names(canonicalize_name(Requirement(r).name), provided)
            for r in project["dependencies"]
        ), f"{module} is in the core dependencies too"
    optional = set(cli_main.EXTRAS) | {"cupy", "cupyx"}
    for path in sorted((ROOT / "src").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in tree.body:  # module level only; functions may import what their command needs
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not {n.partition(".")[0] for n in names} & optional, f"{path}: {ast.unparse(node)}"


# -- the command line --------------------------------------------------------------------------------------------
def test_version_prints_the_package_version():
    r = CliRunner().invoke(cli_main.app, ["--version"])
    assert r.exit_code == 0 and r.output == f"teleview {teleview.__version__}\n"
    pyproject = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))
    assert "version" in pyproject["project"]["dynamic"]  # written once, in teleview/__init__.py


@pytest.fixture
def teleview_logger(monkeypatch):
    monkeypatch.setenv(
        "TELEVIEW_LOG_LEVEL", "warning"
    )  # the callback sets it for child processes: restored after
    logger = logging.getLogger("teleview")
    handlers, level = list(logger.handlers), logger.level
    yield logger
    logger.handlers[:] = handlers
    logger.setLevel(level)


def test_log_level_configures_teleview_logging_once(teleview_logger, capsys):
    for argv in (["--log-level", "debug", "rig", "--help"], ["--log-level", "INFO", "rig", "--help"]):
        r = CliRunner().invoke(cli_main.app, argv)
        assert r.exit_code == 0, r.output
    assert teleview_logger.level == logging.INFO
    assert os.environ["TELEVIEW_LOG_LEVEL"] == "info"
    assert len([h for h in teleview_logger.handlers if isinstance(h, cli_main._StderrHandler)]) == 1
    logging.getLogger("teleview.transport.test").debug("not shown")
    logging.getLogger("teleview.transport.test").info("shown")
    assert capsys.readouterr().err == "info: teleview.transport.test: shown\n"


def test_log_level_rejects_an_unknown_level(teleview_logger):
    r = CliRunner().invoke(cli_main.app, ["--log-level", "loud", "rig", "--help"])
    assert r.exit_code == 2 and "'loud' is not one of" in r.output


def _app_raising(exc: BaseException) -> typer.Typer:
    app = typer.Typer(cls=cli_main.TeleviewGroup)

    @app.command()
    def a():
        raise exc

    @app.command()
    def b():
        pass

    return app


@pytest.mark.parametrize(
    "module, extra",
    [("pycolmap", "calib"), ("rerun", "rerun"), ("rerun.blueprint", "rerun")],
)
def test_a_missing_extra_is_one_line_naming_it(module, extra):
    exc = ModuleNotFoundError(f"No module named '{module}'", name=module)
    r = CliRunner().invoke(_app_raising(exc), ["a"])
    assert r.exit_code == 2
    assert r.stderr == (
        f"error: this needs teleview's optional part '{extra}' ({module} is not installed): "
        f"pip install 'teleview[{extra}]'\n"
    )


def test_pandas_missing_pyarrow_names_the_parquet_extra():
    try:
        try:
            import pyarrow_is_not_here  # noqa: F401
        except ModuleNotFoundError as inner:
            inner.name = "pyarrow"
            raise ImportError("Missing optional dependency 'pyarrow'.") from inner
    except ImportError as exc:
        assert cli_main.missing_extra(exc) == ("pyarrow", "parquet")


def test_a_missing_core_module_stays_a_bug():
    assert cli_main.missing_extra(ModuleNotFoundError("x", name="numpy")) is None
    assert cli_main.missing_extra(ValueError("rerun")) is None


# -- the C RTP gate's notice -------------------------------------------------------------------------------------
def test_python_gate_notice_is_one_line_once(monkeypatch, caplog):
    pytest.importorskip("gi")
    from teleview.transport import gst, guard

    monkeypatch.setattr(gst, "element_available", lambda name: False)
    monkeypatch.setattr(guard, "_noticed", type(guard._noticed)())
    with caplog.at_level(logging.WARNING, logger="teleview.transport.guard"):
        guard._notice_python_gate()
        guard._notice_python_gate()
    assert [r.getMessage() for r in caplog.records] == [guard.NATIVE_MISSING]
    assert "\n" not in guard.NATIVE_MISSING and "make native" in guard.NATIVE_MISSING

    caplog.clear()
    monkeypatch.setattr(gst, "element_available", lambda name: True)
    monkeypatch.setattr(guard, "_noticed", type(guard._noticed)())
    guard._notice_python_gate()
    assert caplog.records == []


# -- three.js inside the package ---------------------------------------------------------------------------------
def test_vendored_three_js_is_the_pinned_release_with_its_licence():
    three = (VENDOR / "three.module.js").read_text(encoding="utf-8")
    pinned = json.loads((ROOT / "package.json").read_text())["dependencies"]["three"]  # "0.170.0"
    assert re.search(r"const REVISION = '(\d+)'", three).group(1) == pinned.split(".")[1]
    licence = (VENDOR / "three.LICENSE").read_text(encoding="utf-8")
    assert licence.startswith("The MIT License") and "three.js authors" in licence
    node = ROOT / "node_modules" / "three" / "build" / "three.module.js"
    if node.is_file():  # after `make node`: the copy is the installed release, byte for byte
        assert node.read_bytes() == (VENDOR / "three.module.js").read_bytes()


def test_three_js_comes_from_the_package_without_node_modules(monkeypatch, tmp_path):
    from teleview.console import immersive_app

    monkeypatch.setenv("TELEVIEW_NODE_MODULES", str(tmp_path))
    assert immersive_app._three_module() == tmp_path / "three" / "build" / "three.module.js"
    monkeypatch.delenv("TELEVIEW_NODE_MODULES")
    monkeypatch.setattr(immersive_app, "__file__", str(tmp_path / "a" / "b" / "c" / "immersive_app.py"))
    assert immersive_app._three_module() == immersive_app.VENDORED_THREE_MODULE
    assert immersive_app.VENDORED_THREE_MODULE.is_file()


# -- the wheel, installed in a fresh venv ------------------------------------------------------------------------
def _source_copy(dest: Path) -> Path:
    """The working tree's files (tracked and new, not ignored ones) copied to ``dest``: a build there leaves no
    build/ or egg-info in the repository."""
    listed = (
        subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True, check=True
        )
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file() and not rel.startswith(("node_modules/", "tests/", "benchmarks/", "docs/")):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def _native_buildable() -> bool:
    modules = ["gstreamer-1.0", "gstreamer-base-1.0", "gstreamer-net-1.0", "gio-2.0"]
    return (
        shutil.which("pkg-config") is not None
        and subprocess.run(["pkg-config", "--exists", *modules], check=False).returncode == 0
    )


SERVE_THREE = textwrap.dedent(
    """
    import asyncio, json, sys, urllib.request
    import teleview
    from teleview.console import immersive_app
    from teleview.transport.gst import element_available, NATIVE_DIR

    async def main():
        server = immersive_app.make_immersive(width=96, height=54, rate_hz=20, port=0)
        url = await server.start()
        try:
            loop = asyncio.get_running_loop()
            body = await loop.run_in_executor(
                None, lambda: urllib.request.urlopen(url + "static/vendor/three.module.js", timeout=30).read())
        finally:
            await server.stop()
        return body

    body = asyncio.run(main())
    print(json.dumps({
        "teleview": teleview.__file__,
        "three": str(immersive_app.THREE_MODULE),
        "served_is_installed_copy": body == immersive_app.THREE_MODULE.read_bytes(),
        "served_bytes": len(body),
        "native_gate": element_available("tvrtpguard"),
        "native_dir": str(NATIVE_DIR),
    }))
    """
)


@pytest.mark.slow
def test_wheel_installs_in_a_fresh_venv_and_runs_the_demo(tmp_path):
    source = _source_copy(tmp_path / "source")
    wheels = tmp_path / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(source),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            wheels,
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = wheels.glob("teleview-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for inside in (
        "teleview/console/static/index.html",
        "teleview/console/static/common/wire.js",
        "teleview/console/static/immersive/immersive.js",
        "teleview/console/static/immersive/vendor/three.module.js",
        "teleview/console/static/immersive/vendor/three.LICENSE",
    ):
        assert inside in names
    native = "teleview/transport/native/libgsttvrtpguard.so"
    assert (native in names) == _native_buildable()
    assert wheel.name.startswith(f"teleview-{teleview.__version__}-")

    venv = tmp_path / "fresh"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True, timeout=120)
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", "--no-index", wheel],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # the dependencies: this venv's, already installed (after the install, so pip never sees them as its own)
    purelib = Path(
        subprocess.check_output(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], text=True
        ).strip()
    )
    (purelib / "zz_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")

    env = {
        k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TELEVIEW_NODE_MODULES", "VIRTUAL_ENV")
    }
    run = dict(cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    r = subprocess.run([venv / "bin" / "teleview", "--version"], **run)
    assert r.returncode == 0 and r.stdout == f"teleview {teleview.__version__}\n", r.stderr
    r = subprocess.run(
        [venv / "bin" / "teleview", "demo", "--headless", "--frames", "3", "--out", "demo"], **run
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "demo").is_dir()

    r = subprocess.run([python, "-c", SERVE_THREE], **run)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    installed = purelib / "teleview"
    assert Path(got["teleview"]).is_relative_to(installed)
    assert Path(got["three"]) == installed / "console" / "static" / "immersive" / "vendor" / "three.module.js"
    assert got["served_is_installed_copy"] and got["served_bytes"] > 1_000_000
    assert Path(got["native_dir"]).is_relative_to(installed)
    assert got["native_gate"] == _native_buildable()
