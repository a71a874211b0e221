"""edgemap.model_card: the one reader and writer of model cards, on the committed zoo's cards and
on cards written here."""
from __future__ import annotations

import json
import stat

import numpy as np
import pytest

from edgemap.config import REPO_ROOT
from edgemap.model_card import (CARD_VERSION, KeypointCard, ModelCardError, TurnCard, card_path, check_card,
                                kind_of, load_keypoint_card, load_segmentation_card, load_turn_card, read_card,
                                write_card, zoo_cards)

ZOO = REPO_ROOT / "assets" / "zoo"


def test_every_committed_card_reads_and_has_its_kind():
    cards = zoo_cards(ZOO)
    kinds = {c["model_file"]: kind_of(c) for c in cards}
    assert set(kinds.values()) == {"keypoints", "segmentation", "turn"}
    for name, kind in kinds.items():
        path = ZOO / name.replace(".onnx", ".json")
        if kind == "keypoints":
            card = load_keypoint_card(path)
            assert isinstance(card, KeypointCard) and card.stride == 4 and card.cls in ("chair", "table")
            assert card.flip_pairs and card.mean.max() <= 1.0
            check_card(read_card(path), str(path))
        elif kind == "turn":
            assert isinstance(load_turn_card(path), TurnCard)
        else:
            assert load_segmentation_card(path)["classes"]
    # by class, then fp32, fp16, int8
    chair = [c["precision"] for c in cards if c.get("class") == "chair" and kind_of(c) == "keypoints"]
    assert chair == ["fp32", "fp16", "int8"]


def test_committed_cards_are_byte_for_byte_what_the_writer_writes(tmp_path):
    """The writer's layout (indent 1, final newline) is the committed one, so a card rewritten
    unchanged keeps the checksum SHA256SUMS records."""
    for path in sorted(ZOO.glob("*.json")):
        out = write_card(tmp_path / path.name, read_card(path))
        assert out.read_bytes() == path.read_bytes(), path.name
        assert stat.S_IMODE(out.stat().st_mode) == 0o644


def test_reader_refuses_what_it_cannot_read(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("[1, 2]")
    with pytest.raises(ModelCardError, match=r"m.json: field '-': top level must be a JSON object"):
        read_card(path)
    path.write_text("{not json")
    with pytest.raises(ModelCardError, match=r"field '-': cannot read the model card"):
        read_card(path)
    with pytest.raises(ModelCardError, match="cannot read the model card"):
        read_card(tmp_path / "absent.json")
    write_card(path, {"card_version": "2.0", "model_file": "m.onnx"})
    with pytest.raises(ModelCardError, match=r"field 'card_version': '2.0': this reader knows card version 1"):
        read_card(path)
    write_card(path, {"card_version": CARD_VERSION.split(".")[0] + ".7", "model_file": "m.onnx"})
    assert read_card(path)["model_file"] == "m.onnx"  # a newer minor version only adds fields


def test_typed_views_name_the_field_at_fault(tmp_path):
    good = read_card(ZOO / "keypoints_chair_fp32.json")
    for field, value, match in (("input_width", "128", "input_width"), ("color_order", "HSV", "color_order"),
                                ("mean", [0.5, 0.5], "mean/std")):
        write_card(tmp_path / "k.json", {**good, field: value})
        with pytest.raises(ModelCardError, match=match):
            load_keypoint_card(tmp_path / "k.json")
    write_card(tmp_path / "k.json", {**good, "output": {**good["output"], "blur_kernel": 4}})
    with pytest.raises(ModelCardError, match="output.blur_kernel"):
        load_keypoint_card(tmp_path / "k.json")
    # 0-255 mean and std are taken to 0-1
    write_card(tmp_path / "k.json", {**good, "mean": [124.0, 116.0, 104.0], "std": [58.0, 57.0, 57.0]})
    np.testing.assert_allclose(load_keypoint_card(tmp_path / "k.json").mean, np.array([124, 116, 104]) / 255)
    turn = read_card(ZOO / "turn_chair_fp32.json")
    write_card(tmp_path / "t.json", {**turn, "type": "keypoints"})
    with pytest.raises(ModelCardError, match="field 'type'"):
        load_turn_card(tmp_path / "t.json")
    write_card(tmp_path / "s.json", {"input_width": 480})
    with pytest.raises(ModelCardError, match="input_height"):
        load_segmentation_card(tmp_path / "s.json")


def test_zoo_cards_take_only_cards_whose_model_is_there(tmp_path):
    write_card(tmp_path / "keypoints_chair_fp32.json", {"model_file": "keypoints_chair_fp32.onnx", "class": "chair",
                                                        "precision": "fp32"})
    write_card(tmp_path / "keypoints_chair_int8.json", {"model_file": "keypoints_chair_int8.onnx", "class": "chair",
                                                        "precision": "int8"})
    (tmp_path / "keypoints_chair_int8.onnx").write_bytes(b"")
    (tmp_path / "other.json").write_text(json.dumps([1]))
    assert [c["model_file"] for c in zoo_cards(tmp_path)] == ["keypoints_chair_int8.onnx"]
    assert card_path(tmp_path / "keypoints_chair_int8.onnx") == tmp_path / "keypoints_chair_int8.json"
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ModelCardError, match="broken.json"):
        zoo_cards(tmp_path)


def test_kind_of():
    assert kind_of({"model_file": "segmentation_fp32.onnx", "task": "semantic_segmentation"}) == "segmentation"
    assert kind_of({"model_file": "m.onnx", "task": "upright_turn"}) == "turn"
    assert kind_of({"model_file": "keypoints_table_int8.onnx"}) == "keypoints"
    assert kind_of({"model_file": "detector.onnx"}) is None
