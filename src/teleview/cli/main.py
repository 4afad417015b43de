"""teleview's command line. Thin: parse, call the library, print. Heavy imports happen inside commands."""

from __future__ import annotations

import enum
import importlib
import logging
import os
import sys

import typer

import teleview
from teleview.cli.errors import CliGroup, fail

# teleview writes figures to files; never let pyplot pick a GUI backend (and abort without a display)
os.environ.setdefault("MPLBACKEND", "Agg")
# one CPU budget for the process: teleview's stages run their own threads (the view pipeline's, the kernels'
# bands), and the matrices BLAS sees are small, so its own pool of a thread per core would only compete with them
# (and stall while another program is busy). Set before numpy is imported; an explicit setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

#: The optional parts of teleview (pyproject.toml's extras), by the top-level module a command imports from one:
#: a command that needs a missing one ends with one line naming the extra to install.
EXTRAS = {"rerun": "rerun", "pycolmap": "calib", "pyarrow": "parquet", "foxglove": "foxglove"}


def missing_extra(exc: BaseException) -> tuple[str, str] | None:
    """(module, extra) when ``exc`` is an ImportError for a module of one of :data:`EXTRAS` (or raised while
    handling one, as pandas does for pyarrow), else None."""
    if not isinstance(exc, ImportError):
        return None
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, ModuleNotFoundError) and cause.name:
            extra = EXTRAS.get(cause.name.partition(".")[0])
            if extra is not None:
                return cause.name, extra
        cause = cause.__cause__ or cause.__context__
    return None


class TeleviewGroup(CliGroup):
    """:class:`CliGroup`'s error policy, plus: a command that needs an optional part that is not installed is one
    line naming the extra (exit 2)."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except ImportError as exc:
            found = missing_extra(exc)
            if found is None:
                raise
            module, extra = found
            fail(
                f"this needs teleview's optional part '{extra}' ({module} is not installed): "
                f"pip install 'teleview[{extra}]'"
            )


class LogLevel(enum.StrEnum):
    debug = "debug"
    info = "info"
    warning = "warning"
    error = "error"


class _StderrHandler(logging.Handler):
    """Writes to the sys.stderr of the moment (a test runner may swap it), one record a line."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:
            self.handleError(record)


class _Formatter(logging.Formatter):
    """``warning: teleview.transport: message``, like the command line's own ``warning:`` lines."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {record.name}: {super().format(record)}"


def configure_logging(level: str) -> None:
    """Send teleview's log records at ``level`` and above to stderr, through one handler on the ``teleview``
    logger (configuring again replaces it; other libraries' loggers are left as they are)."""
    logger = logging.getLogger("teleview")
    for handler in [h for h in logger.handlers if isinstance(h, _StderrHandler)]:
        logger.removeHandler(handler)
    handler = _StderrHandler()
    handler.setFormatter(_Formatter("%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(getattr(logging, level.upper()))


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"teleview {teleview.__version__}")
        raise typer.Exit()


app = typer.Typer(
    cls=TeleviewGroup,
    name="teleview",
    help="Augmented Telepresence from multi-camera and lidar rigs: sources, recording, inspection, the demo, "
    "and the engineering tools (calibration, sync analysis, QoE studies).",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
)


@app.callback()
def _options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print teleview's version and exit."
    ),
    log_level: LogLevel = typer.Option(
        LogLevel.warning,
        "--log-level",
        envvar="TELEVIEW_LOG_LEVEL",
        case_sensitive=False,
        help="Which of teleview's log messages reach stderr (the processes a command starts inherit it).",
    ),
) -> None:
    configure_logging(log_level.value)
    os.environ["TELEVIEW_LOG_LEVEL"] = log_level.value  # for the nodes and tools a command starts


# Each entry: module under teleview.cli that defines `register(app)`. A module adds its commands or groups.
COMMAND_MODULES = [
    "teleview.cli.sources_cmd",
    "teleview.cli.demo_cmd",
    "teleview.cli.views_cmd",
    "teleview.cli.sync_cmd",
    "teleview.cli.qoe_cmd",
    "teleview.cli.calib_cmd",
    "teleview.cli.transport_cmd",
    "teleview.cli.console_cmd",
    "teleview.cli.immersive_cmd",
    "teleview.cli.eval_cmd",
    "teleview.cli.rig_cmd",
]

for _name in COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:
        if exc.name != _name:
            raise
        continue
    _module.register(app)


if __name__ == "__main__":
    app()
