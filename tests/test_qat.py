"""Quantization-aware fine-tuning (training.qat): BatchNorm folding keeps the function, the
simulated rounding is symmetric INT8 as export.quantize builds it, QAT runs train, resume and
give ordinary checkpoints, and their INT8 export has zero-valued zero points."""
import numpy as np
import torch

from edgemap.config import REPO_ROOT
from training import qat, train
from training.model import ModelConfig, SimpleBaseline, load_checkpoint_model
from test_training import _log, _train_args


def _trained_like(seed=0) -> SimpleBaseline:
    """A small model with non-trivial BatchNorm statistics (as after training)."""
    torch.manual_seed(seed)
    m = SimpleBaseline(ModelConfig(num_keypoints=6, head_channels=[16, 16, 16], input_width=64, input_height=64))
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            n = mod.num_features
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
            assert n > 0
    for mod in m.head.modules():
        if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            torch.nn.init.normal_(mod.weight, std=0.1)
    torch.nn.init.normal_(m.final.weight, std=0.1)
    return m.eval()


def test_folding_batchnorms_keeps_the_output_and_the_layout():
    m = _trained_like()
    x = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        before = m(x)
    folded = qat.fold_batchnorms(m)
    assert folded == 37  # every Conv / ConvTranspose + BatchNorm pair of MobileNetV3-Small and the head
    m.train()  # a folded BatchNorm stays in eval mode: no batch statistics
    with torch.no_grad():
        after = m(x)
    assert torch.allclose(before, after, atol=1e-5 * before.abs().max().item())
    fresh = SimpleBaseline(m.cfg)
    fresh.load_state_dict(m.state_dict())  # still SimpleBaseline's keys


def test_weights_are_rounded_symmetric_int8_per_channel():
    conv = torch.nn.Conv2d(4, 8, 3)
    torch.nn.init.normal_(conv.weight)
    q = qat.WeightFakeQuant(axis=0)(conv.weight).detach()
    for ch in range(8):
        w, wq = conv.weight[ch].detach(), q[ch]
        step = w.abs().max() / qat.QMAX
        levels = torch.round(wq / step)
        assert torch.allclose(levels * step, wq, atol=1e-6)  # on the grid, zero point 0
        assert levels.abs().max() <= qat.QMAX
        assert (wq - w).abs().max() <= step / 2 + 1e-6
    deconv = torch.nn.ConvTranspose2d(4, 8, 4)
    qt = qat.WeightFakeQuant(axis=None)(deconv.weight).detach()
    step = deconv.weight.detach().abs().max() / qat.QMAX
    assert torch.allclose(torch.round(qt / step) * step, qt, atol=1e-6)  # one scale for the tensor


def test_prepared_model_simulates_int8_and_gives_back_float_weights():
    m = _trained_like()
    x = torch.randn(4, 3, 64, 64)
    with torch.no_grad():
        ref = m(x)
    done = qat.prepare(m)
    assert done == {"batchnorms_folded": 37, "convolutions": 56}
    m.train()
    with torch.no_grad():
        m(x)  # the observers see the activations' ranges
    m.eval()
    qat.set_observers(m, False)
    with torch.no_grad():
        sim = m(x)
    err = (sim - ref).abs().max().item()
    assert 0 < err < 0.25 * ref.abs().max().item()  # rounded, but the same function
    plain = SimpleBaseline(m.cfg).eval()
    plain.load_state_dict(qat.float_state_dict(m))  # strict: SimpleBaseline's layout
    with torch.no_grad():
        assert torch.allclose(plain(x), ref, atol=1e-4 * ref.abs().max().item())
    grads = [p for p in m.parameters() if p.requires_grad]
    assert grads and all(p.dim() == 4 or p.dim() == 1 for p in grads)


def test_qat_run_resumes_and_exports_symmetric_int8(tiny_coco, tmp_path):
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "float", **{"schedule.max_steps": 2})))
    qat_sets = {"qat.enabled": "true", "qat.freeze_observers_step": 2, "model.init_from": str(tmp_path / "float" / "last.pt"),
                "optim.lr": 1e-4}
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "qat", **qat_sets, **{"schedule.max_steps": 3})))
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "qat", **qat_sets, **{"schedule.max_steps": 4})
                                 + ["--resume"]))
    assert [r["step"] for r in _log(tmp_path, "qat") if r["kind"] == "train"] == [1, 2, 3, 4]
    model, ckpt = load_checkpoint_model(tmp_path / "qat" / "last.pt")  # an ordinary checkpoint
    assert ckpt["qat"] == {"enabled": True, "freeze_observers_step": 2, "distill_weight": 0.0} and ckpt["step"] == 4
    state = ckpt["qat_state"]
    assert any(k.endswith("observer_enabled") for k in state)
    assert all(int(v) == 0 for k, v in state.items() if k.endswith("observer_enabled"))  # frozen at step 2

    from export.onnx_export import export_onnx
    from export.quantize import inspect_qdq, quantize_int8

    fp32 = export_onnx(model, tmp_path / "qat_fp32.onnx", (96, 64), 17)
    crops = np.random.default_rng(0).normal(size=(8, 3, 96, 64)).astype(np.float32)
    graph = inspect_qdq(quantize_int8(fp32, tmp_path / "qat_int8.onnx", crops))
    assert graph["zero_points"]["tensors"] > 0 and graph["zero_points"]["nonzero"] == 0
    assert graph["weights"]["ConvTranspose"] == {"per_tensor": 3}
    assert (REPO_ROOT / "configs" / "train_qat.yaml").is_file()


def test_a_missing_float_model_is_named(tiny_coco, tmp_path):
    import pytest

    args = _train_args(tiny_coco, tmp_path, "qat", **{"qat.enabled": "true", "model.init_from": str(tmp_path / "no.pt")})
    with pytest.raises(SystemExit, match="model.init_from: .*no.pt not found"):
        train.main(train.get_args_parser().parse_args(args))


def test_distillation_fits_the_float_teacher(tiny_coco, tmp_path, monkeypatch):
    """qat.distill_weight adds its weight times the MSE to the float model's heatmaps (the
    teacher: model.init_from, frozen) to the loss; the checkpoint records the weight; a run
    without a float checkpoint to learn from is refused, naming the field."""
    import pytest

    assert train.distillation_loss(torch.zeros(1, 2, 3, 3), torch.full((1, 2, 3, 3), 2.0)).item() == 2.0
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "float", **{"schedule.max_steps": 2})))
    sets = {"qat.enabled": "true", "model.init_from": str(tmp_path / "float" / "last.pt"), "optim.lr": 0.0,
            "schedule.max_steps": 1}
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "plain", **sets)))
    seen = []

    def recorded(pred, teacher):
        seen.append((pred.shape, teacher.shape, teacher.requires_grad))
        return torch.tensor(0.5)

    monkeypatch.setattr(train, "distillation_loss", recorded)
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "distil", **sets, **{"qat.distill_weight": 2.0})))
    plain, distil = (_log(tmp_path, n)[0]["loss"] for n in ("plain", "distil"))
    assert distil == pytest.approx(plain + 2.0 * 0.5, rel=1e-6)
    assert len(seen) == 1 and seen[0][0] == seen[0][1] and not seen[0][2]
    assert load_checkpoint_model(tmp_path / "distil" / "last.pt")[1]["qat"]["distill_weight"] == 2.0
    bad = _train_args(tiny_coco, tmp_path, "bad", **{**sets, "qat.distill_weight": 1.0, "model.init_from": "null"})
    with pytest.raises(SystemExit, match="qat.distill_weight"):
        train.main(parser.parse_args(bad))
