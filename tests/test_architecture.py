"""The import direction of DESIGN.md, checked by import-linter's contracts in pyproject.toml."""

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_import_contracts_hold():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    proc = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "broken" not in proc.stdout.lower().replace("0 broken", "")


def test_cli_help_lists_commands():
    proc = subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "teleview" in proc.stdout.lower()


#: teleview's exception classes that are not the user's to fix, and why (every other one derives from UserError)
NOT_USER_ERRORS = {
    "teleview.transport.gst.TransportError": "a GStreamer pipeline that fails while running",
    "teleview.transport.supervisor.NodeFailed": "a transport node that died (its log says why)",
    "teleview.transport.keyframes.RtcpError": "a bad packet off the network: dropped and counted, never raised out",
    "teleview.console.protocol.ControlError": "a bad page message: the server answers the page, never raised out",
    "teleview.immersive.control.TaskControlError": "a bad page message in a study: answered to the page",
}


def test_every_error_class_is_a_user_error_or_named_as_not_one():
    """One base for the errors (teleview.errors.UserError): every exception class the package defines derives from
    it, unless it is listed above with its reason. Oracle: every module of the package imported and searched."""
    import importlib
    import inspect
    import pkgutil

    import teleview
    from teleview.errors import UserError

    found = {}
    for info in pkgutil.walk_packages(teleview.__path__, "teleview."):
        if ".static" in info.name or info.name.endswith("__main__"):
            continue
        try:
            module = importlib.import_module(info.name)
        except ImportError:  # an optional extra (cupy, open3d) not installed: its module defines no error class
            continue
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, BaseException) and cls.__module__ == info.name:
                found[f"{info.name}.{name}"] = cls
    assert len(found) >= 25, sorted(found)
    stray = sorted(k for k, c in found.items() if not issubclass(c, UserError) and k not in NOT_USER_ERRORS)
    assert stray == [], "derive these from teleview.errors.UserError or list them with a reason"
    listed_but_user = sorted(k for k in NOT_USER_ERRORS if k in found and issubclass(found[k], UserError))
    assert listed_but_user == [] and all(k in found for k in NOT_USER_ERRORS)


def test_the_cli_takes_any_user_error_for_the_users_and_anything_else_for_a_bug():
    """The CLI's one decision (teleview.cli.errors.is_user_error: one line and exit 2, else a traceback and exit 1)
    follows the base class: a library error it never named (a trajectory that goes back in time) is the user's."""
    from teleview.cli.errors import is_user_error
    from teleview.motion.trajectory import TrajectoryError

    assert is_user_error(TrajectoryError("poses.csv: row 3 goes back in time"))
    assert not is_user_error(KeyError("a bug"))
