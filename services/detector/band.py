"""The band of image rows the detector's network sees, from the camera's horizon row and height (the band rule).

The network input (default 256x832, 3.25:1) is filled best by an image of its own aspect. A camera image
narrower than that (16:9, 4:3) is height-limited: letterboxed whole, it is shrunk until its height fits and
the rest of the input width stays padding, so distant cars get few pixels. The sky above the horizon and the
nearest rows of road hold no vehicle worth those pixels, so the rule crops a band of rows instead:

- **height**: the rows that fill the input at the width-limited scale, ``B = W_img * H_in / W_in`` (so the
  image is shrunk only as much as its width needs); when ``B`` covers the whole image (KITTI's 1242x375 at
  256x832: ``B = 382``), the whole image is used and nothing changes.
- **position**: the band puts ``a = (tallest - h_cam) / tallest`` of its rows above the horizon row (the
  calibration's principal point row ``cy`` for a level camera) and the rest below. Why: a vehicle standing on
  a flat road at distance ``Z`` spans ``f h_cam / Z`` rows below the horizon and ``f (h - h_cam) / Z`` above
  it (similar triangles, ``f`` cancels). The nearest vehicle whose bottom still lies in the band has
  ``f h_cam / Z = (1 - a) B``; it fits whole when ``f (h - h_cam) / Z <= a B``, i.e. for every height up to
  ``tallest`` with the ``a`` above. :data:`TALLEST_WHOLE_M` = 2.5 m keeps cars and vans whole; closer or
  taller trucks are cut at the band's top, where the counter's height check leaves them unmeasured
  (``GroundPlane.first_row``) instead of calling them cars.
- the band is then shifted to lie inside the image (a horizon near an edge).

``--rows TOP:BOTTOM`` overrides the band, ``--size HxW`` the input (and so ``B``). Without a horizon
(no calibration yet) or a camera height (a source that does not know it, no ``--camera-height``), the whole
image is used. Measured in docs/detector.md ("The band rule").
"""

from __future__ import annotations

TALLEST_WHOLE_M = 2.5  # m: vehicles up to this height stay whole from the band's nearest row (cars, vans)


def band_rows(image_cols: int, input_size: tuple[int, int]) -> float:
    """Rows of an image ``image_cols`` wide that fill the input ``(H, W)`` at its width-limited scale."""
    input_h, input_w = input_size
    return image_cols * input_h / input_w


def road_band(image_size: tuple[int, int], horizon_row: float, camera_height: float,
              input_size: tuple[int, int], tallest: float = TALLEST_WHOLE_M) -> tuple[float, float] | None:
    """The band ``(top, bottom)`` (fractions of the image height) of an ``(rows, cols)`` image, or None when
    the whole image fits the input at its width-limited scale. Raises ValueError on a non-positive height.

    >>> road_band((375, 1242), 185.2, 1.65, (256, 832)) is None  # KITTI: the whole frame fills 256x832
    True
    >>> [round(v, 3) for v in road_band((375, 667), 185.2, 1.65, (256, 832))]  # its 16:9 crop
    [0.308, 0.855]
    """
    if not camera_height > 0 or not tallest > 0:
        raise ValueError(f"camera height and tallest vehicle must be positive metres, got {camera_height}, "
                         f"{tallest}")
    rows, cols = image_size
    height = band_rows(cols, input_size)
    if height >= rows:
        return None
    above = height * max(0.0, (tallest - camera_height) / tallest)
    top = min(max(horizon_row - above, 0.0), rows - height)
    return top / rows, (top + height) / rows
