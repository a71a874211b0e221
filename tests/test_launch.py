"""`runtime launch` on the independent BEHAVE sample: backend and four edge nodes as separate
processes over zenoh on loopback; TRACKS.jsonl against ground_truth.json."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edgemap.geometry import symmetric_pose_error
from runtime.launch import LaunchError, resolve_sequence
from edgemap.objects import load_object
from edgemap.tracks import read_tracks
from sample_paths import BEHAVE_SAMPLE as SAMPLE, BEHAVE_SEQ as SEQ, SAMPLE_CHAIR as OBJ


def test_resolve_sequence_accepts_root_or_sequence(tmp_path):
    assert resolve_sequence(SEQ) == SEQ
    assert resolve_sequence(SAMPLE) == SEQ
    with pytest.raises(LaunchError, match="neither a sequence"):
        resolve_sequence(tmp_path)


def _launch(tmp_path, *flags):
    out, rrd = tmp_path / "TRACKS.jsonl", tmp_path / "map.rrd"
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(SAMPLE), "--object", str(OBJ),
                        "--out", str(out), "--rrd", str(rrd), *flags], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert rrd.is_file() and rrd.stat().st_size > 10000
    counters = json.loads(next(l for l in r.stdout.splitlines() if '"backend"' in l).split("] ", 1)[1])["backend"]
    assert counters["malformed_packets"] == 0 and counters["sync_late"] == 0 and counters["frame_sets"] == 3
    # Every edge prints its stage counts at the end of its stream (runtime.edge.node.EdgeStats).
    stages = [json.loads(l)["edge"] for l in r.stdout.splitlines() if l.startswith('{"edge"')]
    assert sorted(st["sensor"] for st in stages) == [0, 1, 2, 3] and all(st["frames"] == 3 for st in stages)
    assert sum(st["sent"] for st in stages) == counters["messages"]
    said = next(l for l in r.stderr.splitlines() if l.startswith("runtime launch: detections"))
    return read_tracks(out), said


def _chair_errors(lines):
    """Per frame-set: (track id, cm, deg) of the one chair seen, or None where it is not."""
    gt = json.loads((SAMPLE / "ground_truth.json").read_text())
    assert [l["frame"] for l in lines] == [f["frame"] for f in gt["frames"]] == ["t0001.000", "t0002.000", "t0003.000"]
    assert [l["stamp"] for l in lines] == [1.0, 2.0, 3.0]
    model = load_object(OBJ)
    centre = model.mesh.vertices.mean(0)
    out = []
    for line, g in zip(lines, gt["frames"]):
        seen = [o for o in line["objects"] if o["views"] > 0]
        assert len(seen) <= 1 and all(o["class"] == "chair" and o["object"] == "samplechair" for o in seen)
        if not seen:
            out.append(None)
            continue
        T = np.array(seen[0]["T_world_object"]).reshape(4, 4)
        dt, dr = symmetric_pose_error(T, np.array(g["T_world_object"]).reshape(4, 4), model.symmetry_transforms(), centre)
        out.append((seen[0]["track_id"], 100 * dt, dr))
    return out


def test_launch_runs_the_zoo_networks_by_default(tmp_path):
    """No flag but the source, the object and the output: the zoo's segmentation and keypoint
    networks, no ground truth, and the chair (an object the zoo never saw) tracked."""
    lines, said = _launch(tmp_path)
    assert "segmenter " in said and "assets/zoo/segmentation_" in said and "keypoints_chair_" in said
    assert said.endswith("ground truth used: none")
    errors = [e for e in _chair_errors(lines) if e is not None]
    assert len(errors) >= 2 and all(cm < 5.0 and deg < 5.0 for _, cm, deg in errors), errors
    assert len({i for i, _, _ in errors}) == 1  # one chair, one track, though it is carried about


def test_launch_with_the_recordings_ground_truth(tmp_path):
    """--gt-masks --gt-keypoints: the recording's masks and keypoints, said in the log; every
    frame-set holds the chair; --static-map writes the static scene's map (MAP.ply, MAP.json)."""
    lines, said = _launch(tmp_path, "--gt-masks", "--gt-keypoints", "--static-map", str(tmp_path / "MAP.ply"))
    assert said.endswith("ground truth used: --gt-masks, --gt-keypoints")
    import trimesh

    cloud = trimesh.load(tmp_path / "MAP.ply", process=False)
    labels = cloud.metadata["_ply_raw"]["vertex"]["data"]["label"]
    meta = json.loads((tmp_path / "MAP.json").read_text())
    assert len(cloud.vertices) > 1000 and meta["voxel_size"] == 0.05 and "floor" in meta["labels"]
    assert labels.max() < len(meta["labels"]) and (labels == meta["labels"].index("floor")).sum() > 100
    errors = _chair_errors(lines)
    assert None not in errors and all(cm < 5.0 and deg < 5.0 for _, cm, deg in errors), errors
    assert len({i for i, _, _ in errors}) == 1


DEPLOYMENT = Path(__file__).resolve().parent.parent / "configs" / "deployment_example.yaml"


def _run_nodes(tmp_path, endpoint, sensors, max_frames=None):
    """The backend and edge nodes of the example deployment as separate processes; outputs to tmp."""
    cli = [sys.executable, "-m", "runtime.cli"]
    backend = subprocess.Popen(cli + ["backend", "--deployment", str(DEPLOYMENT), "--listen", endpoint,
                                      "--out", str(tmp_path / "T.jsonl"), "--state", str(tmp_path / "state.json"),
                                      "--rrd", str(tmp_path / "map.rrd")],
                               stdout=subprocess.PIPE, text=True)
    assert backend.stdout.readline().strip() == "EDGEMAP BACKEND READY"
    extra = ["--max-frames", str(max_frames)] if max_frames else []
    # The recording's masks and keypoints (explicit flags): this test is about the deployment's processes.
    edges = [subprocess.Popen(cli + ["edge", "--deployment", str(DEPLOYMENT), "--sensor", str(s), "--connect", endpoint,
                                     "--gt-masks", "--gt-keypoints", *extra]) for s in sensors]
    assert [e.wait(timeout=600) for e in edges] == [0] * len(sensors)
    out, _ = backend.communicate(timeout=600)
    assert backend.returncode == 0
    return json.loads(out.strip().splitlines()[-1])["backend"]


def test_deployment_nodes_and_backend_restart_from_state(tmp_path):
    from runtime.launch import free_tcp_port, load_deployment

    dep = load_deployment(DEPLOYMENT)
    assert sorted(dep["sensors"]) == [0, 1, 2, 3] and Path(dep["objects"][0]).is_dir()
    # The four sensors stop after two frames; the backend ends with them.
    first = _run_nodes(tmp_path, f"tcp/127.0.0.1:{free_tcp_port()}", [0, 1, 2, 3], max_frames=2)
    assert first["frame_sets"] == 2
    ids = {o["track_id"] for l in read_tracks(tmp_path / "T.jsonl") for o in l["objects"]}
    # A new backend process restores its tracks from the state file; the sensors replay the
    # whole recording: the two frames it already fused are late, the third continues the track.
    second = _run_nodes(tmp_path, f"tcp/127.0.0.1:{free_tcp_port()}", [0, 1, 2, 3])
    assert second["sync_late"] == 8 and second["frame_sets"] == 1
    lines = read_tracks(tmp_path / "T.jsonl")
    assert [l["frame"] for l in lines] == ["t0001.000", "t0002.000", "t0003.000"]
    assert {o["track_id"] for o in lines[-1]["objects"] if o["views"] > 0} == ids == {1}


def test_deployment_errors_name_file_and_field(tmp_path):
    from runtime.launch import load_deployment

    bad = tmp_path / "dep.yaml"
    bad.write_text("calibration: c.json\nobjects: [o]\nsensors:\n  - {id: 0, source: webcam}\n")
    with pytest.raises(LaunchError, match=r"dep.yaml: field 'sensors\[0\].source'"):
        load_deployment(bad)


def test_launch_fails_cleanly_when_the_edges_fail(tmp_path):
    out = tmp_path / "TRACKS.jsonl"
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(SEQ), "--object", str(OBJ),
                        "--out", str(out), "--gt-masks", "--keypoints", f"chair={tmp_path / 'missing.onnx'}"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 1
    # The first edge to fail is named with its code; launch stopped the others (-15) at once.
    assert re.search(r"runtime launch: edge \d exited with 2", r.stderr), r.stderr[-2000:]
    assert out.is_file() and read_tracks(out) == []  # the backend was told to flush and end


def _fake_zoo(tmp_path, names=("keypoints_chair_fp32", "keypoints_chair_fp16", "keypoints_table_fp32",
                                 "segmentation_fp32")):
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    for name in names:
        (zoo / f"{name}.onnx").write_bytes(b"")
        (zoo / f"{name}.json").write_text("{}")
    return zoo


def test_models_come_from_the_zoo_unless_named(tmp_path):
    from runtime.zoo import resolve_models

    zoo = _fake_zoo(tmp_path)
    m = resolve_models({"chair", "table"}, zoo, {"table": "/my/table.onnx"}, precision="fp32")
    assert m.keypoints == {"chair": str(zoo / "keypoints_chair_fp32.onnx"), "table": "/my/table.onnx"}
    assert m.segmenter == str(zoo / "segmentation_fp32.onnx") and m.ground_truth() == []
    assert "ground truth used: none" in m.describe()
    gt = resolve_models({"chair"}, zoo, gt_masks=True, gt_keypoints=True)
    assert gt.segmenter is None and gt.keypoints == {} and gt.ground_truth() == ["--gt-masks", "--gt-keypoints"]
    assert gt.edge_args() == ["--gt-masks", "--gt-keypoints"]


def test_a_missing_zoo_model_is_named(tmp_path):
    from edgemap.config import ConfigError
    from runtime.zoo import resolve_models

    zoo = _fake_zoo(tmp_path, ("keypoints_chair_fp32",))
    with pytest.raises(ConfigError, match=r"no segmentation model \(segmentation_<precision>.onnx.*--gt-masks"):
        resolve_models({"chair"}, zoo)
    with pytest.raises(ConfigError, match=r"no keypoint model for class 'table' \(keypoints_table_<precision>.onnx"):
        resolve_models({"table"}, zoo, gt_masks=True)
    with pytest.raises(ConfigError, match="no such folder"):
        resolve_models({"chair"}, tmp_path / "missing")
    assert resolve_models({"table"}, zoo, gt_masks=True, no_keypoints=True).keypoints == {}


def test_launch_without_a_zoo_fails_naming_the_model(tmp_path):
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(SEQ), "--object", str(OBJ),
                        "--out", str(tmp_path / "T.jsonl"), "--zoo", str(tmp_path / "nozoo")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2
    assert "no segmentation model" in r.stderr and str(tmp_path / "nozoo") in r.stderr
    assert not (tmp_path / "T.jsonl").exists()  # nothing started


def test_a_killed_backend_ends_launch_at_once(tmp_path):
    """launch watches its children: the backend killed right after it is ready stops every
    edge, launch exits 1 naming the backend and its exit code, and TRACKS.jsonl stays valid."""
    import os
    import signal

    out = tmp_path / "T.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "runtime.cli", "launch", "--source", str(SEQ), "--object", str(OBJ),
                          "--out", str(out), "--gt-masks", "--gt-keypoints", "-v"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pid = None
    for line in p.stderr:
        if "launch: backend pid" in line:
            pid = int(line.split("backend pid ")[1].split()[0])
            break
    assert pid is not None, "launch never said its backend's pid"
    os.kill(pid, signal.SIGKILL)
    rest = p.stderr.read()
    assert p.wait(timeout=600) == 1
    assert "runtime launch: backend exited with -9" in rest
    assert "edge(s) ran; stopping them" in rest  # nothing waits for streams that can no longer end
    assert not out.exists() or all(isinstance(l, dict) for l in read_tracks(out))  # whole lines only


def test_an_empty_recording_fails_at_once_naming_the_folder(tmp_path):
    import shutil

    root = tmp_path / "sample"
    shutil.copytree(SAMPLE, root, ignore=lambda d, names: [n for n in names if n.startswith("t0")])
    empty = root / "sequences" / SEQ.name
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(empty), "--object", str(OBJ),
                        "--out", str(tmp_path / "T.jsonl"), "--gt-masks", "--gt-keypoints"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and f"{empty}: no frame folders" in r.stderr
    assert not (tmp_path / "T.jsonl").exists()


def test_a_missing_or_corrupt_image_skips_that_frame_of_that_camera(tmp_path):
    """Camera 0's depth of frame 2 missing and its colour of frame 3 corrupt: those two frames
    of that camera are skipped with the files named, every frame-set is still fused from the
    other cameras, and the run ends normally."""
    import shutil

    root = tmp_path / "sample"
    shutil.copytree(SAMPLE, root)
    seq = root / "sequences" / SEQ.name
    depth = next((seq / "t0002.000").glob("k0.depth.*"))
    depth.unlink()
    colour = next((seq / "t0003.000").glob("k0.color.*"))
    colour.write_bytes(b"not an image")
    out = tmp_path / "T.jsonl"
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "launch", "--source", str(root), "--object", str(OBJ),
                        "--out", str(out), "--gt-masks", "--gt-keypoints"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "camera 0: 2 frame(s) skipped" in r.stderr and str(depth) in r.stderr and str(colour) in r.stderr
    lines = read_tracks(out)
    assert [l["frame"] for l in lines] == ["t0001.000", "t0002.000", "t0003.000"]
    assert all(len([o for o in l["objects"] if o["views"] > 0]) == 1 for l in lines)


def test_a_wildcard_listen_endpoint_is_refused_unless_allowed(tmp_path):
    from runtime.cli import is_wildcard_endpoint, main

    assert is_wildcard_endpoint("tcp/0.0.0.0:7447") and is_wildcard_endpoint("tcp/[::]:7447")
    assert not is_wildcard_endpoint("tcp/127.0.0.1:7447") and not is_wildcard_endpoint("tcp/[::1]:7447")
    args = ["backend", "--object", str(OBJ), "--cameras", str(SEQ), "--listen", "tcp/0.0.0.0:7447",
            "--out", str(tmp_path / "T.jsonl")]
    assert main(args) == 2  # refused before anything listens
    assert not (tmp_path / "T.jsonl").exists()
