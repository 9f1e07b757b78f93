"""perceive() end to end: the shipped frames, each error case, and the accuracy bars on held-out frames."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pytest

from workbench.perception.camera import Camera, look_at
from workbench.perception.errors import (
    GripperPlaneBehindCamera,
    NoRopeFound,
    RopeLeavesFrame,
    RopeTooShort,
    SeveralRopes,
)
from workbench.perception.evaluate import evaluate
from workbench.perception.pipeline import PerceptionConfig, load_frames, perceive
from workbench.perception.render import HELD_OUT_SEED, TUNING_SEEDS, Renderer, render_dataset, scene_from_truth
from workbench.perception.segment import SegmentConfig

STATIC = pathlib.Path(__file__).resolve().parents[1] / "static" / "perception"
TEST_SEED = 7
"""Held-out seed of the accuracy test: neither the shipped/tuning seeds nor eval's default."""


@pytest.fixture(scope="module")
def frames():
    return load_frames(STATIC)


@pytest.fixture(scope="module")
def renderer(frames):
    return Renderer(frames[0].camera)


def _rms_mm(result, truth) -> float:
    p = np.asarray(truth["particles_world_m"])[truth["grasp_index"] :]
    return 1e3 * float(np.sqrt(np.mean(np.sum((result.particles_m - p) ** 2, axis=1))))


def test_load_frames_pairs_images_with_truth_and_backgrounds(frames):
    assert len(frames) == 6
    assert all(f.truth is not None and f.background_bgr is not None for f in frames)
    assert all(f.image_bgr.shape == (720, 1280, 3) for f in frames)
    with pytest.raises(FileNotFoundError, match="dlo perceive render"):
        load_frames(STATIC / "missing")


def test_the_analytic_estimator_reads_eq2_at_the_grasp_of_the_perceived_rope(frames):
    from models.flex_estimators import load_estimator

    frame = frames[0]
    result = perceive(frame.image_bgr, frame.camera, PerceptionConfig(estimator="analytic"), frame.background_bgr)
    assert np.allclose(result.particles_plane_m[0], 0.0)
    expected = float(load_estimator("analytic").predict(result.particles_plane_m)[0])
    assert result.flexibility_per_m == pytest.approx(expected)


@pytest.mark.parametrize("method", ["color", "background"])
def test_shipped_frames_give_particles_flexibility_and_ring(frames, method):
    config = PerceptionConfig(segment=SegmentConfig(method=method))
    for frame in frames:
        result = perceive(frame.image_bgr, frame.camera, config, frame.background_bgr)
        assert result.particles_m.shape == (31, 3) and result.observed_points_m.shape == (20, 2)
        np.testing.assert_allclose(result.particles_plane_m[11:], result.observed_points_m)
        steps = np.linalg.norm(np.diff(result.particles_plane_m, axis=0), axis=1)
        # 1.2 cm of arc apart: chords are shorter only where a limp rope bends sharply at the clamp
        assert np.all(steps <= 0.01201) and np.median(steps) > 0.01195 and steps.min() > 0.011
        assert _rms_mm(result, frame.truth) < 3.0, frame.path.name
        label = frame.truth["flexibility_label_per_m"]
        assert abs(result.flexibility_per_m - label) < 0.15 * abs(label) + 0.15, frame.path.name
        ring = frame.truth["ring"]
        assert np.linalg.norm(result.ring_pose.centre_m - ring["centre_m"]) < 0.002
        radius = frame.truth["appearance"]["rope_radius_m"]
        assert abs(result.rope_radius_m - radius) < 0.0015


def test_no_rope_is_an_error(frames, renderer):
    scene = dataclasses.replace(scene_from_truth(frames[2].truth), rope_positions_m=None)
    image = renderer.render(scene, np.random.default_rng(0))
    with pytest.raises(NoRopeFound, match="no rope-coloured region"):
        perceive(image, frames[2].camera)
    # a rope lying elsewhere is not the held one
    elsewhere = np.asarray(frames[1].truth["particles_world_m"]) + (0.05, 0.0, -0.3)
    scene = dataclasses.replace(scene, extra_ropes_m=[elsewhere])
    with pytest.raises(NoRopeFound, match="no rope leaves the gripper"):
        perceive(renderer.render(scene, np.random.default_rng(0)), frames[2].camera)


def test_a_second_rope_is_an_error(frames, renderer):
    scene = scene_from_truth(frames[2].truth)
    apart = np.asarray(frames[1].truth["particles_world_m"]) + (0.05, 0.0, -0.33)
    with pytest.raises(SeveralRopes, match="other rope-like region"):
        perceive(
            renderer.render(dataclasses.replace(scene, extra_ropes_m=[apart]), np.random.default_rng(0)),
            frames[2].camera,
        )
    crossing = np.asarray(frames[1].truth["particles_world_m"]) + (0.0, 0.0, -0.2)
    with pytest.raises(SeveralRopes, match="forks"):
        perceive(
            renderer.render(dataclasses.replace(scene, extra_ropes_m=[crossing]), np.random.default_rng(0)),
            frames[2].camera,
        )


def test_a_rope_leaving_the_frame_is_an_error(frames):
    cam = frames[0].camera
    raised = Camera(cam.K, cam.dist, cam.width, cam.height, look_at((0.27, -0.68, 1.05), (0.27, 0.0, 1.05)))
    image = Renderer(raised).render(scene_from_truth(frames[0].truth), np.random.default_rng(0))
    with pytest.raises(RopeLeavesFrame, match="image border"):
        perceive(image, raised)


def test_a_rope_shorter_than_the_estimator_needs_is_an_error(frames, renderer):
    scene = scene_from_truth(frames[3].truth)
    short = dataclasses.replace(scene, rope_positions_m=scene.rope_positions_m[:32])  # ends 26 cm from the grasp
    with pytest.raises(RopeTooShort, match="estimator needs 36.0 cm"):
        perceive(renderer.render(short, np.random.default_rng(0)), frames[3].camera)


def test_a_gripper_plane_behind_the_camera_is_an_error(frames):
    cam = frames[0].camera
    eye = cam.position_m
    away = Camera(cam.K, cam.dist, cam.width, cam.height, look_at(eye, 2 * eye - (0.27, 0.0, 0.84)))
    with pytest.raises(GripperPlaneBehindCamera, match="T_world_camera is the camera pose"):
        perceive(frames[0].image_bgr, away)


def test_accuracy_bars_on_held_out_frames(tmp_path):
    assert TEST_SEED not in TUNING_SEEDS and TEST_SEED != HELD_OUT_SEED
    render_dataset(tmp_path, 6, TEST_SEED)
    report = evaluate(load_frames(tmp_path))
    assert report["failures"] == []
    assert report["particle_rms_mm"]["max"] <= 3.0
    assert report["ring_position_mm"]["max"] <= 2.0
    assert report["ring_angle_deg"]["max"] <= 1.0
    flex = report["flexibility"]
    assert flex["mae_image_per_m"] <= flex["mae_clean_per_m"] + flex["margin_per_m"]
    assert report["passed"]
    rows = report["per_frame"]
    assert all(math.isfinite(r["flexibility_image_per_m"]) for r in rows)


def test_a_mask_broken_by_the_opening_gets_a_second_look_with_a_finer_one(frames):
    """An opening wider than the rope erases it; perceive retries with a 1 px opening (thin ropes)."""
    from workbench.perception.pipeline import select_rope
    from workbench.perception.segment import segment_rope

    frame = frames[0]
    coarse = PerceptionConfig(segment=dataclasses.replace(SegmentConfig(), open_px=41))
    with pytest.raises(NoRopeFound):  # the first look alone finds nothing
        select_rope(segment_rope(frame.image_bgr, coarse.segment), frame.camera, coarse)
    result = perceive(frame.image_bgr, frame.camera, coarse)
    assert _rms_mm(result, frame.truth) < 3.0
    with pytest.raises(NoRopeFound):  # a frame without a rope is still refused
        perceive(np.full_like(frame.image_bgr, 128), frame.camera, coarse)
