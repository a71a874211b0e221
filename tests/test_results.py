"""evaluation.results: the results tables from a zoo's cards, benchmarks.json and a system report."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from evaluation import results

REPO = Path(__file__).resolve().parents[1]
MACHINE = {"platform": "Linux", "machine": "x86_64", "cpu": "Test CPU 9000", "cores": 2, "python": "3.11",
           "onnxruntime": "1.32.0", "provider": "CPUExecutionProvider", "intra_op_threads": 1}


def _keypoint_card(precision: str, ap: float, flip: float, gate: dict | None = None) -> dict:
    card = {"class": "chair", "model_file": f"keypoints_chair_{precision}.onnx", "precision": precision,
            "input_width": 128, "input_height": 192,
            "metrics": {"oks_ap": ap, "annotations": 321, "split": "data/chair_val/annotations/val.json",
                        "flip_test": {"oks_ap": flip, "upright": {"oks_ap": 0.7123}}},
            "training_data": {"image_count": 4567},
            "latency": {"batch_1": {"median_ms": 3.21}, "batch_6": {"median_ms": 20.49}},
            "machine": MACHINE, "zoo": {"published": ["fp32", precision], "int8": {"published": True}},
            "checkpoint_file": "keypoints_chair.pt"}
    if gate:
        card["quantization"] = {"gate": gate}
    return card


def _bench() -> dict:
    mach = {"date": "2030-01-02T03:04:05+00:00", "git_commit": "abc", "cpu": "Bench CPU 7"}
    return {"machine": {"cpu": "Bench CPU 7", "cores": 2, "memory_gib": 8.0, "date": mach["date"], "git_commit": "abc"},
            "benchmarks": {
                "edge": {"status": "ok", "command": "python -m evaluation.bench_edge", "machine": mach,
                         "figures": {"objects": 6, "visible_objects": 6, "size": [640, 480], "repeats": 8,
                                     "frame": "a test frame",
                                     "runs": {"fp32": {"stages_ms": {"detection": 1.23, "icp": 40.0}, "total_ms": 111.11,
                                                       "detections": 5},
                                              "online fp32 seg + fp32": {"stages_ms": {"detection": 80.0, "icp": 50.0},
                                                                         "total_ms": 222.22, "detections": 3}}}},
                "backend": {"status": "ok", "command": "python -m evaluation.bench_backend", "machine": mach,
                            "output": " sensors  objects  messages  ms/frame-set\n       4       10        40           5.5\n"
                                      "      16      100      1600          77.7\n"},
                "latency": {"status": "failed", "command": "python -m export.latency", "machine": mach,
                            "error": "no ONNX models in the zoo to time"}}}


def _setup(tmp_path: Path) -> tuple[Path, Path, Path]:
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    gate = {"passed": True, "drop_points": 1.2345, "flip_test": {"passed": True, "drop_points": 0.5}}
    (zoo / "keypoints_chair_fp32.json").write_text(json.dumps(_keypoint_card("fp32", 0.61234, 0.64321)))
    (zoo / "keypoints_chair_int8.json").write_text(json.dumps(_keypoint_card("int8", 0.60001, 0.63002, gate)))
    bench = tmp_path / "benchmarks.json"
    bench.write_text(json.dumps(_bench()))
    readme = tmp_path / "README.md"
    readme.write_text("# Title\n\nbefore\n\n## Where it stands\n\n<!-- results:begin -->\nold text\n"
                      "<!-- results:end -->\n\nafter\n")
    return zoo, bench, readme


def test_results_tables_and_readme(tmp_path):
    zoo, bench, readme = _setup(tmp_path)
    out = tmp_path / "docs" / "results.md"
    code = subprocess.run([sys.executable, "-m", "evaluation.results", "--zoo", str(zoo), "--bench", str(bench),
                           "--report", str(tmp_path / "no_report"), "--out", str(out), "--readme", str(readme)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert code.returncode == 0, code.stderr
    md = out.read_text()
    # the zoo's keypoint table: one row per card with the figures as the cards hold them
    assert "| `keypoints_chair_fp32.onnx` | 0.6123 | 0.6432 | 0.7123 |" in md
    assert "| `keypoints_chair_int8.onnx` | 0.6000 | 0.6300 |" in md
    assert "passed: -1.23 / -0.50 points (plain / flip test)" in md
    assert "| 321 | 4567 | 3.2 ms | 20.5 ms | Test CPU 9000 |" in md
    assert "Segmentation: not measured." in md
    # benchmarks: the edge stages, the backend's printed table, a failed benchmark said so
    assert "| **whole frame** | 111.1 | 222.2 |" in md
    assert "| 16 | 100 | 1600 | 77.7 |" in md
    assert "Failed: no ONNX models in the zoo to time." in md
    assert "Measured on Bench CPU 7, 2030-01-02T03:04:05+00:00" in md
    assert "### Online edge over a recording (evaluation.bench_recording)\n\nnot measured." in md
    # no system report: not measured, never a figure from elsewhere
    assert "not measured: no `" in md
    # the README: the section between the markers rewritten, everything else kept
    text = readme.read_text()
    assert text.startswith("# Title\n\nbefore\n\n## Where it stands\n\n<!-- results:begin -->\n| stage | result |")
    assert text.endswith("<!-- results:end -->\n\nafter\n")
    assert "old text" not in text
    block = text[text.index(results.BEGIN):text.index(results.END)]
    assert "chair: FP32 0.6123 (flip test 0.6432), INT8 0.6000 (flip test 0.6300) on 321 val crops" in block
    assert "| system, online | not measured |" in block
    assert "| segmentation | not measured |" in block
    assert "111.1 ms with the frame's masks (5 poses); 222.2 ms online (3 poses) per 640x480 frame of 6 objects" in block
    assert "4 sensors x 10 objects 5.5 ms, 16 sensors x 100 objects 77.7 ms per frame-set" in block
    assert "[" in block and "(docs/results.md)" in block  # the link is relative to the README
    # a second run changes nothing
    before = (md, text)
    assert results.main(["--zoo", str(zoo), "--bench", str(bench), "--report", str(tmp_path / "no_report"),
                         "--out", str(out), "--readme", str(readme)]) == 0
    assert (out.read_text(), readme.read_text()) == before


def test_system_report_table(tmp_path):
    zoo, bench, readme = _setup(tmp_path)
    report = tmp_path / "report"
    report.mkdir()
    summary = {"online|backend": {"n": 3, "t_mean_cm": 2.346, "t_std_cm": 1.0, "r_mean_deg": 1.5, "r_std_deg": 0.25}}
    missed = {"seqA|online": {"missed": {"pnp": 0, "icp_sensor": 0, "backend": 1},
                              "gt": {"pnp": 4, "icp_sensor": 4, "backend": 4},
                              "false": {"pnp": 0, "icp_sensor": 0, "backend": 1}}}
    (report / "results.json").write_text(json.dumps({
        "sources": ["recs/seqA"], "backend": "inprocess", "pose_gate_m": 0.5,
        "configs": [{"name": "online", "segmenter": "zoo/segmentation_fp32.onnx",
                     "keypoints": {"chair": "zoo/keypoints_chair_fp32.onnx"}}],
        "summary": summary, "missed": missed, "notes": [],
        "tracking": {"seqA|online": {"mota": 0.75, "num_switches": 0, "num_misses": 1, "num_false_positives": 0,
                                     "num_objects": 4}},
        "static_map": {"seqA|online": {"voxels": 1234, "precision": 0.98765, "recall": 0.8, "floor_recall": 0.996,
                                       "floor_precision": 0.93, "ghosts": 0, "object_voxels": 2},
                       "seqB|online": {"voxels": 999, "precision": 0.97, "recall": 0.85, "floor_recall": 0.999,
                                       "floor_precision": 0.95, "ghosts": 1, "object_voxels": 0}}}))
    out = tmp_path / "results.md"
    assert results.main(["--zoo", str(zoo), "--bench", str(bench), "--report", str(report), "--out", str(out),
                         "--readme", str(readme)]) == 0
    md = out.read_text()
    assert "| online | PnP + ICP fused on the backend | 3 | 1 / 4 | 1 | 2.35 ± 1.00 | 1.50 ± 0.25 |" in md
    assert "--source recs/seqA --out " in md and "--precision fp32" in md
    assert "Machine: not recorded in results.json." in md
    assert "| seqA | online | 0.750 | 0 | 1 | 0 | 4 |" in md
    assert "3 of 4 object-frames fused, 1 false, 2.35 ± 1.00 cm / 1.50 ± 0.25 deg" in readme.read_text()
    # the static maps: a row per recording, and their range in the README
    assert "| seqA | online | 1234 | 0.988 | 0.800 | 0.996 | 0.930 | 0 | 2 |" in md
    assert ("| static map | online (zoo segmentation + zoo keypoints), 2 recordings: precision 0.97-0.99, "
            "recall 0.80-0.85, floor labelled floor 1.00, 1 ghost and 2 object voxels |") in readme.read_text()


def test_readme_without_markers_is_refused(tmp_path, capsys):
    zoo, bench, readme = _setup(tmp_path)
    readme.write_text("# no markers here\n")
    assert results.main(["--zoo", str(zoo), "--bench", str(bench), "--report", str(tmp_path),
                         "--out", str(tmp_path / "r.md"), "--readme", str(readme)]) == 2
    assert "markers" in capsys.readouterr().err
    assert readme.read_text() == "# no markers here\n"
