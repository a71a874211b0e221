"""Top-down keypoint evaluation with ground-truth boxes (docs/formats/cli.md).

    python -m training.evaluate --model MODEL --ann ANN.json --images DIR --out RESULTS.json
        [--flip-test] [--symmetry rule|best] [--overlays DIR] [--metrics-out M.json] [--plot BREAKDOWN.png]

MODEL is a training checkpoint (.pt) or an exported .onnx with its model card MODEL.json
beside it (run with onnxruntime). Writes COCO results and prints OKS AP / AP50 / AP75
(pycocotools, sigmas from edgemap.schema), PCK and the mean pixel error per keypoint,
and where the OKS is lost: by pose (upright or lying), the image border, occlusion and size.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from tqdm import tqdm

from edgemap.fileio import atomic_write_bytes, atomic_write_text
from edgemap.model_card import ModelCardError, read_card
from edgemap.schema import ClassSchema, class_schema
from training.codec import HeatmapCodec, flip_heatmaps
from training.data import TopDownDataset
from training.loss import SYMMETRY_MODES
from training.transforms import CropConfig, apply_affine, invert_affine

CARD_FIELDS = ("class", "keypoint_names", "input_width", "input_height", "color_order", "mean", "std",
               "crop", "output")
DEFAULT_BLUR_KERNEL = 5
PCK_BOX_FRACTION = 0.05
PCK_PIXELS = 10.0
MAX_UPRIGHT_TILT_DEG = 20.0  # "upright": the object's up axis within this of the world's +z


@dataclass
class Predictor:
    """A model as evaluation sees it: its card (input and output layout) and a function from
    normalised crops (N, 3, H, W) float32 to heatmaps (N, K, h, w) float32."""

    card: dict
    infer: Callable[[np.ndarray], np.ndarray]
    source: str

    @property
    def schema(self) -> ClassSchema:
        return class_schema(self.card["class"])

    @property
    def codec(self) -> HeatmapCodec:
        out = self.card["output"]
        return HeatmapCodec(self.card["input_width"], self.card["input_height"], int(out.get("stride", 4)),
                            float(out.get("sigma", 2.0)), int(out.get("blur_kernel", DEFAULT_BLUR_KERNEL)))

    @property
    def crop(self) -> CropConfig:
        return CropConfig(self.card["input_width"], self.card["input_height"], float(self.card["crop"]["padding"]))


def torch_predictor(model: torch.nn.Module, card: dict, source: str = "model") -> Predictor:
    model.eval()
    device = next(model.parameters()).device

    @torch.no_grad()
    def infer(x: np.ndarray) -> np.ndarray:
        return model(torch.from_numpy(x).to(device)).float().cpu().numpy()

    return Predictor(card, infer, source)


def load_card(path: Path) -> dict:
    """Read and check an ONNX model's card MODEL.json."""
    if not path.is_file():
        raise SystemExit(f"{path}: model card not found (an .onnx model needs MODEL.json beside it)")
    try:
        card = read_card(path)
    except ModelCardError as e:
        raise SystemExit(str(e)) from None
    for key in CARD_FIELDS:
        if key not in card:
            raise SystemExit(f"{path}: field '{key}' missing from the model card")
    if card["output"].get("type") != "heatmaps":
        raise SystemExit(f"{path}: field 'output.type' is {card['output'].get('type')!r}; this evaluator reads heatmaps")
    if str(card["color_order"]).upper() not in ("RGB", "BGR"):
        raise SystemExit(f"{path}: field 'color_order' must be RGB or BGR")
    schema = class_schema(card["class"])
    if list(card["keypoint_names"]) != list(schema.keypoints):
        raise SystemExit(f"{path}: field 'keypoint_names' {card['keypoint_names']} is not the spec order "
                         f"{list(schema.keypoints)}")
    return card


def onnx_predictor(path: Path, threads: int = 0) -> Predictor:
    import onnxruntime as ort

    card = load_card(path.with_suffix(".json"))
    opts = ort.SessionOptions()
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")  # denormals are slow on CPUs
    if threads:
        opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), opts, providers=ort.get_available_providers())
    inp = sess.get_inputs()[0]
    dtype = np.float16 if inp.type == "tensor(float16)" else np.float32
    fixed_batch = inp.shape[0] if isinstance(inp.shape[0], int) else None
    bgr = str(card["color_order"]).upper() == "BGR"

    def infer(x: np.ndarray) -> np.ndarray:
        if bgr:  # the loader makes RGB; a BGR model wants the channels reversed
            x = x[:, ::-1]
        x = np.ascontiguousarray(x, dtype=dtype)
        step = fixed_batch or len(x)
        outs = [sess.run(None, {inp.name: x[i:i + step]})[0] for i in range(0, len(x), step)]
        return np.concatenate(outs).astype(np.float32)

    return Predictor(card, infer, str(path))


def load_predictor(model_path: str | Path, threads: int = 0) -> Predictor:
    path = Path(model_path)
    if not path.is_file():
        raise SystemExit(f"{path}: model file not found")
    if path.suffix == ".onnx":
        return onnx_predictor(path, threads)
    from training.model import checkpoint_card, load_checkpoint_model

    model, ckpt = load_checkpoint_model(path)
    return torch_predictor(model, checkpoint_card(ckpt), str(path))


def align_labelling(reference: np.ndarray, heatmaps: np.ndarray, label_perms: np.ndarray) -> np.ndarray:
    """Heatmaps (N, K, h, w) relabelled, per sample, to the labelling of its symmetry group
    (label_perms (N, G, K)) that overlaps `reference` most: a network trained with the best
    labelling may label the flipped crop of a table by another labelling of the group, and
    averaging two labellings would blur both."""
    rows = np.arange(len(heatmaps))[:, None, None]
    candidates = heatmaps[rows, label_perms]  # (N, G, K, h, w)
    overlap = (reference[:, None] * candidates).sum(axis=(2, 3, 4))
    return candidates[np.arange(len(heatmaps)), overlap.argmax(1)]


def predict(predictor: Predictor, dataset: TopDownDataset, batch_size: int = 16, flip_test: bool = False,
            workers: int = 0, progress: bool = True, symmetry: str = "rule") -> tuple[list[dict], np.ndarray]:
    """Top-down prediction on every annotation of `dataset` (its GT boxes, no augmentation).

    Returns COCO results (one per annotation) and keypoints (N, K, 3) [x, y, score] in image pixels.
    symmetry "best": the flip test brings the flipped crop's heatmaps to the labelling of the
    unflipped crop's (align_labelling) before averaging.
    """
    codec, perm = predictor.codec, predictor.schema.flip_permutation()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers)
    preds = []
    for batch in tqdm(loader, desc="evaluate", disable=not progress, leave=False):
        x = batch["image"].numpy()
        hm = predictor.infer(x)
        if flip_test:
            flipped = flip_heatmaps(predictor.infer(np.ascontiguousarray(x[..., ::-1])), perm)
            if symmetry == "best":
                flipped = align_labelling(hm, flipped, batch["label_perms"].numpy())
            hm = 0.5 * (hm + flipped)
        xy, conf = codec.decode(hm)
        for j, M in enumerate(batch["affine"].numpy()):
            img_xy = apply_affine(invert_affine(M), xy[j])
            preds.append(np.concatenate([img_xy, conf[j][:, None]], 1))
    preds = np.stack(preds) if preds else np.zeros((0, predictor.schema.num_keypoints, 3))
    results = [result_entry(ann, kp, dataset.category_id) for ann, kp in zip(dataset.anns, preds)]
    return results, preds


def predict_turns(turn_model: str | Path, dataset: TopDownDataset, threads: int = 0, min_prob: float | None = None,
                  progress: bool = True) -> np.ndarray:
    """(N,) the quarter turns a turn model (training.orientation, run by runtime.edge.orientation)
    gives the dataset's annotations, as the runtime takes them (runtime.edge.orientation.choose_turns,
    at the card's min_prob unless given)."""
    from runtime.edge.orientation import choose_turns, load_turn_card

    if min_prob is None and Path(turn_model).with_suffix(".json").is_file():
        min_prob = load_turn_card(Path(turn_model).with_suffix(".json")).min_prob
    return choose_turns(turn_probabilities(turn_model, dataset, threads, progress), 0.5 if min_prob is None else min_prob)


def turn_probabilities(turn_model: str | Path, dataset: TopDownDataset, threads: int = 0,
                       progress: bool = True) -> np.ndarray:
    """(N, 4) a turn model's probabilities for the dataset's annotations, one image at a time
    as the runtime sees them."""
    from runtime.edge.orientation import NUM_TURNS, TurnModel

    path = Path(turn_model)
    if not path.is_file():
        raise SystemExit(f"{path}: turn model file not found")
    model = TurnModel(path, threads=threads)
    if model.card.cls != dataset.schema.name:
        raise SystemExit(f"{path.with_suffix('.json')}: field 'class' is {model.card.cls!r}, the keypoints are "
                         f"{dataset.schema.name!r}")
    by_image: dict[int, list[int]] = {}
    for i, a in enumerate(dataset.anns):
        by_image.setdefault(a["image_id"], []).append(i)
    probs = np.zeros((len(dataset.anns), NUM_TURNS))
    for image_id, idx in tqdm(by_image.items(), desc="turns", disable=not progress, leave=False):
        boxes = np.array([dataset.anns[i]["bbox"] for i in idx], float)
        probs[idx] = model.probabilities(dataset.read_image(image_id), boxes)
    return probs


def result_entry(ann: dict, keypoints: np.ndarray, category_id: int, score_threshold: float = 0.2) -> dict:
    """COCO result for one annotation; score = mean confidence of the confident keypoints
    (SimpleBaseline's rescoring), or of all keypoints when none is confident."""
    conf = keypoints[:, 2]
    good = conf[conf > score_threshold]
    score = float(good.mean() if len(good) else conf.mean())
    return {"image_id": int(ann["image_id"]), "category_id": int(category_id),
            "keypoints": [round(float(v), 3) for v in keypoints.reshape(-1)], "score": round(score, 5)}


def coco_keypoint_ap(coco_gt: COCO, results: list[dict], schema: ClassSchema, category_id: int) -> dict:
    """OKS AP, AP50, AP75 and AR with pycocotools and the schema's sigmas."""
    if not results:
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "AR": 0.0}
    with contextlib.redirect_stdout(io.StringIO()):
        coco_dt = coco_gt.loadRes(copy.deepcopy(results))  # loadRes adds fields in place
        ev = COCOeval(coco_gt, coco_dt, iouType="keypoints")
        ev.params.kpt_oks_sigmas = schema.sigmas
        ev.params.catIds = [category_id]
        ev.params.imgIds = sorted({r["image_id"] for r in results})
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    return {"AP": float(s[0]), "AP50": float(s[1]), "AP75": float(s[2]), "AR": float(s[5])}


def pixel_metrics(anns: list[dict], preds: np.ndarray, schema: ClassSchema) -> dict:
    """PCK (error < 5 % of the box diagonal, and < 10 px) and the mean pixel error per keypoint,
    over ground-truth keypoints with v > 0."""
    gt = np.stack([np.asarray(a["keypoints"], float).reshape(-1, 3) for a in anns])  # (N, K, 3)
    vis = gt[..., 2] > 0
    err = np.linalg.norm(preds[..., :2] - gt[..., :2], axis=-1)
    diag = np.array([np.hypot(a["bbox"][2], a["bbox"][3]) for a in anns])[:, None]
    count = max(int(vis.sum()), 1)
    per_kp = {name: (float(err[vis[:, k], k].mean()) if vis[:, k].any() else None)
              for k, name in enumerate(schema.keypoints)}
    return {
        "PCK@0.05": float((err < PCK_BOX_FRACTION * diag)[vis].sum() / count),
        "PCK@10px": float((err < PCK_PIXELS)[vis].sum() / count),
        "mean_px_error": float(err[vis].mean()) if vis.any() else None,
        "px_error_per_keypoint": per_kp,
        "visible_keypoints": int(vis.sum()),
    }


def tilt_deg(ann: dict, image: dict) -> float | None:
    """Angle (degrees, 0-90) between the object's up axis and the world's +z, from the
    annotation's keypoints_3d (camera frame): the normal of the first four keypoints (the seat
    or the top quadrant; level on an upright object) turned into the world by the image's
    T_world_cam. None when the annotation or image lacks those fields."""
    kp, T = ann.get("keypoints_3d"), image.get("T_world_cam")
    if kp is None or T is None:
        return None
    q = np.asarray(kp, float).reshape(-1, 3)[:4]
    n = np.cross(q[2] - q[0], q[3] - q[1])
    n = np.asarray(T, float).reshape(4, 4)[:3, :3] @ n
    norm = np.linalg.norm(n)
    return float(np.degrees(np.arccos(min(1.0, abs(n[2]) / norm)))) if norm > 1e-9 else None


def subset_ap(dataset: TopDownDataset, results: list[dict], keep: list[int]) -> dict:
    """OKS AP of the annotations `keep` (indices into dataset.anns) and their results alone."""
    gt = COCO()
    gt.dataset = {"images": list(dataset.coco.imgs.values()), "categories": list(dataset.coco.cats.values()),
                  "annotations": [dataset.anns[i] for i in keep]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
    return coco_keypoint_ap(gt, [results[i] for i in keep], dataset.schema, dataset.category_id)


def upright_metrics(dataset: TopDownDataset, results: list[dict], preds: np.ndarray) -> dict | None:
    """OKS AP and pixel error on the upright objects only (MAX_UPRIGHT_TILT_DEG): the runtime
    makes every pose upright on the floor, so these are the instances it is built for; the
    generator also lays some objects on their side (scene.tip_prob). None without 3D labels."""
    tilts = [tilt_deg(a, dataset.coco.imgs[a["image_id"]]) for a in dataset.anns]
    if not tilts or any(t is None for t in tilts):
        return None
    keep = [i for i, t in enumerate(tilts) if t <= MAX_UPRIGHT_TILT_DEG]
    if not keep:
        return {"annotations": 0, "of": len(tilts)}
    ap = subset_ap(dataset, results, keep)
    px = pixel_metrics([dataset.anns[i] for i in keep], preds[keep], dataset.schema)
    return {**ap, "mean_px_error": px["mean_px_error"], "annotations": len(keep), "of": len(tilts),
            "max_tilt_deg": MAX_UPRIGHT_TILT_DEG}


def object_oks(anns: list[dict], preds: np.ndarray, schema: ClassSchema) -> tuple[np.ndarray, np.ndarray]:
    """Each annotation's OKS against its own prediction (N,), and whether it counts (N,) (some
    keypoint with v > 0). COCO's formula; written out because pycocotools gives it only as one
    image's score-sorted detection x ground-truth matrix, and here the pairing is known."""
    gt = np.stack([np.asarray(a["keypoints"], float).reshape(-1, 3) for a in anns])
    vis = gt[..., 2] > 0
    area = np.array([float(a["area"]) for a in anns])[:, None]
    var = (2.0 * np.asarray(schema.sigmas, float)) ** 2  # COCO: kappa = 2 sigma
    e = ((preds[..., :2] - gt[..., :2]) ** 2).sum(-1) / var / (area + np.spacing(1)) / 2
    counted = vis.any(1)
    return np.where(vis, np.exp(-e), 0.0).sum(1) / np.maximum(vis.sum(1), 1), counted


def best_labelling(dataset: TopDownDataset, preds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predictions (N, K, 3) relabelled, per annotation, to the labelling of its object's
    symmetry group (dataset.label_permutations) with the highest OKS against that annotation,
    and the chosen group index per annotation (N,). Top-down with ground-truth boxes pairs each
    prediction with its annotation, so choosing the labelling per pair is the best-labelling OKS
    of the pair; COCO's matching then runs unchanged on the relabelled predictions. The OKS
    sigmas are equal for every keypoint (edgemap.schema), so relabelling the prediction or the
    ground truth is the same."""
    if not len(preds):
        return preds, np.zeros(0, int)
    perms = np.stack([dataset.label_permutations(a) for a in dataset.anns])  # (N, G, K)
    rows = np.arange(len(preds))
    candidates = preds[rows[:, None, None], perms]  # (N, G, K, 3)
    oks = np.stack([object_oks(dataset.anns, candidates[:, g], dataset.schema)[0] for g in range(perms.shape[1])], 1)
    choice = oks.argmax(1)  # ties (chairs: every row the identity) keep the first, the prediction as it is
    return candidates[rows, choice], choice


def breakdown_groups(dataset: TopDownDataset) -> dict[str, dict[str, np.ndarray]]:
    """Boolean masks over dataset.anns: {factor: {group: mask}} for the factors that make
    keypoints hard: pose (upright / lying; needs 3D labels), the image border cutting the
    object, occlusion (share of the in-image keypoints flagged v = 1) and size (longer box side)."""
    anns, imgs = dataset.anns, dataset.coco.imgs
    gt = np.stack([np.asarray(a["keypoints"], float).reshape(-1, 3) for a in anns])
    vis = gt[..., 2] > 0
    occluded = (gt[..., 2] == 1).sum(1) / np.maximum(vis.sum(1), 1)
    box = np.array([a["bbox"] for a in anns], float)
    size = box[:, 2:].max(1)
    groups: dict[str, dict[str, np.ndarray]] = {}
    tilts = [tilt_deg(a, imgs[a["image_id"]]) for a in anns]
    if all(t is not None for t in tilts):
        up = np.array(tilts) <= MAX_UPRIGHT_TILT_DEG
        groups["pose"] = {"upright": up, "tipped": ~up}
    if all("width" in imgs[a["image_id"]] and "height" in imgs[a["image_id"]] for a in anns):
        w = np.array([imgs[a["image_id"]]["width"] for a in anns], float)
        h = np.array([imgs[a["image_id"]]["height"] for a in anns], float)
        cut = (box[:, 0] <= 1) | (box[:, 1] <= 1) | (box[:, 0] + box[:, 2] >= w - 1) | (box[:, 1] + box[:, 3] >= h - 1)
        groups["image border"] = {"inside": ~cut, "cut by the border": cut}
    groups["occluded keypoints"] = {"under 25 %": occluded < 0.25, "25-50 %": (occluded >= 0.25) & (occluded < 0.5),
                                    "50 % or more": occluded >= 0.5}
    groups["box side"] = {"under 64 px": size < 64, "64-128 px": (size >= 64) & (size < 128), "128 px or more": size >= 128}
    return groups


def breakdown_metrics(dataset: TopDownDataset, results: list[dict], preds: np.ndarray) -> dict:
    """Where the OKS AP is lost: for each group of breakdown_groups its count, OKS AP, mean
    OKS and share of the missing OKS (the sum of 1 - OKS over all counted annotations)."""
    oks, counted = object_oks(dataset.anns, preds, dataset.schema)
    missing = max(float((1 - oks)[counted].sum()), 1e-12)
    out = {"mean_oks": float(oks[counted].mean()) if counted.any() else None, "groups": {}}
    for factor, masks in breakdown_groups(dataset).items():
        rows = {}
        for name, mask in masks.items():
            m = mask & counted
            if not m.any():
                continue
            rows[name] = {"annotations": int(m.sum()), "share": float(m.sum() / counted.sum()),
                          "AP": subset_ap(dataset, results, np.flatnonzero(m).tolist())["AP"],
                          "mean_oks": float(oks[m].mean()), "share_of_missing_oks": float((1 - oks)[m].sum() / missing)}
        out["groups"][factor] = rows
    return out


def plot_breakdown(b: dict, path: Path, title: str) -> Path:
    """Bar chart of breakdown_metrics: OKS AP and share of the missing OKS per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, ap, miss, share = [], [], [], []
    for factor, rows in b["groups"].items():
        for name, r in rows.items():
            labels.append(f"{factor}: {name} (n={r['annotations']})")
            ap.append(r["AP"])
            miss.append(r["share_of_missing_oks"])
            share.append(r["share"])
    y = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(labels) + 1.5))
    ax.barh(y - 0.27, ap, 0.27, label="OKS AP")
    ax.barh(y, share, 0.27, label="share of annotations")
    ax.barh(y + 0.27, miss, 0.27, label="share of the missing OKS")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=100)
    plt.close(fig)
    return atomic_write_bytes(path, png.getvalue())


def evaluate(predictor: Predictor, dataset: TopDownDataset, flip_test: bool = False, batch_size: int = 16,
             workers: int = 0, progress: bool = True, symmetry: str = "rule") -> tuple[dict, list[dict], np.ndarray]:
    """Metrics, COCO results and (N, K, 3) predictions for a dataset.

    symmetry "rule": the predictions are scored against the labels as the dataset has them (its
    labelling rule); "best": each prediction takes the labelling of its object's symmetry group
    that fits its annotation best (best_labelling) before every metric, and the results are the
    relabelled predictions. Chairs score the same either way."""
    if symmetry not in SYMMETRY_MODES:
        raise ValueError(f"symmetry: {symmetry!r} is not one of {SYMMETRY_MODES}")
    results, preds = predict(predictor, dataset, batch_size, flip_test, workers, progress, symmetry)
    relabelled = 0
    if symmetry == "best":
        preds, choice = best_labelling(dataset, preds)
        results = [result_entry(ann, kp, dataset.category_id) for ann, kp in zip(dataset.anns, preds)]
        relabelled = int(np.count_nonzero(choice))
    metrics = coco_keypoint_ap(dataset.coco, results, dataset.schema, dataset.category_id)
    metrics.update(pixel_metrics(dataset.anns, preds, dataset.schema))
    metrics["annotations"] = len(results)
    metrics["symmetry"] = {"matching": symmetry, "relabelled": relabelled}
    upright = upright_metrics(dataset, results, preds)
    if upright is not None:
        metrics["upright"] = upright
    metrics["breakdown"] = breakdown_metrics(dataset, results, preds)
    return metrics, results, preds


def write_overlays(dataset: TopDownDataset, preds: np.ndarray, out_dir: Path, count: int) -> list[Path]:
    import cv2

    from training.overlay import write_overlay

    paths = []
    step = max(1, len(dataset.anns) // max(count, 1))
    for i in range(0, len(dataset.anns), step)[:count]:
        ann = dataset.anns[i]
        img = cv2.cvtColor(dataset.read_image(ann["image_id"]), cv2.COLOR_RGB2BGR)
        gt = np.asarray(ann["keypoints"], float).reshape(-1, 3)
        paths.append(write_overlay(out_dir / f"ann{ann['id']:08d}.jpg", img, gt, preds[i], dataset.schema, ann["bbox"]))
    return paths


def format_metrics(m: dict) -> str:
    lines = [f"OKS AP {m['AP']:.4f}  AP50 {m['AP50']:.4f}  AP75 {m['AP75']:.4f}  AR {m['AR']:.4f}",
             f"PCK@0.05 {m['PCK@0.05']:.4f}  PCK@10px {m['PCK@10px']:.4f}  "
             f"mean pixel error {m['mean_px_error'] if m['mean_px_error'] is None else round(m['mean_px_error'], 2)}"
             f"  ({m['visible_keypoints']} visible keypoints, {m['annotations']} annotations)",
             "mean pixel error per keypoint:"]
    for name, e in m["px_error_per_keypoint"].items():
        lines.append(f"  {name:20s} {'-' if e is None else f'{e:.2f}'}")
    sym = m.get("symmetry") or {}
    if sym.get("matching") == "best":
        lines.append(f"best labelling over the symmetry group: {sym['relabelled']} of {m['annotations']} predictions "
                     f"took another labelling than the file's")
    u = m.get("upright")
    if u and u.get("annotations"):
        lines.append(f"upright objects only (tilt <= {u['max_tilt_deg']:g} deg, {u['annotations']} of {u['of']}): "
                     f"OKS AP {u['AP']:.4f}  AP50 {u['AP50']:.4f}  mean pixel error {u['mean_px_error']:.2f}")
    b = m.get("breakdown")
    if b and b["mean_oks"] is not None:
        lines.append(f"where OKS is lost (mean OKS {b['mean_oks']:.3f}):")
        lines.append(f"  {'group':40s} {'count':>6s} {'share':>6s} {'OKS AP':>7s} {'mean OKS':>9s} {'missing OKS':>12s}")
        for factor, rows in b["groups"].items():
            for name, r in rows.items():
                lines.append(f"  {factor + ': ' + name:40s} {r['annotations']:6d} {r['share']:6.1%} {r['AP']:7.4f} "
                             f"{r['mean_oks']:9.3f} {r['share_of_missing_oks']:12.1%}")
    return "\n".join(lines)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="checkpoint .pt or exported .onnx (with MODEL.json beside it)")
    p.add_argument("--ann", required=True, help="COCO keypoints annotation file")
    p.add_argument("--images", required=True, help="folder the file_name entries are relative to")
    p.add_argument("--out", required=True, help="COCO results JSON to write")
    p.add_argument("--flip-test", action="store_true", help="average with the horizontally flipped crop")
    p.add_argument("--symmetry", default="rule", choices=SYMMETRY_MODES,
                   help="rule: score against the labels as the file has them (the default; figures compare); "
                        "best: each prediction takes the labelling of its object's symmetry group (tables) that "
                        "fits its annotation best, for the metrics and the results written")
    p.add_argument("--overlays", default=None, help="folder for overlay pictures (GT green, prediction red)")
    p.add_argument("--num-overlays", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="CPU threads for inference (0: library default)")
    p.add_argument("--metrics-out", default=None, help="also write the metrics as JSON here")
    p.add_argument("--plot", default=None, help="also draw where OKS is lost (the breakdown) as a PNG here")
    p.add_argument("--turns", default="none",
                   help="turn each crop upright first: 'none', 'label' (told by the 3D labels: the ceiling a "
                        "turn model can reach) or a turn model .onnx (training.orientation)")
    return p


def main(args) -> dict:
    torch.set_flush_denormal(True)  # denormal floats are many times slower on CPUs
    if args.threads:
        torch.set_num_threads(args.threads)
    predictor = load_predictor(args.model, args.threads)
    card = predictor.card
    dataset = TopDownDataset(args.ann, args.images, card["class"], predictor.crop, predictor.codec,
                             augment=None, min_keypoints=0, mean=card["mean"], std=card["std"],
                             turns="label" if args.turns == "label" else "none")
    if args.turns not in ("none", "label"):
        dataset.turns = predict_turns(args.turns, dataset, args.threads)
    metrics, results, preds = evaluate(predictor, dataset, args.flip_test, args.batch_size, args.workers,
                                       symmetry=args.symmetry)
    metrics["turns"] = {"source": args.turns, "turned": int(np.count_nonzero(dataset.turns))}
    if card.get("crop", {}).get("upright_turns") and args.turns == "none":
        print("note: this model was trained on crops turned upright (crop.upright_turns); without --turns its "
              "lying objects come unturned")
    atomic_write_text(args.out, json.dumps(results))
    if args.metrics_out:
        atomic_write_text(args.metrics_out, json.dumps(metrics, indent=1))
    if args.overlays:
        write_overlays(dataset, preds, Path(args.overlays), args.num_overlays)
    if args.plot:
        plot_breakdown(metrics["breakdown"], Path(args.plot),
                       f"{Path(predictor.source).name} on {args.ann}{' (flip test)' if args.flip_test else ''}")
    print(f"model {predictor.source} on {args.ann}{' (flip test)' if args.flip_test else ''}"
          f"{'' if args.turns == 'none' else f', crops turned by {args.turns}'}"
          f"{'' if args.symmetry == 'rule' else ', best labelling over the symmetry group'}")
    print(format_metrics(metrics))
    print(f"results: {args.out}")
    return metrics


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
