"""Tests of the procedural furniture library (scenegen/library): generate, split, check."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from edgemap.objects import ObjectModelError, load_object
from scenegen.library.catalogue import build_instance, write_catalogue, write_instance
from scenegen.library.check import check_folder, run_check
from scenegen.library.split import SPLITS, list_split, split_of_seed, styles_of
from sample_paths import SAMPLE_CHAIR as FIXTURE_CHAIR

REPO = Path(__file__).resolve().parents[1]
ALL_STYLES = styles_of()
SEEDS = (0, 1, 8001, 9002)


def test_at_least_six_chair_and_four_table_styles():
    assert len(styles_of("chair")) >= 6 and len(styles_of("table")) >= 4


@pytest.mark.parametrize("cls,style", ALL_STYLES)
def test_every_style_generates_valid_objects(tmp_path, cls, style):
    for seed in SEEDS:
        folder = write_instance(tmp_path, cls, style, seed)
        model = load_object(folder)
        data = json.loads((folder / "object.json").read_text())
        assert data["name"] == f"{cls}_{style}_{seed:04d}" and data["class"] == cls
        assert data["up"] == [0.0, 0.0, 1.0]
        assert data["source"] == f"scenegen.library 1.0 style={style} seed={seed}"
        assert data["split"] == split_of_seed(seed)
        mesh = trimesh.load(folder / "mesh.glb", force="mesh", process=False)
        assert mesh.vertices[:, 2].min() == 0.0  # floor exactly at z = 0
        assert (folder / "mesh.glb").stat().st_size < 300_000
        # The mesh is in the canonical frame already: footprint centred, +x forward.
        np.testing.assert_allclose(model.T_canonical_mesh, np.eye(4), atol=1e-6)
        assert model.surface_distance(model.keypoints).max() < 0.01
        _assert_spec_layout(cls, model.keypoints, data["symmetry"], data["params"])


def _assert_spec_layout(cls, kp, symmetry, params):
    """Quadrant order, heights and symmetry as spec/objects.md defines them."""
    signs = [(1, 1), (1, -1), (-1, -1), (-1, 1)]
    for i, (sx, sy) in enumerate(signs):
        assert np.sign(kp[i, 0]) == sx and np.sign(kp[i, 1]) == sy
    if cls == "chair":
        assert symmetry == "none"
        assert 0.40 <= kp[0, 2] <= 0.50  # seat height
        assert kp[4, 1] > 0 > kp[5, 1] and kp[4:, 2].min() > kp[:4, 2].max() + 0.25
        assert np.allclose(kp[:4, 2], kp[0, 2])
    else:
        assert 0.70 <= kp[0, 2] <= 0.78  # table height
        assert np.all(kp[4:, 2] == 0.0)
        for i, (sx, sy) in enumerate(signs):
            assert np.sign(kp[4 + i, 0]) == sx and np.sign(kp[4 + i, 1]) == sy
        length, width = kp[0, 0] - kp[3, 0], kp[0, 1] - kp[1, 1]
        assert length >= width - 1e-9
        assert symmetry == ("yaw4" if params["length"] == params["width"] else "yaw2")


def test_same_seed_gives_identical_bytes_and_other_seeds_differ(tmp_path):
    for cls, style in ALL_STYLES:
        a = write_instance(tmp_path / "a", cls, style, 5)
        b = write_instance(tmp_path / "b", cls, style, 5)
        c = write_instance(tmp_path / "c", cls, style, 6)
        assert (a / "mesh.glb").read_bytes() == (b / "mesh.glb").read_bytes()
        assert (a / "object.json").read_bytes() == (b / "object.json").read_bytes()
        pa = json.loads((a / "object.json").read_text())["params"]
        pc = json.loads((c / "object.json").read_text())["params"]
        assert pa != pc


def test_square_tables_are_yaw4_symmetric_meshes():
    mesh, kp, symmetry, _ = build_instance("table", "square", 3)
    assert symmetry == "yaw4"
    turned = mesh.copy().apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1]))
    np.testing.assert_allclose(turned.bounds, mesh.bounds, atol=1e-9)
    # A quarter turn takes every corner to the next one: labels are equivalent (yaw4).
    np.testing.assert_allclose(kp[:4, :2] @ np.array([[0, 1], [-1, 0]]), kp[[3, 0, 1, 2], :2], atol=1e-9)


def test_splits_are_disjoint_and_cover_all_styles():
    ranges = list(SPLITS.values())
    for i, a in enumerate(ranges):
        for b in ranges[i + 1:]:
            assert not set(a) & set(b)
    val = list_split("val", count=2 * len(ALL_STYLES))
    assert {(c, s) for c, s, _ in val} == set(ALL_STYLES)
    assert all(split_of_seed(n) == "val" for _, _, n in val)
    assert list_split("test", "table", "trestle", 3) == [("table", "trestle", n) for n in (9000, 9001, 9002)]
    with pytest.raises(ValueError, match="outside every split"):
        split_of_seed(10_000)
    with pytest.raises(ValueError, match="unknown style"):
        list_split("train", "chair", "trestle")


def _edit(tmp_path, change) -> Path:
    """A copy of a generated chair whose object.json is changed by change(data, folder)."""
    src = write_instance(tmp_path / "src", "chair", "slatback", 11)
    folder = tmp_path / "bad"
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(src, folder)
    data = json.loads((folder / "object.json").read_text())
    change(data, folder)
    (folder / "object.json").write_text(json.dumps(data))
    return folder


def _scale_mm(data, folder):
    mesh = trimesh.load(folder / "mesh.glb", force="mesh", process=False)
    mesh.apply_scale(1000.0)
    (folder / "mesh.glb").write_bytes(mesh.export(file_type="glb"))
    data["keypoints"] = (np.array(data["keypoints"]) * 1000).tolist()


BAD = {
    "wrong_count": (lambda d, f: d.update(keypoints=d["keypoints"][:5]), "keypoints"),
    "missing_field": (lambda d, f: d.pop("up"), "up"),
    "bad_class": (lambda d, f: d.update({"class": "sofa"}), "class"),
    "non_unit_up": (lambda d, f: d.update(up=[0.0, 0.0, 2.0]), "up"),
    "mm_units": (_scale_mm, "mesh"),
    "off_surface": (lambda d, f: d["keypoints"][4].__setitem__(2, d["keypoints"][4][2] + 0.05), "keypoints"),
    "wrong_order": (lambda d, f: d.update(keypoints=[d["keypoints"][i] for i in (1, 0, 2, 3, 4, 5)]), "keypoints"),
    "missing_mesh": (lambda d, f: d.update(mesh="nothere.glb"), "mesh"),
    "chair_symmetry": (lambda d, f: d.update(symmetry="yaw2"), "symmetry"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_object_json_is_refused_naming_the_field(tmp_path, case):
    change, fieldname = BAD[case]
    folder = _edit(tmp_path, change)
    model, faults = check_folder(folder)
    assert faults, case
    assert f"field '{fieldname}'" in faults[0] and "object.json" in faults[0]
    if case not in ("chair_symmetry",):
        with pytest.raises(ObjectModelError) as err:
            load_object(folder)
        assert err.value.field == fieldname


def test_table_leg_keypoint_off_the_floor_is_a_fault(tmp_path):
    folder = write_instance(tmp_path, "table", "apron", 3)
    data = json.loads((folder / "object.json").read_text())
    half = data["params"]["leg_thickness"] / 2  # apron tables have square legs
    data["keypoints"][5][0] += half  # onto the leg's front face, 30 cm up: on the surface, not the foot
    data["keypoints"][5][2] = 0.3
    (folder / "object.json").write_text(json.dumps(data))
    _, faults = check_folder(folder)
    assert any("leg keypoint 5" in f and "floor" in f for f in faults)


def test_check_cli_draws_generated_and_foreign_objects(tmp_path, capsys):
    chair = write_instance(tmp_path, "chair", "office", 8003)
    table = write_instance(tmp_path, "table", "trestle", 8003)
    png = tmp_path / "views.png"
    assert run_check([str(chair), str(table), str(FIXTURE_CHAIR)], str(png)) == 0
    out = capsys.readouterr().out
    assert out.count("OK ") == 3
    import cv2

    for name in (chair.name, table.name, FIXTURE_CHAIR.name):
        img = cv2.imread(str(tmp_path / f"views-{name}.png"))
        assert img is not None and img.shape[0] == img.shape[1] and img.shape[0] >= 600
        assert (img < 200).any(axis=2).mean() > 0.03  # something was drawn on the white background


def test_check_cli_exits_nonzero_with_one_line_per_fault(tmp_path):
    bad = _edit(tmp_path, BAD["wrong_count"][0])
    good = write_instance(tmp_path, "table", "square", 1)
    run = subprocess.run([sys.executable, "-m", "scenegen.library", "check", str(bad), str(good), "--png", str(tmp_path / "x.png")],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert run.returncode == 1
    lines = run.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ["FAULT", "OK"]
    assert "field 'keypoints'" in lines[0]


def test_generate_cli_and_catalogue(tmp_path):
    run = subprocess.run([sys.executable, "-m", "scenegen.library", "generate", "--out", str(tmp_path / "g"),
                          "--class", "table", "--split", "test", "--count", "7"],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    names = sorted(p.name for p in (tmp_path / "g").iterdir())
    assert len(names) == 7 and all(split_of_seed(int(n.rsplit("_", 1)[1])) == "test" for n in names)
    bad = subprocess.run([sys.executable, "-m", "scenegen.library", "generate", "--out", str(tmp_path / "h"),
                          "--split", "train", "--seed", "9500"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "not in split train" in bad.stderr
    index = json.loads(write_catalogue(tmp_path / "cat").read_text())
    assert len(index["objects"]) == 3 * len(ALL_STYLES)
    for entry in index["objects"]:
        model = load_object(tmp_path / "cat" / entry["folder"])
        assert model.cls == entry["class"] and model.extra["split"] == entry["split"]


def test_committed_catalogue_matches_the_generator():
    index_path = REPO / "assets" / "objects" / "catalogue.json"
    if not index_path.is_file():
        pytest.skip("catalogue not generated yet")
    index = json.loads(index_path.read_text())
    for entry in index["objects"][:: max(1, len(index["objects"]) // 6)]:
        model = load_object(index_path.parent / entry["folder"])
        _, kp, _, _ = build_instance(entry["class"], entry["style"], entry["seed"])
        np.testing.assert_allclose(model.keypoints, kp, atol=1e-6)
