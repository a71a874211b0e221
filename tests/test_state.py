"""The backend's state writer (runtime/backend/state.py): the newest snapshot wins, close
waits for it, a failed write reaches the loop naming the file."""

import numpy as np
import pytest

from runtime.backend.state import StateWriter, load_state
from runtime.backend.staticmap import StaticMap


def _grid():
    smap = StaticMap()
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 29.5], [0, 0, 1]])
    smap.integrate(np.full((60, 80), 1.5, np.float32), np.zeros((60, 80), np.int64), K, np.eye(4))
    return smap


def test_the_newest_state_is_written_and_close_waits_for_it(tmp_path):
    smap = _grid()
    writer = StateWriter(tmp_path / "state.json", tmp_path / "state.static.npz")
    writer.submit({"n": 0}, smap.snapshot())  # the only grid: kept when newer states replace it
    for n in range(1, 50):
        writer.submit({"n": n})
    writer.close()
    assert load_state(tmp_path / "state.json") == {"n": 49}
    assert writer.written + writer.superseded == 50 and writer.written >= 1
    restored = StaticMap.load(tmp_path / "state.static.npz")
    assert len(restored.occupied()[0]) == len(smap.occupied()[0]) > 0
    with pytest.raises(RuntimeError, match="closed"):
        writer.submit({"n": 50})


def test_a_failed_write_is_raised_in_the_loop_naming_the_file(tmp_path):
    (tmp_path / "plain").write_text("a file where the state's folder should be")
    writer = StateWriter(tmp_path / "plain" / "state.json")
    writer.submit({"n": 1})
    with pytest.raises(OSError, match="plain"):
        writer.flush()
    writer.close()  # the error was handed over once; closing is clean
    assert not (tmp_path / "plain" / "state.json").exists()


def test_a_backend_whose_state_write_fails_still_closes_its_outputs(tmp_path):
    from backend_helpers import make_chair, ring_cameras
    from runtime.backend.node import Backend

    (tmp_path / "plain").write_text("a file where the state's folder should be")
    b = Backend({}, [make_chair(tmp_path / "chair")], ring_cameras(2), out_path=tmp_path / "T.jsonl",
                state_path=tmp_path / "plain" / "state.json")
    with pytest.raises(OSError, match="plain"):
        b.close()
    assert b.writer._f.closed  # TRACKS.jsonl closed all the same
