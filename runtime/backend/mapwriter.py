"""MAP.ply written off the backend's frame-set loop (docs/backend.md, "Static map").

Finding the occupied voxels and writing MAP.ply takes about half a second on the demo's map;
done in the loop it would stall the frame-sets of that moment. The loop takes a copy of the
grid's active blocks (StaticMap.snapshot, a few ms) and hands it to one writer thread, which
finds the occupied voxels and writes MAP.ply and MAP.json atomically. The finished map (its
points and labels) comes back to the loop, which gives it to the rerun and ROS 2 outputs, so
those are only ever called from the loop's thread. A thread, not a process: the work is numpy
sorting and file writes that release the GIL for most of their time, and a process would have
to be sent the snapshot (megabytes) each time.

At most one write waits behind the running one; a write asked for while one already waits is
skipped (counted), the next period's takes its place; the last write of a run is never skipped.
"""
from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

log = logging.getLogger(__name__)


class MapWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="static-map-writer")
        self._futures: list[Future] = []  # oldest first: the running write, then the waiting one
        self.written = self.skipped = 0

    def submit(self, snapshot, boxes, views: int, always: bool = False) -> bool:
        """Write the snapshot's map (boxes left out); False (skipped) when a write already waits,
        unless `always` (the last write of a run)."""
        if not always and sum(not f.running() and not f.done() for f in self._futures) >= 1:
            self.skipped += 1
            return False
        self._futures.append(self._pool.submit(self._write, snapshot, list(boxes), views))
        return True

    def _write(self, snapshot, boxes, views: int):
        path, n, cloud = snapshot.write(self.path, boxes)
        log.info("backend: static map %s: %d voxels from %d views", path, n, views)
        return cloud

    def finished(self, wait: bool = False) -> list:
        """The (centres, labels) of the writes done since the last call, oldest first (all of
        them, waiting for the running ones, when `wait`). A write that failed raises here."""
        done = [f for f in self._futures if wait or f.done()]
        self._futures = [f for f in self._futures if f not in done]
        out = [f.result() for f in done]
        self.written += len(out)
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=True)
