"""Tests of the `vslam` command line (vslam.cli): every command runs for real, in-process.

Each command (synth, run, eval, demo) has its twin here, driven through typer's CliRunner; one
test runs the installed console script in a subprocess.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from conftest import REPO_ROOT, SAMPLE
from picture_helpers import assert_picture
from typer.testing import CliRunner

from vslam.cli import app
from vslam.io import open_sequence, read_kitti, read_ply, read_tum, write_tum
from vslam.outputs import OUTPUT_FILES
from vslam.synthetic.movers import read_coverage, read_labels, read_movers
from vslam.synthetic.render import RenderConfig, write_sequence

RENDER = RenderConfig(num_frames=30, turns=0.2, seed=1).resized(320, 240)
ATE_TOL_M = 0.01 * RENDER.radius  # 1 % of the circle radius
KITTI_ATE_TOL_M = 0.30

runner = CliRunner()


def invoke(*args: str | Path):
    """Run `vslam ARGS...` in-process; exceptions other than SystemExit propagate."""
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def assert_failed(result, *fragments: str) -> None:
    """Non-zero exit, an `error:` line on stderr naming every fragment, no traceback."""
    assert result.exit_code != 0, result.output
    assert "error:" in result.stderr, result.output
    for fragment in fragments:
        assert fragment in result.stderr, f"{fragment!r} not in {result.stderr!r}"
    assert "Traceback" not in result.output


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly rendered 30-frame arc, 320x240 (about 1.5 s to render)."""
    return write_sequence(RENDER, tmp_path_factory.mktemp("cli") / "seq")


@pytest.fixture(scope="module")
def run_out(seq_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Output folder of `vslam run SEQ --out DIR --no-progress` (full SLAM, folder preset)."""
    out = tmp_path_factory.mktemp("cli") / "run"
    result = invoke("run", seq_dir, "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    assert "ATE RMSE" in result.stdout
    assert "(run: until the map is final)" in result.stdout and "tracking " in result.stdout
    assert f"wrote {out}/" in result.stdout
    assert "folder layout, 30 frames, preset synthetic" in result.stderr
    return out


def load_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def corrupt_copy(seq_dir: Path, dest: Path) -> Path:
    shutil.copytree(seq_dir, dest)
    return dest


# ----------------------------------------------------------------------------- console script
def test_console_script_help() -> None:
    exe = Path(sys.executable).parent / "vslam"
    if not exe.exists():
        pytest.fail(f"console script {exe} is not installed (pip install -e .)")
    proc = subprocess.run(
        [str(exe), "--help"], capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 0, proc.stderr
    for command in ("run", "eval", "synth", "demo"):
        assert command in proc.stdout
    assert "Stereo visual SLAM" in proc.stdout


@pytest.mark.parametrize("command", ["run", "eval", "synth", "demo"])
def test_command_help(command: str) -> None:
    result = invoke(command, "--help")
    assert result.exit_code == 0
    assert "Usage" in result.stdout


# ----------------------------------------------------------------------------- synth
def test_synth_writes_a_sequence(tmp_path: Path) -> None:
    out = tmp_path / "small"
    result = invoke("synth", out, "--frames", 12, "--width", 160, "--height", 120)
    assert result.exit_code == 0, result.output
    assert "wrote 12 stereo frames (160x120)" in result.stdout
    for name in ("calib.yaml", "groundtruth.txt", "times.txt"):
        assert (out / name).is_file(), name
    assert len(list((out / "left").glob("*.png"))) == 12
    assert len(list((out / "right").glob("*.png"))) == 12
    seq = open_sequence(out)
    assert len(seq) == 12
    assert (seq.camera.width, seq.camera.height) == (160, 120)
    assert seq.groundtruth is not None and seq.groundtruth.shape == (12, 4, 4)
    assert seq.frame(11).left.shape == (120, 160)


def test_synth_refuses_a_non_empty_folder(tmp_path: Path) -> None:
    out = tmp_path / "seq"
    assert invoke("synth", out, "--frames", 3, "--width", 64, "--height", 48).exit_code == 0
    before = sorted(p.name for p in (out / "left").iterdir())
    result = invoke("synth", out, "--frames", 4, "--width", 64, "--height", 48)
    assert_failed(result, "--overwrite", "not empty")
    assert sorted(p.name for p in (out / "left").iterdir()) == before  # untouched

    result = invoke("synth", out, "--frames", 4, "--width", 64, "--height", 48, "--overwrite")
    assert result.exit_code == 0, result.output
    assert len(list((out / "left").glob("*.png"))) == 4


def test_synth_rejects_a_bad_trajectory(tmp_path: Path) -> None:
    result = invoke("synth", tmp_path / "x", "--trajectory", "spiral", "--frames", 2)
    assert_failed(result, "--trajectory", "spiral")
    assert not (tmp_path / "x").exists()


def test_synth_loop_returns_to_its_start(tmp_path: Path) -> None:
    out = tmp_path / "loop"
    args = ("--trajectory", "loop", "--frames", 22, "--width", 96, "--height", 72)
    result = invoke("synth", out, *args)
    assert result.exit_code == 0, result.output
    seq = open_sequence(out)
    assert len(seq) == 22 and seq.groundtruth is not None
    assert np.allclose(seq.groundtruth[20], seq.groundtruth[0], atol=1e-6)  # 1.1 laps
    assert not np.allclose(seq.groundtruth[10], seq.groundtruth[0], atol=0.5)
    assert seq.frame(20).left.std() > 20


def test_synth_renders_movers_with_ground_truth(tmp_path: Path) -> None:
    out = tmp_path / "movers"
    size = ("--frames", 10, "--width", 96, "--height", 72)
    result = invoke("synth", out, *size, "--movers", 2, "--mover-speed", 0.8)
    assert result.exit_code == 0, result.output
    frames = read_movers(out)
    assert len(frames) == 10 and [s.object_id for s in frames[3]] == [1, 2]
    assert all(np.isclose(np.linalg.norm(s.velocity), 0.8) for f in frames for s in f)
    assert len(list((out / "labels").glob("*.png"))) == 10
    share = read_coverage(out)
    assert f"2 movers (movers.json, labels/) cover {100 * np.median(share):.1f} %" in result.stdout

    out = tmp_path / "crossing"
    result = invoke("synth", out, *size, "--preset", "mover_crossing")
    assert result.exit_code == 0, result.output
    assert read_labels(out, 5).mean() > 0.2  # half-way round the box crosses close in front

    assert_failed(invoke("synth", tmp_path / "x", *size, "--preset", "nope"), "nope")
    result = invoke("synth", tmp_path / "x", *size, "--movers", 80, "--mover-speed", 1)
    assert_failed(result, "could not place 80 movers")
    assert not (tmp_path / "x").exists()


def test_synth_rejects_a_bad_config(tmp_path: Path) -> None:
    result = invoke("synth", tmp_path / "x", "--trajectory", "loop", "--turns", -1)
    assert_failed(result, "turns")
    assert not (tmp_path / "x").exists()


def test_synth_is_deterministic(tmp_path: Path) -> None:
    args = ("--frames", 2, "--width", 64, "--height", 48, "--seed", 7)
    assert invoke("synth", tmp_path / "a", *args).exit_code == 0
    assert invoke("synth", tmp_path / "b", *args).exit_code == 0
    for side in ("left", "right"):
        for name in ("000000.png", "000001.png"):
            a = (tmp_path / "a" / side / name).read_bytes()
            assert a == (tmp_path / "b" / side / name).read_bytes()


def test_synth_kitti00_street(
    tmp_path: Path, kitti00_gt: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "street"
    args = ("--preset", "kitti00", "--frames", "100:103", "--width", 310, "--height", 94)
    monkeypatch.delenv("VSLAM_KITTI00_POSES", raising=False)
    assert_failed(invoke("synth", out, *args), "--poses FILE", "VSLAM_KITTI00_POSES=FILE")
    assert not out.exists()
    result = invoke("synth", out, *args, "--poses", kitti00_gt / "KITTI_00_gt.txt")
    assert result.exit_code == 0, result.output
    assert "wrote 3 stereo frames (310x94)" in result.stdout
    seq = open_sequence(out)
    assert len(seq) == 3 and seq.groundtruth is not None
    gt = read_kitti(kitti00_gt / "KITTI_00_gt.txt")[100:103]
    assert np.allclose(seq.groundtruth, gt, atol=1e-6)
    assert seq.camera.baseline == pytest.approx(0.5372)
    assert seq.frame(2).left.shape == (94, 310) and seq.frame(2).left.std() > 20
    # the same street along an explicit poses file, and bad frame ranges
    poses = tmp_path / "poses.txt"
    poses.write_text("".join((kitti00_gt / "KITTI_00_gt.txt").read_text().splitlines(True)[:50]))
    result = invoke("synth", tmp_path / "p", "--poses", poses, "--frames", "48:52")
    assert_failed(result, "50 poses", "48..51")
    assert not (tmp_path / "p").exists()
    assert_failed(invoke("synth", tmp_path / "q", "--frames", "5:x"), "--frames", "5:x")
    assert_failed(invoke("synth", tmp_path / "q", "--frames", "3:5"), "needs poses")
    missing = invoke("synth", tmp_path / "q", "--poses", tmp_path / "none.txt")
    assert_failed(missing, "cannot read the poses")


# ----------------------------------------------------------------------------- run
def test_run_writes_every_output(run_out: Path, seq_dir: Path) -> None:
    for name in OUTPUT_FILES:
        assert (run_out / name).is_file(), name
    assert not list(run_out.glob(".*"))  # no temporary files left behind
    summary = load_summary(run_out)
    for key in ("frames", "keyframes", "landmarks", "lost_frames", "fps", "evaluation"):
        assert key in summary, key
    assert summary["complete"] is True
    assert summary["frames"] == RENDER.num_frames
    assert 2 <= summary["keyframes"] < summary["frames"]
    assert summary["landmarks"] > 100
    assert summary["lost_frames"] == []
    assert summary["fps"] > 0
    # Two rates, honestly named: the run's (until the map is final) is the one `fps` reports,
    # and tracking (until the last frame's pose) is at least as fast; the back end's lag
    # beside them.
    assert summary["run_fps"] == summary["fps"]
    assert summary["tracking_fps"] >= summary["run_fps"] > 0
    assert summary["realtime"]["backend_lag_keyframes"]["max"] >= 0
    assert summary["layout"] == "folder" and summary["preset"] == "synthetic"
    assert summary["backend"] is True
    assert summary["realtime"]["backend_mode"] == "parallel"  # the CLI's default
    assert summary["realtime"]["backend_restarts"] == 0
    assert summary["realtime"]["latency_ms"]["p95"] > 0
    calibration = summary["stereo_calibration"]  # a rendered rig: exact, nothing to correct
    assert calibration["enabled"] is True and abs(calibration["disparity_offset_px"]) < 0.2
    rmse = summary["evaluation"]["ate"]["rmse_m"]
    assert 0 <= rmse <= ATE_TOL_M

    traj = read_tum(run_out / "trajectory_tum.txt")
    assert traj.poses.shape == (summary["frames"], 4, 4)
    np.testing.assert_allclose(traj.timestamps, open_sequence(seq_dir).timestamps, atol=1e-9)
    kitti = read_kitti(run_out / "trajectory_kitti.txt")
    np.testing.assert_allclose(kitti, traj.poses, atol=1e-6)
    keyframes = read_tum(run_out / "keyframes_tum.txt")
    assert keyframes.poses.shape == (summary["keyframes"], 4, 4)
    assert set(np.round(keyframes.timestamps, 6)) <= set(np.round(traj.timestamps, 6))

    points, colors = read_ply(run_out / "map.ply")
    assert 100 < points.shape[0] <= summary["landmarks"]
    assert points.shape[1] == 3 and np.isfinite(points).all()
    assert colors is not None and colors.shape == points.shape and colors.dtype == np.uint8
    assert np.array_equal(colors[:, 0], colors[:, 1]) and np.array_equal(colors[:, 0], colors[:, 2])
    assert len(np.unique(colors[:, 0])) > 10  # real grey levels, not a constant fill


def test_run_with_the_sync_backend(run_out: Path, seq_dir: Path, tmp_path: Path) -> None:
    """--sync-backend maps every keyframe before the next frame: the same map, deterministic."""
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        result = invoke("run", seq_dir, "--out", out, "--no-progress", "--sync-backend")
        assert result.exit_code == 0, result.output
    a, b = (load_summary(out) for out in outs)
    assert a["realtime"]["backend_mode"] == "sync"
    assert a["realtime"]["backend_lag_keyframes"]["max"] == 0
    assert a["realtime"]["backend_updates"] == a["keyframes"]
    np.testing.assert_array_equal(
        read_tum(outs[0] / "trajectory_tum.txt").poses,
        read_tum(outs[1] / "trajectory_tum.txt").poses,
    )
    parallel = load_summary(run_out)["evaluation"]["ate"]["rmse_m"]
    assert a["evaluation"]["ate"]["rmse_m"] <= ATE_TOL_M and parallel <= ATE_TOL_M


def test_run_without_backend(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "vo"
    result = invoke("run", seq_dir, "--out", out, "--no-progress", "--no-backend")
    assert result.exit_code == 0, result.output
    summary = load_summary(out)
    assert summary["backend"] is False
    assert summary["frames"] == RENDER.num_frames
    assert summary["lost_frames"] == []
    assert summary["evaluation"]["ate"]["rmse_m"] <= 2 * ATE_TOL_M
    assert read_tum(out / "trajectory_tum.txt").poses.shape == (RENDER.num_frames, 4, 4)
    points, _ = read_ply(out / "map.ply")
    assert points.shape[0] > 100


def test_run_max_frames(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "five"
    result = invoke("run", seq_dir, "--out", out, "--no-progress", "--max-frames", 5, "--no-report")
    assert result.exit_code == 0, result.output
    # --no-report: every output but the report
    assert (out / "summary.json").is_file() and (out / "map.npz").is_file()
    assert not list(out.glob("report*"))
    assert "5 frames" in result.stderr
    assert read_tum(out / "trajectory_tum.txt").poses.shape == (5, 4, 4)
    assert read_kitti(out / "trajectory_kitti.txt").shape == (5, 4, 4)
    summary = load_summary(out)
    assert summary["frames"] == 5
    assert summary["evaluation"] is not None  # ground truth truncated with the frames


def test_run_explicit_preset(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "default"
    args = ("--out", out, "--no-progress", "--max-frames", 8, "--preset", "default")
    result = invoke("run", seq_dir, *args)
    assert result.exit_code == 0, result.output
    assert load_summary(out)["preset"] == "default"


def _garbage_mid_left(seq: Path) -> str:
    path = seq / "left" / "000012.png"
    path.write_bytes(b"this is not a png file\x00\xff" * 8)
    return str(path)


def _truncated_mid_right(seq: Path) -> str:
    path = seq / "right" / "000020.png"
    path.write_bytes(path.read_bytes()[:1500])
    return str(path)


def _wrong_size_mid(seq: Path) -> str:
    path = seq / "left" / "000007.png"
    shutil.copy(seq.parent / "tiny.png", path)
    return str(path)


def _missing_calib(seq: Path) -> str:
    (seq / "calib.yaml").unlink()
    return "unrecognised sequence layout"


def _broken_calib(seq: Path) -> str:
    (seq / "calib.yaml").write_text("fx: 225.0\nfy: [\n")
    return "calib.yaml"


def _missing_right_image(seq: Path) -> str:
    (seq / "right" / "000003.png").unlink()
    return "count mismatch"


CORRUPTIONS = {
    "garbage-png-mid-sequence": _garbage_mid_left,
    "truncated-png-mid-sequence": _truncated_mid_right,
    "wrong-size-png-mid-sequence": _wrong_size_mid,
    "missing-calib": _missing_calib,
    "broken-calib": _broken_calib,
    "missing-right-image": _missing_right_image,
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_run_on_a_corrupt_sequence_fails_cleanly(
    corruption: str, seq_dir: Path, tmp_path: Path
) -> None:
    cv2.imwrite(str(tmp_path / "tiny.png"), np.zeros((24, 32), np.uint8))
    seq = corrupt_copy(seq_dir, tmp_path / "seq")
    problem = CORRUPTIONS[corruption](seq)
    out = tmp_path / "out"
    result = invoke("run", seq, "--out", out, "--no-progress")
    assert_failed(result, problem)
    assert result.exit_code == 2
    if "mid-sequence" in corruption:  # opened fine, failed while running
        assert "frames, preset synthetic" in result.stderr
        assert "no results written" in result.stderr
    assert not out.exists() or not any(out.iterdir()), "a failed run wrote outputs"


@pytest.mark.parametrize("kind", ["missing", "empty", "file"])
def test_run_on_a_non_sequence_fails_cleanly(kind: str, tmp_path: Path) -> None:
    target = tmp_path / "input"
    expected = {
        "missing": "does not exist",
        "empty": "unrecognised sequence layout",
        "file": "is a file",
    }[kind]
    if kind == "empty":
        target.mkdir()
    elif kind == "file":
        target.write_text("hello\n")
    out = tmp_path / "out"
    result = invoke("run", target, "--out", out, "--no-progress")
    assert_failed(result, expected, str(target))
    assert not out.exists()


def test_run_unknown_preset_fails_cleanly(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = invoke("run", seq_dir, "--out", out, "--preset", "bogus", "--no-progress")
    assert_failed(result, "bogus")
    assert not out.exists()


# ----------------------------------------------------------------------------- eval
def test_eval_prints_ate(run_out: Path, seq_dir: Path) -> None:
    result = invoke("eval", run_out / "trajectory_tum.txt", seq_dir / "groundtruth.txt")
    assert result.exit_code == 0, result.output
    assert "ATE RMSE" in result.stdout
    assert f"poses {RENDER.num_frames}" in result.stdout
    assert "align se3" in result.stdout


def test_eval_json_matches_the_run_summary(run_out: Path, seq_dir: Path) -> None:
    args = ("eval", run_out / "trajectory_tum.txt", seq_dir / "groundtruth.txt", "--json")
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    assert metrics["num_poses"] == RENDER.num_frames
    expected = load_summary(run_out)["evaluation"]["ate"]["rmse_m"]
    assert metrics["ate"]["rmse_m"] == pytest.approx(expected, abs=1e-9)


def test_eval_kitti_format_matches_tum(run_out: Path, seq_dir: Path) -> None:
    """KITTI files have no timestamps: poses are matched by order, giving the same ATE."""
    gt = seq_dir / "groundtruth.txt"
    tum = json.loads(invoke("eval", run_out / "trajectory_tum.txt", gt, "--json").stdout)
    result = invoke("eval", run_out / "trajectory_kitti.txt", gt, "--json")
    assert result.exit_code == 0, result.output
    kitti = json.loads(result.stdout)
    assert kitti["num_poses"] == tum["num_poses"]
    assert kitti["ate"]["rmse_m"] == pytest.approx(tum["ate"]["rmse_m"], abs=1e-6)


def test_eval_keyframes_against_full_ground_truth(run_out: Path, seq_dir: Path) -> None:
    """Timestamps associate the keyframe subset with the matching ground-truth poses."""
    args = ("eval", run_out / "keyframes_tum.txt", seq_dir / "groundtruth.txt", "--json")
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    assert metrics["num_poses"] == load_summary(run_out)["keyframes"]
    assert metrics["ate"]["rmse_m"] <= ATE_TOL_M


def test_eval_sim3(run_out: Path, seq_dir: Path) -> None:
    est, gt = run_out / "trajectory_tum.txt", seq_dir / "groundtruth.txt"
    result = invoke("eval", est, gt, "--align", "sim3", "--json")
    assert result.exit_code == 0, result.output
    sim3 = json.loads(result.stdout)
    se3 = json.loads(invoke("eval", est, gt, "--json").stdout)
    assert sim3["ate"]["scale"] == pytest.approx(1.0, abs=0.02)  # stereo: metric scale
    assert sim3["ate"]["rmse_m"] <= se3["ate"]["rmse_m"] + 1e-12  # one more degree of freedom
    text = invoke("eval", est, gt, "--align", "sim3")
    assert text.exit_code == 0 and "align sim3" in text.stdout


def test_eval_identical_trajectories_is_zero(seq_dir: Path) -> None:
    gt = seq_dir / "groundtruth.txt"
    result = invoke("eval", gt, gt, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["ate"]["rmse_m"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    ("kind", "content"),
    [
        ("binary", b"\x89\xff\xfe\x00garbage\n" * 10),
        ("text", b"hello world\nthis is not a trajectory\n"),
        ("bad-number", b"0.0 1 2 3 0 0 0 one\n0.1 1 2 3 0 0 0 1\n"),
        ("empty", b""),
    ],
)
def test_eval_garbage_estimate_fails_cleanly(
    kind: str, content: bytes, tmp_path: Path, seq_dir: Path
) -> None:
    bad = tmp_path / f"{kind}.txt"
    bad.write_bytes(content)
    result = invoke("eval", bad, seq_dir / "groundtruth.txt")
    assert_failed(result)


def test_eval_missing_file_and_bad_align(tmp_path: Path, seq_dir: Path) -> None:
    gt = seq_dir / "groundtruth.txt"
    assert_failed(invoke("eval", tmp_path / "nope.txt", gt), "nope.txt", "no such file")
    assert_failed(invoke("eval", gt, gt, "--align", "affine"), "--align", "affine")


def test_run_writes_a_report(run_out: Path) -> None:
    """report.html and its pictures: the trajectory against the ground truth from above, the
    error over time, the stages and the timeline with the keyframes, each decoded and looked
    at."""
    assert_picture(run_out / "report_trajectory.png", "estimate", "groundtruth", "keyframe")
    assert_picture(run_out / "report_errors.png", "estimate", "keyframe")
    assert_picture(run_out / "report_stages.png", "estimate", min_pixels=500)
    assert_picture(run_out / "report_timeline.png", "estimate", "keyframe")
    page = (run_out / "report.html").read_text()
    rmse = load_summary(run_out)["evaluation"]["ate"]["rmse_m"]
    assert f"RMSE {1e3 * rmse:.3f} mm" in page and 'src="report_errors.png"' in page


def test_eval_plot_in_millimetres(run_out: Path, seq_dir: Path, tmp_path: Path) -> None:
    est, gt = run_out / "trajectory_tum.txt", seq_dir / "groundtruth.txt"
    result = invoke("eval", est, gt, "--plot", tmp_path / "plots")
    assert result.exit_code == 0, result.output
    rmse = json.loads(invoke("eval", est, gt, "--json").stdout)["ate"]["rmse_m"]
    assert f"ATE RMSE {1e3 * rmse:.3f} mm" in result.stdout  # to the micrometre
    assert_picture(tmp_path / "plots" / "report_trajectory.png", "estimate", "groundtruth")
    assert_picture(tmp_path / "plots" / "report_errors.png", "estimate", "keyframe")
    assert "report_errors.png" in (tmp_path / "plots" / "report.html").read_text()


def _write_euroc_cams(root: Path, body_from_cam0: np.ndarray) -> Path:
    """mav0/cam0 and cam1 sensor.yaml (RENDER's camera, no distortion, cam1 11 cm right of
    cam0, as EuRoC writes them: `%YAML:1.0`, T_BS as an opencv-matrix-like mapping)."""
    cam1 = body_from_cam0.copy()
    cam1[:3, 3] += body_from_cam0[:3, 0] * 0.11
    fx = RENDER.width * 0.8
    for name, T in (("cam0", body_from_cam0), ("cam1", cam1)):
        folder = root / "mav0" / name
        folder.mkdir(parents=True)
        numbers = ", ".join(f"{v:.12f}" for v in T.reshape(-1))
        (folder / "sensor.yaml").write_text(
            "%YAML:1.0\nsensor_type: camera\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{numbers}]\n"
            f"resolution: [{RENDER.width}, {RENDER.height}]\ncamera_model: pinhole\n"
            f"intrinsics: [{fx}, {fx}, {RENDER.width / 2}, {RENDER.height / 2}]\n"
            "distortion_model: radial-tangential\ndistortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n"
        )
    return root


def test_eval_against_body_ground_truth(run_out: Path, seq_dir: Path, tmp_path: Path) -> None:
    """Ground truth of a body with the camera at T_BS (EuRoC's IMU): --gt-frame body --t-bs,
    from 16 numbers, a EuRoC cam0 sensor.yaml or the dataset folder, scores as the camera's."""
    from scipy.spatial.transform import Rotation

    est, gt_file = run_out / "trajectory_tum.txt", seq_dir / "groundtruth.txt"
    cam = read_tum(gt_file)
    body_from_cam = np.eye(4)
    body_from_cam[:3, :3] = Rotation.from_euler("xyz", [80, -5, 95], degrees=True).as_matrix()
    body_from_cam[:3, 3] = [0.3, -0.2, 0.1]
    body = tmp_path / "body.txt"
    write_tum(body, cam.poses @ np.linalg.inv(body_from_cam), cam.timestamps)
    (tmp_path / "T_BS.txt").write_text(" ".join(f"{v:.15g}" for v in body_from_cam.ravel()))
    euroc = _write_euroc_cams(tmp_path / "euroc", body_from_cam)
    want = json.loads(invoke("eval", est, gt_file, "--json").stdout)["ate"]["rmse_m"]
    raw = json.loads(invoke("eval", est, body, "--json").stdout)["ate"]["rmse_m"]
    assert raw > 10 * want  # the body is not where the camera is
    for t_bs in (tmp_path / "T_BS.txt", euroc / "mav0" / "cam0" / "sensor.yaml", euroc):
        result = invoke("eval", est, body, "--gt-frame", "body", "--t-bs", t_bs, "--json")
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout)["ate"]["rmse_m"] == pytest.approx(want, abs=2e-5)
    assert_failed(invoke("eval", est, body, "--gt-frame", "body"), "--t-bs")
    (tmp_path / "short.txt").write_text("1 2 3 4 5")
    args = ("eval", est, body, "--gt-frame", "body", "--t-bs", tmp_path / "short.txt")
    assert_failed(invoke(*args), "short.txt", "16 numbers")


# ----------------------------------------------------------------------------- demo
def test_demo_on_a_given_sequence(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = invoke("demo", "--out", out, "--sequence", seq_dir)
    assert result.exit_code == 0, result.output
    assert "ATE RMSE" in result.stdout
    for name in OUTPUT_FILES:
        assert (out / name).is_file(), name
    assert load_summary(out)["evaluation"]["ate"]["rmse_m"] <= ATE_TOL_M


def test_demo_default_sample(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`vslam demo` renders its sample into the cache on first use (the package ships no
    images) and reuses it after: the same files as the checkout's copy."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("VSLAM_CACHE_DIR", str(cache))
    out = tmp_path / "demo"
    result = invoke("demo", "--out", out)
    assert result.exit_code == 0, result.output
    summary = load_summary(out)
    assert summary["frames"] == len(open_sequence(SAMPLE))
    assert summary["lost_frames"] == []
    assert summary["evaluation"]["ate"]["rmse_m"] < 0.02
    # docs/file-formats.md's schema describes what is written
    schema = json.loads((REPO_ROOT / "docs" / "schemas" / "summary.schema.json").read_text())
    jsonschema.validate(summary, schema)
    (rendered,) = (cache / "samples").iterdir()
    assert summary["sequence"] == str(rendered.resolve())

    def data_files(root: Path) -> list[Path]:  # README.md describes; the data must be equal
        return sorted(
            p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name != "README.md"
        )

    files = data_files(SAMPLE)
    assert files == data_files(rendered)
    for name in files:
        assert (rendered / name).read_bytes() == (SAMPLE / name).read_bytes(), name


def test_demo_says_where_to_put_the_sample_when_the_cache_is_read_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("VSLAM_CACHE_DIR", str(blocker / "cache"))
    result = invoke("demo", "--out", tmp_path / "demo")
    assert_failed(result, "set VSLAM_CACHE_DIR to a writable folder")


def test_demo_missing_sequence_fails_cleanly(tmp_path: Path) -> None:
    result = invoke("demo", "--out", tmp_path / "o", "--sequence", tmp_path / "none")
    assert_failed(result, "does not exist")


# ----------------------------------------------------------------------------- variant
def test_variant_there_and_back_and_blackout(tmp_path: Path) -> None:
    out = tmp_path / "tab"
    result = invoke("variant", SAMPLE, out, "--there-and-back", "--step", 4, "--seed", 1)
    assert result.exit_code == 0, result.output
    assert f"50 stereo frames to {out}/" in result.stdout  # step 4: 40 + 10 frames
    seq = open_sequence(out)
    meta = json.loads((out / "variant.json").read_text())
    assert len(seq) == 50 and meta["source_index"][-1] == 0 and sum(meta["is_return"]) == 10
    assert seq.groundtruth is not None
    assert np.allclose(seq.groundtruth[-1], open_sequence(SAMPLE).groundtruth[0], atol=1e-6)

    result = invoke("variant", SAMPLE, out, "--blackout", "12:3")
    assert_failed(result, "--overwrite")
    result = invoke("variant", SAMPLE, out, "--blackout", "12:3", "--overwrite")
    assert result.exit_code == 0, result.output
    seq = open_sequence(out)
    assert len(seq) == 40 and not seq.frame(14).left.any() and seq.frame(15).left.any()


def test_variant_disparity_offset(tmp_path: Path) -> None:
    out = tmp_path / "off"
    result = invoke("variant", SAMPLE, out, "--disparity-offset", "-1")
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "variant.json").read_text())
    assert meta["kind"] == "disparity_offset" and meta["pixels"] == -1.0
    assert len(open_sequence(out)) == 40


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        ((), "exactly one of"),
        (("--there-and-back", "--blackout", "3"), "exactly one of"),
        (("--blackout", "3", "--disparity-offset", "1"), "exactly one of"),
        (("--disparity-offset", "0"), "0 pixels"),
        (("--blackout", "x:2"), "START:COUNT"),
        (("--blackout", "38:5"), "does not fit"),
    ],
)
def test_variant_bad_arguments_fail_cleanly(tmp_path: Path, args: tuple, fragment: str) -> None:
    result = invoke("variant", SAMPLE, tmp_path / "v", *args)
    assert_failed(result, fragment)
    assert not (tmp_path / "v").exists()


def test_variant_of_a_missing_sequence_fails_cleanly(tmp_path: Path) -> None:
    result = invoke("variant", tmp_path / "nothing", tmp_path / "v", "--there-and-back")
    assert_failed(result, "nothing")
    assert not (tmp_path / "v").exists()


# ----------------------------------------------------------------------------- real data
@pytest.mark.data
def test_run_kitti_seq_a(kitti_seq_a: Path, tmp_path: Path) -> None:
    out = tmp_path / "kitti"
    result = invoke("run", kitti_seq_a, "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    assert "kitti layout" in result.stderr and "preset kitti" in result.stderr
    summary = load_summary(out)
    assert summary["layout"] == "kitti" and summary["preset"] == "kitti"
    assert summary["frames"] == 51
    assert summary["lost_frames"] == []
    rmse = summary["evaluation"]["ate"]["rmse_m"]
    assert rmse <= KITTI_ATE_TOL_M, f"ATE RMSE {rmse:.3f} m > {KITTI_ATE_TOL_M} m"
    assert read_tum(out / "trajectory_tum.txt").poses.shape == (51, 4, 4)
    points, colors = read_ply(out / "map.ply")
    assert points.shape[0] > 100 and colors is not None


def test_run_on_a_sequence_whose_image_folders_are_links(tmp_path: Path) -> None:
    """The left and right folders are symbolic links to folders elsewhere (as datasets kept on
    another disk often are): the run writes everything, and the map names its keyframes'
    images inside the sequence folder, as COLMAP looks them up (it crashed after the last
    frame with "... is not in the subpath of ...", nothing written)."""
    from vslam.mapio import load_map

    store, seq = tmp_path / "store", tmp_path / "seq"
    store.mkdir()
    seq.mkdir()
    for side in ("left", "right"):
        shutil.copytree(SAMPLE / side, store / side)
        (seq / side).symlink_to(store / side, target_is_directory=True)
    for name in ("calib.yaml", "times.txt", "groundtruth.txt"):
        if (SAMPLE / name).exists():
            shutil.copy(SAMPLE / name, seq / name)
    out = tmp_path / "out"
    result = invoke("run", seq, "--out", out, "--no-progress", "--max-frames", 12, "--sync-backend")
    assert result.exit_code == 0, result.output
    names = load_map(out / "map.npz").image_names
    assert names and all(n.startswith("left/") and n.endswith(".png") for n in names), names


def test_version_prints_the_installed_version() -> None:
    from importlib.metadata import version

    result = invoke("--version")
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == f"vslam {version('vslam')}"
