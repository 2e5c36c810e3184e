import numpy as np

from agent.normalizer import Normalizer


def test_mean_and_std_match_numpy_over_several_updates():
    rng = np.random.default_rng(0)
    data = rng.normal([1.0, -2.0, 5.0], [0.5, 2.0, 3.0], size=(1000, 3))
    norm = Normalizer(3, eps=1e-6, clip=100.0)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean, data.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(norm.std, data.std(axis=0), rtol=1e-4)
    np.testing.assert_allclose(
        norm.normalize(data), (data - data.mean(0)) / data.std(0), rtol=1e-3, atol=1e-4
    )


def test_std_floor_and_clipping():
    norm = Normalizer(2, eps=0.01, clip=5.0)
    norm.update(np.array([[3.0, 0.0], [3.0, 2.0]]))
    # Constant first feature: std floored at eps, not zero.
    assert norm.std[0] == np.float32(0.01)
    out = norm.normalize(np.array([[4.0, 1.0], [2.0, 100.0]]))
    assert out[0, 0] == 5.0 and out[1, 0] == -5.0  # clipped
    assert out[0, 1] == 0.0
    assert out[1, 1] == 5.0


def test_state_round_trip_reproduces_statistics():
    rng = np.random.default_rng(1)
    a = Normalizer(4)
    a.update(rng.normal(size=(50, 4)))
    b = Normalizer(4)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.std, b.std)
    more = rng.normal(size=(10, 4))
    a.update(more)
    b.update(more)
    np.testing.assert_array_equal(a.std, b.std)
