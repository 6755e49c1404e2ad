"""``n3dr sfm`` end to end: real photos without priors, bad input, argument errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from n3dr.cli import main
from n3dr.geometry import umeyama


def _fox_reference(fox_dir: Path) -> dict[str, np.ndarray]:
    tj = json.loads((fox_dir / "transforms.json").read_text())
    # transforms.json is OpenGL camera-to-world: the camera centre is the translation.
    return {Path(f["file_path"]).name: np.asarray(f["transform_matrix"])[:3, 3] for f in tj["frames"]}


@pytest.mark.slow
def test_fox_without_priors_registers_and_matches_reference(fox_dir: Path, tmp_path: Path) -> None:
    import pycolmap

    out = tmp_path / "fox"
    rc = main(["sfm", str(fox_dir / "images"), "--out", str(out), "--no-progress"])
    assert rc == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["total"] == 50
    assert stats["registered"] >= 48  # the bar
    assert stats["mean_reproj_error_px"] < 1.0  # SIFT at 270x480: sub-pixel when the model is right
    assert len(stats["merge_latencies_s"]) == len(stats["merges"]) >= 2  # 45-image sections + final
    rec = pycolmap.Reconstruction(str(out / "model"))  # readable by pycolmap
    assert rec.num_reg_images() == stats["registered"]
    assert (out / "points.ply").stat().st_size > 1000
    ref = _fox_reference(fox_dir)
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    names = [c["name"] for c in cams if c["name"] in ref]
    src = np.array([c["center_m"] for c in cams if c["name"] in ref])
    dst = np.array([ref[n] for n in names])
    s, R, t = umeyama(src, dst)
    err = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)
    extent = np.linalg.norm(dst.max(0) - dst.min(0))
    # The bar: median centre error <= 1% of the scene extent (we measure ~0.1%).
    assert np.median(err) <= 0.01 * extent
    # the journal has one sfm_update per merge, with its latency
    ev = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()]
    ups = [e for e in ev if e["event"] == "sfm_update"]
    assert len(ups) == len(stats["merges"]) and all(e["latency_s"] > 0 for e in ups)


def _write(path: Path, img: np.ndarray) -> None:
    assert cv2.imwrite(str(path), img)


@pytest.mark.slow
def test_bad_input_is_skipped_with_reasons(fox_dir: Path, tmp_path: Path) -> None:
    src = sorted((fox_dir / "images").glob("*.jpg"))[:16]
    d = tmp_path / "imgs"
    d.mkdir()
    for p in src:
        shutil.copy(p, d / p.name)
    h, w = cv2.imread(str(src[0])).shape[:2]
    stem = src[3].stem
    _write(d / f"{stem}_black.png", np.zeros((h, w), np.uint8))
    _write(d / f"{stem}_blank.png", np.full((h, w), 128, np.uint8))
    (d / f"{stem}_broken.png").write_bytes(b"\x89PNG not really an image")
    yy, xx = np.mgrid[0:h, 0:w]
    smooth = (127 + 60 * np.sin(xx / w * np.pi) * np.cos(yy / h * np.pi)).astype(np.uint8)
    _write(d / f"{stem}_smooth.png", cv2.GaussianBlur(smooth, (0, 0), 8))
    shutil.copy(src[5], d / f"{src[5].stem}_dup.jpg")
    pri = tmp_path / "priors.csv"
    pri.write_text("name,x,y,z\n" f"{src[0].name},nan,0,0\n")  # one NaN prior, the rest absent
    out = tmp_path / "out"
    rc = main(["sfm", str(d), "--out", str(out), "--priors", str(pri), "--no-progress"])
    assert rc == 0
    stats = json.loads((out / "stats.json").read_text())
    reasons = {s["file"]: s["reason"] for s in stats["skipped"] if s["what"] == "image"}
    assert "black" in reasons[f"{stem}_black.png"]
    assert "blank" in reasons[f"{stem}_blank.png"]
    assert "unreadable" in reasons[f"{stem}_broken.png"]
    assert "featureless" in reasons[f"{stem}_smooth.png"]
    assert reasons[f"{src[5].stem}_dup.jpg"] == f"duplicate of {src[5].name}"
    prior_reasons = {s["file"]: s["reason"] for s in stats["skipped"] if s["what"] == "prior"}
    assert "non-finite" in prior_reasons[src[0].name]
    assert "no position prior" in prior_reasons[src[1].name]
    assert stats["total"] == 21
    assert stats["registered"] >= 12  # the good photos still make a model
    journal = (out / "journal.jsonl").read_text()
    assert journal.count('"sfm_skip"') == len(stats["skipped"])


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["sfm", "--out", "x"], "give either IMAGES_DIR or --session"),
        (["sfm", "/nonexistent/folder", "--out", "x"], "not a folder of images"),
        (["sfm", "--session", "/nonexistent/s", "--out", "x"], "no session folder"),
    ],
)
def test_argument_errors_are_one_line(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_bad_camera_flag(fox_dir: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["sfm", str(fox_dir / "images"), "--out", str(tmp_path / "o"), "--camera", "1,2,x"]) == 2
    assert "expected four numbers" in capsys.readouterr().err
