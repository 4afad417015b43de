"""Unknown keys in what a user writes (rig files, study plans, topologies, source specs, calibration files): every
message names the key and says what was meant, or what is allowed, the same way.

    raise RigError(f"{path}: cameras.c.fxx: unknown key in [cameras.c] ({hint('fxx', allowed)})")
    # ... (did you mean 'fx'?)
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["hint", "unknown"]


def hint(key: str, allowed: Iterable[str]) -> str:
    """``did you mean 'fx'?`` (the nearest allowed key, when one is close), else ``expected one of: a, b, c``."""
    names = sorted(allowed)
    close = difflib.get_close_matches(str(key), names, n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}?" if close else f"expected one of: {', '.join(names)}"


def unknown(given: Iterable[str], allowed: Iterable[str]) -> list[str]:
    """The keys of ``given`` that are not ``allowed``, sorted."""
    ok = set(allowed)
    return sorted(k for k in given if k not in ok)
