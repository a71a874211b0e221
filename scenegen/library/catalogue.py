"""Build library instances, write them as object folders, and write the committed catalogue.

An object folder is exactly what docs/formats/objects.md defines: `mesh.glb` and
`object.json` (name, class, mesh, up, keypoints, symmetry, source) plus the extra fields
`style`, `seed`, `split` and `params` (the style's sampled parameters).
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from edgemap.fileio import atomic_write_bytes, atomic_write_text
from edgemap.objects import ObjectModel, load_object, write_object_json
from scenegen.library import LIBRARY_VERSION
from scenegen.library.parts import merge
from scenegen.library.split import STYLES, SPLITS, list_split, split_of_seed, styles_of

MESH_FILE = "mesh.glb"


def instance_name(cls: str, style: str, seed: int) -> str:
    return f"{cls}_{style}_{seed:04d}"


def sample_params(cls: str, style: str, seed: int):
    """The style's parameter dataclass, drawn from np.random.default_rng(seed)."""
    styles_of(cls, style)  # raises a clear error for an unknown class or style
    return STYLES[cls][style].sample(np.random.default_rng(seed))


def build_instance(cls: str, style: str, seed: int) -> tuple[trimesh.Trimesh, np.ndarray, str, object]:
    """(mesh, keypoints (K, 3), symmetry, params) of one instance, in the canonical frame.

    The parts are merged and shifted so that the footprint's bounding box is centred on the
    origin and the lowest vertex lies exactly at z = 0, as the canonical frame requires.
    """
    params = sample_params(cls, style, seed)
    built = params.build()
    mesh = merge(built.parts)
    lo, hi = mesh.bounds
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    v = mesh.vertices + shift
    v[:, 2] -= v[:, 2].min()  # exact zero after the float shift
    mesh.vertices = v
    mesh.metadata = {}  # concatenate keeps the first part's creation metadata; it means nothing here
    keypoints = built.keypoints + shift
    return mesh, keypoints, built.symmetry, params


def _params_json(params) -> dict:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(params).items()}


def source_of(style: str, seed: int) -> str:
    return f"scenegen.library {LIBRARY_VERSION} style={style} seed={seed}"


def write_instance(out_dir: str | Path, cls: str, style: str, seed: int, resume: bool = True) -> Path:
    """Write one instance as an object folder under out_dir and validate it with load_object.

    With resume=True a folder whose object.json already names the same generator version,
    style and seed is kept as it is (object.json is written last, so it marks completion).
    """
    folder = Path(out_dir) / instance_name(cls, style, seed)
    if resume and (folder / "object.json").is_file():
        try:
            done = json.loads((folder / "object.json").read_text()).get("source") == source_of(style, seed)
        except json.JSONDecodeError:
            done = False
        if done and (folder / MESH_FILE).is_file():
            return folder
    mesh, keypoints, symmetry, params = build_instance(cls, style, seed)
    atomic_write_bytes(folder / MESH_FILE, mesh.export(file_type="glb"))
    extra = {"style": style, "seed": int(seed), "split": split_of_seed(seed), "params": _params_json(params)}
    model = ObjectModel(folder, instance_name(cls, style, seed), cls, MESH_FILE, np.array([0.0, 0.0, 1.0]),
                        keypoints, symmetry, source_of(style, seed), extra)
    write_object_json(model)
    load_object(folder)  # every generated object passes the same validation as a user's
    return folder


def generate(out_dir: str | Path, instances: list[tuple[str, str, int]], resume: bool = True) -> list[Path]:
    """Write the given (class, style, seed) instances; progress and ETA with tqdm."""
    return [write_instance(out_dir, c, s, n, resume) for c, s, n in tqdm(instances, desc="objects", unit="obj")]


def catalogue_instances(per_style: int = 1) -> list[tuple[str, str, int, str]]:
    """(class, style, seed, split): the first `per_style` seeds of every style in every split."""
    out = []
    for split in SPLITS:
        n_styles = len(styles_of())
        out += [(c, s, n, split) for c, s, n in list_split(split, count=per_style * n_styles)]
    return out


def write_catalogue(out_dir: str | Path, per_style: int = 1, resume: bool = True) -> Path:
    """Write the catalogue folders and their index `catalogue.json` under out_dir."""
    out_dir = Path(out_dir)
    entries = catalogue_instances(per_style)
    generate(out_dir, [(c, s, n) for c, s, n, _ in entries], resume)
    index = {
        "generator": f"scenegen.library {LIBRARY_VERSION}",
        "splits": {k: [v.start, v.stop - 1] for k, v in SPLITS.items()},
        "objects": [{"folder": instance_name(c, s, n), "class": c, "style": s, "seed": n, "split": sp}
                    for c, s, n, sp in entries],
    }
    return atomic_write_text(out_dir / "catalogue.json", json.dumps(index, indent=1) + "\n")
