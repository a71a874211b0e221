"""`make demo` (runtime.demo): the runtime on a recording, the pose table, .rrd and overlay."""
import subprocess
import sys

import pytest

from runtime.config import SHARED_DIR

SAMPLE = SHARED_DIR / "fixtures/behave_sample"
needs_sample = pytest.mark.skipif(not (SAMPLE / "ground_truth.json").is_file(), reason="shared BEHAVE sample not present")


def _run(args, timeout=240):
    r = subprocess.run([sys.executable, "-m", "runtime.demo", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def _check_outputs(stdout, out):
    assert "PnP + ICP fused on the backend" in stdout and "translation error (cm)" in stdout
    rrds, overlays = list(out.glob("*.rrd")), list((out / "images").glob("overlay_*.png"))
    assert rrds and rrds[0].stat().st_size > 10000 and str(rrds[0]) in stdout
    assert overlays and overlays[0].stat().st_size > 10000 and str(overlays[0]) in stdout
    assert (out / "report.md").is_file()


def test_demo_in_process_first_frames(tmp_path):
    """The default recording (committed demo, else the shared sample), first two frames."""
    out = tmp_path / "demo"
    stdout = _run(["--max-frames", "2", "--out", str(out), "--zoo", str(tmp_path / "nozoo")])
    _check_outputs(stdout, out)
    assert "GROUND-TRUTH-KEYPOINT MODE" in stdout  # an empty zoo is said loudly


@needs_sample
def test_demo_launch_on_the_sample(tmp_path):
    """Edge processes and backend over zenoh (runtime launch) on the shared sample."""
    out = tmp_path / "demo"
    stdout = _run(["--source", str(SAMPLE), "--object", str(SAMPLE / "object" / "samplechair"), "--out", str(out),
                   "--zoo", str(tmp_path / "nozoo")])
    _check_outputs(stdout, out)
    assert "runtime launch" in stdout and "MOTA 1.00" in stdout
