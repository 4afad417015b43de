"""The part of teleview's build that pyproject.toml cannot say: the wheel carries teleview's C GStreamer element, the
RTP gate ``tvrtpguard`` (src/teleview/transport/native/tvrtpguard.c), compiled where the wheel is built.

It needs a C compiler (``$CC``, else ``cc``) and GStreamer's development files found by pkg-config (Debian:
``libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev``). Without them, or with ``TELEVIEW_NO_NATIVE=1``, the
wheel is built without the element (a pure-Python wheel) and says so; teleview then gates RTP in Python and says so
once when a receiver starts. Editable installs (``pip install -e``) leave it to ``make native``.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import Distribution, setup
from setuptools.command.bdist_wheel import bdist_wheel
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
NATIVE_SOURCE = HERE / "src" / "teleview" / "transport" / "native" / "tvrtpguard.c"
#: where the element lies inside the package (teleview.transport.gst puts this folder on GST_PLUGIN_PATH)
NATIVE_TARGET = Path("teleview") / "transport" / "native" / "libgsttvrtpguard.so"
PKG_CONFIG_MODULES = ("gstreamer-1.0", "gstreamer-base-1.0", "gstreamer-net-1.0", "gio-2.0")


def _native_flags() -> tuple[tuple[list[str], list[str]] | None, str]:
    """((compiler command, pkg-config flags), "") when the element can be built here, else (None, why not)."""
    if os.environ.get("TELEVIEW_NO_NATIVE"):
        return None, "TELEVIEW_NO_NATIVE is set"
    if not NATIVE_SOURCE.is_file():
        return None, f"{NATIVE_SOURCE.name} is not in this source tree"
    cc = shlex.split(os.environ.get("CC", "cc"))
    if not cc or shutil.which(cc[0]) is None:
        return None, f"no C compiler ({' '.join(cc) or 'CC is empty'})"
    if shutil.which("pkg-config") is None:
        return None, "pkg-config is not installed"
    found = subprocess.run(
        ["pkg-config", "--cflags", "--libs", *PKG_CONFIG_MODULES], capture_output=True, text=True, check=False
    )
    if found.returncode != 0:
        return None, "GStreamer's development files are not installed (libgstreamer1.0-dev)"
    return (cc, shlex.split(found.stdout)), ""


class BuildPy(build_py):
    """build_py, then the C RTP gate compiled into the build's package folder."""

    def run(self):
        super().run()
        if self.editable_mode:
            return
        flags, why = _native_flags()
        out = Path(self.build_lib) / NATIVE_TARGET
        if flags is None:
            print(
                f"teleview: building without the C RTP gate ({why}); the Python gate will be used",
                file=sys.stderr,
            )
            return
        out.parent.mkdir(parents=True, exist_ok=True)
        cc, pkg = flags
        cmd = [*cc, "-O2", "-Wall", "-shared", "-fPIC", "-o", str(out), str(NATIVE_SOURCE), *pkg]
        built = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if built.returncode != 0:
            out.unlink(missing_ok=True)
            tail = built.stderr.strip().splitlines()[-1:] or ["no message"]
            print(
                f"teleview: the C RTP gate did not compile ({tail[0]}); the Python gate will be used",
                file=sys.stderr,
            )


class NativeDistribution(Distribution):
    """A distribution that holds a shared library when the C element can be built: its wheel is then a platform
    wheel, installed to platlib."""

    def has_ext_modules(self):
        return _native_flags()[0] is not None


class BdistWheel(bdist_wheel):
    """A wheel with the C element is tagged for this platform (it holds a shared library), but for any Python
    3 (the element does not link to Python): ``py3-none-<platform>``."""

    def get_tag(self):
        python, abi, platform = super().get_tag()
        return ("py3", "none", platform) if not self.root_is_pure else (python, abi, platform)


setup(distclass=NativeDistribution, cmdclass={"build_py": BuildPy, "bdist_wheel": BdistWheel})
