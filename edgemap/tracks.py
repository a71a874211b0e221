"""TRACKS.jsonl (docs/formats/tracks.md): what the backend writes, one JSON object per fused
frame-set, in time order:
`{"stamp": 3.0, "frame": "t0003.000", "objects": [{"track_id": 1, "class": "chair",
"object": "chairwood", "T_world_object": [16 numbers, row-major], "views": 3}]}`.
Each line is written whole and flushed to disk before the next frame-set, so a crash leaves
complete lines only.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


class TracksWriter:
    """Appends TRACKS.jsonl lines; `append=True` continues a file after a backend restart."""

    def __init__(self, path: str | Path, append: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a" if append else "w")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def track_record(stamp: float, frame: str, objects: list[dict]) -> dict:
    return {"stamp": round(float(stamp), 6), "frame": frame, "objects": objects}


def object_record(track_id: int, cls: str, name: str, T_world_object: np.ndarray, views: int) -> dict:
    return {"track_id": int(track_id), "class": cls, "object": name,
            "T_world_object": np.asarray(T_world_object, float).reshape(16).tolist(), "views": int(views)}


def read_tracks(path: str | Path) -> list[dict]:
    """TRACKS.jsonl -> list of records; T_world_object kept as given (16 numbers)."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: line {n}: not valid JSON ({e})") from None
    return out
