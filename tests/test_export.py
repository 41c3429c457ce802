"""Map save/load, COLMAP / PLY / TUM / KITTI exports of a `vslam run` output, and evo.

A 30-frame rendered arc is run through the full pipeline once per module; its output folder
(written by `write_outputs`, so with map.npz) is what every export reads.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import require_data
from typer.testing import CliRunner

from vslam.cli import app
from vslam.eval import ate
from vslam.export import build_colmap_model, export_colmap, export_run
from vslam.export.colmap_adapter import PIXEL_OFFSET, observation_errors, read_model
from vslam.geometry.se3 import invert_se3
from vslam.io import open_sequence, read_kitti, read_ply, read_tum, write_tum
from vslam.mapio import (
    MAP_FILENAME,
    MAP_FORMAT_VERSION,
    MapFormatError,
    load_map,
    save_map,
)
from vslam.outputs import write_outputs
from vslam.pipeline import PipelineConfig, PipelineResult, run_sequence
from vslam.synthetic.render import RenderConfig, write_sequence

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
ERROR_TOL_PX = 1e-6
EVO_TOL_M = 1e-3

runner = CliRunner()


def invoke(*args: str | Path):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(RENDER, tmp_path_factory.mktemp("export") / "seq")


@pytest.fixture(scope="module")
def config() -> PipelineConfig:
    return PipelineConfig.preset("synthetic")


@pytest.fixture(scope="module")
def result(seq_dir: Path, config: PipelineConfig) -> PipelineResult:
    return run_sequence(open_sequence(seq_dir), config)


@pytest.fixture(scope="module")
def run_dir(
    seq_dir: Path, result: PipelineResult, config: PipelineConfig, tmp_path_factory
) -> Path:
    """What `vslam run` leaves: trajectories, map.ply, map.npz, summary.json."""
    out = tmp_path_factory.mktemp("export") / "run"
    extra = {"sequence": str(seq_dir), "layout": "folder", "preset": "synthetic", "backend": True}
    seq = open_sequence(seq_dir)
    write_outputs(result, out, groundtruth=seq.groundtruth, extra=extra, config=config)
    return out


def assert_results_equal(a: PipelineResult, b: PipelineResult) -> None:
    """Every field identical (bit for bit for arrays)."""
    assert a.camera == b.camera
    for name in ("timestamps", "world_from_cam", "keyframe_indices", "landmark_ids", "landmarks"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert np.array_equal(a.landmark_colors, b.landmark_colors)
    assert a.landmark_colors.dtype == b.landmark_colors.dtype == np.uint8
    assert a.statuses == b.statuses and a.lost_frames == b.lost_frames
    assert a.timings_ms == b.timings_ms and a.fps == b.fps and a.complete == b.complete
    assert a.tracking_fps == b.tracking_fps
    assert sorted(a.keyframe_observations) == sorted(b.keyframe_observations)
    for k, (ids, meas) in a.keyframe_observations.items():
        ids2, meas2 = b.keyframe_observations[k]
        assert np.array_equal(ids, ids2) and np.array_equal(meas, meas2), k


# ----------------------------------------------------------------------------- map file
def test_run_output_holds_the_map(run_dir: Path, result: PipelineResult) -> None:
    assert (run_dir / MAP_FILENAME).is_file()
    assert result.keyframe_observations, "the pipeline gave no keyframe observations"
    assert not list(run_dir.glob(".*"))  # no temporary files left


def test_map_round_trip_is_lossless(
    run_dir: Path, result: PipelineResult, config: PipelineConfig
) -> None:
    saved = load_map(run_dir)  # a folder or the file itself
    assert_results_equal(saved.result, result)
    assert saved.config == config
    assert saved.info["config_source"] == "explicit"
    assert saved.info["format_version"] == MAP_FORMAT_VERSION
    assert saved.info["extra"]["preset"] == "synthetic"
    assert saved.descriptors is None and saved.descriptor_type is None  # KLT: no descriptors
    assert saved.image_names is None
    assert np.array_equal(saved.keyframe_frame_ids, sorted(result.keyframe_observations))
    # save the loaded map again: identical content
    again = load_map(save_map(run_dir.parent / "again.npz", saved.result, config=saved.config))
    assert_results_equal(again.result, result)
    assert again.config == config


def test_map_keeps_descriptors_and_image_names(result: PipelineResult, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, size=(len(result.landmark_ids), 32), dtype=np.uint8)
    names = [f"left/{i:06d}.png" for i in sorted(result.keyframe_observations)]
    path = save_map(
        tmp_path / "m.npz", result, descriptors=desc, descriptor_type="orb", image_names=names
    )
    saved = load_map(path)
    assert saved.descriptor_type == "orb"
    assert saved.descriptors.dtype == np.uint8 and np.array_equal(saved.descriptors, desc)
    assert saved.image_names == names
    assert saved.config is None
    with pytest.raises(ValueError, match="descriptors must have shape"):
        save_map(tmp_path / "bad.npz", result, descriptors=desc[:-1], descriptor_type="orb")
    with pytest.raises(ValueError, match="image_names"):
        save_map(tmp_path / "bad.npz", result, image_names=names[:-1])
    assert not (tmp_path / "bad.npz").exists()


@pytest.mark.parametrize("backend", [True, False])
def test_write_outputs_stores_the_preset_config(
    result: PipelineResult, tmp_path: Path, backend: bool
) -> None:
    """`vslam run` passes the preset name in `extra`; the map then holds that preset's config."""
    write_outputs(result, tmp_path, extra={"preset": "kitti", "backend": backend})
    saved = load_map(tmp_path)
    assert saved.config == PipelineConfig.preset("kitti").with_(use_backend=backend)
    assert saved.info["config_source"] == "preset"


def test_corrupt_or_foreign_map_files_give_clear_errors(run_dir: Path, tmp_path: Path) -> None:
    good = (run_dir / MAP_FILENAME).read_bytes()
    cases = {
        "missing.npz": None,
        "text.npz": b"hello, I am not a map\n",
        "empty.npz": b"",
        "truncated.npz": good[: len(good) // 2],
    }
    expected = {
        "missing.npz": "missing",
        "text.npz": "not a vslam map file",
        "empty.npz": "not a vslam map file",
        "truncated.npz": "corrupt",
    }
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with pytest.raises(MapFormatError, match=expected[name]) as info:
            load_map(tmp_path / name)
        assert name in str(info.value)
    # a NumPy archive that is not ours, and a zip of something else
    np.savez(tmp_path / "foreign.npz", poses=np.eye(4), points=np.zeros((3, 3)))
    with pytest.raises(MapFormatError, match="not a vslam map .*without the 'magic' entry"):
        load_map(tmp_path / "foreign.npz")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as z:
        z.writestr("readme.txt", "hi")
    with pytest.raises(MapFormatError, match="not a vslam map"):
        load_map(tmp_path / "other.zip")
    # a newer format version
    with np.load(run_dir / MAP_FILENAME) as z:
        entries = {k: z[k] for k in z.files}
    entries["format_version"] = np.asarray(MAP_FORMAT_VERSION + 1)
    np.savez(tmp_path / "newer.npz", **entries)
    with pytest.raises(MapFormatError, match="newer than this vslam reads"):
        load_map(tmp_path / "newer.npz")
    # inconsistent shapes
    entries["format_version"] = np.asarray(MAP_FORMAT_VERSION)
    entries["landmarks"] = entries["landmarks"][:-1]
    np.savez(tmp_path / "shapes.npz", **entries)
    with pytest.raises(MapFormatError, match="'landmarks'"):
        load_map(tmp_path / "shapes.npz")


def test_flipped_bytes_never_load_silently_wrong(run_dir: Path, tmp_path: Path) -> None:
    """Each entry is CRC-checked: a damaged file raises MapFormatError or loads intact."""
    good = (run_dir / MAP_FILENAME).read_bytes()
    reference = load_map(run_dir)
    offsets = np.linspace(4, len(good) - 1, 60).astype(int)
    raised = 0
    for off in offsets.tolist():
        bad = bytearray(good)
        bad[off] ^= 0xFF
        path = tmp_path / "flipped.npz"
        path.write_bytes(bytes(bad))
        try:
            saved = load_map(path)
        except MapFormatError:
            raised += 1
            continue
        assert_results_equal(saved.result, reference.result)  # damage was in unused header bytes
    assert raised >= len(offsets) * 0.8


# ----------------------------------------------------------------------------- COLMAP
@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_colmap_round_trip(run_dir: Path, result: PipelineResult, tmp_path: Path, fmt: str) -> None:
    report = export_run(run_dir, "colmap", tmp_path, colmap_format=fmt)
    folder = tmp_path / "sparse" / "0"
    suffix = ".bin" if fmt == "binary" else ".txt"
    for name in ("cameras", "images", "points3D"):
        assert (folder / f"{name}{suffix}").is_file()
    ours = build_colmap_model(load_map(run_dir))  # the model export_run wrote
    rec = pycolmap.Reconstruction(str(folder))

    k = len(result.keyframe_indices)
    assert rec.num_cameras() == 1
    assert rec.num_images() == rec.num_reg_images() == k == report["images"]
    assert rec.num_points3D() == report["points3D"] == ours.stats["points3D"] > 100
    assert rec.compute_num_observations() == report["observations"] == ours.stats["observations"]

    # every observation's reprojection error, as pycolmap computes it from the files
    theirs = observation_errors(rec)
    written = {(i + 1, j): e for i, errs in enumerate(ours.errors) for j, e in enumerate(errs)}
    assert theirs.keys() == written.keys()
    diff = np.array([abs(theirs[key] - written[key]) for key in written])
    assert diff.max() < ERROR_TOL_PX
    mean_theirs = float(np.mean(list(theirs.values())))
    assert abs(mean_theirs - report["mean_reprojection_error_px"]) < ERROR_TOL_PX
    # COLMAP's own mean (over points of the mean track error) equals ours
    assert abs(rec.compute_mean_reprojection_error() - report["mean_point_error_px"]) < ERROR_TOL_PX
    assert report["mean_reprojection_error_px"] < 1.0  # a good synthetic map

    # conventions: cam_from_world inverted, pixel origin shifted by half a pixel
    cam = rec.camera(1)
    pin = result.camera.left
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (pin.width, pin.height)
    np.testing.assert_allclose(
        cam.params, [pin.fx, pin.fy, pin.cx + PIXEL_OFFSET, pin.cy + PIXEL_OFFSET], atol=1e-12
    )
    kf_ids = sorted(result.keyframe_observations)
    for i, row in enumerate(result.keyframe_indices.tolist()):
        image = rec.image(i + 1)
        assert image.name == f"left/{kf_ids[i]:06d}.png"  # the sequence's own file names
        T = np.eye(4)
        T[:3, :4] = image.cam_from_world().matrix()
        np.testing.assert_allclose(invert_se3(T), result.world_from_cam[row], atol=1e-9)
    row_of = {int(lid): r for r, lid in enumerate(result.landmark_ids.tolist())}
    for pid in list(rec.point3D_ids())[:200]:
        np.testing.assert_allclose(rec.point3D(pid).xyz, result.landmarks[row_of[pid]], atol=1e-9)
    # our reader gives back the vslam-convention model
    back = read_model(folder)
    np.testing.assert_allclose(back.world_from_cam, ours.model.world_from_cam, atol=1e-9)
    for a, b in zip(back.keypoints, ours.model.keypoints, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_colmap_export_filters_observations(run_dir: Path) -> None:
    saved = load_map(run_dir)
    loose = build_colmap_model(saved, max_reprojection_error=None)
    strict = build_colmap_model(saved, max_reprojection_error=0.2, min_track_length=2)
    assert loose.stats["observations_in_map"] == strict.stats["observations_in_map"]
    assert strict.stats["dropped_reprojection"] > 0
    assert strict.stats["observations"] < loose.stats["observations"]
    assert max(e.max() for e in strict.errors if len(e)) <= 0.2
    ids, counts = np.unique(np.concatenate(strict.model.keypoint_point_ids), return_counts=True)
    assert counts.min() >= 2 and len(ids) == strict.stats["points3D"]
    total = loose.stats
    assert (
        total["observations"] + sum(v for k, v in total.items() if k.startswith("dropped"))
        == (total["observations_in_map"])
    )


def test_colmap_export_with_images(run_dir: Path, seq_dir: Path, tmp_path: Path) -> None:
    report = export_run(run_dir, "colmap", tmp_path, colmap_format="both", copy_images=True)
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    seq = open_sequence(seq_dir)
    assert (tmp_path / "sparse" / "0" / "images.txt").is_file()
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        assert image.name.startswith("left/")  # named after the sequence's own files
        written = cv2.imread(str(tmp_path / "images" / image.name), cv2.IMREAD_GRAYSCALE)
        frame = int(Path(image.name).stem)
        assert np.array_equal(written, seq.frame(frame).left)
    assert report["images"] == rec.num_images()


def test_colmap_export_of_a_pipeline_result(result: PipelineResult, tmp_path: Path) -> None:
    """export_colmap also takes a PipelineResult straight from run_sequence."""
    export = export_colmap(result, tmp_path, fmt="text")
    rec = pycolmap.Reconstruction(str(export.folder))
    assert rec.num_points3D() == export.stats["points3D"]


# ----------------------------------------------------------------------------- PLY, TUM, KITTI
def test_ply_tum_kitti_exports(run_dir: Path, result: PipelineResult, tmp_path: Path) -> None:
    export_run(run_dir, "ply", tmp_path)
    points, colors = read_ply(tmp_path / "map.ply")
    finite = np.isfinite(result.landmarks).all(axis=1)
    np.testing.assert_allclose(points, result.landmarks[finite], atol=1e-4)  # float32 file
    assert np.array_equal(colors[:, 0], result.landmark_colors[finite])
    export_run(run_dir, "tum", tmp_path)
    traj = read_tum(tmp_path / "trajectory_tum.txt")
    np.testing.assert_allclose(traj.poses, result.world_from_cam, atol=1e-8)
    np.testing.assert_allclose(traj.timestamps, result.timestamps, atol=1e-9)
    kf = read_tum(tmp_path / "keyframes_tum.txt")
    assert len(kf.poses) == len(result.keyframe_indices)
    export_run(run_dir, "kitti", tmp_path)
    np.testing.assert_allclose(
        read_kitti(tmp_path / "trajectory_kitti.txt"), result.world_from_cam, atol=1e-8
    )


# ----------------------------------------------------------------------------- CLI
def test_cli_export(run_dir: Path, tmp_path: Path) -> None:
    res = invoke("export", run_dir, "--format", "colmap", "--out", tmp_path / "c")
    assert res.exit_code == 0, res.output
    assert "COLMAP model" in res.stdout
    assert pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0")).num_images() > 0
    res = invoke("export", run_dir, "-f", "tum", "-o", tmp_path / "t", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["format"] == "tum"
    assert (tmp_path / "t" / "trajectory_tum.txt").is_file()


def test_cli_export_errors(run_dir: Path, tmp_path: Path) -> None:
    def failed(res, fragment: str) -> None:
        assert res.exit_code == 2, res.output
        assert "error:" in res.stderr and fragment in res.stderr, res.stderr
        assert "Traceback" not in res.output

    failed(invoke("export", run_dir, "--format", "obj", "--out", tmp_path), "--format")
    failed(invoke("export", tmp_path / "nope", "-f", "ply", "-o", tmp_path), "no such")
    old = tmp_path / "old_run"
    old.mkdir()
    (old / "summary.json").write_text("{}")
    failed(invoke("export", old, "-f", "ply", "-o", tmp_path / "x"), "no map file")
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    data = (broken / MAP_FILENAME).read_bytes()
    (broken / MAP_FILENAME).write_bytes(data[:1000])
    failed(invoke("export", broken, "-f", "ply", "-o", tmp_path / "y"), "corrupt")


# ----------------------------------------------------------------------------- evo
def _evo_ape(gt: Path, est: Path, tmp: Path, *flags: str) -> float:
    """ATE RMSE (m) computed by the evo_ape command line (`tum` format)."""
    exe = Path(sys.executable).parent / "evo_ape"
    if not exe.is_file():
        pytest.fail("evo is not installed; it is in the dev extra: pip install -e '.[dev]'")
    res_zip = tmp / f"ape_{len(list(tmp.glob('ape_*')))}.zip"
    proc = subprocess.run(
        [str(exe), "tum", str(gt), str(est), *flags, "--save_results", str(res_zip)],
        capture_output=True,
        text=True,
        timeout=120,
        env={"HOME": str(tmp), "MPLBACKEND": "Agg", "PATH": str(exe.parent)},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with zipfile.ZipFile(res_zip) as z:
        stats = json.loads(z.read("stats.json"))
    return float(stats["rmse"])


def test_evo_ape_agrees_with_our_ate(
    run_dir: Path, seq_dir: Path, result: PipelineResult, tmp_path: Path
) -> None:
    """Our TUM output goes through evo_ape; its SE(3)/Sim(3)-aligned ATE equals ours.

    The estimate is perturbed (5 cm noise, 2 % scale) so the ATE is far above the tolerance.
    """
    seq = open_sequence(seq_dir)
    gt_path = tmp_path / "gt_tum.txt"
    write_tum(gt_path, seq.groundtruth, seq.timestamps)
    rng = np.random.default_rng(1)
    est = result.world_from_cam.copy()
    est[:, :3, 3] = 1.02 * est[:, :3, 3] + rng.normal(0.0, 0.05, size=(len(est), 3))
    est_path = tmp_path / "perturbed_tum.txt"
    write_tum(est_path, est, result.timestamps)
    for path in (run_dir / "trajectory_tum.txt", est_path):
        traj = read_tum(path)
        ours_se3 = ate(traj.poses, seq.groundtruth, "se3").rmse
        ours_sim3 = ate(traj.poses, seq.groundtruth, "sim3").rmse
        evo_se3 = _evo_ape(gt_path, path, tmp_path, "--align")
        evo_sim3 = _evo_ape(gt_path, path, tmp_path, "--align", "--correct_scale")
        assert abs(evo_se3 - ours_se3) < EVO_TOL_M, (path.name, evo_se3, ours_se3)
        assert abs(evo_sim3 - ours_sim3) < EVO_TOL_M, (path.name, evo_sim3, ours_sim3)
    assert ours_se3 > 20 * EVO_TOL_M  # the perturbed case is a real check


@pytest.mark.data
def test_evo_ape_on_kitti(tmp_path: Path) -> None:
    """Real stereo data: vslam run on kitti_seqA, evo_ape on its TUM output vs ground truth."""
    seq = open_sequence(require_data("kitti_seqA"))
    res = run_sequence(seq, PipelineConfig.preset("kitti"))
    write_outputs(res, tmp_path / "run", groundtruth=seq.groundtruth)
    gt_path = tmp_path / "gt_tum.txt"
    write_tum(gt_path, seq.groundtruth, seq.timestamps)
    traj = read_tum(tmp_path / "run" / "trajectory_tum.txt")
    ours = ate(traj.poses, seq.groundtruth, "se3").rmse
    theirs = _evo_ape(gt_path, tmp_path / "run" / "trajectory_tum.txt", tmp_path, "--align")
    assert abs(theirs - ours) < EVO_TOL_M, (theirs, ours)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert abs(summary["evaluation"]["ate"]["rmse_m"] - theirs) < EVO_TOL_M


def test_write_outputs_of_a_library_run_keeps_its_config_and_image_names(
    seq_dir: Path, result: PipelineResult, config: PipelineConfig, tmp_path: Path
) -> None:
    """The README's library example: `write_outputs(result, out, sequence=seq)`. The map then
    holds the run's config and its keyframes' image names inside the sequence folder, as a
    COLMAP export names them (both were None, and the export named images `000049.png`)."""
    seq = open_sequence(seq_dir)
    summary = write_outputs(result, tmp_path, sequence=seq)
    saved = load_map(tmp_path)
    assert saved.config == config
    assert saved.image_names is not None and len(saved.image_names) == len(result.keyframe_indices)
    assert all(name.startswith("left/") for name in saved.image_names), saved.image_names
    assert all((seq_dir / name).is_file() for name in saved.image_names)
    assert summary["evaluation"] is not None  # the sequence's ground truth was used
