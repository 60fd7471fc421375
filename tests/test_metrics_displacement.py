"""minADE, minFDE and wADE."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from motionscale.metrics import average_displacement, final_displacement, min_ade, min_fde, weighted_ade

TRUTH = np.zeros((4, 2))
MODES = np.stack([np.tile([0.0, 1.0], (4, 1)), np.stack([np.arange(4.0), np.zeros(4)], axis=-1)])  # [K=2, T=4, 2]


def test_hand_computed_values():
    valid = np.ones(4, bool)
    np.testing.assert_allclose(average_displacement(MODES, TRUTH, valid), [1.0, 1.5])
    np.testing.assert_allclose(final_displacement(MODES, TRUTH, valid), [1.0, 3.0])
    assert min_ade(MODES, TRUTH, valid) == 1.0 and min_fde(MODES, TRUTH, valid) == 1.0
    assert weighted_ade(MODES, np.array([0.25, 0.75]), TRUTH, valid) == pytest.approx(0.25 * 1.0 + 0.75 * 1.5)


def test_invalid_steps_are_left_out():
    valid = np.array([True, False, False, False])
    np.testing.assert_allclose(average_displacement(MODES, TRUTH, valid), [1.0, 0.0])
    assert np.isnan(min_fde(MODES, TRUTH, valid))
    assert np.isnan(min_ade(MODES, TRUTH, np.zeros(4, bool)))


def test_leading_axes_are_kept():
    batch = np.broadcast_to(MODES, (3, 5, 2, 4, 2))
    assert min_ade(batch, np.zeros((3, 5, 4, 2)), np.ones((3, 5, 4), bool)).shape == (3, 5)


coords = arrays(np.float64, (3, 6, 2), elements=st.floats(-50, 50))


@settings(max_examples=50, deadline=None)
@given(coords, arrays(np.float64, (6, 2), elements=st.floats(-50, 50)),
       arrays(np.float64, 3, elements=st.floats(0.01, 1.0)))
def test_wade_lies_between_min_and_max_ade(modes, truth, weights):
    valid = np.ones(6, bool)
    probs = weights / weights.sum()
    ade = average_displacement(modes, truth, valid)
    w = weighted_ade(modes, probs, truth, valid)
    assert ade.min() - 1e-9 <= w <= ade.max() + 1e-9
    one_hot = np.eye(3)[np.argmin(ade)]
    assert weighted_ade(modes, one_hot, truth, valid) == pytest.approx(min_ade(modes, truth, valid))
