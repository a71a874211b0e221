"""The heatmap codec: encode then decode returns the keypoints; flips are exact."""
import numpy as np
import pytest

from edgemap.schema import class_schema
from training.codec import HeatmapCodec, flip_heatmaps
from training.transforms import flip_keypoints


def _random_keypoints(rng, k, w, h, margin=8):
    xy = rng.uniform([margin, margin], [w - margin, h - margin], (k, 2))
    return np.concatenate([xy, np.full((k, 1), 2.0)], 1)


@pytest.mark.parametrize("blur", [0, 5])
@pytest.mark.parametrize("sigma", [1.5, 2.0, 3.0])
def test_round_trip_within_a_tenth_of_a_pixel(sigma, blur):
    codec = HeatmapCodec(192, 256, stride=4, sigma=sigma, blur_kernel=blur)
    rng = np.random.default_rng(0)
    # DARK's blur is biased within a few cells of the heatmap border; the plain decode is not.
    margin = 16 if blur else 6
    kp = np.stack([_random_keypoints(rng, 8, 192, 256, margin) for _ in range(20)])
    heatmaps = np.stack([codec.encode(k)[0] for k in kp])
    assert heatmaps.shape == (20, 8, 64, 48)
    xy, conf = codec.decode(heatmaps)
    err = np.abs(xy - kp[..., :2])
    assert err.max() < 0.1, err.max()
    assert np.all(conf > 0.8)


def test_invisible_and_outside_keypoints_have_zero_weight():
    codec = HeatmapCodec(96, 128, sigma=2.0)
    kp = np.array([[40.0, 50.0, 2], [10.0, 10.0, 0], [-30.0, 20.0, 1], [50.0, 60.0, 1]])
    heatmaps, weights = codec.encode(kp)
    assert weights.tolist() == [1, 0, 0, 1]
    assert heatmaps[1].max() == 0 and heatmaps[2].max() == 0
    assert heatmaps[0].max() == pytest.approx(1.0, abs=0.1)


def test_single_heatmap_stack_decodes():
    codec = HeatmapCodec(96, 128)
    kp = np.array([[33.3, 71.7, 2.0]])
    xy, conf = codec.decode(codec.encode(kp)[0])
    assert xy.shape == (1, 2) and conf.shape == (1,)
    assert np.allclose(xy[0], kp[0, :2], atol=0.1)


@pytest.mark.parametrize("cls", ["chair", "table"])
def test_flipped_heatmaps_equal_heatmaps_of_flipped_keypoints(cls):
    schema = class_schema(cls)
    codec = HeatmapCodec(96, 128, sigma=2.0)
    kp = _random_keypoints(np.random.default_rng(1), schema.num_keypoints, 96, 128)
    original, _ = codec.encode(kp)
    flipped, _ = codec.encode(flip_keypoints(kp, 96, schema))
    back = flip_heatmaps(flipped[None], schema.flip_permutation())[0]
    assert np.allclose(back, original, atol=1e-5)


class _FixedSession:
    """An onnxruntime stand-in that returns given heatmaps whatever the input."""

    def __init__(self, heatmaps):
        self.heatmaps = heatmaps

    def run(self, _outputs, _feeds):
        return [self.heatmaps]


@pytest.mark.parametrize("blur", [0, 5])
def test_training_and_runtime_decode_the_same_heatmaps_to_the_same_keypoints(blur):
    """training.evaluate's decode (HeatmapCodec.decode, then the inverse of the training crop's
    affine) and the edge node's (KeypointModel.predict) give bit-identical image keypoints."""
    from runtime.edge.keypoints import KeypointCard, KeypointModel
    from edgemap.topdown import box_center_size, crop_affine
    from training.transforms import CropConfig, apply_affine, invert_affine

    rng = np.random.default_rng(3)
    schema = class_schema("chair")
    k, n, w, h = schema.num_keypoints, 40, 64, 96  # 40 x K maps: more than cv2's 512 channels per blur
    codec = HeatmapCodec(w, h, stride=4, sigma=2.0, blur_kernel=blur)
    # Network-like maps: Gaussians at random points, noise, some empty and some negative cells.
    hm = np.stack([codec.encode(_random_keypoints(rng, k, w, h, margin=-4))[0] for _ in range(n)])
    hm += rng.normal(0, 0.05, hm.shape).astype(np.float32)
    hm[0, :3] = 0.0
    boxes = np.concatenate([rng.uniform(0, 300, (n, 2)), rng.uniform(5, 200, (n, 2))], 1)

    km = KeypointModel.__new__(KeypointModel)  # predict() needs the card, a session and its input
    km.card = KeypointCard("chair", list(schema.keypoints), w, h, "RGB", np.zeros(3), np.ones(3), 1.25,
                           w / h, 4, "fp32", blur_kernel=blur)
    km.session, km.input_name, km.input_dtype, km.flip_permutation = _FixedSession(hm), "input", np.float32, None
    runtime_xy, runtime_conf = km.predict(np.zeros((400, 500, 3), np.uint8), boxes)

    crop = CropConfig(w, h, 1.25)
    xy, conf = codec.decode(hm)
    training_xy = np.stack([apply_affine(invert_affine(crop_affine(*box_center_size(b, crop), w, h)), xy[i])
                            for i, b in enumerate(boxes)])
    assert np.array_equal(runtime_xy, training_xy)
    assert np.array_equal(runtime_conf, conf.astype(float))
