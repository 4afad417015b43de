"""What every benchmark records beside its numbers: commit, machine, versions, load."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def environment(packages: tuple[str, ...] = ("numpy", "numba", "opencv-contrib-python-headless")) -> dict:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=RESULTS.parent, timeout=10
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                # the code's state: the benchmarks' own outputs (results/) written before this call do not count
                ["git", "status", "--porcelain", "--untracked-files=no", "--", ":/", ":(top,exclude)benchmarks/results"],
                capture_output=True,
                text=True,
                cwd=RESULTS.parent,
                timeout=10,
            ).stdout.strip()
        )
    except OSError:
        commit, dirty = "unknown", None
    versions = {}
    for p in packages:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {
        "commit": commit,
        "dirty": dirty,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },
        "load_average": os.getloadavg(),
        "versions": versions,
    }


def write(name: str, payload: dict) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, default=float))
    return path
