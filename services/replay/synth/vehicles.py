"""Cars and box trucks as shaded 3-D polygon models (drawn through the pinhole camera by the renderer).

Why this shape: measured in ../shared/docs/notes-detector.md, YOLOX-Nano finds code-drawn cars when they are
true 3-D shaded boxes (body + tapered cabin) with dark glass on every cabin face, head/tail lights, a
contact shadow and tyres with rims (86-95 %), and hardly at all as flat drawings. Trucks get a cab with a
windscreen and a tall cargo box.

A model is a list of :class:`Part` (drawn in order for a car; cab and box sorted by distance for a truck);
each part holds convex solid faces and coplanar decals (glass, lights, wheels) that are drawn only when
their parent face faces the camera. Coordinates: vehicle-local ``(a, up, f)`` = (right, up, forward) m,
origin at the footprint centre on the ground, converted to world by :func:`to_world`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.replay.synth.town import Vehicle

SUN = np.array([0.45, -0.8, 0.4]) / np.linalg.norm([0.45, -0.8, 0.4])  # world, pointing towards the sun


@dataclass
class Face:
    """A convex planar polygon ``pts`` (K, 3) with grey ``tone``; ``shaded``: apply sun shading."""

    pts: np.ndarray
    tone: float
    shaded: bool = True
    decals: list[Face] = field(default_factory=list)


@dataclass
class Part:
    """A convex solid (its faces) with the decals on them; ``centre`` for depth sorting.

    Parts are drawn by ``layer`` (lower first) and, within a layer, far to near.
    """

    faces: list[Face]
    centre: np.ndarray
    layer: int = 0


def _box(
    a0: float,
    a1: float,
    u0: float,
    u1: float,
    f0: float,
    f1: float,
    top: tuple[float, float, float, float] | None = None,
) -> list[np.ndarray]:
    """Faces of a box ``a0..a1 x u0..u1 x f0..f1``; ``top`` = (a0, a1, f0, f1) of a smaller top (a frustum).

    Returns polygons [top, right, left, front, back] with outward winding irrelevant (normals are computed
    from the solid's centre). The bottom is never visible from a camera above it and is left out.
    """
    ta0, ta1, tf0, tf1 = top if top is not None else (a0, a1, f0, f1)
    b = [(a0, u0, f0), (a1, u0, f0), (a1, u0, f1), (a0, u0, f1)]
    t = [(ta0, u1, tf0), (ta1, u1, tf0), (ta1, u1, tf1), (ta0, u1, tf1)]
    faces = [
        t,
        [b[1], b[2], t[2], t[1]],
        [b[0], b[3], t[3], t[0]],
        [b[3], b[2], t[2], t[3]],
        [b[0], b[1], t[1], t[0]],
    ]
    return [np.array(f, float) for f in faces]


def _inset(poly: np.ndarray, frac_a: float, frac_b: float | None = None, out: float = 0.01) -> np.ndarray:
    """Shrink a quad towards its centre (``frac`` of each direction) and push it ``out`` m off the face."""
    frac_b = frac_a if frac_b is None else frac_b
    c = poly.mean(axis=0)
    e1 = (poly[1] + poly[2] - poly[0] - poly[3]) / 2.0  # first-edge direction
    e2 = (poly[2] + poly[3] - poly[0] - poly[1]) / 2.0
    n = np.cross(e1, e2)
    n = n / max(np.linalg.norm(n), 1e-9)
    res = []
    for p in poly:
        d = p - c
        d1 = (d @ e1) / (e1 @ e1) * e1
        d2 = d - d1
        res.append(c + d1 * (1 - frac_a) + d2 * (1 - frac_b))
    res = np.array(res)
    # Push along the normal pointing away from the vehicle's vertical axis side of the face.
    sign = 1.0 if (c[[0, 2]] @ n[[0, 2]] + (c[1] - 0.7) * n[1]) >= 0 else -1.0
    return res + sign * out * n


def _wheel(a: float, f: float, r: float, side: float, n: int = 14) -> list[Face]:
    """Tyre, rim and hub as polygons in the vertical plane ``a`` (``side`` = +1 right, -1 left)."""

    def disc(radius: float, k: int, off: float) -> np.ndarray:
        ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
        return np.stack(
            [np.full(k, a + side * off), r + radius * np.sin(ang), f + radius * np.cos(ang)], axis=1
        )

    return [
        Face(disc(r * 1.12, n, 0.0), 12.0, shaded=False),
        Face(disc(r, n, 0.02), 22.0, shaded=False),
        Face(disc(r * 0.62, 10, 0.03), 150.0, shaded=True),
        Face(disc(r * 0.22, 8, 0.035), 70.0, shaded=False),
    ]


def _tyres(axles: list[float], half_track: float, r: float, width: float) -> list[Part]:
    """Tyres as octagonal prisms (axis across the car): they show below the body seen from front or back."""
    parts = []
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False) + np.pi / 8
    for f in axles:
        for side in (-1.0, 1.0):
            a_out, a_in = side * half_track, side * (half_track - width)
            ring = np.stack([r + r * np.sin(ang), f + r * np.cos(ang)], axis=1)
            faces = []
            for i in range(8):
                (u0, f0), (u1, f1) = ring[i], ring[(i + 1) % 8]
                faces.append(
                    Face(
                        np.array([(a_in, u0, f0), (a_out, u0, f0), (a_out, u1, f1), (a_in, u1, f1)]),
                        20.0,
                        shaded=False,
                    )
                )
            faces.append(Face(np.array([(a_out, u, ff) for u, ff in ring]), 22.0, shaded=False))
            parts.append(Part(faces, np.array([side * (half_track - width / 2), r, f]), layer=0))
    return parts


def car_model(v: Vehicle) -> list[Part]:
    """Body (slightly tapered box), wheels, lights, plates, and a tapered cabin with glass on every face."""
    rng = np.random.default_rng(v.seed)
    length, width, height = v.size
    la, lf = width / 2, length / 2
    clear = rng.uniform(0.22, 0.3)
    belt = rng.uniform(0.55, 0.62) * height
    body_tone = float(v.shade)
    body = _box(-la, la, clear, belt, -lf, lf, top=(-la + 0.1, la - 0.1, -lf + 0.15, lf - 0.3))
    top, right, left, front, back = body
    r = rng.uniform(0.3, 0.35)
    axle = lf - rng.uniform(0.75, 0.95)
    faces = [
        Face(top, body_tone),
        Face(right, body_tone),
        Face(left, body_tone),
        Face(front, body_tone),
        Face(back, body_tone),
    ]
    rocker = body_tone * 0.55
    for side, face in ((1.0, faces[1]), (-1.0, faces[2])):
        # Dark sill along the bottom of the side, then the wheels over it.
        a = side * (la + 0.003)
        face.decals.append(
            Face(
                np.array(
                    [
                        (a, clear, -lf + 0.05),
                        (a, clear, lf - 0.05),
                        (a, clear + 0.12, lf - 0.05),
                        (a, clear + 0.12, -lf + 0.05),
                    ]
                ),
                rocker,
                shaded=False,
            )
        )
        for f in (axle, -axle + 0.1):
            face.decals.extend(_wheel(side * (la + 0.005), f, r, side))
    lamp_u0, lamp_u1 = belt - 0.2, belt - 0.06
    front_f, back_f = lf - 0.0, -lf + 0.0
    for s in (-1.0, 1.0):
        head = np.array(
            [
                (s * (la - 0.1), lamp_u0, front_f),
                (s * (la - 0.45), lamp_u0, front_f),
                (s * (la - 0.45), lamp_u1, front_f - 0.1),
                (s * (la - 0.1), lamp_u1, front_f - 0.1),
            ]
        )
        faces[3].decals.append(Face(head + (0, 0, 0.012), 240.0, shaded=False))
        tail = np.array(
            [
                (s * (la - 0.08), lamp_u0, back_f),
                (s * (la - 0.38), lamp_u0, back_f),
                (s * (la - 0.38), lamp_u1, back_f + 0.05),
                (s * (la - 0.08), lamp_u1, back_f + 0.05),
            ]
        )
        faces[4].decals.append(Face(tail - (0, 0, 0.012), 70.0, shaded=False))
    grille = np.array(
        [
            (-0.4, clear + 0.2, front_f + 0.012),
            (0.4, clear + 0.2, front_f + 0.012),
            (0.4, lamp_u0 - 0.02, front_f + 0.012),
            (-0.4, lamp_u0 - 0.02, front_f + 0.012),
        ]
    )
    faces[3].decals.append(Face(grille, 30.0, shaded=False))
    for f_plate, face in ((front_f + 0.014, faces[3]), (back_f - 0.014, faces[4])):
        plate = np.array(
            [
                (-0.26, clear + 0.12, f_plate),
                (0.26, clear + 0.12, f_plate),
                (0.26, clear + 0.25, f_plate),
                (-0.26, clear + 0.25, f_plate),
            ]
        )
        face.decals.append(Face(plate, 215.0, shaded=False))
    # Bumpers: a dark band low on the front and the back.
    for f_b, face in ((front_f + 0.011, faces[3]), (back_f - 0.011, faces[4])):
        band = np.array(
            [(-la, clear, f_b), (la, clear, f_b), (la, clear + 0.1, f_b), (-la, clear + 0.1, f_b)]
        )
        face.decals.insert(0, Face(band, 38.0, shaded=False))
    parts = _tyres([axle, -axle + 0.1], la - 0.02, r, 0.2)
    parts.append(Part(faces, np.array([0.0, (clear + belt) / 2, 0.0]), layer=1))

    # Cabin: a frustum on the body's top; hatchback or saloon rear (proportions of common cars).
    hatch = rng.random() < 0.45
    f_front0, f_front1 = lf * rng.uniform(0.3, 0.45), lf * rng.uniform(0.0, 0.12)
    f_back0 = -lf * (rng.uniform(0.88, 0.95) if hatch else rng.uniform(0.68, 0.8))
    f_back1 = -lf * (rng.uniform(0.8, 0.88) if hatch else rng.uniform(0.45, 0.55))
    cab = _box(
        -la + 0.1, la - 0.1, belt, height, f_back0, f_front0, top=(-la + 0.26, la - 0.26, f_back1, f_front1)
    )
    ctop, cright, cleft, cfront, cback = cab
    glass = float(rng.uniform(25, 55))
    cab_faces = [
        Face(ctop, body_tone),
        Face(cright, body_tone),
        Face(cleft, body_tone),
        Face(cfront, body_tone),
        Face(cback, body_tone),
    ]
    cab_faces[3].decals.append(Face(_inset(cfront, 0.1, 0.14), glass + 10, shaded=False))
    cab_faces[4].decals.append(Face(_inset(cback, 0.14, 0.16), glass, shaded=False))
    for face, poly in ((cab_faces[1], cright), (cab_faces[2], cleft)):
        # Two side windows split by the B-pillar.
        b0, b1, t1, t0 = poly  # bottom rear?, bottom front?, top, top (order from _box)
        for lo, hi in ((0.05, 0.49), (0.53, 0.95)):
            q = np.array([b0 + (b1 - b0) * lo, b0 + (b1 - b0) * hi, t0 + (t1 - t0) * hi, t0 + (t1 - t0) * lo])
            q = np.array(
                [
                    q[0] + (q[3] - q[0]) * 0.08,
                    q[1] + (q[2] - q[1]) * 0.08,
                    q[2] - (q[2] - q[1]) * 0.08,
                    q[3] - (q[3] - q[0]) * 0.08,
                ]
            )
            face.decals.append(Face(_inset(q, 0.0, 0.0, out=0.01), glass, shaded=False))
    parts.append(Part(cab_faces, np.array([0.0, (belt + height) / 2, (f_back0 + f_front0) / 2]), layer=2))
    return parts


def truck_model(v: Vehicle) -> list[Part]:
    """Box truck: a chassis, a cab with windscreen and side windows, a tall cargo box, 2-3 axles."""
    rng = np.random.default_rng(v.seed)
    length, width, height = v.size
    la, lf = width / 2, length / 2
    cab_len = rng.uniform(1.8, 2.2)
    cab_h = rng.uniform(2.5, 2.9)
    cab_tone = float(v.shade)
    box_tone = float(rng.choice([rng.uniform(190, 235), v.shade, rng.uniform(120, 170)]))
    r = rng.uniform(0.45, 0.52)
    chassis = _box(-la + 0.25, la - 0.25, 0.4, 1.0, -lf + 0.3, lf - 0.3)
    ch_faces = [Face(p, 35.0) for p in chassis]
    front_axle, rear = lf - 1.1, [-lf + 1.5] + ([-lf + 2.6] if length > 6.8 else [])
    for side, face in ((1.0, ch_faces[1]), (-1.0, ch_faces[2])):
        for f in [front_axle, *rear]:
            face.decals.extend(_wheel(side * (la - 0.05), f, r, side))
    cab = _box(
        -la + 0.03,
        la - 0.03,
        0.55,
        cab_h,
        lf - cab_len,
        lf,
        top=(-la + 0.1, la - 0.1, lf - cab_len, lf - 0.25),
    )
    ctop, cright, cleft, cfront, cback = cab
    glass = float(rng.uniform(25, 50))
    cab_faces = [Face(p, cab_tone) for p in cab]
    # Windscreen on the upper part of the front face.
    b0, b1, t1, t0 = cfront[0], cfront[1], cfront[2], cfront[3]
    lo_frac = (1.45 - 0.55) / (cab_h - 0.55)
    ws = np.array([b0 + (t0 - b0) * lo_frac, b1 + (t1 - b1) * lo_frac, t1, t0])
    cab_faces[3].decals.append(Face(_inset(ws, 0.08, 0.12), glass + 10, shaded=False))
    for s in (-1.0, 1.0):
        head = np.array(
            [
                (s * (la - 0.15), 0.75, lf),
                (s * (la - 0.5), 0.75, lf),
                (s * (la - 0.5), 0.95, lf),
                (s * (la - 0.15), 0.95, lf),
            ]
        ) + (0, 0, 0.012)
        cab_faces[3].decals.append(Face(head, 240.0, shaded=False))
    grille = np.array(
        [(-0.55, 0.7, lf + 0.012), (0.55, 0.7, lf + 0.012), (0.55, 1.2, lf + 0.012), (-0.55, 1.2, lf + 0.012)]
    )
    cab_faces[3].decals.append(Face(grille, 40.0, shaded=False))
    for face, poly in ((cab_faces[1], cright), (cab_faces[2], cleft)):
        b0, b1, t1, t0 = poly
        frac = (1.45 - 0.55) / (cab_h - 0.55)
        q = np.array([b0 + (t0 - b0) * frac, b1 + (t1 - b1) * frac, t1, t0])
        face.decals.append(Face(_inset(q, 0.2, 0.15), glass, shaded=False))
    box_f1 = lf - cab_len - 0.12
    box = _box(-la, la, 1.0, height, -lf, box_f1)
    box_faces = [Face(p, box_tone) for p in box]
    back = box[4]
    for s in (-1.0, 1.0):
        tail = np.array(
            [
                (s * (la - 0.1), 1.05, -lf),
                (s * (la - 0.4), 1.05, -lf),
                (s * (la - 0.4), 1.25, -lf),
                (s * (la - 0.1), 1.25, -lf),
            ]
        ) - (0, 0, 0.012)
        box_faces[4].decals.append(Face(tail, 70.0, shaded=False))
    seam = np.array(
        [
            back[0] + (back[1] - back[0]) * 0.495,
            back[0] + (back[1] - back[0]) * 0.505,
            back[3] + (back[2] - back[3]) * 0.505,
            back[3] + (back[2] - back[3]) * 0.495,
        ]
    ) - (0, 0, 0.012)
    box_faces[4].decals.append(Face(seam, box_tone * 0.45, shaded=False))
    # Rear doors: a dark frame, two lock rods each, a plate; they make a box read as a truck from behind.
    b0, b1, t1, t0 = back[0], back[1], back[2], back[3]

    def on_back(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        lo0, lo1 = b0 + (b1 - b0) * x0, b0 + (b1 - b0) * x1
        hi0, hi1 = t0 + (t1 - t0) * x0, t0 + (t1 - t0) * x1
        return np.array(
            [lo0 + (hi0 - lo0) * y0, lo1 + (hi1 - lo1) * y0, lo1 + (hi1 - lo1) * y1, lo0 + (hi0 - lo0) * y1]
        ) - (0, 0, 0.013)

    frame_tone = box_tone * 0.5
    for x0, x1, y0, y1 in ((0.0, 0.04, 0, 1), (0.96, 1.0, 0, 1), (0, 1, 0.0, 0.05), (0, 1, 0.95, 1.0)):
        box_faces[4].decals.append(Face(on_back(x0, x1, y0, y1), frame_tone, shaded=False))
    for x in (0.2, 0.36, 0.64, 0.8):
        box_faces[4].decals.append(Face(on_back(x - 0.008, x + 0.008, 0.05, 0.95), frame_tone, shaded=False))
    box_faces[4].decals.append(Face(on_back(0.38, 0.62, 0.07, 0.14), 215.0, shaded=False))
    if rng.random() < 0.6:  # a logo panel on the box sides
        for face, poly in ((box_faces[1], box[1]), (box_faces[2], box[2])):
            b0, b1, t1, t0 = poly
            lo, hi = rng.uniform(0.15, 0.35), rng.uniform(0.6, 0.85)
            q = np.array([b0 + (b1 - b0) * lo, b0 + (b1 - b0) * hi, t0 + (t1 - t0) * hi, t0 + (t1 - t0) * lo])
            face.decals.append(Face(_inset(q, 0.0, 0.45), float(rng.uniform(20, 240)), shaded=True))
    bar = _box(-la + 0.1, la - 0.1, 0.45, 0.62, -lf + 0.02, -lf + 0.12)
    parts = _tyres([front_axle, *rear], la - 0.08, r, 0.3)
    return parts + [
        Part(ch_faces, np.array([0.0, 0.7, 0.0]), layer=1),
        Part([Face(p, 30.0) for p in bar], np.array([0.0, 0.53, -lf + 0.07]), layer=1),
        Part(box_faces, np.array([0.0, (1.0 + height) / 2, (-lf + box_f1) / 2]), layer=2),
        Part(cab_faces, np.array([0.0, cab_h / 2, lf - cab_len / 2]), layer=2),
    ]


def shadow_polygon(v: Vehicle) -> np.ndarray:
    """Contact shadow on the ground: the footprint grown a little, (K, 3) local points at ``up = 0``."""
    length, width, _ = v.size
    la, lf = width / 2 + 0.2, length / 2 + 0.1
    return np.array([(-la, 0.0, -lf), (la, 0.0, -lf), (la, 0.0, lf), (-la, 0.0, lf)])


def to_world(v: Vehicle, local: np.ndarray) -> np.ndarray:
    """Vehicle-local ``(a, up, f)`` points (K, 3) to world ``(x, y down, z)``."""
    c, s = np.cos(v.yaw), np.sin(v.yaw)
    x = v.position[0] + local[:, 0] * c + local[:, 2] * s
    z = v.position[2] - local[:, 0] * s + local[:, 2] * c
    y = v.position[1] - local[:, 1]
    return np.stack([x, y, z], axis=1)


def vehicle_model(v: Vehicle) -> list[Part]:
    """The parts of ``v`` in world coordinates (faces and decals converted)."""
    parts = car_model(v) if v.cls == "car" else truck_model(v)
    for part in parts:
        for face in part.faces:
            face.pts = to_world(v, face.pts)
            for d in face.decals:
                d.pts = to_world(v, d.pts)
        part.centre = to_world(v, part.centre[None])[0]
    return parts


def shade(face_pts: np.ndarray, centre: np.ndarray, tone: float) -> tuple[float, np.ndarray]:
    """Sun-shaded grey of a face and its outward unit normal (pointing away from the part ``centre``)."""
    n = np.cross(face_pts[1] - face_pts[0], face_pts[2] - face_pts[0])
    n = n / max(np.linalg.norm(n), 1e-12)
    if n @ (face_pts.mean(axis=0) - centre) < 0:
        n = -n
    light = 0.5 + 0.6 * max(0.0, float(n @ SUN))
    # Faces looking up mirror the bright sky: a highlight that keeps dark cars apart from dark asphalt.
    sky = 45.0 * max(0.0, -float(n[1]))
    return float(np.clip(tone * light + 8 + sky, 0, 255)), n
