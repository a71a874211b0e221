"""The dataset CLI end to end on tiny renders: files, COCO loading, determinism, resume."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")

from pycocotools.coco import COCO  # noqa: E402

from scenegen import coco  # noqa: E402
from scenegen.dataset import main  # noqa: E402

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent
TINY = ["--set", "scene.width=48", "--set", "scene.height=36", "--set", "render.samples=1",
        "--set", "render.denoiser=none", "--set", "render.max_bounces=1", "--set", "scene.frames=2",
        "--set", "scene.cameras.mounted=1", "--set", "scene.cameras.free=0", "--set", "scene.people=[1,1]",
        "--set", "labels.min_pixels=300"]


def run(out, *extra):
    return main(["render", "--class", "chair", "--out", str(out), *extra, *TINY])


def annotations(out, split):
    doc = json.loads(coco.annotations_path(out, split).read_text())
    return doc["images"], doc["annotations"]


def test_render_merge_validate_and_same_seed_same_labels(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run(a, "--size", "4", "--split", "both", "--merge") == 0
    assert run(b, "--size", "4", "--split", "both", "--merge") == 0
    for split in ("train", "val"):
        assert annotations(a, split) == annotations(b, split)
    images, anns = annotations(a, "train")
    assert len(images) == 4 and len({i["id"] for i in images}) == 4
    api = COCO(str(coco.annotations_path(a, "train")))
    assert api.loadCats(1)[0]["keypoints"][0] == "seat_front_left"
    img = images[0]
    assert coco.read_rgb(a, "train", img["id"]).shape == (36, 48, 3)
    depth = coco.read_depth(a, "train", img["id"])
    assert depth.dtype == np.float32 and 0.3 < np.median(depth[depth > 0]) < 15
    assert (a / "config_both_shard_0_of_1.yaml").exists()
    for ann in anns:
        assert ann["num_keypoints"] == sum(1 for v in ann["keypoints"][2::3] if v > 0)
    assert main(["validate", "--class", "chair", "--out", str(a), "--overlays", "2", *TINY]) == 0
    assert len(list((a / "overlays").glob("*.png"))) == 4


def test_shards_split_the_scenes_without_overlap(tmp_path):
    assert run(tmp_path, "--size", "6", "--split", "train", "--shard", "0/2") == 0
    assert run(tmp_path, "--size", "6", "--split", "train", "--shard", "1/2", "--merge") == 0
    images, _ = annotations(tmp_path, "train")
    assert sorted(i["scene_index"] for i in images) == [0, 0, 1, 1, 2, 2]
    assert len(list((tmp_path / "parts" / "train" / "shard_0_of_2" / "scenes").glob("*.done"))) == 2


def test_killed_run_resumes_with_nothing_lost_or_duplicated(tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "killed"
    assert run(ref, "--size", "8", "--split", "train", "--merge") == 0
    cmd = [sys.executable, "-m", "scenegen.dataset", "render", "--class", "chair", "--out", str(out),
           "--size", "8", "--split", "train", *TINY]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ), start_new_session=True)
    done_dir = out / "parts" / "train" / "shard_0_of_1" / "scenes"
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None and not list(done_dir.glob("*.done")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = len(list(done_dir.glob("*.done")))
    assert 1 <= first < 4, "the kill should land after the first scene and before the last"
    stamps = {p.name: p.stat().st_mtime_ns for p in done_dir.glob("*.done")}
    assert run(out, "--size", "8", "--split", "train", "--merge") == 0
    assert {p.name: p.stat().st_mtime_ns for p in done_dir.glob("*.done") if p.name in stamps} == stamps
    assert annotations(out, "train") == annotations(ref, "train")
    assert len(list((out / "images" / "train").glob("*.jpg"))) == 8


def test_ray_renders_the_same_dataset_and_skips_finished_scenes(tmp_path):
    ray = pytest.importorskip("ray")
    ref, out = tmp_path / "ref", tmp_path / "ray"
    assert run(ref, "--size", "6", "--split", "train", "--merge") == 0
    assert run(out, "--size", "2", "--split", "train") == 0  # scene 0 finished before, by the local pool
    done_dir = out / "parts" / "train" / "shard_0_of_1" / "scenes"
    first = (done_dir / "000000.done").stat().st_mtime_ns
    ray.init(num_cpus=1, include_dashboard=False)
    try:
        assert run(out, "--size", "6", "--split", "train", "--merge", "--ray") == 0
    finally:
        ray.shutdown()
    assert (done_dir / "000000.done").stat().st_mtime_ns == first
    assert sorted(p.name for p in done_dir.glob("*.done")) == ["000000.done", "000001.done", "000002.done"]
    assert annotations(out, "train") == annotations(ref, "train")
    assert sorted(p.name for p in (out / "images" / "train").iterdir()) == \
        sorted(p.name for p in (ref / "images" / "train").iterdir())


def test_merge_takes_the_class_of_the_rendered_scenes(tmp_path):
    """`merge --out DIR` without --class once wrote a table set as chairs (the render default)."""
    from scenegen import dataset
    from scenegen.coco import DatasetError

    scenes = tmp_path / "parts" / "train" / "shard_0_of_1" / "scenes"
    scenes.mkdir(parents=True)
    for i in range(2):
        rec = {"scene_index": i, "images": [{"id": i + 1, "file_name": f"{i:08d}.jpg", "width": 8, "height": 8}],
               "annotations": [{"id": i + 1, "image_id": i + 1, "category_id": 2}]}
        (scenes / f"{i:06d}.json").write_text(json.dumps(rec))
        (scenes / f"{i:06d}.done").write_text("")
    assert dataset.main(["merge", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "annotations" / "train.json").read_text())
    names = [c["name"] for c in doc["categories"]]
    # The target class first (the keypoint category), then the mask-only categories of the
    # static scene and persons (edgemap/masks.py); never the render default's chair.
    assert names[0] == "table" and "chair" not in names and len(doc["annotations"]) == 2
    with pytest.raises(DatasetError, match="000000.json: field 'annotations\\[\\].category_id'"):
        dataset.main(["merge", "--out", str(tmp_path), "--class", "chair"])
