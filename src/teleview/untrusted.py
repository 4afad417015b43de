"""Reading what arrives from outside the process (a page's WebSocket message): bounded before it is parsed.

:func:`loads_bounded` checks the size, the nesting depth and the length of every number in the raw text before
``json.loads`` sees it, so a deeply nested message, a 4000-digit number or a repeated key is a one-line
:class:`UntrustedInputError`, never a ``RecursionError`` or a traceback from deep inside the parser.
"""

from __future__ import annotations

import json

from teleview.errors import UserError

__all__ = ["UntrustedInputError", "loads_bounded", "shown", "MAX_DEPTH", "MAX_NUMBER_CHARS"]

#: deepest nesting of objects and arrays a message may have (a control message needs 3)
MAX_DEPTH = 4
#: longest number literal, in characters (a float64 needs at most 24: sign, 17 digits, point, exponent)
MAX_NUMBER_CHARS = 32

_NUMBER_CHARS = frozenset("0123456789+-.eE")


def shown(value, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for an error message about a value from outside."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class UntrustedInputError(UserError, ValueError):
    """A message from outside broke a limit or is not JSON; the text says which and what is allowed."""


def _check_shape(text: str, max_depth: int, max_number_chars: int) -> None:
    depth = 0
    run = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
            continue
        if ch in _NUMBER_CHARS:
            run += 1
            if run > max_number_chars:
                raise UntrustedInputError(f"a number longer than {max_number_chars} characters")
            continue
        run = 0
        if ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > max_depth:
                raise UntrustedInputError(f"nested deeper than {max_depth} levels")
        elif ch in "]}":
            depth -= 1


def _no_duplicates(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise UntrustedInputError(f"key {key[:40]!r} appears twice")
        out[key] = value
    return out


def loads_bounded(
    data: str | bytes,
    max_bytes: int,
    max_depth: int = MAX_DEPTH,
    max_number_chars: int = MAX_NUMBER_CHARS,
):
    """Parse one JSON message from outside. Raises :class:`UntrustedInputError` when it is longer than
    ``max_bytes`` (UTF-8), not UTF-8, nested deeper than ``max_depth``, holds a number literal longer than
    ``max_number_chars``, a repeated key, or is not JSON. ``NaN`` and ``Infinity`` parse (as Python's json does)
    so that the caller's field check can name the field they are in."""
    if isinstance(data, bytes | bytearray):
        if len(data) > max_bytes:
            raise UntrustedInputError(f"message of {len(data)} bytes exceeds {max_bytes}")
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError:
            raise UntrustedInputError("message is not UTF-8 text") from None
    else:
        text = data
        size = len(text) if len(text) > max_bytes else len(text.encode("utf-8", "surrogatepass"))
        if size > max_bytes:
            raise UntrustedInputError(f"message of {size} bytes exceeds {max_bytes}")
    _check_shape(text, max_depth, max_number_chars)
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except UntrustedInputError:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise UntrustedInputError(f"message is not JSON: {exc}") from None
