"""The backend's state file: its tracks and synchroniser, written after every frame-set and
read at start, so a restarted backend continues where it stopped."""
from __future__ import annotations

import json
from pathlib import Path

from edgemap.fileio import atomic_write_text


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
