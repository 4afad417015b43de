"""The newest frame of each camera and the newest scan of a sample stream: what every consumer that works on the
present holds between samples (the console's views, ``teleview render``, the immersive view's stereo pairs)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from .types import Frame, Scan

__all__ = ["LatestFrames"]


class LatestFrames:
    """Keeps the newest frame per camera and the newest scan; says what arrived since it was last taken.

    Frames are "fresh" from :meth:`add` until :meth:`take_fresh` (or :meth:`take`) hands them out; a fresh frame
    replaced by a newer one of its camera was never used (:meth:`add` returns it, ``replaced`` counts it). A scan is
    handed out once by :meth:`take_scan`. Not thread-safe: a caller that shares it between threads holds its lock.
    """

    def __init__(self) -> None:
        self.frames: dict[str, Frame] = {}
        self.scan: Scan | None = None
        #: samples added, per camera or lidar name
        self.delivered: Counter[str] = Counter()
        #: fresh frames replaced before anyone took them, per camera
        self.replaced: Counter[str] = Counter()
        self._fresh: set[str] = set()
        self._scan_taken: Scan | None = None

    def add(self, sample: Frame | Scan) -> Frame | Scan | None:
        """Keep ``sample`` as its camera's (or the lidar's) newest; returns the sample it replaced before that was
        taken, else None."""
        if isinstance(sample, Scan):
            self.delivered[sample.lidar] += 1
            untaken = self.scan if self.scan is not None and self.scan is not self._scan_taken else None
            self.scan = sample
            return untaken
        name = sample.camera
        self.delivered[name] += 1
        untaken = self.frames.get(name) if name in self._fresh else None
        if untaken is not None:
            self.replaced[name] += 1
        self.frames[name] = sample
        self._fresh.add(name)
        return untaken

    @property
    def has_fresh(self) -> bool:
        """A frame arrived that nobody took yet."""
        return bool(self._fresh)

    def is_fresh(self, camera: str) -> bool:
        return camera in self._fresh

    def take_fresh(self) -> dict[str, Frame]:
        """The frames that arrived since the last take, by camera name in sorted order; they stop being fresh."""
        out = {name: self.frames[name] for name in sorted(self._fresh)}
        self._fresh.clear()
        return out

    def take(self, names: Iterable[str]) -> dict[str, Frame]:
        """The frames of ``names`` (those present), removed: the next instant starts without them."""
        out = {}
        for name in names:
            if name in self.frames:
                out[name] = self.frames.pop(name)
                self._fresh.discard(name)
        return out

    def take_scan(self) -> Scan | None:
        """The newest scan if it was not taken before, else None (its work is done once)."""
        if self.scan is None or self.scan is self._scan_taken:
            return None
        self._scan_taken = self.scan
        return self.scan
