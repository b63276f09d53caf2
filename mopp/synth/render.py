"""Renderer: grey stereo frames of the synthetic town through a KITTI-like pinhole camera.

Method (painter's algorithm with planar textured polygons, all in OpenCV):

1. Sky: a 360-degree panorama at infinity, remapped by the camera's heading (no parallax, so it is the
   same in both stereo images).
2. Ground: one top-down ground map; the ground plane maps to the image by a homography, so each band of
   image rows is one ``cv2.warpPerspective`` from a mip level chosen by the band's depth (less aliasing
   far away). Vehicles' contact shadows are darkened onto it.
3. Buildings: far to near (by distance to their footprint). Each visible facade is clipped to the view
   wedge in the ground plane (exact for a level camera and vertical faces), split into sub-quads of a few
   metres, and each sub-quad is warped from an anisotropic mip level of its own facade texture.
4. Vehicles: far to near, each drawn into its own layer with anti-aliased polygons and composited where no
   building is nearer (an inverse-depth buffer of the buildings), which also gives ground-truth boxes and
   visible fractions.
5. A slight lens blur and sensor noise.

The renderer also returns the inverse depth of every pixel (1/Z, 0 for the sky), used to check stereo.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mopp.synth import textures
from mopp.synth.town import Building, Town
from mopp.synth.vehicles import UNBOXED_CLASS, Part, shade, shadow_polygon, to_world, vehicle_model
from shared.camera import StereoCamera

FACADE_PX_PER_M = 25.0
HAZE_GREY = 190.0
HAZE_RANGE = 450.0  # m: facades fade towards the haze grey as exp(-d / HAZE_RANGE)
NOISE_PAD = 64
LEVEL_CACHE_BYTES = 200_000_000  # lit mip levels kept per renderer (cleared when exceeded)


def stereo_rig(fx: float, baseline: float, width: int, height: int, cx: float | None = None,
               cy: float | None = None) -> StereoCamera:
    """A rectified stereo pinhole pair (square pixels, principal point at the image centre unless given);
    the right camera ``baseline`` m along +x. The renderer draws any such rig (``mopp synth --camera``).

    >>> rig = stereo_rig(436.0, 0.11, 752, 480)  # a EuRoC-like rig after rectification
    >>> (rig.cx, rig.cy, rig.fy)
    (375.5, 239.5, 436.0)
    """
    return StereoCamera(fx=fx, fy=fx, cx=(width - 1) / 2 if cx is None else cx,
                        cy=(height - 1) / 2 if cy is None else cy, baseline=baseline, width=width, height=height)


# The default rig: like KITTI odometry 00-02 (P0/P1), so that the synthetic town's results compare with
# KITTI's. Nothing downstream assumes it: every consumer reads the camera from calib.txt or the bus.
KITTI_CAMERA = stereo_rig(718.856, 0.5371, 1241, 376, cx=607.1928, cy=185.2157)


@dataclass(frozen=True)
class VehicleView:
    """A vehicle seen in one image: ``box`` (x1, y1, x2, y2) of its visible pixels (x2, y2 exclusive),
    ``visible_fraction`` = visible pixels / pixels of its whole silhouette (in or out of the image),
    ``distance`` m from the camera centre."""

    id: int
    cls: str
    box: tuple[int, int, int, int]
    visible_fraction: float
    distance: float


@dataclass
class Frame:
    """One rendered image, its inverse depth (1/Z per pixel, 0 = sky; None unless asked for) and the
    vehicles it shows."""

    image: np.ndarray
    inv_depth: np.ndarray | None
    vehicles: list[VehicleView]


def _clip_segment_to_wedge(
    p0: np.ndarray, p1: np.ndarray, near: float, tan_r: float, tan_l: float
) -> tuple[float, float] | None:
    """Parameter range [t0, t1] of the camera-frame ground segment p0->p1 ((x, z) pairs) inside the view
    wedge z >= near, x <= z * tan_r, -x <= z * tan_l. None when it misses."""
    t0, t1 = 0.0, 1.0
    d = p1 - p0
    # Each half-plane as a . p + b >= 0.
    for a, b in (((0.0, 1.0), -near), ((-1.0, tan_r), 0.0), ((1.0, tan_l), 0.0)):
        f0 = a[0] * p0[0] + a[1] * p0[1] + b
        fd = a[0] * d[0] + a[1] * d[1]
        if abs(fd) < 1e-12:
            if f0 < 0:
                return None
            continue
        t = -f0 / fd
        if fd > 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 >= t1:
            return None
    return t0, t1


class Renderer:
    """Renders frames of ``town`` through ``camera``.

    ``max_distance``: buildings and vehicles farther than this (m) are skipped. ``segment_m``: facades are
    split into sub-quads of at most this length, each with its own mip level. ``noise_sigma``: sensor noise
    (grey levels). Facade textures are generated lazily per face from the building seed (deterministic).
    """

    def __init__(
        self,
        town: Town,
        camera: StereoCamera = KITTI_CAMERA,
        max_distance: float = 160.0,
        segment_m: float = 4.0,
        near: float = 0.3,
        noise_sigma: float = 1.2,
        blur_sigma: float = 0.55,
    ):
        self.town, self.cam = town, camera
        self.max_distance, self.segment_m, self.near = max_distance, segment_m, near
        self.noise_sigma, self.blur_sigma = noise_sigma, blur_sigma
        self.h = town.camera_height
        self.K = camera.K
        # Margins so faces just outside the field of view are not dropped (1 px + line widths).
        self.tan_r = (camera.width - camera.cx + 2) / camera.fx
        self.tan_l = (camera.cx + 2) / camera.fx
        self._textures: dict[tuple[int, int], np.ndarray] = {}
        self._levels: dict[tuple[int, int, int, int, int], np.ndarray] = {}
        self._level_bytes = 0
        self._prepare_faces(town.buildings)
        self._prepare_ground()
        self._prepare_sky()
        noise = np.empty((camera.height + NOISE_PAD, camera.width + NOISE_PAD), np.int16)
        cv2.setRNGSeed(int(town.seed) & 0x7FFFFFFF)
        cv2.randn(noise, 0, noise_sigma)
        self._noise = noise
        self._objects = town.objects  # parked vehicles and stop signs, drawn and boxed alike
        self._models = {v.id: vehicle_model(v) for v in self._objects}
        self._draw_lists: dict[int, _DrawList] = {}
        self._shadows = {v.id: to_world(v, shadow_polygon(v)) for v in town.objects}
        self._veh_pos = np.array([[v.position[0], v.position[2]] for v in town.objects]).reshape(-1, 2)

    # --- preparation -------------------------------------------------------------------------------

    def _prepare_faces(self, buildings: list[Building]) -> None:
        p0, p1, normal, height, bid, fidx = [], [], [], [], [], []
        for b in buildings:
            c = b.footprint.mean(axis=0)
            for i in range(4):
                a, e = b.footprint[i], b.footprint[(i + 1) % 4]
                n = np.array([e[1] - a[1], -(e[0] - a[0])])
                n /= np.linalg.norm(n)
                if n @ ((a + e) / 2 - c) < 0:
                    n = -n
                p0.append(a), p1.append(e), normal.append(n), height.append(b.height)
                bid.append(b.id), fidx.append(i)
        self.f_p0, self.f_p1 = np.array(p0).reshape(-1, 2), np.array(p1).reshape(-1, 2)
        self.f_n, self.f_h = np.array(normal).reshape(-1, 2), np.array(height)
        self.f_bid, self.f_idx = np.array(bid, int), np.array(fidx, int)
        self._seeds = {b.id: b.seed for b in buildings}
        sun2 = np.array([0.55, 0.83])
        # Per-facade light: orientation to the sun plus a per-building tint, so blocks do not look alike.
        tint = np.array([np.random.default_rng(self._seeds[i]).uniform(0.9, 1.1) for i in self.f_bid])
        self.f_light = (0.78 + 0.22 * (self.f_n @ sun2)) * tint if len(tint) else np.zeros(0)

    def _prepare_ground(self) -> None:
        g = self.town.ground
        self.ground_levels = [g.image]
        for _ in range(6):
            prev = self.ground_levels[-1]
            self.ground_levels.append(
                cv2.resize(
                    prev,
                    (max(prev.shape[1] // 2, 1), max(prev.shape[0] // 2, 1)),
                    interpolation=cv2.INTER_AREA,
                )
            )
        self.ground_fill = float(np.mean(g.image[::16, ::16]))
        cam = self.cam
        rows = np.arange(cam.height, dtype=np.float64)
        below = rows + 0.5 > cam.cy + 0.5
        self.ground_inv_depth_rows = np.where(below, (rows - cam.cy) / (cam.fy * self.h), 0.0).astype(
            np.float32
        )
        # Mip level per row: geometric mean of lateral and in-depth texel footprint per pixel.
        z = np.where(below, cam.fy * self.h / np.maximum(rows - cam.cy, 1e-3), np.inf)
        lateral = z / cam.fx / g.res
        along = z * z / (cam.fy * self.h) / g.res
        level = np.floor(np.log2(np.maximum(np.sqrt(lateral * along), 1.0)) + 0.2)
        self.ground_level_rows = np.clip(level, 0, len(self.ground_levels) - 1).astype(int)
        self.first_ground_row = int(np.argmax(below))

    def _prepare_sky(self) -> None:
        cam = self.cam
        self.pano_w = int(round(2 * np.pi * cam.fx))
        pano_h = int(cam.cy + 60)
        self.pano_horizon = pano_h - 40
        rng = np.random.default_rng(np.random.SeedSequence([self.town.seed, 7]))
        self.pano = textures.sky_panorama(self.pano_w, pano_h, self.pano_horizon, rng)
        self.sky_rows = self.first_ground_row + 2
        u = np.arange(cam.width, dtype=np.float64) - cam.cx
        v = np.arange(self.sky_rows, dtype=np.float64) - cam.cy
        self.sky_az = (np.arctan(u / cam.fx) * self.pano_w / (2 * np.pi)).astype(np.float32)
        elev = np.arctan(-v[:, None] / np.sqrt(cam.fx**2 + u[None, :] ** 2))
        self.sky_map_y = (self.pano_horizon - elev * cam.fx).astype(np.float32)
        self.sky_map_x = np.ascontiguousarray(np.broadcast_to(self.sky_az[None, :], self.sky_map_y.shape))

    # --- textures ----------------------------------------------------------------------------------

    def facade(self, face: int) -> np.ndarray:
        """Full-resolution texture of facade ``face`` (generated on first use)."""
        key = (int(self.f_bid[face]), int(self.f_idx[face]))
        tex = self._textures.get(key)
        if tex is None:
            rng = np.random.default_rng(np.random.SeedSequence([self._seeds[key[0]], key[1]]))
            length = float(np.linalg.norm(self.f_p1[face] - self.f_p0[face]))
            tex = textures.facade_texture(
                length, float(self.f_h[face]), rng, FACADE_PX_PER_M, street_facing=key[1] == 0
            )
            self._textures[key] = tex
        return tex

    def _facade_level(self, face: int, lx: int, ly: int, haze: int) -> np.ndarray:
        """Mip level ``(lx, ly)`` of a facade, its sun light and ``haze`` / 20 of distance haze baked in."""
        key = (int(self.f_bid[face]), int(self.f_idx[face]), lx, ly, haze)
        lvl = self._levels.get(key)
        if lvl is None:
            base = self.facade(face)
            lvl = base if lx == 0 and ly == 0 else textures.texture_level(base, lx, ly)
            h = haze / 20.0
            lvl = cv2.convertScaleAbs(lvl, alpha=float(self.f_light[face]) * (1 - h), beta=HAZE_GREY * h)
            if self._level_bytes > LEVEL_CACHE_BYTES:
                self._levels.clear()
                self._level_bytes = 0
            self._levels[key] = lvl
            self._level_bytes += lvl.nbytes
        return lvl

    # --- per frame ---------------------------------------------------------------------------------

    def render(self, pose: np.ndarray, noise_seed: int = 0, with_depth: bool = False) -> Frame:
        """Render the view of camera-to-world ``pose`` (4x4, level camera); returns a :class:`Frame`.

        ``with_depth``: also compute the per-pixel inverse depth (costs a few ms).
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"pose must be a 4x4 camera-to-world matrix, got shape {pose.shape}")
        r_cw = pose[:3, :3].T
        t_cw = -r_cw @ pose[:3, 3]
        cam = self.cam
        img = np.empty((cam.height, cam.width), np.uint8)
        self._draw_sky(img, pose)
        self._draw_ground(img, r_cw, t_cw)
        views = self._visible_vehicles(pose, r_cw, t_cw)
        for vid, _ in views:
            self._draw_shadow(img, vid, r_cw, t_cw)
        face_ids = np.zeros((cam.height, cam.width), np.int32)
        self._draw_buildings(img, face_ids, pose, r_cw, t_cw)
        ids = np.zeros((cam.height, cam.width), np.int32)
        veh_inv = np.zeros((cam.height, cam.width), np.float32)
        drawn = {}
        coef = self.face_plane_coefficients(r_cw, t_cw)
        for vid, _ in views:
            drawn[vid] = self._draw_vehicle(img, face_ids, coef, ids, veh_inv, vid, r_cw, t_cw)
        inv_depth = None
        if with_depth:
            inv_depth = np.maximum(
                np.maximum(self.face_inv_depth(face_ids, coef), veh_inv), self.ground_inv_depth_rows[:, None]
            )
            # Vehicles are drawn over facades: there, the vehicle depth wins.
            inv_depth = np.where(ids > 0, veh_inv, inv_depth)
        out = self._finish(img, noise_seed)
        return Frame(image=out, inv_depth=inv_depth, vehicles=self._vehicle_views(ids, views, drawn))

    def _draw_sky(self, img: np.ndarray, pose: np.ndarray) -> None:
        heading = np.arctan2(pose[0, 2], pose[2, 2])
        # One add per frame: BORDER_WRAP takes the panorama column modulo its width.
        offset = float(np.mod(heading * self.pano_w / (2 * np.pi), self.pano_w))
        map_x = cv2.add(self.sky_map_x, offset)
        cv2.remap(
            self.pano, map_x, self.sky_map_y, cv2.INTER_LINEAR, dst=img[: self.sky_rows], borderMode=cv2.BORDER_WRAP
        )

    def _draw_ground(self, img: np.ndarray, r_cw: np.ndarray, t_cw: np.ndarray) -> None:
        g = self.town.ground
        cam = self.cam
        origin = r_cw @ np.array([g.x0, self.h, g.z0]) + t_cw
        rows = self.ground_level_rows
        r = self.first_ground_row
        while r < cam.height:
            lvl = rows[r]
            r1 = r
            while r1 < cam.height and rows[r1] == lvl:
                r1 += 1
            scale = g.res * (2**lvl)
            h_mat = self.K @ np.column_stack([r_cw[:, 0] * scale, r_cw[:, 2] * scale, origin])
            shift = np.array([[1, 0, 0], [0, 1, -r], [0, 0, 1.0]])
            cv2.warpPerspective(
                self.ground_levels[lvl],
                shift @ h_mat,
                (cam.width, r1 - r),
                dst=img[r:r1],
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self.ground_fill,
            )
            r = r1

    def _project(self, pts_w: np.ndarray, r_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
        """World points (K, 3) to camera frame (K, 3)."""
        return pts_w @ r_cw.T + t_cw

    def _clip_near(self, pc: np.ndarray) -> np.ndarray:
        """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) to z >= near."""
        out = []
        k = len(pc)
        for i in range(k):
            a, b = pc[i], pc[(i + 1) % k]
            ina, inb = a[2] >= self.near, b[2] >= self.near
            if ina:
                out.append(a)
            if ina != inb:
                t = (self.near - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        return np.array(out).reshape(-1, 3)

    def _to_pixels(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (K, 3) with z > 0 to pixel coordinates (K, 2)."""
        cam = self.cam
        out = pc[:, :2] / pc[:, 2:3]
        out[:, 0] = out[:, 0] * cam.fx + cam.cx
        out[:, 1] = out[:, 1] * cam.fy + cam.cy
        return out

    def _draw_buildings(
        self, img: np.ndarray, face_ids: np.ndarray, pose: np.ndarray, r_cw: np.ndarray, t_cw: np.ndarray
    ) -> None:
        if not len(self.f_p0):
            return
        cam_xz = pose[[0, 2], 3]
        facing = np.einsum("ij,ij->i", cam_xz - self.f_p0, self.f_n) > 0.01
        # Distance from the camera to each face segment.
        d = self.f_p1 - self.f_p0
        t = np.clip(np.einsum("ij,ij->i", cam_xz - self.f_p0, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        dist = np.linalg.norm(self.f_p0 + d * t[:, None] - cam_xz, axis=1)
        cand = np.flatnonzero(facing & (dist < self.max_distance))
        if not cand.size:
            return
        r2 = r_cw[np.ix_([0, 2], [0, 2])]
        t2 = t_cw[[0, 2]]
        q0, q1 = self.f_p0[cand] @ r2.T + t2, self.f_p1[cand] @ r2.T + t2
        # Building order: far to near by their nearest face distance.
        bdist: dict[int, float] = {}
        for f in cand:
            bdist[self.f_bid[f]] = min(bdist.get(self.f_bid[f], np.inf), dist[f])
        order = np.argsort([-bdist[self.f_bid[f]] for f in cand], kind="stable")
        quads: list[_Quad] = []
        for k in order:
            span = _clip_segment_to_wedge(q0[k], q1[k], self.near, self.tan_r, self.tan_l)
            if span is not None:
                quads.extend(self._facade_quads(int(cand[k]), span, r_cw, t_cw))
        for quad in _unhidden(quads, self.cam.width, self.cam.height):
            self._warp_quad(img, face_ids, quad, r_cw, t_cw)

    def _facade_quads(
        self, face: int, span: tuple[float, float], r_cw: np.ndarray, t_cw: np.ndarray
    ) -> list[_Quad]:
        """The visible part ``span`` of one facade as sub-quads of at most ``segment_m``, each with its own
        anisotropic mip level (texels per pixel across from the bottom edge, down from the shorter side)."""
        cam = self.cam
        p0, p1, height = self.f_p0[face], self.f_p1[face], float(self.f_h[face])
        length = float(np.linalg.norm(p1 - p0))
        e3 = np.array([(p1 - p0)[0], 0.0, (p1 - p0)[1]]) / length
        top0 = np.array([p0[0], self.h - height, p0[1]])
        tex_h, tex_w = self.facade(face).shape
        t0, t1 = span
        n_seg = max(int(np.ceil((t1 - t0) * length / self.segment_m)), 1)
        edges = np.linspace(t0, t1, n_seg + 1)
        # Top and bottom points of every sub-quad edge, projected at once.
        tops = top0 + np.outer(edges * length, e3)
        pc = np.concatenate([tops, tops + (0, height, 0)]) @ r_cw.T + t_cw
        pix = self._to_pixels(pc)
        top_px, bot_px = pix[: n_seg + 1], pix[n_seg + 1 :]
        dist = float(np.linalg.norm(pc[n_seg // 2]))
        # Haze in steps of 1/20, none in the first 30 m (keeps the texture cache small).
        haze = int(round(20 * (1.0 - np.exp(-max(dist - 30.0, 0.0) / HAZE_RANGE))))
        w_px = np.maximum(np.abs(np.diff(bot_px[:, 0])), 1e-3)
        h_px = np.maximum(np.minimum((bot_px - top_px)[:-1, 1], (bot_px - top_px)[1:, 1]), 1e-3)
        lx = np.clip(np.floor(np.log2(np.maximum(tex_w * np.diff(edges) / w_px, 1.0))), 0, 6).astype(int)
        ly = np.clip(np.floor(np.log2(np.maximum(tex_h / h_px, 1.0))), 0, 6).astype(int)
        out = []
        for i in range(n_seg):
            corners = np.array([top_px[i], top_px[i + 1], bot_px[i + 1], bot_px[i]])
            x0, y0 = np.floor(corners.min(axis=0)).astype(int)
            x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 1
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
            if x1 > x0 and y1 > y0:
                out.append(
                    _Quad(face, corners, (x0, y0, x1, y1), (edges[i], edges[i + 1]), int(lx[i]), int(ly[i]), haze)
                )
        return out

    def _warp_quad(
        self, img: np.ndarray, face_ids: np.ndarray, quad: _Quad, r_cw: np.ndarray, t_cw: np.ndarray
    ) -> None:
        """Warp one facade sub-quad from its mip level straight into ``img`` and mark ``face_ids``.

        BORDER_TRANSPARENT writes only pixels that map inside the (column-sliced) texture, so no masks are
        needed; the face id goes into ``face_ids`` (depth is computed from the face planes on demand).
        """
        face = quad.face
        p0, p1, height = self.f_p0[face], self.f_p1[face], float(self.f_h[face])
        length = float(np.linalg.norm(p1 - p0))
        e3 = np.array([(p1 - p0)[0], 0.0, (p1 - p0)[1]]) / length
        top0 = np.array([p0[0], self.h - height, p0[1]])
        tex = self._facade_level(face, quad.lx, quad.ly, quad.haze)
        a, b = quad.span
        x0, y0, x1, y1 = quad.bounds
        sx, sy = length / tex.shape[1], height / tex.shape[0]
        c0 = int(np.floor(a * tex.shape[1]))
        c1 = min(int(np.ceil(b * tex.shape[1])) + 1, tex.shape[1])
        origin = r_cw @ (top0 + e3 * (c0 * sx)) + t_cw
        h_mat = self.K @ np.column_stack([(r_cw @ e3) * sx, r_cw[:, 1] * sy, origin])
        h_mat = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ h_mat
        cv2.warpPerspective(
            tex[:, c0:c1],
            h_mat,
            (x1 - x0, y1 - y0),
            dst=img[y0:y1, x0:x1],
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )
        cv2.fillConvexPoly(face_ids, np.round(quad.corners * 16).astype(np.int32), int(face) + 1, cv2.LINE_8, 4)

    def face_plane_coefficients(self, r_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
        """(F + 1, 3) coefficients (a, b, c) with 1/Z = a (u - cx) + b (v - cy) + c for each facade plane
        (row 0: no facade, all zero). A plane n.X = d seen by the camera has
        1/Z = (n . K^-1 [u, v, 1]) / d."""
        cam = self.cam
        coef = np.zeros((len(self.f_p0) + 1, 3), np.float32)
        if not len(self.f_p0):
            return coef
        n_c = np.column_stack([self.f_n[:, 0], np.zeros(len(self.f_n)), self.f_n[:, 1]]) @ r_cw.T
        p_c = (
            np.column_stack([self.f_p0[:, 0], np.full(len(self.f_p0), self.h), self.f_p0[:, 1]]) @ r_cw.T
            + t_cw
        )
        d = np.einsum("ij,ij->i", n_c, p_c)
        d = np.where(np.abs(d) < 1e-9, 1e-9, d)
        coef[1:] = np.column_stack([n_c[:, 0] / cam.fx / d, n_c[:, 1] / cam.fy / d, n_c[:, 2] / d])
        return coef

    def face_inv_depth(self, face_ids: np.ndarray, coef: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
        """Inverse depth (1/Z) of the facade pixels in ``face_ids`` (a crop at ``(x0, y0)``), 0 elsewhere;
        ``coef`` from :meth:`face_plane_coefficients`."""
        cam = self.cam
        us = np.arange(x0, x0 + face_ids.shape[1], dtype=np.float32)[None, :] - np.float32(cam.cx)
        vs = np.arange(y0, y0 + face_ids.shape[0], dtype=np.float32)[:, None] - np.float32(cam.cy)
        c = coef[face_ids]
        return c[..., 0] * us + c[..., 1] * vs + c[..., 2]

    # --- vehicles ----------------------------------------------------------------------------------

    def _visible_vehicles(
        self, pose: np.ndarray, r_cw: np.ndarray, t_cw: np.ndarray
    ) -> list[tuple[int, float]]:
        """(vehicle id, distance) of vehicles possibly in view, far to near."""
        if not len(self._veh_pos):
            return []
        rel = self._veh_pos - pose[[0, 2], 3]
        dist = np.linalg.norm(rel, axis=1)
        r2 = r_cw[np.ix_([0, 2], [0, 2])]
        local = rel @ r2.T
        radius = 4.5
        ok = (dist < self.max_distance * 0.6) & (local[:, 1] > -radius)
        ok &= local[:, 0] - radius <= (local[:, 1] + radius) * self.tan_r
        ok &= -local[:, 0] - radius <= (local[:, 1] + radius) * self.tan_l
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(-dist[idx], kind="stable")]
        return [(self._objects[i].id, float(dist[i])) for i in idx]

    def _draw_shadow(self, img: np.ndarray, vid: int, r_cw: np.ndarray, t_cw: np.ndarray) -> None:
        pc = self._clip_near(self._project(self._shadows[vid], r_cw, t_cw))
        if len(pc) < 3:
            return
        pix = self._to_pixels(pc)
        cam = self.cam
        pad = 6
        x0, y0 = np.floor(pix.min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(pix.max(axis=0)).astype(int) + pad
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), np.float32)
        cv2.fillConvexPoly(mask, np.round((pix - (x0, y0)) * 16).astype(np.int32), 1.0, cv2.LINE_AA, 4)
        blur = max(1.0, 0.02 * (x1 - x0))
        mask = cv2.GaussianBlur(mask, (0, 0), blur)
        roi = img[y0:y1, x0:x1]
        roi[:] = (roi * (1.0 - 0.72 * mask)).astype(np.uint8)

    def _draw_list(self, vid: int) -> _DrawList:
        """Flattened polygons of a vehicle (built once): vertices, per-polygon tone and parent face plane."""
        dl = self._draw_lists.get(vid)
        if dl is None:
            dl = _DrawList.build(self._models[vid])
            self._draw_lists[vid] = dl
        return dl

    def _draw_vehicle(
        self,
        img: np.ndarray,
        face_ids: np.ndarray,
        coef: np.ndarray,
        ids: np.ndarray,
        veh_inv: np.ndarray,
        vid: int,
        r_cw: np.ndarray,
        t_cw: np.ndarray,
    ) -> tuple[int, tuple[int, int, int, int]]:
        """Draw one vehicle where no facade is nearer; returns (silhouette area in px incl. off-image parts,
        in-image box of the drawing (x0, y0, x1, y1)); area 0 when not in view."""
        cam = self.cam
        cam_w = -r_cw.T @ t_cw
        dl = self._draw_list(vid)
        parts = self._models[vid]
        order = dl.order_for(parts, cam_w)
        pc = dl.verts @ r_cw.T + t_cw
        facing = np.einsum("ij,ij->i", cam_w - dl.plane_pt, dl.plane_n) > 1e-6
        order = order[facing[order]]
        if not order.size:
            return 0, (0, 0, 0, 0)
        # Usually the whole vehicle is in front of the near plane: project every vertex at once into 1/16 px
        # fixed point; polygons crossing the near plane (the camera passing a vehicle) are clipped one by one.
        polys: list[tuple[np.ndarray, float]] = []
        if pc[:, 2].min() >= self.near:
            fixed = np.round(self._to_pixels(pc) * 16).astype(np.int32)
            used = np.repeat(facing, dl.end - dl.start)
            lo, hi = fixed[used].min(axis=0), fixed[used].max(axis=0)
            polys = [(fixed[dl.start[k] : dl.end[k]], dl.tone[k]) for k in order]
        else:
            for k in order:
                v = pc[dl.start[k] : dl.end[k]]
                if v[:, 2].min() < self.near:
                    v = self._clip_near(v)
                    if len(v) < 3:
                        continue
                polys.append((np.round(self._to_pixels(v) * 16).astype(np.int32), dl.tone[k]))
            if not polys:
                return 0, (0, 0, 0, 0)
            allpts = np.concatenate([q for q, _ in polys])
            lo, hi = allpts.min(axis=0), allpts.max(axis=0)
        # Canvas extended one image size around the frame, so off-image silhouette parts are counted.
        ex0, ey0 = (lo // 16 - 1).tolist()
        ex1, ey1 = (-(-hi // 16) + 2).tolist()
        ex0, ey0 = max(ex0, -cam.width), max(ey0, -cam.height)
        ex1, ey1 = min(ex1, 2 * cam.width), min(ey1, 2 * cam.height)
        if ex1 <= ex0 or ey1 <= ey0:
            return 0, (0, 0, 0, 0)
        layer = np.zeros((ey1 - ey0, ex1 - ex0), np.uint8)
        mask = np.zeros_like(layer)
        ix0, iy0, ix1, iy1 = max(ex0, 0), max(ey0, 0), min(ex1, cam.width), min(ey1, cam.height)
        inside = (slice(iy0 - ey0, iy1 - ey0), slice(ix0 - ex0, ix1 - ex0))
        if ix1 > ix0 and iy1 > iy0:
            layer[inside] = img[iy0:iy1, ix0:ix1]
        shift = np.array([16 * ex0, 16 * ey0], np.int32)
        for pts, tone in polys:
            pts = pts - shift
            cv2.fillConvexPoly(layer, pts, tone, cv2.LINE_AA, 4)
            cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_AA, 4)
        total = int(np.count_nonzero(mask > 127))
        if ix1 <= ix0 or iy1 <= iy0:
            return total, (0, 0, 0, 0)
        z_near = max(float(pc[:, 2].min()), self.near)
        z_mean = max(float(pc[:, 2].mean()), self.near)
        m_in = mask[inside]
        # Occlusion by facades only: the ground under a car is nearer than the car's far side.
        fid = face_ids[iy0:iy1, ix0:ix1]
        free = np.ones(fid.shape, bool)
        if fid.any():
            free = self.face_inv_depth(fid, coef, ix0, iy0) < 1.0 / z_near
        show = (m_in > 0) & free
        np.copyto(img[iy0:iy1, ix0:ix1], layer[inside], where=show)
        solid = (m_in > 127) & free
        ids[iy0:iy1, ix0:ix1][solid] = vid + 1
        veh_inv[iy0:iy1, ix0:ix1][solid] = 1.0 / z_mean
        return total, (ix0, iy0, ix1, iy1)

    def _vehicle_views(
        self,
        ids: np.ndarray,
        views: list[tuple[int, float]],
        drawn: dict[int, tuple[int, tuple[int, int, int, int]]],
    ) -> list[VehicleView]:
        out = []
        by_id = {v.id: v for v in self._objects}
        for vid, dist in views:
            total, (x0, y0, x1, y1) = drawn.get(vid, (0, (0, 0, 0, 0)))
            if total <= 0 or x1 <= x0 or by_id[vid].cls == UNBOXED_CLASS:
                continue
            ys, xs = np.nonzero(ids[y0:y1, x0:x1] == vid + 1)
            if not len(xs):
                continue
            box = (int(x0 + xs.min()), int(y0 + ys.min()), int(x0 + xs.max()) + 1, int(y0 + ys.max()) + 1)
            out.append(
                VehicleView(
                    id=vid,
                    cls=by_id[vid].cls,
                    box=box,
                    visible_fraction=round(min(len(xs) / total, 1.0), 4),
                    distance=round(dist, 3),
                )
            )
        return out

    def _finish(self, img: np.ndarray, noise_seed: int) -> np.ndarray:
        """Lens blur (anti-aliases polygon edges) and sensor noise (deterministic per ``noise_seed``)."""
        out = cv2.GaussianBlur(img, (3, 3), self.blur_sigma) if self.blur_sigma > 0 else img
        if self.noise_sigma > 0:
            # A window of a pre-drawn noise field at a per-frame offset: cheap, deterministic, and too weak
            # (sigma ~1 grey level) to create trackable corners of its own.
            rng = np.random.default_rng(int(noise_seed) & 0x7FFFFFFF)
            oy, ox = rng.integers(0, NOISE_PAD, 2)
            noise = self._noise[oy : oy + out.shape[0], ox : ox + out.shape[1]]
            out = cv2.add(out, noise, dtype=cv2.CV_8U)  # saturating uint8 + int16, no full-frame int16 copy
        return out


@dataclass(frozen=True)
class _Quad:
    """A facade sub-quad to warp: ``face`` index, image ``corners`` (4, 2) (top-left, top-right,
    bottom-right, bottom-left along the face), in-image ``bounds`` (x0, y0, x1, y1), facade parameter
    ``span`` (t0, t1), mip level ``lx``, ``ly`` and ``haze`` step."""

    face: int
    corners: np.ndarray
    bounds: tuple[int, int, int, int]
    span: tuple[float, float]
    lx: int
    ly: int
    haze: int


def _unhidden(quads: list[_Quad], width: int, height: int) -> list[_Quad]:
    """The quads (in drawing order, far to near) that are not entirely painted over by later ones.

    Occlusion culling for the painter's algorithm: walking from the last-drawn quad back, a quad whose
    pixels are all already covered by later quads would be overwritten completely, so its warp (the main
    cost of a frame in a built-up street) is skipped. The output is unchanged up to the anti-aliasing of
    polygon edges (coverage uses the same rasterisation as the face ids).
    """
    covered = np.zeros((height, width), np.uint8)
    keep = []
    for quad in reversed(quads):
        x0, y0, x1, y1 = quad.bounds
        pts = np.round((quad.corners - (x0, y0)) * 16).astype(np.int32)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, pts, 1, cv2.LINE_8, 4)
        region = covered[y0:y1, x0:x1]
        if np.any(mask > region):
            keep.append(quad)
            np.maximum(region, mask, out=region)
    return keep[::-1]


def right_pose(pose: np.ndarray, baseline: float) -> np.ndarray:
    """Camera-to-world pose of the right camera of a rectified pair (``baseline`` m along the left x axis)."""
    out = np.array(pose, dtype=np.float64, copy=True)
    out[:3, 3] += out[:3, 0] * baseline
    return out


@dataclass
class _DrawList:
    """A vehicle's polygons flattened for fast per-frame projection.

    ``verts`` (V, 3) world points; polygon k is ``verts[start[k]:end[k]]`` with grey ``tone[k]``, culled with
    the plane (``plane_pt[k]``, ``plane_n[k]``) of its parent face; ``solid[k]`` marks faces (not decals);
    ``part[k]`` the part index, so trucks can re-order parts by distance.
    """

    verts: np.ndarray
    start: np.ndarray
    end: np.ndarray
    tone: list[float]
    plane_pt: np.ndarray
    plane_n: np.ndarray
    solid: list[bool]
    part: np.ndarray

    @classmethod
    def build(cls, parts: list[Part]) -> _DrawList:
        verts, start, end, tone, ppt, pn, solid, part_of = [], [], [], [], [], [], [], []
        n = 0
        for pi, part in enumerate(parts):
            for face in part.faces:
                t_face, normal = shade(face.pts, part.centre, face.tone)
                items = [(face.pts, t_face if face.shaded else face.tone, True)]
                items += [
                    (d.pts, shade(d.pts, part.centre, d.tone)[0] if d.shaded else d.tone, False)
                    for d in face.decals
                ]
                for pts, t, is_solid in items:
                    verts.append(pts)
                    start.append(n)
                    n += len(pts)
                    end.append(n)
                    tone.append(float(np.clip(t, 0, 255)))
                    ppt.append(face.pts[0])
                    pn.append(normal)
                    solid.append(is_solid)
                    part_of.append(pi)
        return cls(
            np.concatenate(verts),
            np.array(start),
            np.array(end),
            tone,
            np.array(ppt),
            np.array(pn),
            solid,
            np.array(part_of),
        )

    def order_for(self, parts: list[Part], cam_w: np.ndarray) -> np.ndarray:
        """Polygon draw order (indices): parts by layer (tyres, body, cabin / box and cab), far to near within
        a layer; polygons of one part in build order (faces before their decals)."""
        key = [(parts[p].layer, -float(np.linalg.norm(parts[p].centre - cam_w))) for p in range(len(parts))]
        by_part = sorted(range(len(parts)), key=lambda p: key[p])
        # Polygons are stored part by part, so a part's polygons are one contiguous run.
        runs = np.searchsorted(self.part, np.arange(len(parts) + 1))
        return np.concatenate([np.arange(runs[p], runs[p + 1]) for p in by_part])
