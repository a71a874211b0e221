"""export.sequence: the INT8 choice and the per-precision card fields every kind of export shares
(the whole sequence runs end to end in tests/test_export.py and tests/test_export_segmentation.py)."""
from __future__ import annotations

from pathlib import Path

from export.gate import int8_gate
from export.sequence import FP16_NOTES, ExportSequence, precision_fields


class Kind(ExportSequence):
    score_key, score_name = "AP", "AP"

    def candidate_summary(self, t):
        return {**t["candidate"], "oks_ap": t["metrics"]["AP"]}

    def refusal(self, reason):
        return f"kind: INT8 REFUSED - {reason}"


def _tried(name, ap, fp32_ap=0.60, nonzero=0):
    gate = int8_gate(fp32_ap, ap, 1.5)
    return {"file": Path(name), "candidate": {"calibrate": name}, "metrics": {"AP": ap}, "gate": gate,
            "qdq": {"zero_points": {"nonzero": nonzero}}, "check": {},
            "eligible": gate.passed and nonzero == 0,
            "reason": gate.reason if nonzero == 0 else "non-zero zero points (not symmetric)"}


def test_the_best_eligible_candidate_is_chosen():
    tried = [_tried("a", 0.595), _tried("b", 0.62, nonzero=3), _tried("c", 0.598), _tried("d", 0.50)]
    best, status = Kind().choose_int8(tried)
    assert best["candidate"] == {"calibrate": "c"}  # b scores higher but is not symmetric
    assert status["published"] and status["chosen"] == {"calibrate": "c"} and status["reason"] == best["reason"]
    assert [c["oks_ap"] for c in status["candidates"]] == [0.595, 0.62, 0.598, 0.50]


def test_a_refusal_gives_the_closest_candidates_reason(capsys):
    best, status = Kind().choose_int8([_tried("a", 0.55), _tried("b", 0.57)])
    assert best is None and not status["published"]
    assert "INT8 OKS AP 57.00 vs FP32 60.00" in status["reason"] and "not published" in status["reason"]
    assert "kind: INT8 REFUSED - INT8 OKS AP 57.00" in capsys.readouterr().err
    _, status = Kind().choose_int8([])
    assert status["reason"] == "no INT8 candidates configured"


def test_card_fields_per_precision():
    assert precision_fields("fp32", None) == (None, {}, [])
    quant, extra, notes = precision_fields("fp16", None)
    assert quant is None and "keep_io_types=True" in extra["fp16"] and notes == FP16_NOTES
    best = _tried("c", 0.598)
    best["candidate"] = {"calibrate": "percentile", "from": "qat"}
    best["qdq"] = {"op_counts": {}, "zero_points": {"nonzero": 0}}
    quant, extra, notes = precision_fields("int8", best)
    assert quant["calibrate"] == "percentile" and quant["from"] == "qat" and quant["format"] == "QDQ"
    assert quant["gate"] == best["gate"].to_dict() and quant["graph"] is best["qdq"]
    assert quant["biases"].startswith("float32") and extra == {} and notes == []
