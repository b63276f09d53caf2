"""The band rule (services/detector/band.py): the rows the network sees, from the horizon and the camera height."""

from __future__ import annotations

import argparse

import pytest

from services.detector.band import TALLEST_WHOLE_M, band_rows, road_band
from services.detector.options import parse_camera_height
from shared.messages import Calibration, MessageError, decode

KITTI = dict(horizon_row=185.2, camera_height=1.65)


def test_a_kitti_frame_fills_the_input_whole_so_the_band_is_the_whole_image():
    assert road_band((375, 1242), **KITTI, input_size=(256, 832)) is None
    assert road_band((376, 1241), **KITTI, input_size=(256, 832)) is None


def test_a_16_9_image_gets_the_rows_that_fill_the_input_around_its_horizon():
    top, bottom = road_band((375, 667), **KITTI, input_size=(256, 832))
    rows = (bottom - top) * 375
    assert rows == pytest.approx(667 * 256 / 832)  # the width-limited scale: no padding rows, no lost columns
    assert top * 375 == pytest.approx(185.2 - rows * (TALLEST_WHOLE_M - 1.65) / TALLEST_WHOLE_M)
    assert top <= 0.35 and bottom >= 0.8  # holds the hand-picked band of the issue, at the same scale


def test_the_tallest_vehicle_at_the_band_bottom_fits_whole():
    """Similar triangles: a vehicle TALLEST_WHOLE_M tall whose bottom is the band's last row reaches its top."""
    rows, horizon, height, focal = 900, 430.0, 1.4, 1200.0
    top, bottom = road_band((rows, 1600), horizon, height, (256, 832))
    below = bottom * rows - horizon  # rows of road below the horizon in the band
    distance = focal * height / below
    vehicle_top = horizon - focal * (TALLEST_WHOLE_M - height) / distance
    assert vehicle_top == pytest.approx(top * rows)


def test_the_band_stays_inside_the_image_and_a_high_camera_starts_it_at_the_horizon():
    assert road_band((900, 1600), 20.0, 1.5, (256, 832))[0] == 0.0  # horizon near the top
    assert road_band((900, 1600), 890.0, 1.5, (256, 832))[1] == pytest.approx(1.0)  # near the bottom
    top, _ = road_band((900, 1600), 300.0, 3.0, (256, 832))  # a camera above the tallest vehicle
    assert top == pytest.approx(300 / 900)


def test_size_overrides_the_band_height():
    small = road_band((900, 1600), 450.0, 1.5, (256, 832))
    tall = road_band((900, 1600), 450.0, 1.5, (320, 832))
    assert tall[1] - tall[0] > small[1] - small[0]
    assert band_rows(1600, (320, 832)) == pytest.approx(1600 * 320 / 832)
    assert road_band((900, 1600), 450.0, 1.5, (480, 832)) is None  # 480x832 holds the whole 16:9 image


def test_bad_camera_heights_are_refused_in_one_line():
    with pytest.raises(ValueError, match="positive"):
        road_band((900, 1600), 450.0, 0.0, (256, 832))
    with pytest.raises(argparse.ArgumentTypeError, match="camera-height"):
        parse_camera_height("-1")
    with pytest.raises(argparse.ArgumentTypeError, match="metres"):
        parse_camera_height("tall")
    bad = Calibration("s", 700.0, 700.0, 600.0, 180.0, 0.5, 1241, 376, camera_height=-2.0).encode()
    with pytest.raises(MessageError, match="camera height"):
        decode(Calibration, bad)
    assert decode(Calibration, Calibration("s", 700.0, 700.0, 600.0, 180.0, 0.5, 1241, 376).encode()) \
        .camera_height is None
