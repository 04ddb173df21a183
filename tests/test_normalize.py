"""normalize.py: min-max statistics and [-1, 1] normalization, numpy and torch alike, and the
statistics check."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dp_tutorial.normalize import check_stats, get_data_stats, normalize_data, unnormalize_data

finite = st.floats(-1e4, 1e4, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(
    x=hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=3, max_side=6), elements=finite)
)
def test_normalization_round_trips_into_unit_range(x):
    stats = get_data_stats(x)
    assert stats["min"].dtype == np.float32 and stats["min"].shape == (x.shape[-1],)
    normed = normalize_data(x, stats)
    assert np.all(np.abs(normed) <= 1 + 1e-5)
    float32_resolution = 1e-6 * max(1.0, float(np.abs(x).max()))
    np.testing.assert_allclose(unnormalize_data(normed, stats), x, atol=4 * float32_resolution)
    # Torch in, torch out, same numbers.
    tensor = torch.from_numpy(x)
    torch_normed = normalize_data(tensor, stats)
    assert isinstance(torch_normed, torch.Tensor) and torch_normed.dtype == torch.float32
    np.testing.assert_allclose(torch_normed.numpy(), normed, rtol=1e-6, atol=1e-6)


def test_normalization_hits_minus_one_and_one_and_keeps_constants_finite():
    x = np.array([[0.0, 5.0, 10.0], [4.0, 5.0, 30.0]], np.float32)
    stats = get_data_stats(x)
    normed = normalize_data(x, stats)
    np.testing.assert_allclose(normed, [[-1, 0, -1], [1, 0, 1]])  # constant column -> 0
    np.testing.assert_allclose(unnormalize_data(normed, stats), x)
    np.testing.assert_allclose(unnormalize_data(np.zeros(3), stats), [2, 5, 20])


def test_normalization_follows_tensor_dtype_and_accepts_tensor_stats():
    stats = {"min": torch.tensor([0.0, 1.0]), "max": torch.tensor([2.0, 3.0])}
    x = torch.tensor([[1.0, 3.0]], dtype=torch.float64)
    out = normalize_data(x, stats)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, torch.tensor([[0.0, 1.0]], dtype=torch.float64))
    np.testing.assert_allclose(unnormalize_data(np.array([[-1.0, -1.0]]), stats), [[0, 1]])


def test_stats_of_empty_data_raise():
    with pytest.raises(ValueError, match="non-empty"):
        get_data_stats(np.zeros((0, 3)))




@pytest.mark.parametrize(("stats", "message"), [
    ({"action": {"min": [0, 0], "max": [1, 1]}}, "statistics lack 'obs'"),
    ({"obs": {"min": [0, 0, 0], "max": [1, 1, 1]}, "action": {"min": [0], "max": [1, 1]}},
     r"action\['min'\] must be 2 finite numbers"),
    ({"obs": {"min": [0, np.nan, 0], "max": [1, 1, 1]}, "action": {"min": [0, 0], "max": [1, 1]}},
     r"obs\['min'\] must be 3 finite numbers"),
])
def test_check_stats_names_what_is_missing_or_wrong(stats, message):
    with pytest.raises(ValueError, match=message):
        check_stats(stats, {"obs": 3, "action": 2})
    good = check_stats({"obs": {"min": [0, 1, 2], "max": [3, 4, 5]},
                        "action": {"min": torch.zeros(2), "max": torch.ones(2)}},
                       {"obs": 3, "action": 2})
    assert good["action"]["max"].dtype == np.float32 and good["obs"]["min"].tolist() == [0, 1, 2]
