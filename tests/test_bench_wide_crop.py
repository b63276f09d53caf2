"""The wide-crop bench's band shift (the placement sweep moves a band, never out of the image)."""

import pytest

from bench.bench_wide_crop import shifted


def test_shifted_moves_a_band_and_keeps_it_inside_the_image():
    assert shifted((0.35, 0.8), 0.02) == pytest.approx((0.37, 0.82))
    assert shifted((0.35, 0.8), -0.5) == pytest.approx((0.0, 0.45))  # stopped at the top
    assert shifted((0.35, 0.8), 0.5) == pytest.approx((0.55, 1.0))  # stopped at the bottom
