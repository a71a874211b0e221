"""System evaluation (evaluation.evaluate, evaluation.report) on the BEHAVE sample, and the
benchmark runner (evaluation.bench) on its fast subset."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from evaluation.evaluate import bandwidth, evaluate, match_by_name, submap_mask
from edgemap.messages import ObjectMessage, SegmentMessage
from runtime.transport import FramePacket, SegmentPacket, StaticPacket, objects_key, segments_key, static_key
from sample_paths import BEHAVE_SAMPLE as SAMPLE, SAMPLE_CHAIR as OBJ


@pytest.fixture(scope="module")
def fixture_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    res = evaluate([str(SAMPLE)], [str(OBJ)], out, keypoints="none", mode="gt-masks")
    return out, res


def test_pose_tables_on_the_sample(fixture_report):
    out, res = fixture_report
    s = res["summary"]
    assert set(s) == {f"gt-masks+gt-keypoints|{stage}" for stage in ("pnp", "icp_sensor", "icp_backend", "backend")}
    for v in s.values():
        assert v["n"] > 0 and all(math.isfinite(v[k]) for k in ("t_mean_cm", "t_std_cm", "r_mean_deg", "r_std_deg"))
    for stage in ("icp_sensor", "icp_backend", "backend"):
        assert s[f"gt-masks+gt-keypoints|{stage}"]["t_mean_cm"] < 5.0
        assert s[f"gt-masks+gt-keypoints|{stage}"]["r_mean_deg"] < 5.0
    assert s["gt-masks+gt-keypoints|backend"]["n"] == s["gt-masks+gt-keypoints|icp_backend"]["n"] == 3  # one chair, three frame-sets
    # Cross-check the backend stage against the sample's own ground_truth.json.
    gt = {f["frame"]: np.array(f["T_world_object"]).reshape(4, 4) for f in json.loads((SAMPLE / "ground_truth.json").read_text())["frames"]}
    from edgemap.geometry import symmetric_pose_error
    from edgemap.objects import load_object
    from edgemap.tracks import read_tracks

    model = load_object(OBJ)
    lines = read_tracks(next(iter(res["tracks"].values())))
    assert [l["frame"] for l in lines] == sorted(gt)
    for line in lines:
        T = np.array(line["objects"][0]["T_world_object"]).reshape(4, 4)
        dt, dr = symmetric_pose_error(T, gt[line["frame"]], model.symmetry_transforms(), model.mesh.centroid)
        assert dt < 0.05 and dr < 5.0


def test_iou_bandwidth_tracking_and_report(fixture_report):
    out, res = fixture_report
    assert len(res["iou"]) == 12  # 3 frame-sets x 4 cameras
    for r in res["iou"]:
        assert 0.0 < r["mesh_iou"] <= 1.0 and 0.0 < r["submap_iou"] <= 1.0
        # A pose within a centimetre leaves the mesh IoU close to the ceiling the masks allow.
        assert r["mesh_iou"] > 0.8 * r["mesh_iou_gt_pose"]
    b = next(iter(res["bandwidth"].values()))
    assert b["object_messages"] > 0 and b["object_message_bytes"] == 84 * b["object_messages"]
    assert b["frame_packets"] == 12 and b["frame_packet_bytes"] == 22 * 12 + b["object_message_bytes"]
    assert b["segment_messages"] == b["object_messages"] and b["segment_message_bytes"] > 0
    # A view per camera when it starts, then only views that changed (the chair moves): 4 to 12.
    assert 4 <= b["static_packets"] <= 12 and b["static_packet_bytes"] > b["static_packets"] * 1000
    m = next(iter(res["static_map"].values()))
    assert m["voxels"] > 1000 and m["precision"] > 0.8 and m["ghosts"] == 0 and m["object_voxels"] == 0
    t = next(iter(res["tracking"].values()))
    assert t["num_frames"] == 3 and t["num_switches"] == 0 and t["mota"] == pytest.approx(1.0)
    report = (out / "report.md").read_text()
    for heading in ("Pose errors", "IoU", "Bandwidth", "Static map", "Tracking", "Edge stage counts", "Overlays"):
        assert heading in report
    # The edge nodes' stage counts, summed over the cameras: every camera frame, and no stage
    # keeps more than the one before it.
    stats = next(iter(res["edge_stats"].values()))
    assert stats["frames"] == 12 and stats["detections"] >= stats["segmented"] >= stats["sent"] > 0
    assert "PnP + ICP fused on the backend" in report and "PnP + ICP on the backend" in report
    # the edge's CPU time per camera frame, one row per sequence and input, as many cells as the header
    assert all(v > 0 for v in res["edge_ms_per_frame"].values())
    edge_rows = report.split("## Edge time in this evaluation", 1)[1].split("##", 1)[0].splitlines()
    table_rows = [l for l in edge_rows if l.startswith("|")]
    assert table_rows[0] == "| sequence | input | CPU ms per camera frame |"
    assert len(table_rows) == 2 + len(res["edge_ms_per_frame"]) and all(l.count("|") == 4 for l in table_rows)
    images = [l.split("(", 1)[1].rstrip(")") for l in report.splitlines() if l.startswith("![")]
    assert any("overlay" in i for i in images) and any("pose_errors" in i for i in images)
    for i in images:
        assert (out / i).is_file() and (out / i).stat().st_size > 1000
    assert json.loads((out / "results.json").read_text())["summary"].keys() == res["summary"].keys()


def test_input_configs_never_fake_online_models(tmp_path):
    from evaluation.evaluate import input_configs

    configs, notes = input_configs(str(tmp_path), None, None)  # an empty zoo
    assert [c.name for c in configs] == ["gt-masks+gt-keypoints"]
    assert any("online segmentation: no model in the zoo" in n for n in notes)
    assert any("no keypoint models" in n for n in notes)


def test_match_by_name_uses_positions_for_duplicates():
    est = [("a", np.array([1.0, 0, 0])), ("a", np.array([0.0, 0, 0])), ("b", np.zeros(3))]
    gt = [("a", np.array([0.1, 0, 0])), ("a", np.array([0.9, 0, 0])), ("c", np.zeros(3))]
    assert sorted(match_by_name(est, gt)) == [(0, 1), (1, 0)]


def test_match_by_name_gate_turns_far_poses_into_false_ones():
    est = [("a", np.array([0.0, 0, 0])), ("b", np.array([3.0, 0, 0]))]
    gt = [("a", np.array([0.2, 0, 0])), ("b", np.array([0.0, 0, 0]))]
    assert sorted(match_by_name(est, gt)) == [(0, 0), (1, 1)]
    assert match_by_name(est, gt, max_dist=0.5) == [(0, 0)]  # "b" 3 m off: a false pose and a miss


def test_bandwidth_counts_payload_and_headers():
    msg = ObjectMessage(2, 5, 1.0, 56, 7, np.zeros(3), np.array([0, 0, 0, 1.0]), 0.1, np.eye(3) * 0.01, 0.9, 100, 0)
    seg = SegmentMessage(2, 5, 1.0, 0, np.random.default_rng(0).normal(size=(50, 3)))
    fp = FramePacket(2, 5, 1.0, [msg.encode(), msg.encode()]).encode()
    sp = SegmentPacket(2, 5, 1.0, [seg.encode()]).encode()
    eos = FramePacket(2, 6, 1.0, end_of_stream=True).encode()
    st = StaticPacket(2, 5, 1.0, np.ones((6, 8), np.float32), np.zeros((6, 8), np.uint8), np.eye(3)).encode()
    b = bandwidth([(segments_key(2), sp), (static_key(2), st), (objects_key(2), fp), (objects_key(2), eos)])
    assert b["static_packets"] == 1 and b["static_packet_bytes"] == len(st)
    assert b["frame_packets"] == 1 and b["object_messages"] == 2 and b["object_message_bytes"] == 168
    assert b["frame_packet_bytes"] == len(fp) == 168 + 22
    assert b["segment_points"] == 50
    assert b["segment_messages"] == 1 and b["segment_packet_bytes"] == len(sp) == b["segment_message_bytes"] + 22 + 4


def test_submap_mask_is_dilated():
    from runtime.sources import Frame

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    f = Frame(0, 0.0, np.zeros((80, 100, 3), np.uint8), np.zeros((80, 100), np.float32), K, np.zeros(0), np.eye(4))
    m = submap_mask(np.array([[0.0, 0.0, 2.0]]), f, dilate_px=10)
    assert m.sum() == 100 and m[40, 50]
    assert submap_mask(np.zeros((0, 3)), f).sum() == 0


def test_bench_records_ok_and_failed(tmp_path):
    from evaluation.bench import NOTES_MARKER

    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    # A file from an earlier run: its generated part is replaced, its hand-written notes kept.
    md.write_text(f"# Benchmarks\n\n## Stale section\n\n{NOTES_MARKER}\n\n## My notes\n\n| a | 1 |\n")
    r = subprocess.run([sys.executable, "-m", "evaluation.bench", "--only", "backend", "latency", "recording",
                        "--zoo", str(tmp_path / "nozoo"), "--md", str(md), "--json", str(js)],
                       capture_output=True, text=True, timeout=1200)  # a hang guard only: loaded machines take minutes
    assert r.returncode == 0, r.stdout + r.stderr
    data = json.loads(js.read_text())
    assert data["benchmarks"]["recording"]["status"] == "failed"
    assert "no segmentation model" in data["benchmarks"]["recording"]["error"]
    kept = md.read_text()
    assert "Stale section" not in kept and kept.endswith(f"{NOTES_MARKER}\n\n## My notes\n\n| a | 1 |\n")
    assert kept.index("## Backend scaling") < kept.index(NOTES_MARKER)
    assert data["benchmarks"]["backend"]["status"] == "ok" and "ms/frame-set" in data["benchmarks"]["backend"]["output"]
    assert data["benchmarks"]["latency"]["status"] == "failed" and "no ONNX models" in data["benchmarks"]["latency"]["error"]
    assert data["machine"]["cores"] and data["machine"]["python"] and data["machine"]["git_commit"]
    text = md.read_text()
    assert "## Backend scaling" in text and "## Inference latency" in text and "**failed**" in text


def test_bench_recording_times_every_camera_frame():
    """evaluation.bench_recording on the committed demo recording with the zoo: one figure per
    sequence over all its camera frames, the stages of the fastest pass summing to no more
    than the frame, and the online node finds its chairs."""
    from evaluation.bench_edge import STAGES
    from evaluation.bench_recording import run
    from edgemap.config import REPO_ROOT, load_config

    rows = run([str(REPO_ROOT / "assets/recordings/demo")], REPO_ROOT / "assets/zoo", "fp32",
               load_config(REPO_ROOT / "configs/runtime.yaml"), passes=2)
    assert len(rows) == 1 and rows[0]["frames"] == 20  # 4 cameras x 5 frames
    assert rows[0]["ms_per_frame"] > 0 and rows[0]["poses"] > 0
    stages = rows[0]["stages_ms"]
    assert set(stages) == set(STAGES) and all(v >= 0 for v in stages.values())
    assert stages["detection"] > 0 and stages["keypoints"] > 0
    assert sum(stages.values()) <= rows[0]["ms_per_frame"] * 1.001


def test_bench_training_uses_make_dataset_output_when_there(tiny_coco, tmp_path, monkeypatch):
    """evaluation.bench's training benchmark reads the chair set `make dataset` writes when it has
    both splits (no arguments added, no note); without it, it renders a tiny set (not run here:
    the render is scenegen's own tests' business)."""
    from evaluation import bench

    monkeypatch.setattr(bench, "TRAIN_DATA", tiny_coco)
    assert bench.training_data(tmp_path, 60) == ([], "")


def test_the_paper_figures_stand_beside_our_rows():
    """The paper's Tables I and II (mean over its five BEHAVE sequences) in the report's paper
    column: Table I beside the ground-truth-mask rows, Table II beside the online rows."""
    from evaluation.report import paper_figure

    assert paper_figure("online", "icp_backend") == "7.48 cm / 7.93 deg"  # the paper's "PnP + ICP (backend)"
    assert paper_figure("online", "backend") == "-"  # the fused sensor poses: no row of the paper
    assert paper_figure("gt-masks+zoo-keypoints", "pnp") == paper_figure("gt-masks+gt-keypoints", "pnp") \
        == "9.52 cm / 8.97 deg"
