"""Input and output files: the one place that decides where a result may be written, and writes it safely.

- :func:`check_output` runs before the work: it refuses to write over one of the inputs, refuses to replace an
  existing output unless the user forced it, and creates the output's folder (or refuses, naming why), so a long
  computation never ends in "folder not found" and loses its result.
- :func:`replacing` (and :func:`write_text` / :func:`write_bytes`) write to a temporary name in the same folder
  and rename it over the target only when the file is complete: a crash or an error leaves the old file as it
  was, never half a file.
- :func:`partial_path` names the temporary file for writers that stream (a recording written in place when the
  target is new, so a crash keeps what was written; under the temporary name when it replaces an older file).

Every refusal is an :class:`OutputError` (a ``ValueError``) whose message names the option and the path.
:func:`read_text` reads a text input (a study, a topology) and names the file when it is missing or not text
(:class:`FileError`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from teleview.errors import UserError

__all__ = [
    "FileError",
    "OutputError",
    "check_output",
    "partial_path",
    "read_text",
    "replacing",
    "write_bytes",
    "write_text",
]


class FileError(UserError, ValueError):
    """An input file cannot be read as what it should be (missing, a folder, not UTF-8 text); names the file."""


class OutputError(UserError, ValueError):
    """An output cannot be written where it was asked for (it is an input, it exists, its folder cannot be made)."""


def read_text(path: str | os.PathLike, expected: str) -> str:
    """The UTF-8 text of the file at ``path``; a :class:`FileError` names the file and ``expected`` (what it
    should be, e.g. "a study TOML file") when it is missing, a folder, unreadable or not UTF-8 text."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise FileError(f"{p}: file not found (expected {expected})") from None
    except IsADirectoryError:
        raise FileError(f"{p}: is a folder (expected {expected})") from None
    except OSError as exc:
        raise FileError(f"{p}: cannot read it: {exc.strerror} (expected {expected})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileError(
            f"{p}: not UTF-8 text (byte {exc.start} is 0x{data[exc.start]:02x}); expected {expected}"
        ) from None


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def check_output(
    path: str | os.PathLike,
    *,
    force: bool = False,
    inputs: Iterable[str | os.PathLike | None] = (),
    option: str = "--out",
    folder: bool = False,
) -> Path:
    """Check, before the work starts, that ``path`` may be written; create its folder. Returns the path.

    A file output must not be one of ``inputs`` (compared as files: links and other spellings of the same path
    count) and must not exist unless ``force``. A folder output (``folder=True``) must not be an input, and must
    be empty or absent unless ``force`` (then files of the same name in it are replaced). The
    folder that will hold the output is created here; an :class:`OutputError` names ``option`` and the path when
    any of this fails."""
    p = Path(path).expanduser()
    what = f"{option} {p}"
    for given in inputs:
        if given is None:
            continue
        inp = Path(given).expanduser()
        if not inp.exists():
            continue
        if _same_file(p, inp):
            raise OutputError(f"{what}: is the input {inp}; write the result somewhere else")
    if p.exists() or p.is_symlink():
        if folder:
            if not p.is_dir():
                raise OutputError(f"{what}: exists and is not a folder; give a folder for the output")
            if not force and any(p.iterdir()):
                raise OutputError(
                    f"{what}: the folder exists and is not empty; pass --force to write into it "
                    "(files of the same name are replaced) or give another folder"
                )
        else:
            if p.is_dir():
                raise OutputError(f"{what}: is a folder; give a file name for the output")
            if not force:
                raise OutputError(f"{what}: the file exists; pass --force to replace it")
    parent = p if folder else p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise OutputError(f"{what}: cannot create the folder {parent}: a file is in the way") from None
    except OSError as exc:
        raise OutputError(f"{what}: cannot create the folder {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: the folder {parent} is not writable")
    return p


def partial_path(path: str | os.PathLike) -> Path:
    """A new, unused temporary name next to ``path`` that keeps its extension (``.NAME.partial-XXXX.EXT``)."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.partial-", suffix=p.suffix, dir=p.parent or ".")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # the permissions a plain open() would give, not mkstemp's 0600
    return Path(tmp)


@contextmanager
def replacing(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; when the block completes it is renamed over ``path`` (atomic on
    one file system), when it raises the temporary file is removed and ``path`` is left as it was."""
    p = Path(path)
    tmp = partial_path(p)
    try:
        yield tmp
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` through :func:`replacing`; returns the path."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding=encoding)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through :func:`replacing`; returns the path."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)
