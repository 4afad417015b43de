"""GStreamer start-up for teleview: the one place that imports ``gi`` (with :mod:`teleview.transport` siblings).

``init()`` loads Gst, GstRtp, GstApp and GstVideo once and returns the ``Gst`` module. Tracers (the latency tracer
of :mod:`teleview.transport.latency`) must be set in the environment before the first ``init()`` of a process.
teleview's own elements (``native/``, built by ``make native``: the RTP gate ``tvrtpguard``) are put on
``GST_PLUGIN_PATH`` first, so this process and the GStreamer tools it starts find them.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

__all__ = ["init", "element_available", "missing_elements", "TransportError", "NATIVE_DIR"]

#: where ``make native`` builds teleview's GStreamer plugins
NATIVE_DIR = Path(__file__).with_name("native")

_lock = threading.Lock()
_gst = None


class TransportError(RuntimeError):
    """A pipeline could not be built or started (the message names the element or node)."""


def init(tracer_log: str | os.PathLike | None = None):
    """Initialise GStreamer once per process and return the ``Gst`` module.

    ``tracer_log``: when given (first call only), enable the latency tracer (per element and end to end) and write
    its records to that file; see :func:`teleview.transport.latency.parse_tracer_log`.
    """
    global _gst
    with _lock:
        if _gst is not None:
            return _gst
        if tracer_log is not None:
            os.environ["GST_TRACERS"] = "latency(flags=pipeline+element)"
            os.environ["GST_DEBUG"] = "GST_TRACER:7"
            os.environ["GST_DEBUG_FILE"] = str(tracer_log)
            os.environ["GST_DEBUG_NO_COLOR"] = "1"
        _pin_unwinder()
        _preload_freetype_users()
        _add_native_plugins()
        import gi

        gi.require_version("Gst", "1.0")
        gi.require_version("GstRtp", "1.0")
        gi.require_version("GstApp", "1.0")
        gi.require_version("GstVideo", "1.0")
        from gi.repository import Gst, GstApp, GstRtp, GstVideo  # noqa: F401

        Gst.init(None)
        _gst = Gst
        return Gst


def _add_native_plugins() -> None:
    if not any(NATIVE_DIR.glob("libgst*.so")):
        return
    paths = [p for p in os.environ.get("GST_PLUGIN_PATH", "").split(os.pathsep) if p]
    if str(NATIVE_DIR) not in paths:
        os.environ["GST_PLUGIN_PATH"] = os.pathsep.join([str(NATIVE_DIR), *paths])


def _pin_unwinder() -> None:
    """Make libgcc_s's C++ unwinder global before GStreamer pulls in libunwind.

    libgstreamer links libunwind, which also exports ``_Unwind_Resume``. When numpy is imported first (its
    libgfortran loads libgcc_s privately), libsrt's C++ exceptions resolve to libunwind's unwinder and the process
    aborts inside libsrt the moment a caller with a wrong passphrase is refused (std::terminate from
    ``__gxx_personality_v0``, seen with libsrt-gnutls 1.5 on Debian 12). Loading libgcc_s with RTLD_GLOBAL first
    keeps one unwinder for everyone.
    """
    import ctypes

    try:
        ctypes.CDLL("libgcc_s.so.1", mode=os.RTLD_GLOBAL)
    except OSError:
        pass


def _preload_freetype_users() -> None:
    """Load matplotlib's FreeType module before GStreamer.

    PyGObject brings in pycairo and the system libcairo/libfreetype; importing matplotlib's ft2font (its own
    FreeType build) after that crashes the process (abort or segfault, seen with GStreamer 1.22, PyGObject 3.50,
    matplotlib 3.11 on Debian 12). Loaded first, both work. Costs a few tens of ms; skipped when matplotlib is absent.
    """
    try:
        import matplotlib.ft2font  # noqa: F401
    except ImportError:
        pass


def element_available(name: str) -> bool:
    """True when the GStreamer element factory ``name`` is installed."""
    Gst = init()
    return Gst.ElementFactory.find(name) is not None


def missing_elements(names: list[str]) -> list[str]:
    """The factory names among ``names`` that are not installed."""
    return [n for n in names if not element_available(n)]
