"""The command line's one error policy.

A user error (a bad file, field, option or spec; an output that may not be written) is one line on stderr,
``error: ...``, and exit code 2, with no traceback. Anything else is a bug in teleview: its traceback and exit
code 1. Commands call :func:`fail` for what they check themselves; the library's errors derive from
:class:`teleview.errors.UserError` and are caught once, where the app runs (:class:`CliGroup`), so a command never
needs its own ``except`` to turn a library error into a message. Usage errors (an unknown option, a value out of an option's
range) are one line too.
"""

from __future__ import annotations

import errno
import math
import re
import sys
from typing import NoReturn

import typer
from typer._click import exceptions as click_errors  # typer carries its own copy of click and its errors
from typer.core import TyperGroup

from teleview.errors import UserError

__all__ = [
    "CliGroup",
    "FORCE_HELP",
    "fail",
    "is_user_error",
    "one_line",
    "require_finite",
    "spec_inputs",
    "warn",
]

#: the help of every command's --force (outputs are never replaced without it; see teleview.files)
FORCE_HELP = "Replace existing output files (an input is never written over)."

#: Operating-system errors a user causes (a missing input, no permission, a full disk): one line, exit 2.
_USER_OS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)
_USER_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.ENAMETOOLONG, errno.ELOOP}


def is_user_error(exc: BaseException) -> bool:
    """True when ``exc`` is the user's to fix (one line, exit 2), False when it is a bug (traceback, exit 1)."""
    if isinstance(exc, (UserError, *_USER_OS_ERRORS)):
        return True
    return type(exc) is OSError and exc.errno in _USER_ERRNOS


def one_line(message: str) -> str:
    """``message`` folded onto one line: an indented list after a colon becomes '; '-separated items."""
    text = re.sub(r":\s*\n\s*", ": ", str(message).strip())
    return re.sub(r"\s*\n\s*(?:- )?", "; ", text)


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        also = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        return f"{where}{also}: {exc.strerror}" if where else exc.strerror
    text = str(exc)
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        text = exc.args[0]
    return text or type(exc).__name__


def fail(message: str) -> NoReturn:
    """Print ``error: message`` as one line on stderr and exit with code 2 (a user error)."""
    typer.echo(f"error: {one_line(message)}", err=True)
    raise typer.Exit(2)


def require_finite(**options: float) -> None:
    """Fail (one line, exit 2) naming the first option whose value is NaN or infinite (``view_rate=...`` is
    ``--view-rate``); click's ranges let NaN through."""
    for name, value in options.items():
        if value is not None and not math.isfinite(value):
            fail(f"--{name.replace('_', '-')} must be a finite number, got {value}")


def warn(message: str) -> None:
    """Print ``warning: message`` as one line on stderr; the command goes on."""
    typer.echo(f"warning: {one_line(message)}", err=True)


def spec_inputs(spec: str | None) -> list[str]:
    """The files or folders a source spec reads (an MCAP recording, a KITTI folder), to keep outputs off them."""
    if not spec:
        return []
    kind, _, rest = spec.strip().partition(":")
    if kind.lower() in ("mcap", "ros2"):
        return [rest]
    if kind.lower() == "kitti":
        return [part for part in rest.split(",calib=") if part]
    if spec.strip().lower().endswith((".mcap", ".db3")):
        return [spec.strip()]
    return []


class CliGroup(TyperGroup):
    """The top-level command group: runs every command under the error policy of this module."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except (typer.Exit, click_errors.ClickException, typer.Abort):
            raise
        except Exception as exc:
            if not is_user_error(exc):
                raise
            fail(_describe(exc))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click_errors.NoArgsIsHelpError as exc:
            from typer import rich_utils

            rich_utils.rich_format_error(exc)
            sys.exit(exc.exit_code)
        except click_errors.UsageError as exc:
            where = exc.ctx.command_path if exc.ctx is not None else "teleview"
            typer.echo(f"error: {one_line(exc.format_message())} (see '{where} --help')", err=True)
            sys.exit(exc.exit_code)
        except click_errors.ClickException as exc:
            typer.echo(f"error: {one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)
