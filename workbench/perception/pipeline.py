"""Camera frame -> held rope's particles, flexibility (shipped GNN) and ring pose.

The interface for scripts and the workbench's Camera panel::

    from workbench.perception.pipeline import load_frames, perceive
    for frame in load_frames("static/perception"):       # images + camera.yml (+ truth JSON)
        result = perceive(frame.image_bgr, frame.camera)  # raises a PerceptionError if unsure
        result.particles_m           # (31, 3) world particles p_10..p_40, 1.2 cm apart, from the grasp [m]
        result.particles_plane_m     # (31, 2) the same as [x, z] in the gripper plane, origin at the grasp [m]
        result.observed_points_m     # (20, 2) p_21..p_40: what the learned estimators read (models.flex_data)
        result.flexibility_per_m     # f [1/m] from the shipped GNN (static/models/flex_gnn.pt)
        result.ring_pose             # RingPose(centre_m (3,), angle_rad, ...) or None without markers

Stages (one module each): ``segment`` (colour / background-difference mask) -> ``centreline``
(connected regions, the one attached to the gripper on the rope's long side, geodesic centre line
ordered from the gripper) -> ``unproject`` (rays onto the gripper plane, resampled every 1.2 cm
from the grasp point) -> ``models.flex_estimators`` (GNN); ``aruco_ring`` for the ring.

Frames where the answer would be wrong raise instead (``workbench.perception.errors``):
``NoRopeFound``, ``SeveralRopes``, ``RopeLeavesFrame``, ``RopeTooShort``,
``GripperPlaneBehindCamera``; a missing ring only gives ``ring_pose = None``.

Imports cv2, numpy, scipy, torch (through models.flex_estimators, loaded on first use) and this
package; never workbench.app.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time

import cv2
import numpy as np

from models.flex_data import INPUT_FIRST, INPUT_GRASP, INPUT_PARTICLES
from workbench.perception.aruco_ring import RingMarkerLayout, RingPose, estimate_ring_pose, make_detector
from workbench.perception.camera import Camera, load_camera
from workbench.perception.centreline import centre_line, regions
from workbench.perception.errors import NoRopeFound, RopeLeavesFrame, SeveralRopes
from workbench.perception.segment import SegmentConfig, segment_rope
from workbench.perception.unproject import (
    PARTICLE_SPACING_M,
    GripperPlane,
    check_plane_in_front,
    resample_polyline,
    unproject_to_plane,
)

PARTICLES_FROM_GRASP = INPUT_PARTICLES - INPUT_GRASP
"""Particles from the grasp to the tip, both included (paper p_10..p_40): 31."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MAX_IMAGE_PIXELS = 50_000_000
"""Largest frame ``read_image`` decodes (150 MB as BGR; a RealSense colour frame is 0.9 MP)."""


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Thresholds of the pipeline; the defaults are tuned on the shipped frames (seed 0)."""

    segment: SegmentConfig = SegmentConfig()
    """How rope pixels are found."""
    grasp: GripperPlane = GripperPlane()
    """The predefined grasp pose; ``GripperPlane.from_file`` reads it from the calibration file."""
    min_area_px: int = 400
    """Mask regions smaller than this are clutter [px] (stickers on the wall reach 330 px; the
    thinnest rope's 36 cm are about 2500 px at the nominal 0.68 m)."""
    attach_radius_m: float = 0.03
    """A region within this distance of the grasp point (in the plane) is attached to the gripper [m]."""
    rival_area_fraction: float = 0.3
    """An unattached region at least this fraction of the rope's area is another candidate rope."""
    max_fork_fraction: float = 0.12
    """Above this share of forked cross-sections the rope region is two ropes touching."""
    end_tolerance_m: float = 0.006
    """A visible rope up to this much shorter than the 36 cm needed is extended along its last
    direction (the tip is found to about a rope radius) [m]; shorter ones raise RopeTooShort."""
    step_px: float = 2.0
    """Centre-line bin width along the rope [px]."""
    estimator: str = "gnn"
    """Flexibility estimator kind (``models.flex_estimators.KINDS``)."""
    estimator_path: str | None = None
    """Checkpoint to load instead of the shipped one."""
    layout: RingMarkerLayout = RingMarkerLayout()
    """Marker layout of the ring (ARUCO_RING.md)."""


@dataclasses.dataclass
class Perception:
    """What one frame says about the held rope and the ring (world frame of the calibration)."""

    particles_m: np.ndarray
    """(31, 3) particles p_10..p_40 from the grasp, 1.2 cm of arc apart [m]."""
    particles_plane_m: np.ndarray
    """(31, 2) the same as gripper-plane [x, z], origin at the grasp [m]."""
    observed_points_m: np.ndarray
    """(20, 2) p_21..p_40 in the plane: the estimator input (models.flex_data format) [m]."""
    flexibility_per_m: float
    """f [1/m] estimated by ``config.estimator`` from ``particles_plane_m`` (learned: its p_21..p_40;
    analytic: eq. (2) at the grasp p_10)."""
    ring_pose: RingPose | None
    """Ring pose from ArUco markers, None if no layout marker is seen."""
    centre_line_px: np.ndarray
    """(k, 2) extracted centre line in the image, from the gripper [px] (for overlays)."""
    mask: np.ndarray
    """(H, W) uint8 rope mask after morphology (255 = rope)."""
    rope_radius_m: float
    """Rope radius estimated from the mask width [m]."""
    timings_ms: dict
    """Wall time of each stage [ms]."""

    def as_dict(self) -> dict:
        return {
            "particles_m": self.particles_m.round(5).tolist(),
            "particles_plane_m": self.particles_plane_m.round(5).tolist(),
            "observed_points_m": self.observed_points_m.round(5).tolist(),
            "flexibility_per_m": round(self.flexibility_per_m, 4),
            "ring_pose": self.ring_pose.as_dict() if self.ring_pose is not None else None,
            "rope_radius_m": round(self.rope_radius_m, 5),
            "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()},
        }


@functools.lru_cache(maxsize=4)
def _estimator(kind: str, path: str | None):
    from models.flex_estimators import load_estimator

    return load_estimator(kind, path)


def _predict(kind: str, path: str | None, particles_plane: np.ndarray) -> float:
    """f of one rope (p_10..p_40, grasp first), on one torch thread: 31 points need no parallelism, and a second worker
    thread on a busy CPU costs up to 100 ms of waiting (measured on this machine's 2 cores)."""
    import torch

    estimator = _estimator(kind, path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return float(estimator.predict(particles_plane)[0])
    finally:
        torch.set_num_threads(threads)


@functools.lru_cache(maxsize=4)
def _detector(layout: RingMarkerLayout):
    return make_detector(layout)


def warm_up(config: PerceptionConfig = PerceptionConfig()) -> None:
    """Load the estimator and the marker detector now, so the first ``perceive`` is not slower."""
    _estimator(config.estimator, config.estimator_path)
    _detector(config.layout)


def _px_per_m(camera: Camera, point_m) -> float:
    """Image scale at a world point [px/m]."""
    return float(camera.K[0, 0] / camera.to_camera(np.asarray(point_m)[None])[0, 2])


def select_rope(mask: np.ndarray, camera: Camera, config: PerceptionConfig):
    """The region of the held rope's long side, or a PerceptionError saying why there is none."""
    plane = config.grasp
    grasp_uv = camera.project(np.asarray(plane.origin_m)[None])[0]
    attach_px = config.attach_radius_m * _px_per_m(camera, plane.origin_m)
    found = regions(mask, config.min_area_px)
    if not found:
        raise NoRopeFound(
            "no rope-coloured region in the frame; check the lighting and the segmentation "
            f"({config.segment.method}: hue {config.segment.hue_range}, saturation "
            f"{config.segment.saturation_range}, value {config.segment.value_range})"
        )
    ropes, tails, others = [], [], []
    for region in found:
        gap = np.linalg.norm(region.pixels_uv - grasp_uv, axis=1)
        near = region.pixels_uv[gap <= attach_px]
        if not len(near):
            others.append(region)
            continue
        x = plane.to_plane(unproject_to_plane(camera, near, plane))[:, 0]
        (ropes if np.median(x) > 0 else tails).append(region)
    if not ropes:
        where = f"; the largest rope-coloured region is at pixel {found[0].centroid_uv.round().astype(int).tolist()}"
        raise NoRopeFound(
            f"no rope leaves the gripper (grasp at pixel {grasp_uv.round().astype(int).tolist()}) on its "
            f"long side{where}; check that the gripper plane in the calibration file matches the grasp pose, "
            "or, for a thin rope whose mask breaks into pieces, lower SegmentConfig.open_px or the "
            "saturation/chroma thresholds"
        )
    if len(ropes) > 1:
        raise SeveralRopes(
            f"{len(ropes)} rope-coloured regions leave the gripper, at pixels "
            f"{[r.centroid_uv.round().astype(int).tolist() for r in ropes]}; hold one rope only"
        )
    rope = ropes[0]
    rivals = [r for r in others if r.area_px >= config.rival_area_fraction * rope.area_px]
    if rivals:
        raise SeveralRopes(
            f"besides the held rope ({rope.area_px} px) there are {len(rivals)} other rope-like regions "
            f"({[r.area_px for r in rivals]} px at {[r.centroid_uv.round().astype(int).tolist() for r in rivals]}); "
            "remove them from view or narrow the colour range (SegmentConfig.hue_range)"
        )
    if rope.touches_border:
        raise RopeLeavesFrame(
            f"the held rope touches the image border (region box {list(rope.bbox)} px in a "
            f"{camera.width} x {camera.height} frame), so its far end is not seen; move the camera "
            "back or grasp the rope closer to its end"
        )
    return rope, grasp_uv


THIN_ROPE_OPEN_PX = 1
"""Opening kernel [px] of the second look when the configured one finds no rope."""


def perceive(
    image_bgr: np.ndarray,
    camera: Camera,
    config: PerceptionConfig = PerceptionConfig(),
    background_bgr: np.ndarray | None = None,
) -> Perception:
    """Particles, flexibility and ring pose from one BGR uint8 frame (see the module docstring)."""
    times = {}
    t0 = time.perf_counter()
    image = np.asarray(image_bgr)
    camera.check_image(image)
    plane = config.grasp
    check_plane_in_front(camera, plane)
    mask = segment_rope(image, config.segment, background_bgr)
    try:
        rope, grasp_uv = select_rope(mask, camera, config)
    except NoRopeFound:
        if config.segment.open_px <= THIN_ROPE_OPEN_PX:
            raise
        # a thin rope's mask can break into pieces under the opening: look again with a finer
        # one; every later check (one rope leaving the gripper, no fork, inside the frame) still holds
        thin = dataclasses.replace(config.segment, open_px=THIN_ROPE_OPEN_PX)
        mask = segment_rope(image, thin, background_bgr)
        rope, grasp_uv = select_rope(mask, camera, config)
    t1 = time.perf_counter()
    line = centre_line(rope, grasp_uv, config.step_px)
    if line.fork_fraction > config.max_fork_fraction:
        raise SeveralRopes(
            f"the rope region forks along {100 * line.fork_fraction:.0f}% of its length: two ropes touch "
            "or cross; separate them"
        )
    t2 = time.perf_counter()
    on_plane = plane.to_plane(unproject_to_plane(camera, line.points_uv, plane))
    polyline = np.vstack([[0.0, 0.0], on_plane])
    particles_plane = resample_polyline(polyline, PARTICLE_SPACING_M, PARTICLES_FROM_GRASP, config.end_tolerance_m)
    observed = particles_plane[INPUT_FIRST - INPUT_GRASP :]
    t3 = time.perf_counter()
    f = _predict(config.estimator, config.estimator_path, particles_plane)  # the learned ones read p_21..p_40 of it
    t4 = time.perf_counter()
    ring = estimate_ring_pose(image, camera, config.layout, _detector(config.layout))
    t5 = time.perf_counter()
    times.update(
        segment=1e3 * (t1 - t0),
        centre_line=1e3 * (t2 - t1),
        unproject=1e3 * (t3 - t2),
        flexibility=1e3 * (t4 - t3),
        ring=1e3 * (t5 - t4),
        total=1e3 * (t5 - t0),
    )
    radius_m = line.radius_px / _px_per_m(camera, plane.origin_m)
    return Perception(
        plane.to_world(particles_plane), particles_plane, observed, f, ring, line.points_uv, mask, radius_m, times
    )


@dataclasses.dataclass
class Frame:
    """One image of a folder, its camera, and its ground truth / background when present."""

    path: pathlib.Path
    image_bgr: np.ndarray
    camera: Camera
    truth: dict | None
    """Renderer ground truth (``frame_NNN.json``), None for real frames."""
    background_bgr: np.ndarray | None
    """Empty-scene frame for ``SegmentConfig(method="background")``, None if absent."""


def image_size(path) -> tuple[int, int]:
    """(width, height) [px] of an image file as cv2.imread orients it, from its header alone."""
    import warnings

    # PIL (a matplotlib dependency) parses headers and decodes nothing until asked. PNG and JPEG are
    # opened by their plugins directly, which (unlike Image.open) know the size of any image.
    from PIL import Image, JpegImagePlugin, PngImagePlugin

    try:
        with open(path, "rb") as fp:
            head = fp.read(8)
        opener = (
            PngImagePlugin.PngImageFile
            if head.startswith(b"\x89PNG")
            else JpegImagePlugin.JpegImageFile
            if head.startswith(b"\xff\xd8\xff")
            else Image.open
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with opener(path) as im:
                w, h = im.size
                exif = Image.Exif()  # from the header's bytes: PNG's getexif() would decode the image
                exif.load(im.info.get("exif") or b"")
                orientation = exif.get(0x0112, 1)
    except Image.DecompressionBombError as exc:
        raise ValueError(
            f"image {path} is too large ({exc}); at most {MAX_IMAGE_PIXELS / 1e6:.0f} megapixels "
            "are decoded: downscale it (and its calibration)"
        ) from None
    except (OSError, SyntaxError, ValueError) as exc:  # PIL's UnidentifiedImageError is an OSError
        raise ValueError(f"image {path} could not be decoded ({exc}); use PNG or JPEG") from None
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)  # EXIF rotations by 90 degrees


def read_image(path, camera: Camera | None = None) -> np.ndarray:
    """BGR uint8 image, with an error that names the file. The size is read from the header first:
    an image over MAX_IMAGE_PIXELS, or not of ``camera``'s size, is refused before it is decoded."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    w, h = image_size(path)
    if camera is not None:
        camera.check_size(w, h, f"image {path}")
    if w * h > MAX_IMAGE_PIXELS:
        raise ValueError(
            f"image {path} is {w} x {h} px ({w * h / 1e6:.0f} megapixels), more than the "
            f"{MAX_IMAGE_PIXELS / 1e6:.0f} megapixels read_image decodes; downscale it (and its calibration)"
        )
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"image {path} could not be decoded; use PNG or JPEG")
    return image


def load_frames(folder, camera_file: str = "camera.yml") -> list[Frame]:
    """Every image of ``folder`` (sorted; ``*_background.*`` files are attached, not listed), with the
    folder's calibration file and any ``<stem>.json`` ground truth beside each image."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"frame folder {folder} does not exist; render one with `dlo perceive render`")
    camera = load_camera(folder / camera_file)
    frames = []
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if path.stem.endswith("_background"):
            continue
        truth_path = path.with_suffix(".json")
        truth = json.loads(truth_path.read_text()) if truth_path.is_file() else None
        bg_path = next(
            (
                path.with_name(f"{path.stem}_background{s}")
                for s in IMAGE_SUFFIXES
                if path.with_name(f"{path.stem}_background{s}").is_file()
            ),
            None,
        )
        frames.append(
            Frame(path, read_image(path, camera), camera, truth, read_image(bg_path, camera) if bg_path else None)
        )
    if not frames:
        raise FileNotFoundError(f"frame folder {folder} has no images ({', '.join(IMAGE_SUFFIXES)})")
    return frames
