"""The backend's state file: its tracks and synchroniser (and, beside it, the static map's
grid), read at start so a restarted backend continues where it stopped; written off the
frame-set loop by StateWriter.

The loop only takes the snapshot (Backend.state(): plain lists and numbers, about 0.6 ms for
100 tracks; the grid's active blocks copied when the map is due); JSON encoding (7 ms for 100
tracks) and the atomic, fsynced writes run in one writer thread. A thread, not a process: a
process would have to be sent the snapshot (the grid: megabytes), and the writes wait on the
disk, not on the interpreter. Only the newest state matters: a snapshot handed over while an
older one still waits replaces it (counted in `superseded`), keeping the older one's grid
when the newer brings none. close() (and flush()) waits until the last snapshot is on disk, so
a backend stopped right after a frame-set restores everything that frame-set saved; a backend
killed loses at most the snapshot being written (the files on disk stay whole: atomic writes).
"""
from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from edgemap.fileio import atomic_write_text

log = logging.getLogger(__name__)


def save_state(state: dict, path: str | Path) -> Path:
    return atomic_write_text(path, json.dumps(state))


def load_state(path: str | Path) -> dict | None:
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: backend state file is not valid JSON ({e}); delete it to start fresh") from None


class StateWriter:
    """One thread that writes the newest (state, grid snapshot) handed to it: the grid (its
    .save(path), when there is one) to `grid_path`, then the state file to `path`."""

    def __init__(self, path: str | Path, grid_path: str | Path | None = None):
        self.path = Path(path)
        self.grid_path = None if grid_path is None else Path(grid_path)
        self._cond = threading.Condition()
        self._pending: tuple | None = None  # (state, grid snapshot or None)
        self._busy = self._closed = False
        self._error: BaseException | None = None
        self.written = self.superseded = 0
        self._thread = threading.Thread(target=self._run, name="backend-state-writer", daemon=True)
        self._thread.start()

    def submit(self, state: dict, grid=None) -> None:
        """Hand over a snapshot; a write that failed since the last call raises here."""
        with self._cond:
            self._raise()
            if self._closed:
                raise RuntimeError(f"{self.path}: the state writer is closed")
            if self._pending is not None:
                self.superseded += 1
                grid = grid if grid is not None else self._pending[1]
            self._pending = (state, grid)
            self._cond.notify_all()

    def flush(self) -> None:
        """Wait until every snapshot handed over is on disk (a failed write raises here)."""
        with self._cond:
            self._cond.wait_for(lambda: self._pending is None and not self._busy)
            self._raise()

    def close(self) -> None:
        """Flush, then end the thread."""
        try:
            self.flush()
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()
            self._thread.join()

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                if self._pending is None:
                    return
                (state, grid), self._pending, self._busy = self._pending, None, True
            try:
                self._write(state, grid)
            except BaseException as e:  # handed to the loop at its next submit / flush
                log.error("backend: writing the state file %s failed: %s", self.path, e)
                with self._cond:
                    self._error = e
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _write(self, state: dict, grid) -> None:
        if grid is not None and self.grid_path is not None:
            grid.save(self.grid_path)
        save_state(state, self.path)
        self.written += 1
