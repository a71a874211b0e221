"""What BEHAVE's official loader (its `data/` package: SeqInfo, FrameDataReader,
KinectTransform, KinectCalib, and tools/parse_obj_pose.py) reads from a sequence, checked
file by file and field by field on a recording. Written from how that loader behaves, so a
recording that passes here opens there; docs/formats/behave.md lists the same requirements."""
from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from edgemap import behave


def _calibration_block(path: Path, data: dict, key: str) -> dict:
    block = data[key]
    for field in ("fx", "fy", "cx", "cy", "width", "height"):
        assert isinstance(block[field], (int, float)), (path, f"{key}.{field}")
    # opencv[4:] are the distortion coefficients that cv2.projectPoints receives.
    assert isinstance(block["opencv"], list) and len(block["opencv"]) >= 4, (path, f"{key}.opencv")
    return block


def check_info(seq: Path) -> dict:
    """info.json: the loader indexes config, intrinsic and empty (joining the non-null ones to
    the sequence folder), cat, gender and beta, and numbers the cameras 0..len(kinects)-1."""
    info = json.loads((seq / "info.json").read_text())
    for key in ("config", "intrinsic", "empty", "cat", "gender", "beta", "kinects"):
        assert key in info, (seq / "info.json", key)
    assert isinstance(info["config"], str) and isinstance(info["intrinsic"], str) and isinstance(info["cat"], str)
    assert info["kinects"] == list(range(len(info["kinects"]))), "the loader reads cameras 0..n-1"
    return info


def check_calibration(seq: Path, info: dict) -> dict[int, tuple[int, int]]:
    """Per camera: calibration.json (colour and depth blocks, colour<->depth transforms),
    pointcloud_table.npy (what KinectTransform loads for every camera), config.json."""
    sizes = {}
    for k in range(len(info["kinects"])):
        intr = seq / info["intrinsic"] / str(k)
        data = json.loads((intr / "calibration.json").read_text())
        color = _calibration_block(intr / "calibration.json", data, "color")
        _calibration_block(intr / "calibration.json", data, "depth")
        for key in ("color_to_depth", "depth_to_color"):
            assert len(data[key]["rotation"]) == 9 and len(data[key]["translation"]) == 3, (intr, key)
        w, h = int(color["width"]), int(color["height"])
        table = np.load(intr / "pointcloud_table.npy", allow_pickle=False)
        assert table.shape == (h, w, 2) and table.dtype == np.float32, (intr, table.shape, table.dtype)
        # The ray of every colour pixel at depth 1 (these cameras have no distortion).
        v, u = np.mgrid[0:h, 0:w]
        rays = np.dstack([(u - color["cx"]) / color["fx"], (v - color["cy"]) / color["fy"]])
        assert np.abs(table - rays).max() < 1e-5, intr
        cfg = json.loads((seq / info["config"] / str(k) / "config.json").read_text())
        R = np.asarray(cfg["rotation"], float).reshape(3, 3)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and len(cfg["translation"]) == 3
        sizes[k] = (w, h)
    return sizes


def check_frame_images(frame: Path, sizes: dict[int, tuple[int, int]]) -> None:
    """Colour JPEG, uint16 depth PNG, the object mask (obj_rend_mask or obj_mask, PNG or JPEG)
    and the person mask as JPEG (get_person_mask reads only k<k>.person_mask.jpg); the JPEG
    masks thresholded at 127, as the loader does, equal the exact PNG ones."""
    for k, (w, h) in sizes.items():
        color = cv2.imread(str(frame / f"k{k}.color.jpg"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(frame / f"k{k}.depth.png"), cv2.IMREAD_ANYDEPTH)
        assert color is not None and color.shape == (h, w, 3), frame / f"k{k}.color.jpg"
        assert depth is not None and depth.dtype == np.uint16 and depth.shape == (h, w), frame / f"k{k}.depth.png"
        for stem in ("person_mask", "obj_rend_mask"):
            jpg = cv2.imread(str(frame / f"k{k}.{stem}.jpg"), cv2.IMREAD_GRAYSCALE)
            png = cv2.imread(str(frame / f"k{k}.{stem}.png"), cv2.IMREAD_GRAYSCALE)
            assert jpg is not None and png is not None and jpg.shape == (h, w), frame / f"k{k}.{stem}"
            assert np.array_equal(jpg > 127, png > 127), frame / f"k{k}.{stem}.jpg"


def check_fit(frame: Path, root: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit where the loader and parse_obj_pose look: <category>/fit01/<category>_fit.pkl
    (a plain pickle with angle and trans) and _fit.ply, the simplified template
    objects/<obj>/<obj>_f*.ply centred on its mean vertex and posed, vertex for vertex;
    the object's own folder holds the same pair. Returns (angle, trans, fit vertices)."""
    cat = behave.fit_category(name)
    assert (root / "objects" / name / f"{name}.obj").is_file()  # parse_obj_pose's full template
    template = trimesh.load(sorted((root / "objects" / name).glob(f"{name}_f*.ply"))[0], process=False)
    out = None
    for folder in dict.fromkeys((cat, name)):
        fit_dir = frame / folder / "fit01"
        with open(fit_dir / f"{folder}_fit.pkl", "rb") as f:
            data = pickle.load(f)  # the project's own file, read the way the official loader does
        angle, trans = np.asarray(data["angle"]).reshape(3), np.asarray(data["trans"]).reshape(3)
        mesh = trimesh.load(fit_dir / f"{folder}_fit.ply", process=False)
        v = np.asarray(template.vertices)
        posed = (v - v.mean(0)) @ Rotation.from_rotvec(angle).as_matrix().T + trans
        assert np.sum((np.asarray(mesh.vertices) - posed) ** 2) < 1e-8, fit_dir  # parse_obj_pose's own test
        assert np.array_equal(np.asarray(mesh.faces), np.asarray(template.faces)), fit_dir
        out = (angle, trans, np.asarray(mesh.vertices)) if out is None else out
    return out


def check_sequence(seq: Path) -> int:
    """Every check above on every frame; returns the number of frames. Every folder in the
    sequence counts as a frame for the loader's tools (they list folders without filtering)."""
    info = check_info(seq)
    sizes = check_calibration(seq, info)
    frames = sorted(p for p in seq.iterdir() if p.is_dir())
    names = [p.name for p in frames]
    assert frames and all(re.fullmatch(r"t\d{4,}\.\d{3}", n) for n in names), names  # get_timestamps: float(n[1:])
    for frame in frames:
        check_frame_images(frame, sizes)
        check_fit(frame, seq.parent.parent, info["cat"])
    return len(frames)
