"""Shared fixtures. Real data comes through `data_dir` only (``$TELEVIEW_DATA``, default ../shared/data)."""

from __future__ import annotations

import os
from pathlib import Path

# Figures are written to files, never shown: without this, pyplot may pick a GTK backend (GStreamer's gi is
# loaded in the same process) and abort on a machine without a display.
os.environ.setdefault("MPLBACKEND", "Agg")
# as the CLI runs (teleview.cli.main): BLAS in one thread, the stages' own threads beside it
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def _data_root() -> Path:
    return Path(os.environ.get("TELEVIEW_DATA", REPO.parent / "shared" / "data")).resolve()


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """Root of the real data (see ../shared/data/PROVENANCE.md). Skips where absent, fails in CI."""
    root = _data_root()
    if not (root / "PROVENANCE.md").exists():
        msg = f"real data not found at {root} (set TELEVIEW_DATA to the shared/data folder)"
        if os.environ.get("TELEVIEW_REQUIRE_DATA") == "1":
            pytest.fail(msg + "; TELEVIEW_REQUIRE_DATA=1 forbids skipping")
        pytest.skip(msg)
    return root


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20210611)


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where tests keep files a person may want to look at (screenshots, plots)."""
    out = REPO / "artifacts"
    out.mkdir(exist_ok=True)
    return out
