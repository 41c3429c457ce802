"""SfM measured against ground-truth cameras (Strecha fountain-P11) and the pair choices.

`vslam.sfm.run_sfm` with its defaults must register every fountain-P11 photo and place the
cameras within a loose bound of the benchmark's ground truth after a Sim(3); the matching modes
must choose the pairs they promise (linear growth, loop pairs found by retrieval).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import require_data

from vslam.eval.sfm_gt import (
    GroundTruthError,
    camera_accuracy,
    model_accuracy,
    read_strecha_cameras,
)
from vslam.sfm import run_sfm
from vslam.sfm.matching import MATCHING_MODES, match_features

#: Loose bounds: a default run is near 0.04 % and 0.5 deg (the principal point is not refined).
MAX_MEAN_CENTRE_ERROR_PCT = 0.25  # of the camera extent
MAX_ROTATION_ERROR_DEG = 1.5


@pytest.fixture(scope="module")
def fountain() -> Path:
    return require_data("strecha") / "fountain-P11"


@pytest.fixture(scope="module")
def fountain_db(fountain: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The feature database of a quick run (640 px) on fountain-P11."""
    out = tmp_path_factory.mktemp("fountain-db")
    run_sfm(
        fountain / "images",
        out,
        matching="sequential",
        sequential_overlap=1,
        max_image_size=640,
        max_num_features=2048,
        keep_database=True,
    )
    return out / "database.db"


def test_strecha_ground_truth_reads_cameras(fountain: Path) -> None:
    gt = read_strecha_cameras(fountain / "gt_cameras")
    assert len(gt.names) == 11 and gt.names[0] == "0000.jpg"
    R = gt.world_from_cam[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (11, 1, 1)), atol=1e-4
    )
    assert gt.K is not None and np.allclose(gt.K[:, 2], [0, 0, 1])
    # The identity estimate of the ground truth itself (any Sim(3) of it) has no error.
    scaled = gt.world_from_cam.copy()
    scaled[:, :3, 3] = 0.5 * scaled[:, :3, 3] + [1.0, -2.0, 3.0]
    acc = camera_accuracy(gt.names, scaled, gt)
    assert acc.max_error < 1e-9 and acc.rotation_errors_deg.max() < 1e-4
    assert acc.scale == pytest.approx(2.0)
    with pytest.raises(GroundTruthError, match="need 3"):
        camera_accuracy(gt.names[:2], scaled[:2], gt)


def test_strecha_ground_truth_rejects_a_bad_file(tmp_path: Path) -> None:
    (tmp_path / "0000.jpg.camera").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(GroundTruthError, match="0000.jpg.camera"):
        read_strecha_cameras(tmp_path)
    with pytest.raises(GroundTruthError, match="no"):
        read_strecha_cameras(tmp_path / "missing")


@pytest.mark.slow
def test_fountain_registers_every_image_near_the_ground_truth(
    fountain: Path, tmp_path: Path
) -> None:
    summary = run_sfm(fountain / "images", tmp_path)
    assert summary["complete"] and summary["registered_images"] == 11
    acc = model_accuracy(tmp_path / "sparse" / "0", read_strecha_cameras(fountain / "gt_cameras"))
    assert len(acc.names) == 11
    assert acc.mean_error_pct < MAX_MEAN_CENTRE_ERROR_PCT, acc.as_dict()
    assert acc.rotation_errors_deg.max() < MAX_ROTATION_ERROR_DEG, acc.as_dict()
    assert summary["matching_stats"]["mode"] == "hybrid"


def _pairs(db: Path) -> set[tuple[int, int]]:
    """The pairs matched, as (index, index) of the image names (0000.jpg -> 0)."""
    with pycolmap.Database.open(str(db)) as database:
        index = {im.image_id: int(Path(im.name).stem) for im in database.read_all_images()}
        ids, _ = database.read_all_matches()
    pairs = set()
    for pair_id in ids:
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        pairs.add(tuple(sorted((index[a], index[b]))))
    return pairs


def _fresh(db: Path, tmp_path: Path, mode: str) -> Path:
    copy = tmp_path / f"{mode}.db"
    shutil.copy(db, copy)
    with pycolmap.Database.open(str(copy)) as database:
        database.clear_matches()
        database.clear_two_view_geometries()
    return copy


def test_matching_modes_choose_their_pairs(fountain_db: Path, tmp_path: Path) -> None:
    token = pycolmap.CancellationToken()
    found = {}
    for mode in MATCHING_MODES:
        db = _fresh(fountain_db, tmp_path, mode)
        stats = match_features(
            db, mode, overlap=1, num_threads=2, token=token, retrieval_images=3, work_dir=tmp_path
        )
        assert stats["mode"] == mode and stats["pairs_verified"] <= stats["pairs_matched"]
        found[mode] = _pairs(db)
        assert not (tmp_path / "vocabulary.bin").exists()  # the run's tree is not left behind
    n = 11
    # pairs without a single match are not stored; the others' pairs are a subset of every pair
    assert len(found["exhaustive"]) > 0.7 * n * (n - 1) / 2
    assert all(found[mode] <= found["exhaustive"] for mode in MATCHING_MODES)
    # sequential, overlap 1: the next image, plus COLMAP's quadratic step (i + 2)
    assert {(i, i + 1) for i in range(n - 1)} <= found["sequential"]
    assert all(b - a in (1, 2) for a, b in found["sequential"])
    # hybrid adds retrieved pairs beyond the overlap, but far fewer than every pair
    assert found["sequential"] < found["hybrid"]
    assert any(b - a > 2 for a, b in found["hybrid"])
    assert len(found["hybrid"]) < len(found["exhaustive"])
    # retrieval alone connects every image with at most retrieval_images partners each
    assert {i for pair in found["retrieval"] for i in pair} == set(range(n))
    assert len(found["retrieval"]) <= 3 * n


def test_unknown_matching_mode_is_an_error(fountain_db: Path) -> None:
    with pytest.raises(ValueError, match="unknown matching mode"):
        match_features(
            fountain_db, "random", overlap=1, num_threads=1, token=pycolmap.CancellationToken()
        )


@pytest.mark.slow
def test_refining_the_principal_point_finds_the_calibrated_one(
    fountain: Path, tmp_path: Path
) -> None:
    """`--refine-principal-point`: COLMAP's image-centre start moves to the calibrated point."""
    from typer.testing import CliRunner

    from vslam.cli import app

    out = tmp_path / "pp"
    args = ["sfm", str(fountain / "images"), "--out", str(out), "--no-progress"]
    res = CliRunner().invoke(app, [*args, "--max-image-size", "800", "--refine-principal-point"])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    camera = summary["camera"]
    assert summary["registered_images"] == 11 and camera["refine_principal_point"] is True
    gt = read_strecha_cameras(fountain / "gt_cameras")
    calibrated = gt.K[0, :2, 2]
    centre = np.array([1536, 1024]) / 2
    found = np.array(summary["cameras"][0]["params"][1:3])  # SIMPLE_RADIAL: f, cx, cy, k
    # it leaves the centre (8-9 px from the calibrated point) and ends nearer that point
    assert np.linalg.norm(found - calibrated) < 0.6 * np.linalg.norm(centre - calibrated)
    # contradicting fixed known intrinsics is refused with a precise message
    k = ",".join(str(v) for v in (1379.74, 1382.08, 760.095, 503.155))
    bad = CliRunner().invoke(
        app, [*args, "--camera-params", k, "--refine-principal-point"], catch_exceptions=False
    )
    assert bad.exit_code != 0 and "contradicts fixed known intrinsics" in bad.output


def test_image_names_with_spaces_are_matched(fountain: Path, tmp_path: Path) -> None:
    """A pair list separates names by spaces; such names take pycolmap's own pairing."""
    images = tmp_path / "with spaces"
    images.mkdir()
    for i in range(4):
        shutil.copy(fountain / "images" / f"000{i}.jpg", images / f"view {i}.jpg")
    summary = run_sfm(images, tmp_path / "out", max_image_size=320, max_num_features=1024)
    stats = summary["matching_stats"]
    assert stats["mode"] == "hybrid" and stats["pairs_matched"] >= 3
    assert summary["registered_images"] >= 3
