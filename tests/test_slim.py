"""training.slim: a trained head made narrower keeps its most important channels exactly."""
import numpy as np
import pytest
import torch

from export.onnx_export import export_onnx
from tests.test_onnx_import import _trained_looking
from tests.test_training import _train_args
from training import slim, train
from training.model import ModelConfig

CFG = ModelConfig(num_keypoints=6, head_channels=[32, 32, 32], input_width=64, input_height=96)


@pytest.mark.parametrize("head", ["deconv", "upsample"])
def test_dropping_dead_channels_keeps_the_function(head):
    """Channels whose BatchNorm outputs zero (gain and shift 0: ReLU gives 0) rank last and
    carry nothing, so a head without them computes exactly what the full one does."""
    model = _trained_looking(ModelConfig(**{**CFG.to_dict(), "head": head}))
    dead = [torch.arange(0, 32, 2), torch.arange(1, 32, 2), torch.arange(0, 16)]  # 16 of 32 per stage
    with torch.no_grad():
        for stage, d in zip(model.head, dead):
            bn = slim._up(stage)[1]
            bn.weight[d] = 0.0
            bn.bias[d] = 0.0
    small, kept = slim.slim(model, [16, 16, 16])
    assert small.cfg.head_channels == [16, 16, 16]
    for k, d in zip(kept, dead):
        assert not set(k) & set(d.tolist()) and k == sorted(k)
    x = torch.randn(2, 3, 96, 64)
    with torch.no_grad():
        assert torch.allclose(small(x), model(x), atol=1e-6)
    full, _ = slim.slim(model, [32, 32, 32])  # keeping every channel is the identity
    with torch.no_grad():
        assert torch.equal(full(x), model(x))
    with pytest.raises(ValueError, match="stage 0 has 32 channels"):
        slim.slim(model, [64, 16, 16])


def test_slimmed_zoo_model_warm_starts_training(tiny_coco, tmp_path):
    path = export_onnx(_trained_looking(CFG), tmp_path / "zoo.onnx", (96, 64))
    out = tmp_path / "slim.pt"
    assert slim.main(["--checkpoint", str(path), "--head-channels", "16", "16", "8", "--out", str(out)]) == 0
    ck = torch.load(out, weights_only=False)
    assert ck["model_config"]["head_channels"] == [16, 16, 8] and len(ck["kept_channels"][2]) == 8
    train.main(train.get_args_parser().parse_args(_train_args(tiny_coco, tmp_path, "slim64", **{
        "schedule.max_steps": 1, "model.init_from": str(out), "model.head_channels": "[16, 16, 8]",
        "optim.lr": 1e-9, "schedule.warmup_steps": 0})))
    trained = torch.load(tmp_path / "slim64" / "last.pt", weights_only=False)["state_dict"]
    assert np.abs(trained["final.weight"].numpy() - ck["state_dict"]["final.weight"].numpy()).max() < 1e-5
    with pytest.raises(SystemExit, match="not found"):
        slim.main(["--checkpoint", str(tmp_path / "none.pt"), "--head-channels", "8", "8", "8", "--out", str(out)])
    # A training checkpoint slimmed again describes itself like one: evaluation reads it.
    again = tmp_path / "again.pt"
    slim.main(["--checkpoint", str(tmp_path / "slim64" / "last.pt"), "--head-channels", "8", "8", "8", "--out", str(again)])
    from training.evaluate import load_predictor

    predictor = load_predictor(again)
    assert predictor.card["class"] == "chair" and predictor.card["architecture"]["head_channels"] == [8, 8, 8]
    assert predictor.card["output"]["flip_pairs"]
