import numpy as np

from scenegen.depthnoise import DepthNoise


def _plane(z, shape=(120, 160)):
    return np.full(shape, z)


def test_noise_grows_with_distance_and_keeps_the_mean():
    model = DepthNoise(speckle_drop=0.0)
    rng = np.random.default_rng(0)
    near = model.apply(_plane(1.0), 400.0, rng)
    far = model.apply(_plane(4.0), 400.0, rng)
    assert abs(np.mean(near[near > 0]) - 1.0) < 0.002
    assert abs(np.mean(far[far > 0]) - 4.0) < 0.02
    assert np.std(far[far > 0]) > 8 * np.std(near[near > 0])


def test_holes_at_edges_on_dark_surfaces_and_out_of_range():
    model = DepthNoise(speckle_drop=0.0, edge_drop=1.0, dark_drop=1.0)
    depth = _plane(3.0)
    depth[:, 80:] = 1.5  # a step: an edge at column 80
    depth[:10] = 0.2  # closer than the minimum range
    rgb = np.full(depth.shape + (3,), 200, np.uint8)
    rgb[100:, :20] = 5  # a dark patch
    out = model.apply(depth, 400.0, np.random.default_rng(1), rgb)
    assert np.all(out[20:90, 78:82] == 0)
    assert np.all(out[100:, :20] == 0)
    assert np.all(out[:10] == 0)
    assert np.all(out[20:90, 30:60] > 0)


def test_same_seed_same_noise():
    model = DepthNoise()
    a = model.apply(_plane(2.0), 400.0, np.random.default_rng(5))
    b = model.apply(_plane(2.0), 400.0, np.random.default_rng(5))
    assert np.array_equal(a, b)
