"""`dlo perceive` on the shipped frames, its errors, and `dlo perceive render / eval`."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from workbench.cli import main

STATIC = pathlib.Path(__file__).resolve().parents[1] / "static" / "perception"
DLO = [sys.executable, "-m", "workbench.cli"]


def test_perceive_prints_a_sane_result_for_every_shipped_frame():
    out = subprocess.run(
        DLO + ["perceive", "--image", str(STATIC), "--json"], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert obj["failed"] == 0 and len(obj["frames"]) == 6
    for frame in obj["frames"]:
        truth = json.loads(pathlib.Path(frame["image"]).with_suffix(".json").read_text())
        particles = np.array(frame["particles_m"])
        assert particles.shape == (31, 3)
        np.testing.assert_allclose(particles[0], truth["gripper"]["origin_m"], atol=1e-6)  # starts at the grasp
        label = truth["flexibility_label_per_m"]
        assert abs(frame["flexibility_per_m"] - label) < 0.15 * abs(label) + 0.15
        ring = frame["ring_pose"]
        assert np.linalg.norm(np.array(ring["centre_m"]) - truth["ring"]["centre_m"]) < 0.002
        assert (
            frame["timings_ms"]["total"] < 1000
        )  # generous: the bar (200 ms) is measured, not asserted, on a shared CPU


def test_perceive_one_frame_in_text_and_its_errors(capsys, tmp_path):
    image, camera = STATIC / "frame_002.jpg", STATIC / "camera.yml"
    assert main(["perceive", "--image", str(image), "--camera", str(camera)]) == 0
    text = capsys.readouterr().out
    assert "flexibility f =" in text and "ring: centre" in text
    broken = tmp_path / "camera.yml"
    broken.write_text(
        "\n".join(line for line in camera.read_text().splitlines() if not line.startswith("image_height"))
    )
    assert main(["perceive", "--image", str(image), "--camera", str(broken)]) == 2
    assert "image_height" in capsys.readouterr().err
    assert main(["perceive"]) == 2
    assert "--image" in capsys.readouterr().err


def test_render_then_eval_reports_the_bars(capsys, tmp_path):
    assert main(["perceive", "render", "--out", str(tmp_path), "--count", "2", "--seed", "11", "--json"]) == 0
    rendered = json.loads(capsys.readouterr().out)
    assert rendered["frames"] == ["frame_000.jpg", "frame_001.jpg"] and (tmp_path / "frame_001.json").is_file()
    code = main(["perceive", "eval", "--frames", str(tmp_path), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == (0 if report["passed"] else 1)
    assert report["frames"] == 2 and set(report["bars"]) >= {"particle_rms_le_3mm", "ring_position_le_2mm"}
    assert report["particle_rms_mm"]["max"] < 3.0


def test_perceive_names_a_missing_image_or_background_in_one_line(tmp_path, capsys):
    """A path that does not exist is one error line and exit 2, never a traceback."""
    assert main(["perceive", "eval", "--frames", str(tmp_path / "none")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["perceive", "--image", str(tmp_path / "missing.png")]) == 2  # not "camera.yml does not exist"
    assert f"image {tmp_path / 'missing.png'} does not exist" in capsys.readouterr().err
    camera = str(STATIC / "camera.yml")
    for extra in (
        ["--image", str(tmp_path / "missing.png")],
        [
            "--image",
            str(STATIC / "frame_000.jpg"),
            "--method",
            "background",
            "--background",
            str(tmp_path / "nobg.jpg"),
        ],
    ):
        out = subprocess.run(
            DLO + ["perceive", "--camera", camera, *extra], capture_output=True, text=True, timeout=300
        )
        assert out.returncode == 2 and "does not exist" in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def _huge_png(path, width: int, height: int) -> None:
    """A valid PNG header (and first chunk) of any size, a few bytes long: decoding it would take GBs."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def test_an_oversized_image_is_refused_from_its_header_before_decoding(tmp_path, capsys, monkeypatch):
    """A 20000 x 20000 frame (2.7 GB decoded), or one not of the calibration's size, is refused unread."""
    import cv2

    from workbench.perception.pipeline import read_image

    decoded = []
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: decoded.append(a) or None)
    huge, small = tmp_path / "huge.png", tmp_path / "small.png"
    _huge_png(huge, 20000, 20000)
    _huge_png(small, 640, 480)
    camera = STATIC / "camera.yml"
    background = ["--method", "background", "--background", str(huge)]
    for image, flags, words in (
        (huge, [], "20000 x 20000 px"),
        (small, [], "640 x 480 px"),
        (STATIC / "frame_000.jpg", background, "20000 x 20000 px"),
    ):
        assert main(["perceive", "--image", str(image), "--camera", str(camera), *flags]) == 2
        err = capsys.readouterr().err
        assert words in err and "calibration" in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(ValueError, match="megapixels"):
        read_image(huge)  # without a camera too (the workbench's Camera panel)
    assert decoded == []
