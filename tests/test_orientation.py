"""Upright turns: the label geometry, turned crops in training and runtime, the turn model."""
import json

import cv2
import numpy as np
import pytest
import torch

from export import turns as export_turns
from runtime.edge import keypoints as rk
from runtime.edge.orientation import TurnModel, choose_turns, load_turn_card
from training import orientation
from training.data import TopDownDataset
from edgemap.topdown import box_center_size, crop_affine
from training.transforms import CropConfig, turn_of_direction, upright_turn
from edgemap.schema import class_schema


def _rotate_dir(d, quarter_turns):
    """An image direction (y down) as it points in a crop turned by `quarter_turns` (crop_affine)."""
    a = np.deg2rad(90.0 * quarter_turns)
    return np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) @ d


def test_directions_turn_and_the_augmented_label_follows():
    assert [turn_of_direction(np.array(d, float)) for d in ((0, -1), (1, 0), (0, 1), (-1, 0), (0, 0))] == [0, 1, 2, 3, 0]
    rng = np.random.default_rng(0)
    for _ in range(200):
        d = rng.normal(size=2)
        label, q, flip = turn_of_direction(d), int(rng.integers(4)), bool(rng.integers(2))
        seen = _rotate_dir(d, q) * ([-1, 1] if flip else [1, 1])
        if abs(np.degrees(np.arctan2(d[0], -d[1])) % 90 - 45) < 5:
            continue  # near a diagonal the rounding may go either way
        target = orientation.augmented_target(label, q, flip)
        assert target == turn_of_direction(seen)
        up = _rotate_dir(seen, target)  # the seen crop turned by its target: the direction points up
        assert -up[1] > abs(up[0])


def test_upright_turn_follows_a_camera_roll(tiny_coco):
    data = json.loads((tiny_coco / "annotations" / "val.json").read_text())
    ann, image = data["annotations"][0], data["images"][0]
    schema = class_schema("chair")
    assert upright_turn(ann, image, schema) == 0  # standing chairs, cameras above them
    T = np.asarray(ann["T_cam_object"], float).reshape(4, 4)
    K = np.asarray(image["K"], float)
    for k in range(4):
        # Roll the camera about its optical axis by k * 90 degrees (K's principal point is the
        # image centre): the picture turns clockwise, so k counter-clockwise turns set it upright.
        a = np.deg2rad(90.0 * k)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        rolled = {k2: v for k2, v in ann.items() if k2 != "keypoints_3d"}
        rolled["T_cam_object"] = (np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]) @ T).reshape(-1).tolist()
        assert upright_turn(rolled, {**image, "K": K.tolist()}, schema) == k
    assert upright_turn(ann, {k: v for k, v in image.items() if k != "K"}, schema) is None


def test_runtime_turned_crops_are_the_training_crops():
    card = rk.KeypointCard("chair", ["a"] * 6, 64, 96, "RGB", np.zeros(3), np.ones(3), 1.25, 64 / 96, 4, "fp32")
    box = [30.0, 40.0, 50.0, 20.0]
    for turn in range(4):
        c_rt, s_rt = box_center_size(box, card, turn)
        c_tr, s_tr = box_center_size(box, CropConfig(64, 96, 1.25), turn)
        assert np.allclose(c_rt, c_tr) and np.allclose(s_rt, s_tr)
        # The edge node's exact quarter turns, and the same turns in degrees as training passes
        # them (added to its rotation augmentation), give the same crop.
        assert np.allclose(crop_affine(c_rt, s_rt, 64, 96, turn), crop_affine(c_tr, s_tr, 64, 96, rotation_deg=90.0 * turn),
                           atol=1e-12)
    # A lying box (wide) fills the tall crop once turned: its long side runs along the crop's height.
    assert box_center_size(box, card, 1)[1][1] < box_center_size(box, card, 0)[1][1]


def test_turned_crop_is_the_rotated_crop(tiny_coco):
    card = rk.KeypointCard("chair", ["a"] * 6, 64, 64, "RGB", np.zeros(3), np.ones(3), 1.25, 1.0, 4, "fp32")
    km = rk.KeypointModel.__new__(rk.KeypointModel)  # crops() needs only the card
    km.card = card
    img = cv2.cvtColor(cv2.imread(str(tiny_coco / "images" / "val" / "00000000.jpg")), cv2.COLOR_BGR2RGB)
    box = np.array([[30.0, 20.0, 40.0, 40.0]])
    base = km.crops(img, box)[0][0].transpose(1, 2, 0)
    for turn in range(1, 4):
        turned = km.crops(img, box, np.array([turn]))[0][0].transpose(1, 2, 0)
        expect = np.rot90(base, turn)  # counter-clockwise, as the crop turns
        assert np.abs(turned - expect)[2:-2, 2:-2].max() < 3.0 / 255  # bilinear sampling's rounding


def test_choose_turns_keeps_zero_unless_sure():
    probs = np.array([[0.7, 0.1, 0.1, 0.1], [0.2, 0.6, 0.1, 0.1], [0.3, 0.4, 0.2, 0.1]])
    assert choose_turns(probs, 0.5).tolist() == [0, 1, 0]
    assert choose_turns(probs, 0.0).tolist() == [0, 1, 1]


@pytest.fixture(scope="module")
def turn_run(tiny_coco, tmp_path_factory):
    out = tmp_path_factory.mktemp("turn") / "run"
    orientation.main(["train", "--class", "chair", "--train", str(tiny_coco), "--val", str(tiny_coco), "--out", str(out),
                      "--steps", "3", "--batch-size", "4", "--eval-every", "3", "--input-size", "64", "--workers", "0"])
    return out


def test_turn_model_trains_resumes_and_exports(turn_run, tiny_coco, capsys):
    ckpt = torch.load(turn_run / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["kind"] == "turn" and ckpt["step"] == 3 and ckpt["metrics"]["upright"] == 8
    log = [json.loads(line) for line in (turn_run / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 3 and 0.0 <= log[-1]["accuracy"] <= 1.0
    # A finished run resumes to its end and does nothing more.
    orientation.main(["train", "--class", "chair", "--train", str(tiny_coco), "--val", str(tiny_coco),
                      "--out", str(turn_run), "--steps", "3", "--batch-size", "4", "--input-size", "64", "--workers", "0"])
    assert "resumed from" in capsys.readouterr().out
    onnx_path = turn_run / "turn.onnx"
    export_turns.main(["--checkpoint", str(turn_run / "last.pt"), "--out", str(onnx_path)])
    card = load_turn_card(onnx_path.with_suffix(".json"))
    assert (card.cls, card.input_width, card.input_height) == ("chair", 64, 64)
    # onnxruntime on the runtime's crops gives PyTorch's probabilities.
    model = TurnModel(onnx_path, threads=1)
    ds = TopDownDataset(tiny_coco / "annotations/val.json", tiny_coco / "images/val", "chair", CropConfig(64, 64),
                        codec=None, min_keypoints=0)
    a = ds.anns[0]
    img = ds.read_image(a["image_id"])
    probs = model.probabilities(img, [a["bbox"]])
    net, _ = orientation.load_net(turn_run / "last.pt")
    with torch.no_grad():
        ref = torch.softmax(net(torch.from_numpy(model.crops(img, np.array([a["bbox"]])))), -1).numpy()
    assert probs.shape == (1, 4) and np.abs(probs - ref).max() < 1e-4
    m = orientation.main(["evaluate", "--model", str(onnx_path), "--val", str(tiny_coco)])
    assert m["upright"] == 8 and m["lying"] == 0


def test_a_wrong_card_is_named(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps({"type": "heatmaps"}))
    with pytest.raises(ValueError, match=r"m.json: field 'type'"):
        load_turn_card(tmp_path / "m.json")
