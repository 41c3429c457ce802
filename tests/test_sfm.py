"""Structure from motion (`vslam sfm`, `vslam.sfm.run_sfm`) on real photos and failing sets.

lund_door (12 photos with a COLMAP reference model) must register completely and match the
reference after a Sim(3) alignment; sets pycolmap cannot reconstruct (identical views, pure
forward motion, an unrelated image) must be reported as incomplete, never as complete.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import require_data
from typer.testing import CliRunner

from vslam.cli import app
from vslam.eval import ate
from vslam.eval.sfm_gt import model_accuracy, read_colmap_cameras, scene_extent
from vslam.export.colmap_adapter import read_model
from vslam.io import read_ply, read_tum
from vslam.sfm import STAGES, SfmError, list_images, run_sfm
from vslam.synthetic.render import RenderConfig, write_sequence

log = logging.getLogger(__name__)

MAX_CENTRE_ERROR_FRACTION = 0.02  # of the scene extent
MAX_MEAN_REPROJECTION_PX = 1.0

runner = CliRunner()


def invoke(*args: str | Path):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def load_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def model_files(out: Path) -> list[Path]:
    return sorted((out / "sparse" / "0").glob("*")) if (out / "sparse" / "0").is_dir() else []


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def lund_door() -> Path:
    return require_data("lund_door")


@pytest.fixture(scope="module")
def lund_run(lund_door: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """`vslam sfm lund_door/images --out DIR` through the CLI, timed, with progress recorded."""
    out = tmp_path_factory.mktemp("sfm") / "lund"
    t0 = time.perf_counter()
    res = invoke("sfm", lund_door / "images", "--out", out, "--no-progress")
    seconds = time.perf_counter() - t0
    assert res.exit_code == 0, res.output
    return {"out": out, "seconds": seconds, "stdout": res.stdout}


@pytest.fixture(scope="module")
def synthetic_frame(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One rendered 320x240 image (a textured room), unrelated to lund_door."""
    seq = write_sequence(
        RenderConfig(num_frames=1).resized(320, 240), tmp_path_factory.mktemp("sfm") / "one"
    )
    return seq / "left" / "000000.png"


# ----------------------------------------------------------------------------- lund_door
@pytest.mark.data
@pytest.mark.slow
def test_lund_door_registers_every_image(lund_run: dict) -> None:
    summary = load_summary(lund_run["out"])
    assert summary["status"] == "complete" and summary["complete"] is True
    assert summary["registered_images"] == summary["total_images"] == 12
    assert summary["unregistered_images"] == []
    assert summary["mean_reprojection_error_px"] < MAX_MEAN_REPROJECTION_PX
    assert "12/12 images registered" in lund_run["stdout"]
    # one camera (same size, EXIF make, model and focal length) shared by all, as estimated
    # the defaults: the global mapper, the principal point refined
    assert (
        "global mapper; 1 camera(s) (single), SIMPLE_RADIAL, intrinsics estimated, principal "
        "point refined" in lund_run["stdout"]
    )
    assert summary["mapper_requested"] == "global" and summary["mapper_fallback"] is None
    camera = summary["camera"]
    assert camera["mode_requested"] == "auto" and camera["mode"] == "single"
    assert camera["num_cameras"] == 1 and len(summary["cameras"]) == 1
    assert camera["groups"] == [
        {"images": 12, "camera": "1296x1936 NIKON CORPORATION NIKON D60 29 mm"}
    ]
    assert camera["source"] == "estimated" and camera["intrinsics"] == "estimated"
    assert camera["given_params"] is None and camera["final_params"] == [
        summary["cameras"][0]["params"]
    ]
    log.info(
        "lund_door SfM: %.1f s wall, stages %s, %d points, mean reprojection %.3f px",
        lund_run["seconds"],
        summary["timings_s"],
        summary["points3D"],
        summary["mean_reprojection_error_px"],
    )


@pytest.mark.data
@pytest.mark.slow
def test_lund_door_matches_the_reference(lund_run: dict, lund_door: Path) -> None:
    ref = read_colmap_cameras(lund_door / "colmap_ground_truth")
    acc = model_accuracy(lund_run["out"] / "sparse" / "0", ref)
    assert sorted(acc.names) == sorted(ref.names)
    errors = acc.centre_errors
    # the scene: robust bounding-box diagonal of the reference points
    extent = scene_extent(read_model(lund_door / "colmap_ground_truth").points)
    camera_extent = acc.camera_extent
    assert errors.max() < MAX_CENTRE_ERROR_FRACTION * extent
    assert errors.max() < MAX_CENTRE_ERROR_FRACTION * camera_extent  # stricter, also holds
    log.info(
        "lund_door camera centres after Sim(3): max %.4f, mean %.4f (%.4f %% of the scene "
        "extent %.2f, %.4f %% of the camera extent)",
        errors.max(),
        errors.mean(),
        100 * errors.max() / extent,
        extent,
        100 * errors.max() / camera_extent,
    )


@pytest.mark.data
@pytest.mark.slow
def test_lund_door_outputs_agree(lund_run: dict) -> None:
    """Trajectory, PLY and COLMAP model describe the same reconstruction."""
    out = lund_run["out"]
    summary = load_summary(out)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 12
    assert rec.num_points3D() == summary["points3D"]
    assert abs(rec.compute_mean_reprojection_error() - summary["mean_reprojection_error_px"]) < 1e-9
    traj = read_tum(out / "trajectory_tum.txt")
    np.testing.assert_array_equal(traj.timestamps, np.arange(12.0))  # image index, name order
    model = read_model(out / "sparse" / "0")
    names = list_images(Path(summary["images_dir"]))
    for row, name in enumerate(names):
        centre = model.camera_centers[model.image_names.index(name)]
        np.testing.assert_allclose(traj.poses[row, :3, 3], centre, atol=1e-6)
    points, colors = read_ply(out / "map.ply")
    assert len(points) == summary["points3D"] and colors is not None
    assert colors.std() > 5  # real colours from the photos
    for f in summary["files"]:
        assert Path(f).is_file(), f
    assert not list(out.glob(".sfm-work-*"))  # the work folder is removed


@pytest.mark.data
def test_partial_registration_is_reported_incomplete(
    lund_door: Path, synthetic_frame: Path, tmp_path: Path
) -> None:
    """4 door photos and one unrelated image: a 4-image model, flagged incomplete."""
    images = tmp_path / "images"
    images.mkdir()
    for name in ("DSC_0001.JPG", "DSC_0002.JPG", "DSC_0003.JPG", "DSC_0004.JPG"):
        shutil.copy(lund_door / "images" / name, images / name)
    shutil.copy(synthetic_frame, images / "unrelated.png")
    events: list[tuple[str, float]] = []
    summary = run_sfm(
        images,
        tmp_path / "out",
        max_image_size=800,
        progress=lambda stage, f: events.append((stage, f)),
    )
    assert summary["status"] == "incomplete"
    assert summary["complete"] is False
    assert summary["registered_images"] == 4 and summary["total_images"] == 5
    assert summary["unregistered_images"] == ["unrelated.png"]
    assert "unrelated.png" in summary["unregistered_reasons"]
    assert "INCOMPLETE" in summary["message"] and "4 of 5" in summary["message"]
    assert load_summary(tmp_path / "out") == summary
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).num_reg_images() == 4
    # the global mapper (the default) left an image out: the incremental one ran as well
    fallback = summary["mapper_fallback"]
    assert summary["mapper_requested"] == "global" and fallback is not None
    assert "of 5 images" in fallback["reason"] or "failed" in fallback["reason"]
    assert fallback["kept"] == summary["mapper"]
    assert fallback[f"{fallback['kept']}_registered"] == 4
    # progress: every stage, monotonic, ends at 1.0, the incremental mapping driven by
    # pycolmap's callbacks
    fractions = [f for _, f in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    stages = [s for s, _ in events]
    assert set(STAGES) <= set(stages) and stages[-1] == "done"
    assert stages.count("map") >= 1 + 3  # start, initial pair, two more registrations


# ----------------------------------------------------------------------------- failing sets
def test_identical_images_fail_clearly(synthetic_frame: Path, tmp_path: Path) -> None:
    """Three copies of one image have no parallax: nothing registers, no model, no trajectory.

    Stale results of an earlier complete run in the same folder are removed first.
    """
    images = tmp_path / "images"
    images.mkdir()
    for i in range(3):
        shutil.copy(synthetic_frame, images / f"copy_{i}.png")
    out = tmp_path / "out"
    (out / "sparse" / "0").mkdir(parents=True)
    (out / "summary.json").write_text(json.dumps({"complete": True}))
    (out / "sparse" / "0" / "images.bin").write_bytes(b"old")
    (out / "trajectory_tum.txt").write_text("0 0 0 0 0 0 0 1\n")
    res = invoke("sfm", images, "--out", out, "--no-progress")
    assert res.exit_code == 3, res.output  # finished, but incomplete
    assert "warning:" in res.stderr
    summary = load_summary(out)
    assert summary["status"] == "failed" and summary["complete"] is False
    assert summary["registered_images"] == 0 and summary["total_images"] == 3
    assert summary["unregistered_images"] == ["copy_0.png", "copy_1.png", "copy_2.png"]
    assert summary["mean_reprojection_error_px"] is None
    assert model_files(out) == []
    assert not (out / "trajectory_tum.txt").exists() and not (out / "map.ply").exists()


def test_single_camera_mode_skips_other_sizes(synthetic_frame: Path, tmp_path: Path) -> None:
    """camera_mode "single": an image of another size is not used, and the summary says why."""
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        shutil.copy(synthetic_frame, images / f"copy_{i}.png")
    small = cv2.resize(cv2.imread(str(synthetic_frame)), (160, 120))
    cv2.imwrite(str(images / "small.png"), small)
    summary = run_sfm(images, tmp_path / "out", camera_mode="single")
    assert summary["complete"] is False
    assert "160x120 differs" in summary["unregistered_reasons"]["small.png"]
    with pytest.raises(SfmError, match="camera_mode"):
        run_sfm(images, tmp_path / "out", camera_mode="two")  # type: ignore[arg-type]


@pytest.mark.slow
def test_pure_forward_motion(tmp_path: Path) -> None:
    """A rendered camera driving straight ahead (no rotation, 1.5 m over 8 frames): the
    incremental mapper finds no first pair and says so; the global mapper (the default)
    reconstructs every frame, within a few millimetres of the truth after Sim(3)."""
    cfg = RenderConfig(
        num_frames=8,
        trajectory="line",
        line_length=1.5,
        heading_offset_deg=0.0,
        pitch_amplitude_deg=0.0,
        roll_amplitude_deg=0.0,
        height_amplitude=0.0,
    )
    seq = write_sequence(cfg, tmp_path / "seq")
    summary = run_sfm(seq / "left", tmp_path / "incremental", mapper="incremental")
    assert summary["complete"] is False
    assert summary["registered_images"] < summary["total_images"] == 8
    assert summary["status"] in ("failed", "incomplete")
    assert summary["unregistered_images"]
    summary = run_sfm(seq / "left", tmp_path / "global")
    assert summary["complete"] is True and summary["mapper"] == "global"
    assert summary["mapper_fallback"] is None
    est = read_tum(tmp_path / "global" / "trajectory_tum.txt").poses
    error = ate(est, read_tum(seq / "groundtruth.txt").poses, mode="sim3").rmse
    log.info("pure forward motion, global mapper: ATE %.4f m over 1.5 m (Sim(3))", error)
    assert error < 0.01


def test_stop_request_cancels(synthetic_frame: Path, tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for i in range(4):
        shutil.copy(synthetic_frame, images / f"{i}.png")
    summary = run_sfm(images, tmp_path / "out", should_stop=lambda: True)
    assert summary["status"] == "cancelled" and summary["cancelled"] is True
    assert summary["complete"] is False
    assert model_files(tmp_path / "out") == []
    assert load_summary(tmp_path / "out")["status"] == "cancelled"


def test_bad_input(synthetic_frame: Path, tmp_path: Path) -> None:
    with pytest.raises(SfmError, match="missing"):
        run_sfm(tmp_path / "nope", tmp_path / "out")
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(synthetic_frame, one / "a.png")
    with pytest.raises(SfmError, match="at least 2 images"):
        run_sfm(one, tmp_path / "out")
    with pytest.raises(SfmError, match="matching"):
        run_sfm(one, tmp_path / "out", matching="random")  # type: ignore[arg-type]
    with pytest.raises(SfmError, match="camera model"):
        run_sfm(one, tmp_path / "out", camera_model="FISHEYE_9000")
    with pytest.raises(SfmError, match="init_max_forward_motion must be in"):
        run_sfm(one, tmp_path / "out", init_max_forward_motion=1.5)
    with pytest.raises(SfmError, match="init_min_tri_angle_deg in"):
        run_sfm(one, tmp_path / "out", init_min_tri_angle_deg=0.0)
    res = invoke("sfm", one, "--out", tmp_path / "o", "--matching", "random")
    assert res.exit_code == 2 and "error:" in res.stderr
    res = invoke("sfm", one, "--out", tmp_path / "o", "--no-progress")
    assert res.exit_code == 2 and "at least 2 images" in res.stderr


def test_list_images_recurses_in_natural_order(tmp_path: Path) -> None:
    for rel in (
        "b/img10.jpg",
        "b/img2.jpg",
        "a.PNG",
        ".hidden/x.jpg",
        "notes.txt",
        "__MACOSX/y.png",
    ):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    assert list_images(tmp_path) == ["a.PNG", "b/img2.jpg", "b/img10.jpg"]


def test_vocabulary_training_prints_no_faiss_warnings(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """The vocabulary tree is trained on one run's descriptors, fewer than faiss's k-means
    would like: its warnings (printed by C code to the process's stderr, so `vslam sfm` showed
    them) go to the log at DEBUG; other native stderr output still reaches stderr."""
    import os

    from vslam.sfm.matching import _faiss_warnings_to_log, build_vocabulary

    rng = np.random.default_rng(0)
    db = tmp_path / "database.db"
    with pycolmap.Database.open(str(db)) as database:
        camera = pycolmap.Camera.create_from_model_id(
            1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0, 640, 480
        )
        camera_id = database.write_camera(camera)
        for i in range(4):
            image_id = database.write_image(pycolmap.Image(name=f"{i}.png", camera_id=camera_id))
            sift = rng.integers(0, 255, (500, 128), dtype=np.uint8)
            database.write_descriptors(
                image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, sift)
            )
    capfd.readouterr()
    with caplog.at_level(logging.DEBUG, logger="vslam.sfm.matching"):
        stats = build_vocabulary(db, tmp_path / "vocabulary.bin")
    assert stats["training_descriptors"] == 2000
    assert "WARNING" not in capfd.readouterr().err
    assert any("faiss: WARNING clustering" in r.getMessage() for r in caplog.records)
    with _faiss_warnings_to_log():
        os.write(2, b"something else\n")
    assert capfd.readouterr().err == "something else\n"
