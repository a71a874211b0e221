"""export.turns: the turn kind runs the one export sequence (export.sequence), FP32 only and gated
on the keypoint AP its turns give; its cards gain no INT8 fields."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from export.sequence import GATE_EXPORT, GATE_INT8, ExportSequence
from export.turns import TurnExport
from tests.test_export import tiny_checkpoint, tiny_turn_run, zoo_args


class Fp32Only(ExportSequence):
    """A kind like the turn kind: one FP32 file, gated as a whole on a score it is given."""

    precisions, gated, label = ("fp32",), GATE_EXPORT, "fp32 only"

    def __init__(self, root: Path, score: float):
        self.stage, self.out, self.score = root / ".staging", root / "out", score
        self.cfg = {"latency": {"threads": 1}}

    def int8_candidates(self):
        raise AssertionError("a kind without int8 has no candidates")

    def export_float(self, step):
        path = self.stage / "m_fp32.onnx"
        path.write_bytes(b"model")
        step("exported")
        return {"fp32": path}, {"fp32": None}

    def evaluate_float(self, files, step):
        step("evaluated")
        return {"fp32": {"score": self.score}}

    def gate_inputs(self, metrics):
        return {"score": 0.5}, metrics["fp32"]

    def gate(self, reference, candidate):
        passed = candidate["score"] >= reference["score"]
        return {"passed": passed, "reason": f"score {candidate['score']} vs {reference['score']}"}

    def refusal(self, reason):
        return f"REFUSED - {reason}"

    def latency(self, path):
        return {"batch_1": {"median_ms": 1.0}}

    def final_card(self, precision, path, *, metrics, check, latency, machine, quantization, extra_export, notes,
                   zoo):
        return {"model_file": path.name, "metrics": metrics, "zoo": zoo, "quantization": quantization}

    def publish(self, files):
        self.out.mkdir()
        for f in files.values():
            for src in (f, f.with_suffix(".json")):
                src.rename(self.out / src.name)
        shutil.rmtree(self.stage)

    def report(self, published, metrics, checks, latency, machine, status):
        return {"files": published, **status}


def test_a_kind_declares_its_precisions_and_gate():
    assert TurnExport.precisions == ("fp32",) and TurnExport.gated == GATE_EXPORT
    assert TurnExport.run is ExportSequence.run  # no copy of the sequence of its own
    with pytest.raises(TypeError, match="int8"):
        type("Int8NoGate", (ExportSequence,), {"precisions": ("fp32", "int8"), "gated": GATE_EXPORT})
    with pytest.raises(TypeError, match="int8"):
        type("GateNoInt8", (ExportSequence,), {"precisions": ("fp32",), "gated": GATE_INT8})
    with pytest.raises(TypeError, match="precisions"):
        type("NoFp32", (ExportSequence,), {"precisions": ("fp16",), "gated": None})


def test_an_export_gate_publishes_without_int8_fields_or_nothing(tmp_path, capsys):
    result = Fp32Only(tmp_path / "a", 0.6).run(progress=False)
    assert result == {"files": ["fp32"], "published": True, "reason": "score 0.6 vs 0.5"}
    card = json.loads((tmp_path / "a/out/m_fp32.json").read_text())
    assert card["zoo"] == {"published": ["fp32"]} and card["quantization"] is None
    assert not (tmp_path / "a/.staging").exists()

    result = Fp32Only(tmp_path / "b", 0.4).run(progress=False)
    assert result == {"files": [], "published": False, "reason": "score 0.4 vs 0.5"}
    assert not (tmp_path / "b/out").exists() and not (tmp_path / "b/.staging").exists()
    assert "REFUSED - score 0.4 vs 0.5" in capsys.readouterr().err


@pytest.fixture(scope="module")
def int8_zoo(tiny_coco, tmp_path_factory):
    """A one-class zoo whose INT8 model is published (a gate it cannot fail), and a turn run."""
    from edgemap.config import CONFIG_DIR
    from export.zoo import main

    root = tmp_path_factory.mktemp("turnzoo")
    ckpt_path = root / "chair.pt"
    torch.save(tiny_checkpoint(tiny_coco), ckpt_path)
    config = CONFIG_DIR / "export.yaml"
    main(zoo_args(config, root / "zoo", f"classes.chair.checkpoint={ckpt_path}", "int8.max_ap_drop_points=100",
                  "int8.candidates=[{calibrate: minmax, deconv: per_tensor}]"))
    assert (root / "zoo/keypoints_chair_int8.onnx").is_file()
    return {"out": root / "zoo", "config": config, "turn": tiny_turn_run(tiny_coco, root / "turn")}


def _add_turn(zoo, out, *extra):
    from export.zoo import main

    args = zoo_args(zoo["config"], out, "classes.chair.checkpoint=/nonexistent/last.pt",
                    f"classes.chair.turn_checkpoint={zoo['turn'] / 'last.pt'}", "classes.chair.turn_min_prob=1.0",
                    *extra)
    args.add_turn = "chair"
    return main(args)["chair"]


def test_add_turn_runs_the_turn_kind_through_the_sequence(int8_zoo, tmp_path, monkeypatch):
    kinds = []
    run = ExportSequence.run
    monkeypatch.setattr(ExportSequence, "run", lambda self, *a, **k: kinds.append(type(self)) or run(self, *a, **k))
    out = tmp_path / "zoo"
    shutil.copytree(int8_zoo["out"], out)
    result = _add_turn(int8_zoo, out)
    assert kinds == [TurnExport] and result["published"], result["reason"]
    assert "INT8 with the turns" in result["reason"] and set(result["metrics"]) == {"fp32", "fp16", "int8"}
    turn_card = json.loads((out / "turn_chair_fp32.json").read_text())
    assert turn_card["precision"] == "fp32" and turn_card["latency"]["batch_1"]["median_ms"] > 0
    assert not {"quantization", "zoo", "export"} & set(turn_card)  # no INT8 fields it does not have
    assert not list(out.glob("turn_chair_int8*")) and not list(out.glob("turn_chair_fp16*"))


def test_add_turn_refused_by_its_gate_leaves_the_zoo_as_it_was(int8_zoo, tmp_path, capsys):
    out = tmp_path / "zoo"
    shutil.copytree(int8_zoo["out"], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # INT8 with the turns can never be 100 points above FP32: the INT8 part of the turn gate refuses.
    result = _add_turn(int8_zoo, out, "int8.max_ap_drop_points=-100")
    assert not result["published"] and "INT8 with the turns" in result["reason"]
    assert "chair: TURN MODEL REFUSED" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
