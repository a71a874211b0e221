"""`make demo` (evaluation.demo): the runtime on a recording, the pose table, .rrd and overlay."""
import subprocess
import sys

from sample_paths import BEHAVE_SAMPLE as SAMPLE, SAMPLE_CHAIR


def _run(args, timeout=600):
    r = subprocess.run([sys.executable, "-m", "evaluation.demo", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def _check_outputs(stdout, out):
    assert "PnP + ICP fused on the backend" in stdout and "translation error (cm)" in stdout
    rrds, overlays = list(out.glob("*.rrd")), list((out / "images").glob("overlay_*.png"))
    assert rrds and rrds[0].stat().st_size > 10000 and str(rrds[0]) in stdout
    assert overlays and overlays[0].stat().st_size > 10000 and str(overlays[0]) in stdout
    assert (out / "report.md").is_file()


def test_demo_in_process_first_frames(tmp_path):
    """The default recording (the committed demo recording), first two frames: the online
    system's rows first, then the ground-truth comparison rows."""
    out = tmp_path / "demo"
    stdout = _run(["--max-frames", "2", "--out", str(out)])
    _check_outputs(stdout, out)
    table = stdout[stdout.index("translation error (cm)"):]
    assert table.index("online") < table.index("gt-masks+zoo-keypoints") < table.index("gt-masks+gt-keypoints")


def test_demo_without_a_zoo_names_what_is_missing(tmp_path):
    r = subprocess.run([sys.executable, "-m", "evaluation.demo", "--max-frames", "1", "--out", str(tmp_path / "d"),
                        "--zoo", str(tmp_path / "nozoo")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2
    assert f"zoo {tmp_path / 'nozoo'}: no segmentation model (segmentation_<precision>.onnx)" in r.stderr


def test_demo_launch_on_the_sample(tmp_path):
    """Edge processes and backend over zenoh (runtime launch) on the BEHAVE sample, online."""
    out = tmp_path / "demo"
    stdout = _run(["--source", str(SAMPLE), "--object", str(SAMPLE_CHAIR), "--out", str(out), "--online"])
    _check_outputs(stdout, out)
    assert "runtime launch" in stdout and "MOTA " in stdout and " 0 identity switches" in stdout
