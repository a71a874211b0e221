"""The accuracy gate an INT8 model must pass before the zoo publishes it.

INT8 may lose at most `max_drop_points` OKS AP points (AP x 100) against the FP32 export,
both measured with training.evaluate on the same validation split. A model that loses more
is not published; the reason goes into the cards and the zoo README.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

MAX_AP_DROP_POINTS = 1.5


@dataclass(frozen=True)
class GateResult:
    passed: bool
    fp32_ap: float
    int8_ap: float
    drop_points: float  # (fp32 AP - int8 AP) x 100; negative when INT8 scored higher
    max_drop_points: float
    reason: str
    flip_test: dict | None = None  # the same gate on the flip-test APs, where measured

    def to_dict(self) -> dict:
        return asdict(self)


def accuracy_drop(fp32: float, int8: float, max_drop_points: float, metric: str,
                  fields: tuple[str, str] = ("fp32", "int8")) -> tuple[float, bool, str]:
    """(drop in points, passed, reason) of an INT8 score against FP32, both in [0, 1]: the one
    rule behind every gate (keypoint OKS AP here, segmentation mIoU in export.segmentation).
    `fields` name the two values in the error for values out of range."""
    for name, v in zip(fields, (fp32, int8)):
        if v is None or not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"int8 gate: {name} = {v!r} is not an {metric} in [0, 1]")
    drop = round((float(fp32) - float(int8)) * 100.0, 4)
    passed = drop <= max_drop_points
    reason = (f"INT8 {metric} {int8 * 100:.2f} vs FP32 {fp32 * 100:.2f}: a drop of {drop:.2f} points, "
              f"{'within' if passed else 'more than'} the {max_drop_points:g}-point limit")
    if not passed:
        reason += "; INT8 not published"
    return drop, passed, reason


def int8_gate(fp32_ap: float, int8_ap: float, max_drop_points: float = MAX_AP_DROP_POINTS) -> GateResult:
    """Pass when INT8 OKS AP is at most `max_drop_points` points below FP32 (APs in [0, 1])."""
    drop, passed, reason = accuracy_drop(fp32_ap, int8_ap, max_drop_points, "OKS AP", ("fp32_ap", "int8_ap"))
    return GateResult(passed, float(fp32_ap), float(int8_ap), drop, float(max_drop_points), reason)


def gate_both(plain: GateResult, flip_test: GateResult) -> GateResult:
    """One gate from the plain evaluation's and the flip test's: INT8 passes only when both
    drops are within the limit (the runtime can run either way)."""
    passed = plain.passed and flip_test.passed
    strip = "; INT8 not published"
    reason = f"{plain.reason.replace(strip, '')}; with the flip test: {flip_test.reason.replace(strip, '')}"
    if not passed:
        reason += strip
    return GateResult(passed, plain.fp32_ap, plain.int8_ap, plain.drop_points, plain.max_drop_points, reason,
                      flip_test.to_dict())
