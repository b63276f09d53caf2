"""Cars, box trucks and stop signs as shaded 3-D polygon models (drawn through the pinhole camera by the renderer).

Why this shape: measured (docs/detector.md, "Drawn vehicles"), YOLOX-Nano finds code-drawn cars when they are
true 3-D shaded boxes (body + tapered cabin) with dark glass on every cabin face, head/tail lights, a
contact shadow and tyres with rims (86-95 %), and hardly at all as flat drawings. Trucks: see :func:`truck_model`.

A model is a list of :class:`Part` (drawn in order for a car; cab and box sorted by distance for a truck);
each part holds convex solid faces and coplanar decals (glass, lights, wheels) that are drawn only when
their parent face faces the camera. Coordinates: vehicle-local ``(a, up, f)`` = (right, up, forward) m,
origin at the footprint centre on the ground, converted to world by :func:`to_world`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mopp.synth.town import Vehicle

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
        return np.stack([np.full(k, a + side * off), r + radius * np.sin(ang), f + radius * np.cos(ang)], axis=1)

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
        band = np.array([(-la, clear, f_b), (la, clear, f_b), (la, clear + 0.1, f_b), (-la, clear + 0.1, f_b)])
        face.decals.insert(0, Face(band, 38.0, shaded=False))
    parts = _tyres([axle, -axle + 0.1], la - 0.02, r, 0.2)
    parts.append(Part(faces, np.array([0.0, (clear + belt) / 2, 0.0]), layer=1))

    # Cabin: a frustum on the body's top; hatchback or saloon rear (proportions of common cars).
    hatch = rng.random() < 0.45
    f_front0, f_front1 = lf * rng.uniform(0.3, 0.45), lf * rng.uniform(0.0, 0.12)
    f_back0 = -lf * (rng.uniform(0.88, 0.95) if hatch else rng.uniform(0.68, 0.8))
    f_back1 = -lf * (rng.uniform(0.8, 0.88) if hatch else rng.uniform(0.45, 0.55))
    cab = _box(-la + 0.1, la - 0.1, belt, height, f_back0, f_front0, top=(-la + 0.26, la - 0.26, f_back1, f_front1))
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


def _patch(
    quad: np.ndarray, x0: float, x1: float, y0: float, y1: float, centre: np.ndarray, out: float = 0.012
) -> np.ndarray:
    """The part ``[x0, x1] x [y0, y1]`` (fractions) of a face ``quad`` of a :func:`_box`, lifted ``out`` m off
    the face, away from ``centre``.

    ``x`` runs from corner 0 to corner 1 and ``y`` from corner 0 to corner 3; for the side, front and back
    faces of :func:`_box` that is along the face and upwards.
    """
    p0, p1, p2, p3 = quad

    def at(x: float, y: float) -> np.ndarray:
        return (1 - y) * ((1 - x) * p0 + x * p1) + y * ((1 - x) * p3 + x * p2)

    pts = np.array([at(x0, y0), at(x1, y0), at(x1, y1), at(x0, y1)])
    n = np.cross(p1 - p0, p3 - p0)
    n = n / max(np.linalg.norm(n), 1e-12)
    if n @ (quad.mean(axis=0) - centre) < 0:
        n = -n
    return pts + out * n


def _truck_rear(faces: list[Face], back: np.ndarray, centre: np.ndarray, tone: float, rng: np.random.Generator) -> None:
    """Rear doors of a cargo box: a frame, the seam between two doors, handles, a light at each lower corner.

    Kept plain on purpose: measured on the default drive, YOLOX-Nano took a back with many lock rods and
    hinges for a "bench" and found the truck less often (frames 200-208: 0.06-0.42 truck score with them,
    0.14-0.66 without); the under-run bar, the dual wheels and the road seen under the box matter more.
    """

    def add(x0: float, x1: float, y0: float, y1: float, t: float, out: float = 0.012) -> None:
        faces[4].decals.append(Face(_patch(back, x0, x1, y0, y1, centre, out), t, shaded=False))

    for x0, x1, y0, y1 in ((0.0, 0.04, 0, 1), (0.96, 1.0, 0, 1), (0, 1, 0.0, 0.05), (0, 1, 0.95, 1.0)):
        add(x0, x1, y0, y1, tone * 0.6)
    add(0.495, 0.505, 0.05, 0.95, tone * 0.45, 0.014)
    for x in (0.3, 0.7):
        add(x - 0.05, x + 0.05, 0.42, 0.46, tone * 0.4, 0.016)
    for x0, x1 in ((0.01, 0.05), (0.95, 0.99)):
        add(x0, x1, 0.08, 0.2, float(rng.uniform(70, 90)), 0.016)


def truck_model(v: Vehicle) -> list[Part]:
    """Box truck: a cab (flat-fronted or with a bonnet) lower than a tall, usually light cargo box, dual rear
    wheels, a dark chassis under the box, rear doors, an under-run bar with the plate, mirrors.

    The cues are the ones COCO "truck" images of box trucks share: a cab with a windscreen and side windows
    that is clearly separate from (and lower than) the cargo box, the box's light flat sides, visible
    chassis and wheels below it, and, from behind, two plain doors, lights and an under-run bar. Measured
    with bench/bench_synth.py (seed 0) and on the truck frames of seeds 3 and 7: 25 of 119 eligible truck
    views found with the previous model (one solid chassis block, cab as tall as the box), 57 with this one.
    """
    rng = np.random.default_rng(v.seed)
    length, width, height = v.size
    la, lf = width / 2, length / 2
    bonnet = rng.random() < 0.5  # a conventional cab with an engine bonnet, else a flat cab-over front
    hood_len = rng.uniform(1.0, 1.3) if bonnet else 0.0
    cab_len = rng.uniform(1.5, 1.8)
    cab_h = min(rng.uniform(2.4, 2.7), height - 0.45)
    cab_tone = float(v.shade)
    box_tone = float(rng.choice([rng.uniform(205, 240), rng.uniform(205, 240), rng.uniform(150, 190), v.shade]))
    glass = float(rng.uniform(22, 45))
    r = rng.uniform(0.45, 0.5)
    floor = rng.uniform(1.05, 1.2)
    cab_la = la - 0.12
    f_cab1 = lf - hood_len  # cab front face
    f_cab0 = f_cab1 - cab_len
    box_f1 = f_cab0 - rng.uniform(0.12, 0.25)  # a visible gap between cab and box

    # Chassis: two dark frame rails under the box and cab (the road shows between them and the wheels, in
    # the shadow), wheels with rims on the outer faces of a thin carrier, a fuel tank between the axles.
    ch_centre = np.array([0.0, 0.7, 0.0])
    rails = []
    for s in (-1.0, 1.0):
        rail = _box(s * 0.32, s * 0.46, floor - 0.28, floor - 0.02, -lf + 0.25, lf - 0.3)
        rails.append(Part([Face(q, 26.0) for q in rail], np.array([s * 0.39, floor - 0.15, 0.0]), layer=1))
    front_axle = lf - (0.75 + hood_len * 0.55 if bonnet else 1.05)
    rear = [-lf + 1.5] + ([-lf + 2.6] if length > 6.8 else [])
    # The wheels are decals on the two sides of a thin carrier at hub height (its other faces are left out).
    carrier = _box(-la + 0.06, la - 0.06, r - 0.02, r + 0.02, -lf + 0.3, lf - 0.35)
    ch_faces = [Face(carrier[1], 26.0), Face(carrier[2], 26.0)]
    for side, face in ((1.0, ch_faces[0]), (-1.0, ch_faces[1])):
        for f in [front_axle, *rear]:
            face.decals.extend(_wheel(side * (la - 0.04), f, r, side))
    tank_f = (front_axle + rear[0]) / 2
    tank = _box(-la + 0.15, -0.5, floor - 0.75, floor - 0.15, tank_f - 0.45, tank_f + 0.45)
    rails.append(Part([Face(q, 95.0) for q in tank], np.array([-la / 2, floor - 0.45, tank_f]), layer=1))
    # Under-run bar across the back with the number plate, and mud flaps behind the rear wheels.
    bar = _box(-la + 0.08, la - 0.08, 0.42, 0.6, -lf + 0.02, -lf + 0.14)
    bar_centre = np.array([0.0, 0.51, -lf + 0.08])
    bar_faces = [Face(p, 30.0) for p in bar]
    bar_faces[4].decals.append(Face(_patch(bar[4], 0.37, 0.63, -0.05, 1.25, bar_centre, 0.012), 215.0, False))
    flaps = []
    for s in (-1.0, 1.0):
        flap = _box(s * (la - 0.55), s * (la - 0.06), 0.15, 0.85, rear[0] - r - 0.14, rear[0] - r - 0.1)
        flaps.append(Part([Face(p, 22.0, shaded=False) for p in flap], np.array([s * (la - 0.3), 0.5, rear[0] - r]), 1))

    # Cab: narrower than the box, lower than it; windscreen, door windows, door lines, bumper, lights.
    cab = _box(-cab_la, cab_la, 0.55, cab_h, f_cab0, f_cab1, top=(-cab_la + 0.08, cab_la - 0.08, f_cab0, f_cab1 - 0.2))
    cab_centre = np.array([0.0, (0.55 + cab_h) / 2, (f_cab0 + f_cab1) / 2])
    cab_faces = [Face(p, cab_tone) for p in cab]
    ws_lo = (1.35 - 0.55) / (cab_h - 0.55) if not bonnet else (1.5 - 0.55) / (cab_h - 0.55)
    cab_faces[3].decals.append(Face(_patch(cab[3], 0.06, 0.94, ws_lo, 0.92, cab_centre), glass + 12, False))
    for k in (1, 2):
        face, poly = cab_faces[k], cab[k]
        # x runs back to front along the side: door window over the front two thirds, door outline.
        face.decals.append(Face(_patch(poly, 0.3, 0.92, ws_lo + 0.02, 0.9, cab_centre), glass, False))
        for x0, x1, y0, y1 in ((0.26, 0.28, 0.04, 0.93), (0.94, 0.96, 0.04, 0.93)):
            face.decals.append(Face(_patch(poly, x0, x1, y0, y1, cab_centre), cab_tone * 0.5, False))
        face.decals.append(Face(_patch(poly, 0.35, 0.45, 0.45, 0.5, cab_centre, 0.014), cab_tone * 0.45, False))
    if not bonnet:
        front_face, front_poly, front_centre = cab_faces[3], cab[3], cab_centre
        front_bottom, front_top = 0.55, cab_h
    parts_front: list[Part] = []
    if bonnet:
        hood_la = cab_la - 0.12
        hood = _box(-hood_la, hood_la, 0.55, 1.45, f_cab1, lf, top=(-hood_la + 0.05, hood_la - 0.05, f_cab1, lf - 0.15))
        hood_centre = np.array([0.0, 1.0, (f_cab1 + lf) / 2])
        hood_faces = [Face(p, cab_tone) for p in hood]
        parts_front.append(Part(hood_faces, hood_centre, layer=2))
        front_face, front_poly, front_centre = hood_faces[3], hood[3], hood_centre
        front_bottom, front_top = 0.55, 1.45

    def on_front(x0: float, x1: float, u0: float, u1: float, tone: float, out: float = 0.012) -> None:
        span = front_top - front_bottom
        front_face.decals.append(
            Face(
                _patch(front_poly, x0, x1, (u0 - front_bottom) / span, (u1 - front_bottom) / span, front_centre, out),
                tone,
                False,
            )
        )

    on_front(0.0, 1.0, 0.55, 0.78, 32.0)  # bumper
    on_front(0.28, 0.72, 0.82, 1.32, 38.0)  # grille
    for x0, x1 in ((0.05, 0.24), (0.76, 0.95)):
        on_front(x0, x1, 0.9, 1.08, 238.0, 0.014)  # headlights
    on_front(0.38, 0.62, 0.6, 0.72, 215.0, 0.014)  # plate
    # Mirrors on arms ahead of the doors.
    mirrors = []
    for s in (-1.0, 1.0):
        a0, a1 = s * (cab_la + 0.05), s * (cab_la + 0.2)
        m = _box(min(a0, a1), max(a0, a1), 1.55, 2.05, f_cab1 - 0.12, f_cab1 - 0.05)
        mirrors.append(
            Part([Face(p, 30.0, shaded=False) for p in m], np.array([s * (cab_la + 0.12), 1.8, f_cab1 - 0.08]), 2)
        )

    # Cargo box: light flat sides with a dark rail along the floor, rear doors, maybe a logo panel.
    box = _box(-la, la, floor, height, -lf, box_f1)
    box_centre = np.array([0.0, (floor + height) / 2, (-lf + box_f1) / 2])
    box_faces = [Face(p, box_tone) for p in box]
    for k in (1, 2):
        box_faces[k].decals.append(Face(_patch(box[k], 0.0, 1.0, 0.0, 0.06, box_centre), 45.0, False))
        box_faces[k].decals.append(Face(_patch(box[k], 0.0, 1.0, 0.97, 1.0, box_centre), box_tone * 0.7, False))
        for x in (0.25, 0.5, 0.75):  # side posts
            box_faces[k].decals.append(
                Face(_patch(box[k], x - 0.006, x + 0.006, 0.06, 0.97, box_centre), box_tone * 0.8, False)
            )
    _truck_rear(box_faces, box[4], box_centre, box_tone, rng)
    if rng.random() < 0.5:  # a logo panel on both box sides
        tone = float(rng.uniform(20, 240))
        lo, hi = rng.uniform(0.15, 0.35), rng.uniform(0.6, 0.85)
        for k in (1, 2):
            box_faces[k].decals.append(Face(_patch(box[k], lo, hi, 0.3, 0.75, box_centre, 0.014), tone, True))

    tyres = _tyres([front_axle], la - 0.1, r, 0.3) + _tyres(rear, la - 0.05, r, 0.55)
    return (
        tyres
        + [Part(ch_faces, ch_centre, layer=1), *rails, Part(bar_faces, bar_centre, layer=1), *flaps]
        + [Part(box_faces, box_centre, layer=2), Part(cab_faces, cab_centre, layer=2), *parts_front, *mirrors]
    )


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


# "STOP" as strokes on a 3 x 5 cell grid per letter: (column, row, columns wide, rows tall), row 0 at the top.
LETTER_STROKES: dict[str, list[tuple[int, int, int, int]]] = {
    "S": [(0, 0, 3, 1), (0, 0, 1, 3), (0, 2, 3, 1), (2, 2, 1, 3), (0, 4, 3, 1)],
    "T": [(0, 0, 3, 1), (1, 0, 1, 5)],
    "O": [(0, 0, 3, 1), (0, 4, 3, 1), (0, 0, 1, 5), (2, 0, 1, 5)],
    "P": [(0, 0, 3, 1), (0, 0, 1, 5), (2, 0, 1, 3), (0, 2, 3, 1)],
}
UNBOXED_CLASS = "sign pole"  # drawn, occludes, but never reported as an object in the truth
SIGN_FACE_WIDTH = 0.75  # m across the flats (a common stop sign size)
SIGN_CENTRE_HEIGHT = 2.1  # m above the ground


def _octagon(radius: float, centre_up: float, f: float) -> np.ndarray:
    """Regular octagon with flat top and sides in the plane ``f``: (8, 3) local points."""
    angles = np.pi / 8 + np.arange(8) * np.pi / 4
    return np.stack([radius * np.cos(angles), centre_up + radius * np.sin(angles), np.full(8, f)], axis=1)


def _letters(centre_up: float, f: float, flat: float) -> list[Face]:
    """White "STOP" strokes centred on the sign face (plane ``f``), as coplanar rectangles."""
    cell = flat * 0.055  # four 3-cell letters with 1-cell gaps span 15 cells: 0.83 of the flat width
    left, top = -7.5 * cell, centre_up + 2.5 * cell
    faces = []
    for k, letter in enumerate("STOP"):
        x0 = left + 4 * k * cell
        for col, row, w, h in LETTER_STROKES[letter]:
            # Seen from the front (looking along -f) the right-hand axis +a points left: mirror the text.
            a0, a1 = -(x0 + (col + w) * cell), -(x0 + col * cell)
            u1, u0 = top - row * cell, top - (row + h) * cell
            faces.append(Face(np.array([(a0, u0, f), (a1, u0, f), (a1, u1, f), (a0, u1, f)], float), 235.0, False))
    return faces


def stop_sign_model(v: Vehicle) -> list[Part]:
    """A stop sign's octagonal plate facing ``+f`` (white rim, dark red field, "STOP"); its pole is
    :func:`sign_pole_model`.

    Grey levels follow the luminance of the real colours (red 200/30/30 -> about 80, white -> 235), unshaded
    so that the sign reads the same in sun and shade. YOLOX-Nano finds a drawn sign of this look from about
    70 px wide (measured, docs/detector.md).
    """
    flat = SIGN_FACE_WIDTH
    radius = flat / 2 / np.cos(np.pi / 8)
    up = SIGN_CENTRE_HEIGHT
    front, back = _octagon(radius, up, 0.03), _octagon(radius, up, 0.0)
    sides = [np.array([back[i], back[(i + 1) % 8], front[(i + 1) % 8], front[i]]) for i in range(8)]
    field_ = Face(_octagon(radius * 0.88, up, 0.031), 80.0, False)
    face = Face(front, 235.0, False, decals=[field_, *_letters(up, 0.032, flat)])
    return [Part([face, Face(back, 150.0), *(Face(q, 190.0) for q in sides)], np.array([0.0, up, 0.015]))]


def sign_pole_model(v: Vehicle) -> list[Part]:
    """The pole under a sign, a separate object so that the sign's true box is its plate (as in COCO)."""
    top = SIGN_CENTRE_HEIGHT - SIGN_FACE_WIDTH / 4
    pole = _box(-0.035, 0.035, 0.0, top, -0.06, 0.0)
    return [Part([Face(p, 130.0) for p in pole], np.array([0.0, top / 2, -0.03]))]


def object_model(v: Vehicle) -> list[Part]:
    """Local parts of a town object by its class: car, box truck or stop sign."""
    if v.cls == "stop sign":
        return stop_sign_model(v)
    if v.cls == UNBOXED_CLASS:
        return sign_pole_model(v)
    return car_model(v) if v.cls == "car" else truck_model(v)


def vehicle_model(v: Vehicle) -> list[Part]:
    """The parts of ``v`` in world coordinates (faces and decals converted)."""
    parts = object_model(v)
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
