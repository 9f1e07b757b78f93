"""Synthetic camera frames of a held rope, the ring and its markers, with ground truth.

Imports numpy, cv2, sim (statics, ring, materials), models.flex_data (labels) and the camera /
marker layout of this package; no torch. It is a small ray caster: every pixel's ray (through
the calibrated, distorted camera, so the renderer and the pipeline share one camera model) is
intersected analytically with

* a wall behind the scene (neutral paint, low-frequency stains, grey/brown clutter shapes and a
  few small saturated dots, all painted on the wall),
* the ring's marker board (``RingMarkerLayout``) and the ring (the hollow cylinder of
  ``sim.ring.Ring``),
* the gripper (two fingers, palm and wrist: dark boxes around the grasp point),
* the rope: a capsule per segment of the settled ``sim.statics`` rope (all 40 particles, the short
  tail behind the gripper included), with a braid pattern,

shaded with an ambient + Lambert + Phong light, then given uneven lighting, a white-balance cast,
vignetting, Gaussian blur and sensor noise. Randomised per frame: rope material (EI / rho over
the presets' range), rope colour and thickness, ring pose, lighting, blur, noise and clutter.

``render_dataset`` writes ``frame_NNN.jpg`` + ``frame_NNN.json`` (ground truth) per frame and one
``camera.yml`` (OpenCV FileStorage, gripper plane included) per folder.
"""

from __future__ import annotations

import colorsys
import dataclasses
import json
import math
import pathlib

import cv2
import numpy as np

from models.flex_data import INPUT_FIRST, INPUT_GRASP, INPUT_PARTICLES, RATIO_RANGE, SEGMENT_LENGTH_M, label_flexibility
from sim.materials import RopeMaterial
from sim.ring import Ring
from sim.statics import HangSpec, settle_hanging
from workbench.perception.aruco_ring import RingMarkerLayout
from workbench.perception.camera import Camera, look_at, save_camera
from workbench.perception.unproject import GripperPlane

WIDTH_PX, HEIGHT_PX = 1280, 720
"""Frame size: a RealSense D435's colour stream at 1280 x 720."""
FOCAL_PX = 910.0
"""Nominal focal length [px] (69 degree horizontal field of view)."""
CAMERA_EYE_M = (0.27, -0.68, 0.84)
CAMERA_TARGET_M = (0.27, 0.0, 0.84)
"""Nominal camera pose: 0.68 m in front of the gripper plane, looking at it (about 0.75 mm/px)."""
WALL_Y_M = 0.30
"""The background wall is the plane world y = WALL_Y_M."""
RING_CENTRE_RANGE_M = ((0.50, 0.58), (-0.02, 0.02), (0.72, 0.92))
"""Ring centres are drawn uniformly in this box, right of the hanging rope."""
ROPE_RADIUS_RANGE_M = (0.0015, 0.004)
DENSITY_KG_PER_M = 1e-2
"""A held inextensible rope's shape depends on EI / rho only, so one density serves."""
SHIPPED_SEED = 0
"""Seed of the frames in static/perception."""
TUNING_SEEDS = (0, 1000, 2024)
"""Seeds of frames looked at while tuning: the shipped ones, 24 more, and 2024 (the first held-out
set, whose ring errors led to the AprilTag corner refinement)."""
HELD_OUT_SEED = 3033
"""Default seed of ``dlo perceive eval``: frames never looked at while tuning."""


@dataclasses.dataclass
class Scene:
    """Everything one frame shows, in the world frame [m]."""

    rope_positions_m: np.ndarray | None
    """(40, 3) settled particles, or None for a frame without the held rope."""
    rope_radius_m: float
    rope_rgb: tuple[float, float, float]
    """Rope albedo, RGB in [0, 1]."""
    ring: Ring
    grasp: GripperPlane = GripperPlane()
    layout: RingMarkerLayout = RingMarkerLayout()
    extra_ropes_m: list = dataclasses.field(default_factory=list)
    """Further (n, 3) ropes drawn with the same look (distractors for the error tests)."""
    light_dir: tuple[float, float, float] = (-0.3, -0.8, 0.5)
    """Direction towards the key light (world, normalised when used)."""
    ambient: float = 0.45
    diffuse: float = 0.6
    specular: float = 0.15
    gradient: tuple[float, float] = (0.0, 0.0)
    """Multiplicative light gradient across the image (per image width / height)."""
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel (B, G, R) gains of the camera."""
    blur_px: float = 0.8
    """Gaussian blur sigma [px] (defocus and lens)."""
    noise: float = 3.0
    """Sensor noise standard deviation [grey levels of 255]."""
    clutter_seed: int = 0
    """Seed of the wall texture and clutter."""


# ---- geometry helpers --------------------------------------------------------------------------
def _shade(albedo, normals, view, scene: Scene) -> np.ndarray:
    """Ambient + Lambert + Phong of unit normals (n, 3) seen along unit rays ``view`` (n, 3)."""
    L = np.asarray(scene.light_dir, float)
    L = L / np.linalg.norm(L)
    n = np.where((np.sum(normals * view, axis=1) > 0)[:, None], -normals, normals)
    lambert = np.clip(n @ L, 0.0, None)
    reflect = 2 * (n @ L)[:, None] * n - L
    phong = np.clip(np.sum(reflect * -view, axis=1), 0.0, None) ** 20
    albedo = np.broadcast_to(np.asarray(albedo, float), normals.shape)
    return albedo * (scene.ambient + scene.diffuse * lambert)[:, None] + scene.specular * phong[:, None]


def _capsule_hits(o, d, a, b, r):
    """Ray (o (3,), d (n, 3)) vs capsule a-b of radius r: t (n,) (inf on miss) and param along a-b."""
    ba, oa = b - a, o - a
    baba, bard, baoa = ba @ ba, d @ ba, oa @ ba
    rdoa, oaoa = d @ oa, oa @ oa
    qa = baba - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - r * r * baba
    h = qb * qb - qa * qc
    t = np.full(len(d), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        tb = (-qb - np.sqrt(h)) / qa
        y = baoa + tb * bard
        body = (h >= 0) & (y > 0) & (y < baba) & (tb > 0)
        t[body] = tb[body]
        for end in (a, b):
            oc = o - end
            cb = d @ oc
            hc = cb * cb - (oc @ oc - r * r)
            tc = -cb - np.sqrt(hc)
            cap = ~body & (hc >= 0) & (tc > 0) & (tc < t)
            t[cap] = tc[cap]
    return t


def _box_hits(o, d, lo, hi):
    """Ray vs axis-aligned box [lo, hi] (local frame): t (n,) (inf on miss) and normals (n, 3)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (lo - o) * inv, (hi - o) * inv
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    tmin = np.nan_to_num(tmin, nan=-np.inf)
    tmax = np.nan_to_num(tmax, nan=np.inf)
    enter, leave = tmin.max(axis=1), tmax.min(axis=1)
    hit = (enter <= leave) & (enter > 0)
    axis = tmin.argmax(axis=1)
    normals = np.zeros_like(d)
    normals[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return np.where(hit, enter, np.inf), normals


def _ring_hits(o, d, ring: Ring):
    """Ray (ring frame) vs the hollow cylinder: t (n,) and normals (n, 3) in the ring frame."""
    n = len(d)
    best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    half = ring.depth_m / 2
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        for radius, sign in ((ring.outer_radius_m, 1.0), (ring.inner_radius_m, -1.0)):
            c = o[0] ** 2 + o[1] ** 2 - radius**2
            disc = b * b - 4 * a * c
            for root in (-1.0, 1.0):
                t = (-b + root * np.sqrt(disc)) / (2 * a)
                p = o + t[:, None] * d
                ok = (disc >= 0) & (t > 0) & (np.abs(p[:, 2]) <= half) & (t < best)
                best[ok] = t[ok]
                normal[ok] = sign * np.concatenate([p[ok, :2] / radius, np.zeros((int(ok.sum()), 1))], axis=1)
        for zc in (-half, half):
            t = (zc - o[2]) / d[:, 2]
            p = o + t[:, None] * d
            rho = np.hypot(p[:, 0], p[:, 1])
            ok = (t > 0) & (rho >= ring.inner_radius_m) & (rho <= ring.outer_radius_m) & (t < best)
            best[ok] = t[ok]
            normal[ok] = (0.0, 0.0, np.sign(zc))
    return best, normal


def _sample(texture: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples of a 2-D texture at float (col, row) positions (n,) -> (n,)."""
    n = len(col)
    width = 1024
    rows = -(-n // width)
    pad = rows * width - n
    mu = np.concatenate([col, np.zeros(pad, np.float32)]).reshape(rows, width)
    mv = np.concatenate([row, np.zeros(pad, np.float32)]).reshape(rows, width)
    return cv2.remap(texture, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()[:n]


# ---- the renderer ------------------------------------------------------------------------------
class Renderer:
    """Ray caster for one camera; the per-pixel rays are computed once."""

    def __init__(self, camera: Camera):
        self.camera = camera
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        self.rays = camera.pixel_rays(np.stack([u.ravel(), v.ravel()], axis=1))
        self.origin = camera.position_m

    def _window(self, points_m, margin_m: float) -> np.ndarray:
        """Flat pixel indices of the image box around the projection of points (n, 3), padded."""
        cam = self.camera
        pts = np.asarray(points_m, float).reshape(-1, 3)
        in_front = cam.to_camera(pts)[:, 2] > 0.05
        if not in_front.any():
            return np.zeros(0, dtype=np.int64)
        uv = cam.project(pts[in_front])
        depth = cam.to_camera(pts[in_front])[:, 2].min()
        pad = margin_m * cam.K[0, 0] / depth + 4
        u0, v0 = np.floor(uv.min(axis=0) - pad).astype(int)
        u1, v1 = np.ceil(uv.max(axis=0) + pad).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, cam.width - 1), min(v1, cam.height - 1)
        if u0 > u1 or v0 > v1:
            return np.zeros(0, dtype=np.int64)
        uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
        return (vv * cam.width + uu).ravel()

    def _wall(self, scene: Scene) -> np.ndarray:
        """Colour (H*W, 3) of the wall behind everything, texture and clutter included."""
        rng = np.random.default_rng(scene.clutter_seed)
        ppm, x0, z0, w_m, h_m = 500.0, -0.8, 0.2, 2.0, 1.4
        tw, th = int(w_m * ppm), int(h_m * ppm)
        hue = rng.uniform(0, 1)
        base = np.array(colorsys.hsv_to_rgb(hue, rng.uniform(0.0, 0.12), rng.uniform(0.55, 0.85)))[::-1]
        stains = cv2.resize(rng.normal(0, 1, (th // 50, tw // 50)), (tw, th), interpolation=cv2.INTER_CUBIC)
        tex = base[None, None, :] * (1 + 0.05 * stains[..., None])
        for _ in range(rng.integers(6, 14)):  # neutral clutter: boxes, discs, stripes
            colour = tuple(
                float(c)
                for c in np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0, 0.2), rng.uniform(0.15, 0.95)))[
                    ::-1
                ]
            )
            cx, cy = int(rng.uniform(0, tw)), int(rng.uniform(0, th))
            kind = rng.integers(3)
            if kind == 0:
                sx, sy = int(rng.uniform(20, 150)), int(rng.uniform(20, 150))
                cv2.rectangle(tex, (cx - sx, cy - sy), (cx + sx, cy + sy), colour, -1)
            elif kind == 1:
                cv2.circle(tex, (cx, cy), int(rng.uniform(10, 80)), colour, -1, cv2.LINE_AA)
            else:
                dx, dy = rng.uniform(-300, 300, 2)
                cv2.line(tex, (cx, cy), (int(cx + dx), int(cy + dy)), colour, int(rng.uniform(3, 12)), cv2.LINE_AA)
        for _ in range(rng.integers(2, 6)):  # small saturated dots (stickers): smaller than any rope
            colour = tuple(float(c) for c in np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), 0.8, 0.8))[::-1])
            cv2.circle(tex, (int(rng.uniform(0, tw)), int(rng.uniform(0, th))), int(rng.uniform(3, 6)), colour, -1)
        tex = cv2.GaussianBlur(tex.astype(np.float32), (0, 0), 1.0)
        o, d = self.origin, self.rays
        t = (WALL_Y_M - o[1]) / d[:, 1]
        p = o + t[:, None] * d
        mu = ((p[:, 0] - x0) * ppm).astype(np.float32).reshape(self.camera.height, self.camera.width)
        mv = ((z0 + h_m - p[:, 2]) * ppm).astype(np.float32).reshape(self.camera.height, self.camera.width)
        colour = cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)
        return colour * (scene.ambient + scene.diffuse * 0.5), np.where(t > 0, t, np.inf)

    def render(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """BGR uint8 frame of ``scene`` (noise drawn from ``rng``)."""
        cam = self.camera
        colour, depth = self._wall(scene)
        o, rays = self.origin, self.rays

        def paint(index, t, rgb):
            closer = t < depth[index]
            depth[index[closer]] = t[closer]
            colour[index[closer]] = rgb[closer]

        # marker board (textured plane in the ring frame)
        ring, layout = scene.ring, scene.layout
        T_rw = np.linalg.inv(ring.world_from_ring())
        R, tr = T_rw[:3, :3], T_rw[:3, 3]
        s = layout.board_side_m / 2
        board_corners = np.array([[layout.board_offset_m, y, z] for y in (-s, s) for z in (-s, s)])
        W_r = ring.world_from_ring()
        idx = self._window(board_corners @ W_r[:3, :3].T + W_r[:3, 3], 0.0)
        if len(idx):
            o_r, d_r = R @ o + tr, rays[idx] @ R.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (layout.board_offset_m - o_r[0]) / d_r[:, 0]
            p = o_r + t[:, None] * d_r
            inside = (t > 0) & (np.abs(p[:, 1]) <= s) & (np.abs(p[:, 2]) <= s)
            ppm = 2000.0
            board = cv2.GaussianBlur(layout.board_image(ppm).astype(np.float32) / 255.0, (0, 0), 0.8)
            # texel k covers [k, k + 1) / ppm of the board; remap puts texel k's centre at k
            col = ((p[inside, 2] + s) * ppm - 0.5).astype(np.float32)
            row = ((s - p[inside, 1]) * ppm - 0.5).astype(np.float32)
            grey = _sample(board, col, row)
            albedo = 0.05 + 0.85 * grey[:, None] * np.ones(3)
            normal = np.tile(-W_r[:3, 0], (int(inside.sum()), 1))
            paint(idx[inside], t[inside], _shade(albedo, normal, rays[idx[inside]], scene))
        # ring (hollow cylinder)
        idx = self._window(np.asarray(ring.centre_m)[None], ring.outer_radius_m + ring.depth_m)
        if len(idx):
            o_r, d_r = R @ o + tr, rays[idx] @ R.T
            t, n_r = _ring_hits(o_r, d_r, ring)
            hit = np.isfinite(t)
            paint(idx[hit], t[hit], _shade((0.32, 0.33, 0.35), n_r[hit] @ W_r[:3, :3].T, rays[idx[hit]], scene))
        # gripper: fingers either side of the rope, palm and wrist above (grasp frame: x, normal, up)
        g = scene.grasp
        G = np.stack([g.x_axis, np.asarray(g.normal), np.array([0.0, 0.0, 1.0])], axis=1)
        go = np.asarray(g.origin_m)
        r = scene.rope_radius_m
        boxes = [
            ((-0.012, -r - 0.012, -0.014), (0.012, -r, 0.014)),
            ((-0.012, r, -0.014), (0.012, r + 0.012, 0.014)),
            ((-0.03, -r - 0.02, 0.014), (0.03, r + 0.02, 0.06)),
            ((-0.022, -0.022, 0.06), (0.022, 0.022, 0.5)),
        ]
        for k, (lo, hi) in enumerate(boxes):
            lo, hi = np.asarray(lo), np.asarray(hi)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            idx = self._window(corners @ G.T + go, 0.0)
            if not len(idx):
                continue
            t, n_l = _box_hits(G.T @ (o - go), rays[idx] @ G, lo, hi)
            hit = np.isfinite(t)
            albedo = (0.18, 0.18, 0.19) if k < 2 else (0.55, 0.56, 0.58)
            paint(idx[hit], t[hit], _shade(albedo, n_l[hit] @ G.T, rays[idx[hit]], scene))
        # ropes: one capsule per segment, braid stripes along the length
        ropes = ([scene.rope_positions_m] if scene.rope_positions_m is not None else []) + list(scene.extra_ropes_m)
        for rope in ropes:
            rope = np.asarray(rope, float)
            for k in range(len(rope) - 1):
                a, b = rope[k], rope[k + 1]
                idx = self._window(np.stack([a, b]), r)
                if not len(idx):
                    continue
                t = _capsule_hits(o, rays[idx], a, b, r)
                hit = np.isfinite(t)
                if not hit.any():
                    continue
                p = o + t[hit, None] * rays[idx[hit]]
                ba = b - a
                w = np.clip((p - a) @ ba / (ba @ ba), 0.0, 1.0)
                q = a + w[:, None] * ba
                n = (p - q) / r
                tangent = ba / np.linalg.norm(ba)
                side = np.cross(tangent, np.asarray(g.normal))
                phi = np.arctan2(n @ np.asarray(g.normal), n @ side)
                arc = (k + w) * np.linalg.norm(ba)
                braid = 0.88 + 0.12 * np.sin(2 * np.pi * arc / (3 * r) + 2 * phi)
                albedo = np.asarray(scene.rope_rgb[::-1])[None] * braid[:, None]
                paint(idx[hit], t[hit], _shade(albedo, n, rays[idx[hit]], scene))
        # camera: uneven light, vignetting, white balance, blur, noise
        h, w = cam.height, cam.width
        img = colour.reshape(h, w, 3)
        uu, vv = np.meshgrid(np.linspace(-0.5, 0.5, w), np.linspace(-0.5, 0.5, h))
        gain = (1 + scene.gradient[0] * uu + scene.gradient[1] * vv) * (1 - 0.25 * (uu**2 + vv**2))
        img = img * gain[..., None] * np.asarray(scene.white_balance)[None, None]
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), scene.blur_px)
        img = img * 255.0 + rng.normal(0.0, scene.noise, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ---- random scenes and datasets ----------------------------------------------------------------
def sample_camera(rng: np.random.Generator) -> Camera:
    """The nominal camera with calibration-like jitter: intrinsics, small distortion, pose."""
    f = FOCAL_PX * rng.uniform(0.99, 1.01)
    K = np.array(
        [
            [f, 0, WIDTH_PX / 2 + rng.uniform(-6, 6)],
            [0, f * rng.uniform(0.998, 1.002), HEIGHT_PX / 2 + rng.uniform(-6, 6)],
            [0, 0, 1],
        ]
    )
    dist = np.array(
        [rng.uniform(-0.06, 0.06), rng.uniform(-0.03, 0.03), rng.uniform(-5e-4, 5e-4), rng.uniform(-5e-4, 5e-4), 0.0]
    )
    eye = np.asarray(CAMERA_EYE_M) + rng.uniform(-0.02, 0.02, 3)
    target = np.asarray(CAMERA_TARGET_M) + rng.uniform(-0.015, 0.015, 3)
    roll = rng.uniform(-0.03, 0.03)
    return Camera(K, dist, WIDTH_PX, HEIGHT_PX, look_at(eye, target, (math.sin(roll), 0.0, math.cos(roll))))


def sample_materials(rng: np.random.Generator, count: int) -> list[RopeMaterial]:
    """Materials with EI / rho log-uniform over the presets' range (silk to wire rope)."""
    ratios = np.exp(rng.uniform(*np.log(RATIO_RANGE), count))
    return [RopeMaterial(float(q * DENSITY_KG_PER_M), DENSITY_KG_PER_M) for q in ratios]


def settle_ropes(materials: list[RopeMaterial], grasp: GripperPlane = GripperPlane()) -> np.ndarray:
    """World particles (E, 40, 3) of each material held at particle 9 by the clamp at ``grasp``."""
    specs = [HangSpec(m, INPUT_PARTICLES, INPUT_GRASP, 0.0, SEGMENT_LENGTH_M) for m in materials]
    local = settle_hanging(specs)
    rel = local - local[:, INPUT_GRASP : INPUT_GRASP + 1]
    # sim.statics hangs the rope in the world x-z plane; place that plane on the grasp's
    return (
        np.asarray(grasp.origin_m)
        + rel[..., :1] * grasp.x_axis
        + rel[..., 1:2] * np.asarray(grasp.normal)
        + rel[..., 2:3] * np.array([0.0, 0.0, 1.0])
    )


def sample_scene(
    rng: np.random.Generator, rope_positions_m: np.ndarray | None, grasp: GripperPlane = GripperPlane()
) -> Scene:
    """Random look around a given rope: colour, thickness, ring pose, light, blur, noise, clutter."""
    hue = rng.uniform(0, 1)
    rgb = colorsys.hsv_to_rgb(hue, rng.uniform(0.6, 0.95), rng.uniform(0.55, 0.95))
    centre = tuple(float(rng.uniform(*r)) for r in RING_CENTRE_RANGE_M)
    ring = Ring(centre_m=centre, angle_rad=float(rng.uniform(-np.pi, np.pi)))
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-1.0, -0.5), rng.uniform(0.2, 0.9)])
    return Scene(
        rope_positions_m,
        float(rng.uniform(*ROPE_RADIUS_RANGE_M)),
        tuple(float(c) for c in rgb),
        ring,
        grasp=grasp,
        light_dir=tuple(light),
        ambient=float(rng.uniform(0.35, 0.55)),
        diffuse=float(rng.uniform(0.45, 0.7)),
        specular=float(rng.uniform(0.05, 0.25)),
        gradient=tuple(float(x) for x in rng.uniform(-0.3, 0.3, 2)),
        white_balance=tuple(float(x) for x in rng.uniform(0.92, 1.08, 3)),
        blur_px=float(rng.uniform(0.5, 1.4)),
        noise=float(rng.uniform(1.5, 5.0)),
        clutter_seed=int(rng.integers(2**31)),
    )


def ground_truth(scene: Scene, material: RopeMaterial, label_per_m: float) -> dict:
    """JSON-ready truth of one frame (see ``render_dataset``)."""
    p = np.asarray(scene.rope_positions_m)
    plane = scene.grasp.to_plane(p)
    return {
        "particles_world_m": p.round(6).tolist(),
        "grasp_index": INPUT_GRASP,
        "observed_points_m": plane[INPUT_FIRST:].round(6).tolist(),
        "observed_points_0based": [INPUT_FIRST, INPUT_PARTICLES - 1],
        "flexibility_label_per_m": float(label_per_m),
        "material": {
            "bend_stiffness_nm2": material.bend_stiffness_nm2,
            "linear_density_kg_per_m": material.linear_density_kg_per_m,
        },
        "ring": {
            "centre_m": list(scene.ring.centre_m),
            "angle_rad": scene.ring.angle_rad,
            "inner_radius_m": scene.ring.inner_radius_m,
            "outer_radius_m": scene.ring.outer_radius_m,
            "depth_m": scene.ring.depth_m,
        },
        "gripper": {"origin_m": list(scene.grasp.origin_m), "normal": list(scene.grasp.normal)},
        "appearance": {
            "rope_radius_m": scene.rope_radius_m,
            "rope_rgb": list(scene.rope_rgb),
            "light_dir": list(scene.light_dir),
            "ambient": scene.ambient,
            "diffuse": scene.diffuse,
            "specular": scene.specular,
            "gradient": list(scene.gradient),
            "white_balance": list(scene.white_balance),
            "blur_px": scene.blur_px,
            "noise": scene.noise,
            "clutter_seed": scene.clutter_seed,
        },
    }


def scene_from_truth(truth: dict) -> Scene:
    """The Scene a ground-truth JSON describes (to re-render a frame, or a variant of it)."""
    a = truth["appearance"]
    ring = truth["ring"]
    return Scene(
        np.asarray(truth["particles_world_m"]),
        a["rope_radius_m"],
        tuple(a["rope_rgb"]),
        Ring(
            tuple(ring["centre_m"]), ring["angle_rad"], ring["inner_radius_m"], ring["outer_radius_m"], ring["depth_m"]
        ),
        grasp=GripperPlane(tuple(truth["gripper"]["origin_m"]), tuple(truth["gripper"]["normal"])),
        light_dir=tuple(a["light_dir"]),
        ambient=a["ambient"],
        diffuse=a["diffuse"],
        specular=a["specular"],
        gradient=tuple(a["gradient"]),
        white_balance=tuple(a["white_balance"]),
        blur_px=a["blur_px"],
        noise=a["noise"],
        clutter_seed=a["clutter_seed"],
    )


def render_dataset(
    out_dir, count: int, seed: int, jpeg_quality: int = 85, backgrounds: bool = False, progress=None
) -> list[pathlib.Path]:
    """Render ``count`` frames with ground truth into ``out_dir``; returns the image paths.

    Writes ``camera.yml`` (one camera per folder, drawn from ``seed``), ``frame_NNN.jpg`` and
    ``frame_NNN.json`` (truth: the 40 world particles, the estimator's 20 observed points, the
    flexibility label of eq. (2), material, ring pose, look), and with ``backgrounds`` also
    ``frame_NNN_background.jpg`` (the same scene without the rope, fresh noise).
    """
    if count < 1:
        raise ValueError(f"count = {count} must be at least 1")
    if not 50 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg_quality = {jpeg_quality} must lie in [50, 100]")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    camera = sample_camera(rng)
    grasp = GripperPlane()
    save_camera(out / "camera.yml", camera, {"gripper_origin_m": grasp.origin_m, "gripper_normal": grasp.normal})
    materials = sample_materials(rng, count)
    ropes = settle_ropes(materials, grasp)
    labels = label_flexibility(materials)
    renderer = Renderer(camera)
    paths = []
    for k in range(count):
        scene = sample_scene(rng, ropes[k], grasp)
        image = renderer.render(scene, rng)
        path = out / f"frame_{k:03d}.jpg"
        cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        truth = ground_truth(scene, materials[k], labels[k])
        truth.update({"image": path.name, "camera": "camera.yml", "seed": seed, "index": k})
        if backgrounds:
            empty = dataclasses.replace(scene, rope_positions_m=None)
            bg = out / f"frame_{k:03d}_background.jpg"
            cv2.imwrite(str(bg), renderer.render(empty, rng), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            truth["background"] = bg.name
        (out / f"frame_{k:03d}.json").write_text(json.dumps(truth, indent=1) + "\n")
        paths.append(path)
        if progress is not None:
            progress(k + 1)
    return paths
