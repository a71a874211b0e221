"""Warm starts from exported ONNX models (training.onnx_import): the weights come back exactly,
the folded BatchNorms get a scale back, a different architecture is refused by name."""
import numpy as np
import onnxruntime as ort
import pytest
import torch

from export.onnx_export import export_onnx
from tests.test_training import _train_args
from training import onnx_import, train
from training.model import ModelConfig, SimpleBaseline


def _trained_looking(cfg: ModelConfig, seed: int = 0) -> SimpleBaseline:
    """A model whose BatchNorms are not identities, so that folding them matters."""
    torch.manual_seed(seed)
    model = SimpleBaseline(cfg)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
        model.final.weight.normal_(std=0.05)
    return model.eval()


@pytest.mark.parametrize("head", ["deconv", "upsample"])
def test_weights_round_trip_through_onnx(tmp_path, head):
    cfg = ModelConfig(num_keypoints=6, head=head, head_channels=[32, 32, 32], input_width=64, input_height=96)
    path = export_onnx(_trained_looking(cfg), tmp_path / "m.onnx", (96, 64))
    assert onnx_import.architecture(path) == {"backbone": "mobilenet_v3_small", "head": head,
                                              "head_channels": [32, 32, 32], "num_keypoints": 6}
    fresh = SimpleBaseline(cfg)
    done = onnx_import.load_onnx_weights(fresh, path, torch.zeros(1, 3, 96, 64))
    assert done["loaded"] == 56 and len(done["folded"]) == (34 if head == "deconv" else 37)  # upsample: head BNs fold too
    x = torch.randn(3, 3, 96, 64)
    ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"input": x.numpy()})[0]
    fresh.eval()
    with torch.no_grad():
        assert np.abs(fresh(x).numpy() - ref).max() < 1e-4
    # Re-scaling the folded BatchNorms keeps the eval-mode function ...
    batches = [torch.randn(8, 3, 96, 64) for _ in range(4)]
    assert onnx_import.calibrate_folded_batchnorms(fresh, done["folded"], batches) == 32
    with torch.no_grad():
        assert np.abs(fresh(x).numpy() - ref).max() < 1e-4
    # ... and gives training mode (batch statistics) the same function on such data: each
    # folded BatchNorm's batch-statistics output on the calibration inputs equals its stored one.
    modules = dict(fresh.named_modules())
    seen = {}
    hooks = [modules[n].register_forward_hook(lambda m, i, o, n=n: seen.__setitem__(n, i[0])) for n in done["folded"]]
    with torch.no_grad():
        fresh(torch.cat(batches))
    for h in hooks:
        h.remove()
    with torch.no_grad():
        for name in done["folded"]:
            bn, z = modules[name], seen[name]
            assert float(bn.weight.min()) > 0
            stored = torch.nn.functional.batch_norm(z, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
            batch = torch.nn.functional.batch_norm(z, None, None, bn.weight, bn.bias, True, 0.0, bn.eps)
            assert (stored - batch).abs().max() < 1e-3 * max(1.0, float(stored.abs().max()))


def test_a_different_architecture_is_refused(tmp_path):
    cfg = ModelConfig(num_keypoints=6, head_channels=[32, 32, 32], input_width=64, input_height=96)
    path = export_onnx(_trained_looking(cfg), tmp_path / "m.onnx", (96, 64))
    other = SimpleBaseline(ModelConfig(num_keypoints=6, head_channels=[64, 32, 32], input_width=64, input_height=96))
    with pytest.raises(ValueError, match=r"m\.onnx: node .*weight shape"):
        onnx_import.load_onnx_weights(other, path, torch.zeros(1, 3, 96, 64))
    table = SimpleBaseline(ModelConfig(num_keypoints=8, head_channels=[32, 32, 32], input_width=64, input_height=96))
    with pytest.raises(ValueError, match="architecture differs"):
        onnx_import.load_onnx_weights(table, path, torch.zeros(1, 3, 96, 64))


def test_training_warm_starts_from_an_onnx_model(tiny_coco, tmp_path):
    cfg = ModelConfig(num_keypoints=6, head_channels=[128, 128, 128], input_width=64, input_height=96)
    path = export_onnx(_trained_looking(cfg), tmp_path / "zoo.onnx", (96, 64))
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "from_onnx", **{
        "schedule.max_steps": 1, "model.init_from": str(path), "optim.lr": 1e-9, "schedule.warmup_steps": 0,
        "data.val_root": str(tiny_coco)})))
    ck = torch.load(tmp_path / "from_onnx" / "last.pt", weights_only=False)
    assert ck["config"]["model"]["init_from"] == str(path) and ck["config"]["data"]["val_root"] == str(tiny_coco)
    # One step at a tiny learning rate: the convolutions are still the file's.
    w = ck["state_dict"]["final.weight"].numpy()
    import onnx
    from onnx import numpy_helper
    init = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}
    assert any(v.shape == w.shape and np.abs(v - w).max() < 1e-5 for v in init.values())
    with pytest.raises(SystemExit, match="model.head_channels"):
        train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "wrong", **{
            "schedule.max_steps": 1, "model.init_from": str(path), "model.head_channels": "[64, 64, 64]"})))


def test_segmentation_warm_starts_from_its_onnx_model(tiny_coco, tmp_path):
    from export.segmentation import OUTPUT_NAME
    from training import segmentation as seg

    cfg = seg.SegModelConfig(input_width=128, input_height=96)
    torch.manual_seed(0)
    model = seg.SegNet(cfg).eval()
    path = export_onnx(model, tmp_path / "seg.onnx", (96, 128), output_name=OUTPUT_NAME)
    fresh = seg.SegNet(cfg)
    done = onnx_import.load_onnx_weights(fresh, path, torch.zeros(1, 3, 96, 128))
    x = torch.randn(2, 3, 96, 128)
    ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"input": x.numpy()})[0]
    with torch.no_grad():
        assert np.abs(fresh.eval()(x).numpy() - ref).max() < 1e-4
    one = f"{{root: {tiny_coco}, cls: chair, train_split: train, val_split: val}}"
    seg.main(seg.get_args_parser().parse_args([
        "train", "--set", f"data.sets=[{one}]", "--set", f"output.dir={tmp_path}", "--set", "name=s",
        "--set", "data.workers=0", "--set", "model.input_width=128", "--set", "model.input_height=96",
        "--set", "optim.batch_size=4", "--set", "schedule.max_steps=1", "--set", f"model.init_from={path}"]))
    _, ck = seg.load_seg_checkpoint(tmp_path / "s" / "last.pt")
    assert ck["step"] == 1 and ck["config"]["model"]["init_from"] == str(path)
    # `evaluate --checkpoint X.onnx` scores the exported model as the checkpoint it came from.
    trained, _ = seg.load_seg_checkpoint(tmp_path / "s" / "last.pt")
    onnx_path = export_onnx(trained, tmp_path / "s.onnx", (96, 128), output_name=OUTPUT_NAME)
    common = ["evaluate", "--set", f"data.sets=[{one}]", "--set", f"output.dir={tmp_path}", "--set", "name=s",
              "--set", "model.input_width=128", "--set", "model.input_height=96", "--no-instances"]
    from_pt = seg.main(seg.get_args_parser().parse_args(common))
    from_onnx = seg.main(seg.get_args_parser().parse_args(common + ["--checkpoint", str(onnx_path)]))
    assert from_onnx["mIoU"] == pytest.approx(from_pt["mIoU"], abs=1e-6)
