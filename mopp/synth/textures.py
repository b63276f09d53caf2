"""Procedural grey textures (code-generated only): building facades, asphalt, pavement, open ground, sky.

Every generator takes a ``numpy.random.Generator`` so the town is deterministic per seed, and returns a
``uint8`` image. Large images use OpenCV's random fill (seeded from the generator) because it is an order of
magnitude faster than numpy's normal sampler for the ground maps.

Why these choices: visual SLAM needs many corners at every depth and no repeated identical patterns (they
fool loop-closure verification), so each facade draws its own style, and every window, sign and paving slab
gets its own random brightness.
"""

from __future__ import annotations

import cv2
import numpy as np


def _seed_cv(rng: np.random.Generator) -> None:
    """Seed OpenCV's global RNG from ``rng`` (cv2.randn / randu then follow the town seed)."""
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))


def gaussian_noise(shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """float32 zero-mean Gaussian noise of ``shape``."""
    out = np.empty(shape, np.float32)
    _seed_cv(rng)
    cv2.randn(out, 0.0, float(sigma))
    return out


def smooth_noise(
    shape: tuple[int, int], cell_px: float, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """Low-frequency float32 noise: random values on a ``cell_px`` grid, bicubically upsampled."""
    h, w = shape
    gh, gw = max(int(h / cell_px) + 2, 2), max(int(w / cell_px) + 2, 2)
    coarse = rng.normal(0.0, sigma, (gh, gw)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)


def to_u8(img: np.ndarray) -> np.ndarray:
    """Clip a float image to 0..255 and convert to uint8."""
    return np.clip(img, 0, 255).astype(np.uint8)


# --- facades ------------------------------------------------------------------------------------------


def _wall(h: int, w: int, px_per_m: float, base: float, rng: np.random.Generator) -> np.ndarray:
    """Wall material: plaster, stone courses, panels or siding, with weathering (float32)."""
    wall = np.full((h, w), base, np.float32)
    material = rng.integers(0, 4)
    if material == 1:  # stone courses with staggered vertical joints, one tone per stone
        course = rng.uniform(0.3, 0.6) * px_per_m
        stone = rng.uniform(0.6, 1.4) * px_per_m
        rows = int(h / course) + 1
        for r in range(rows):
            y0, y1 = int(r * course), int((r + 1) * course)
            off = rng.uniform(0, stone)
            xs = np.arange(-off, w, stone).astype(int)
            for x0 in xs:
                wall[y0:y1, max(x0, 0) : max(x0 + int(stone), 0)] += rng.normal(0, 7)
            wall[y0 : y0 + 1, :] -= 25
            for x0 in xs:
                if 0 <= x0 < w:
                    wall[y0:y1, x0] -= 25
    elif material == 2:  # large concrete panels with dark joints
        pw, ph = rng.uniform(1.5, 3.5) * px_per_m, rng.uniform(1.0, 3.0) * px_per_m
        for y in np.arange(0, h, ph).astype(int):
            wall[y : y + 2, :] -= 30
        for x in np.arange(rng.uniform(0, pw), w, pw).astype(int):
            wall[:, x : x + 2] -= 30
    elif material == 3:  # horizontal siding boards
        board = rng.uniform(0.15, 0.3) * px_per_m
        for y in np.arange(0, h, board).astype(int):
            wall[y : y + 1, :] -= 18
    wall += smooth_noise((h, w), px_per_m * rng.uniform(1.0, 3.0), rng.uniform(5, 14), rng)
    wall += gaussian_noise((h, w), rng.uniform(3, 7), rng)
    return wall


def _window(
    img: np.ndarray,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    px_per_m: float,
    frame: float,
    glass: float,
    rng: np.random.Generator,
    mullion: bool,
) -> None:
    """Draw one window: frame, glass with a reflection gradient, optional blinds and mullions."""
    f = max(int(0.08 * px_per_m), 1)
    img[y0:y1, x0:x1] = frame
    g = glass + rng.normal(0, 12)
    gy0, gy1, gx0, gx1 = y0 + f, y1 - f, x0 + f, x1 - f
    if gy1 <= gy0 or gx1 <= gx0:
        return
    grad = np.linspace(rng.uniform(-15, 15), rng.uniform(-15, 15), gy1 - gy0, dtype=np.float32)[:, None]
    img[gy0:gy1, gx0:gx1] = g + grad
    if rng.random() < 0.35:  # blinds or a curtain: a lighter band from the top
        band = int((gy1 - gy0) * rng.uniform(0.2, 0.8))
        img[gy0 : gy0 + band, gx0:gx1] = rng.uniform(110, 210)
    if rng.random() < 0.25:  # a bright reflection streak
        sx = int(rng.uniform(gx0, gx1))
        img[gy0:gy1, sx : sx + max(int(0.1 * px_per_m), 1)] += 45
    if mullion:
        img[gy0:gy1, (gx0 + gx1) // 2 - f // 2 : (gx0 + gx1) // 2 + f // 2 + 1] = frame
        img[(gy0 + gy1) // 2 - f // 2 : (gy0 + gy1) // 2 + f // 2 + 1, gx0:gx1] = frame
    img[y1 : y1 + f, x0 - f : x1 + f] = frame + 25  # sill


def _shop_front(
    img: np.ndarray, y_top: int, y_bot: int, w: int, px_per_m: float, rng: np.random.Generator
) -> None:
    """Ground-floor shop: a sign band with random 'lettering', big glass panes and a door."""
    sign_h = int(rng.uniform(0.5, 0.9) * px_per_m)
    sign_tone = rng.uniform(30, 230)
    x_start, x_end = int(rng.uniform(0.2, 1.0) * px_per_m), w - int(rng.uniform(0.2, 1.0) * px_per_m)
    if x_end - x_start < px_per_m * 2:
        return
    img[y_top : y_top + sign_h, x_start:x_end] = sign_tone
    letter_tone = 255 - sign_tone if abs(sign_tone - 128) > 40 else rng.choice([20.0, 235.0])
    x = x_start + int(0.3 * px_per_m)
    lh0, lh1 = y_top + int(sign_h * 0.2), y_top + int(sign_h * 0.8)
    while x < x_end - 0.5 * px_per_m:
        lw = int(rng.uniform(0.15, 0.45) * px_per_m)
        if rng.random() < 0.8:
            img[lh0:lh1, x : x + lw] = letter_tone
            if rng.random() < 0.5:  # a counter inside the letter
                img[
                    lh0 + (lh1 - lh0) // 3 : lh1 - (lh1 - lh0) // 3,
                    x + lw // 3 : x + max(2 * lw // 3, lw // 3 + 1),
                ] = sign_tone
        x += lw + int(rng.uniform(0.05, 0.5) * px_per_m)
    pane_top = y_top + sign_h + int(0.2 * px_per_m)
    pane_w = rng.uniform(1.5, 3.5) * px_per_m
    door_at = rng.integers(0, max(int((x_end - x_start) / pane_w), 1))
    for i, px in enumerate(np.arange(x_start, x_end - pane_w * 0.5, pane_w).astype(int)):
        x1 = min(int(px + pane_w), x_end)
        if i == door_at:
            _window(
                img, px, pane_top, x1, y_bot, px_per_m, rng.uniform(40, 200), rng.uniform(15, 50), rng, False
            )
        else:
            sill = y_bot - int(rng.uniform(0.3, 0.7) * px_per_m)
            _window(
                img, px, pane_top, x1, sill, px_per_m, rng.uniform(40, 200), rng.uniform(20, 90), rng, False
            )


def facade_texture(
    width_m: float,
    height_m: float,
    rng: np.random.Generator,
    px_per_m: float = 25.0,
    street_facing: bool = True,
) -> np.ndarray:
    """A building facade: wall material, floors of windows, a shop or doors at street level, a cornice.

    ``width_m``, ``height_m``: face size in metres; returns a uint8 image of
    ``(round(height_m * px_per_m), round(width_m * px_per_m))``, row 0 at the roof line.
    Side faces (``street_facing=False``) are plainer: fewer windows, sometimes blank walls.
    """
    if width_m <= 0 or height_m <= 0:
        raise ValueError(f"facade size must be positive, got {width_m} x {height_m} m")
    h, w = max(int(round(height_m * px_per_m)), 4), max(int(round(width_m * px_per_m)), 4)
    base = rng.uniform(70, 210)
    img = _wall(h, w, px_per_m, base, rng)
    frame = float(np.clip(base + rng.choice([-1, 1]) * rng.uniform(30, 80), 10, 250))
    glass = rng.uniform(20, 75) if rng.random() < 0.85 else rng.uniform(120, 180)
    ground_h = rng.uniform(3.2, 4.5)
    floor_h = rng.uniform(2.7, 3.4)
    win_w, win_h = rng.uniform(0.8, 1.8), rng.uniform(1.1, 1.9)
    spacing = win_w + rng.uniform(0.6, 2.2)
    mullion = rng.random() < 0.4
    blank = (not street_facing) and rng.random() < 0.4
    keep_p = 1.0 if street_facing else 0.5
    m = px_per_m
    # Upper floors, counted from the ground (row h) upwards.
    y_floor = height_m - ground_h
    first_x = (width_m - (int((width_m - 1.0) / spacing) * spacing)) / 2.0
    while y_floor - floor_h > 0.6 and not blank:
        top = y_floor - floor_h
        if rng.random() < 0.3:  # string course between floors
            img[int(y_floor * m) - 2 : int(y_floor * m) + 2, :] += rng.choice([-35, 35])
        for xc in np.arange(first_x, width_m - 0.5, spacing):
            if rng.random() > keep_p:
                continue
            sill = y_floor - 0.9
            x0, x1 = int((xc - win_w / 2) * m), int((xc + win_w / 2) * m)
            y0, y1 = int((sill - win_h) * m), int(sill * m)
            if x0 > 1 and x1 < w - 1 and y0 > 1:
                _window(img, x0, y0, x1, y1, m, frame, glass, rng, mullion)
        y_floor = top
    ground_top = int((height_m - ground_h) * m)
    if street_facing and rng.random() < 0.55:
        _shop_front(img, ground_top + int(0.3 * m), h - 1, w, m, rng)
    elif not blank:
        for xc in np.arange(first_x, width_m - 0.5, spacing):
            x0, x1 = int((xc - win_w / 2) * m), int((xc + win_w / 2) * m)
            if rng.random() < 0.2:  # a door reaching the ground
                dw = int(rng.uniform(0.9, 1.6) * m)
                _window(img, x0, h - int(2.2 * m), x0 + dw, h - 1, m, frame, rng.uniform(20, 120), rng, False)
            elif rng.random() < keep_p:
                _window(
                    img, x0, h - int((0.9 + win_h) * m), x1, h - int(0.9 * m), m, frame, glass, rng, mullion
                )
    # Plinth and cornice: strong horizontal edges at the bottom and the roof line.
    img[h - int(0.4 * m) :, :] += rng.uniform(-40, -10)
    img[: int(rng.uniform(0.3, 0.7) * m), :] = np.clip(base + rng.choice([-50, 50]), 20, 240)
    img += smooth_noise((h, w), 4 * m, 6, rng)  # grime
    return to_u8(img)


def texture_level(tex: np.ndarray, lx: int, ly: int) -> np.ndarray:
    """Anisotropic mip ('rip-map') level: ``tex`` shrunk by ``2**lx`` across and ``2**ly`` down."""
    h, w = tex.shape[:2]
    size = (max(w >> lx, 1), max(h >> ly, 1))
    return cv2.resize(tex, size, interpolation=cv2.INTER_AREA)


# --- ground -------------------------------------------------------------------------------------------


def _unit_noise(shape: tuple[int, int], rng: np.random.Generator, noise: np.ndarray | None) -> np.ndarray:
    """``noise`` (a shared unit-sigma field, to save time on big maps) or a fresh one."""
    return gaussian_noise(shape, 1.0, rng) if noise is None else noise


def asphalt(
    shape: tuple[int, int], px_per_m: float, rng: np.random.Generator, noise: np.ndarray | None = None
) -> np.ndarray:
    """Asphalt: dark grain, repair patches and blotches (float32). ``noise``: optional unit-sigma grain."""
    img = np.full(shape, rng.uniform(78, 92), np.float32)
    img += 9.0 * _unit_noise(shape, rng, noise)
    img += smooth_noise(shape, 1.5 * px_per_m, 5.0, rng)
    img += smooth_noise(shape, 8.0 * px_per_m, 7.0, rng)
    return img


def paving(
    shape: tuple[int, int], px_per_m: float, rng: np.random.Generator, noise: np.ndarray | None = None
) -> np.ndarray:
    """Pavement of square slabs (one random tone each) with dark joints (float32)."""
    slab = rng.uniform(0.4, 0.7) * px_per_m
    gh, gw = int(shape[0] / slab) + 2, int(shape[1] / slab) + 2
    tones = rng.normal(140, 12, (gh, gw)).astype(np.float32)
    img = cv2.resize(tones, (int(gw * slab), int(gh * slab)), interpolation=cv2.INTER_NEAREST)
    img = img[: shape[0], : shape[1]].copy()
    joints = (np.arange(shape[0]) % slab < 1.0)[:, None] | (np.arange(shape[1]) % slab < 1.0)[None, :]
    img[joints] -= 35
    img += 5.0 * _unit_noise(shape, rng, noise)
    return img


def open_ground(
    shape: tuple[int, int], px_per_m: float, rng: np.random.Generator, noise: np.ndarray | None = None
) -> np.ndarray:
    """Yards and verges: mottled gravel/grass (float32)."""
    img = np.full(shape, 105, np.float32)
    img += smooth_noise(shape, 0.5 * px_per_m, 14.0, rng)
    img += smooth_noise(shape, 5 * px_per_m, 14.0, rng)
    img += 10.0 * _unit_noise(shape, rng, noise)
    return img


def sky_panorama(width: int, height: int, horizon_row: int, rng: np.random.Generator) -> np.ndarray:
    """Sky around 360 degrees (columns = azimuth): bright haze at the horizon, soft clouds, a far tree line.

    ``horizon_row`` is the panorama row of elevation 0; rows above are sky, rows below dark ground.
    """
    rows = np.arange(height, dtype=np.float32)[:, None]
    elev = (horizon_row - rows) / max(horizon_row, 1)
    weight = np.sin(np.pi * np.arange(width) / width) ** 2

    def periodic(a: np.ndarray) -> np.ndarray:
        # Cross-fade with a half-turn shift so the 360-degree seam is continuous.
        return a * weight + np.roll(a, -width // 2, axis=-1) * (1 - weight)

    img = np.broadcast_to(215 - 45 * np.clip(elev, 0, 1), (height, width)).astype(np.float32)
    clouds = periodic(
        smooth_noise((height, width), 60, 1.0, rng) + 0.5 * smooth_noise((height, width), 20, 1.0, rng)
    )
    img += np.clip(clouds, 0, None) * 18 * (elev > 0.05)
    # Distant tree line: an irregular silhouette a few rows above the horizon.
    crest = horizon_row - (
        6
        + 10 * np.abs(smooth_noise((1, width), 25, 1.0, rng)[0])
        + 3 * np.abs(smooth_noise((1, width), 4, 1.0, rng)[0])
    )
    trees = rows >= crest[None, :]
    img[trees] = 95 + periodic(smooth_noise((height, width), 6, 10, rng))[trees]
    img[int(horizon_row) :] = 100
    return to_u8(img)
