"""The published model zoo as the runtime reads it, and the models an edge node runs.

By default an edge node runs the zoo's networks (assets/zoo, or `--zoo DIR`): the segmentation
model as its detector and one keypoint model per object class (turn models beside them,
`edge.turn_models`). Ground truth from a recording replaces a network only where a flag asks
for it: `--gt-masks` (the recording's masks instead of the segmenter), `--gt-keypoints` (the
recording's 2D keypoints instead of the keypoint networks). `--no-keypoints` runs no keypoint
network and takes each pose from its segment alone. Without a readable model and without such
a flag, `resolve_models` stops with an error naming the missing file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from edgemap.config import REPO_ROOT, ConfigError
from edgemap.model_card import card_path

DEFAULT_ZOO = REPO_ROOT / "assets" / "zoo"
PRECISIONS = ("int8", "fp16", "fp32")


def preferred_precisions() -> tuple[str, ...]:
    """The zoo precisions fastest first on this machine's onnxruntime: with TensorRT INT8 (QDQ
    engines), with CUDA alone FP16, on a CPU FP32 (INT8 QDQ and FP16 run slower there,
    docs/benchmarks.md). The gate only publishes INT8 that keeps the accuracy."""
    try:
        import onnxruntime as ort

        providers = set(ort.get_available_providers())
    except ImportError:
        providers = set()
    if "TensorrtExecutionProvider" in providers:
        return ("int8", "fp16", "fp32")
    if "CUDAExecutionProvider" in providers:
        return ("fp16", "fp32", "int8")
    return ("fp32", "fp16", "int8")


def zoo_models(zoo: Path | None, precision: str | None = None) -> tuple[dict[str, str], str | None]:
    """({class: keypoint model}, segmentation model or None) found in a zoo folder.

    Keypoint models are keypoints_<class>_<precision>.onnx with their card; one precision per
    class, `precision` if given, else the first present of preferred_precisions() (the fastest
    on this machine). The segmentation model (seg*.onnx with a card, the zoo's
    segmentation_<precision>.onnx) is `precision` if present, else the same order (INT8 is
    published only when it keeps mIoU, so a missing one must not leave the online configuration
    without a segmenter)."""
    if zoo is None or not Path(zoo).is_dir():
        return {}, None
    zoo = Path(zoo)
    found: dict[str, dict[str, Path]] = {}
    for p in sorted(zoo.glob("keypoints_*_*.onnx")):
        _, cls, prec = p.stem.split("_", 2) if p.stem.count("_") >= 2 else (None, None, None)
        if cls and card_path(p).is_file():
            found.setdefault(cls, {})[prec] = p
    kp = {}
    for cls, by_prec in found.items():
        order = [precision] if precision else list(preferred_precisions())
        pick = next((by_prec[q] for q in order if q in by_prec), None)
        if pick is not None:
            kp[cls] = str(pick)
    segs = sorted(p for p in zoo.glob("seg*.onnx") if card_path(p).is_file())
    order = list(dict.fromkeys(([precision] if precision else []) + list(preferred_precisions())))
    rank = {q: i for i, q in enumerate(order)}
    segs.sort(key=lambda p: rank.get(p.stem.rsplit("_", 1)[-1], len(order)))  # stable: unknown suffixes by name
    return kp, (str(segs[0]) if segs else None)


@dataclass
class EdgeModels:
    """What an edge node runs: its detector's networks, its keypoint networks, and which parts
    of a recording's ground truth stand in for networks (only ever by an explicit flag)."""

    segmenter: str | None = None  # ONNX segmentation model; None with gt_masks or a detector
    detector: str | None = None  # a user's ONNX box detector
    keypoints: dict[str, str] = field(default_factory=dict)  # class -> ONNX keypoint model
    gt_masks: bool = False
    gt_keypoints: bool = False
    no_keypoints: bool = False

    def ground_truth(self) -> list[str]:
        """The recording's ground truth this configuration uses, as flag names ([] online)."""
        return [f for f, on in (("--gt-masks", self.gt_masks), ("--gt-keypoints", self.gt_keypoints)) if on]

    def describe(self) -> str:
        """One line for the log: where detections, keypoints and ground truth come from."""
        det = ("the recording's masks (--gt-masks)" if self.gt_masks else
               f"detector {self.detector}" + (f" + segmenter {self.segmenter}" if self.segmenter else "")
               if self.detector else f"segmenter {self.segmenter}")
        if self.gt_keypoints:
            kp = "the recording's 2D keypoints (--gt-keypoints)"
        elif self.no_keypoints:
            kp = "none, segment-only poses (--no-keypoints)"
        else:
            kp = ", ".join(f"{c}: {p}" for c, p in sorted(self.keypoints.items())) or "none"
        gt = ", ".join(self.ground_truth()) or "none"
        return f"detections: {det}; keypoints: {kp}; ground truth used: {gt}"

    def edge_args(self) -> list[str]:
        """The same choice as `runtime edge` flags, for the processes `runtime launch` starts."""
        out = ["--gt-masks"] if self.gt_masks else []
        out += ["--gt-keypoints"] if self.gt_keypoints else []
        out += ["--no-keypoints"] if self.no_keypoints else []
        out += ["--segmenter", self.segmenter] if self.segmenter else []
        out += ["--detector", self.detector] if self.detector else []
        out += [a for c, p in sorted(self.keypoints.items()) for a in ("--keypoints", f"{c}={p}")]
        return out


def resolve_models(classes, zoo: str | Path | None = None, keypoints: dict[str, str] | None = None,
                   segmenter: str | None = None, detector: str | None = None, gt_masks: bool = False,
                   gt_keypoints: bool = False, no_keypoints: bool = False,
                   precision: str | None = None) -> EdgeModels:
    """The models for object classes `classes`: those named explicitly, the rest from the zoo
    (DEFAULT_ZOO when `zoo` is None). Raises ConfigError naming the missing model and the flag
    that would do without it."""
    if gt_keypoints and no_keypoints:
        raise ConfigError("--gt-keypoints and --no-keypoints exclude each other")
    if gt_masks and (segmenter or detector):
        raise ConfigError("--gt-masks takes the recording's masks: give it without --segmenter / --detector")
    zoo_dir = Path(zoo) if zoo else DEFAULT_ZOO
    kp_zoo, seg_zoo = zoo_models(zoo_dir, precision)
    given = dict(keypoints or {})
    models = EdgeModels(segmenter=segmenter, detector=detector, gt_masks=gt_masks, gt_keypoints=gt_keypoints,
                        no_keypoints=no_keypoints)
    where = f"zoo {zoo_dir}" + ("" if zoo_dir.is_dir() else " (no such folder)")
    if not (gt_masks or segmenter or detector):
        if seg_zoo is None:
            raise ConfigError(f"{where}: no segmentation model (segmentation_<precision>.onnx with its card .json); "
                              "give --zoo DIR, --segmenter MODEL.onnx, or --gt-masks to use the recording's masks")
        models.segmenter = seg_zoo
    if gt_keypoints or no_keypoints:
        return models
    for cls in sorted(set(classes)):
        path = given.get(cls) or kp_zoo.get(cls)
        if path is None:
            raise ConfigError(f"{where}: no keypoint model for class {cls!r} (keypoints_{cls}_<precision>.onnx with "
                              f"its card .json); give --keypoints {cls}=MODEL.onnx, --gt-keypoints or --no-keypoints")
        models.keypoints[cls] = str(path)
    # Models named for classes that are not present still load: a deployment may name them all.
    models.keypoints.update({c: p for c, p in given.items() if c not in models.keypoints})
    return models
