"""SfM camera options and mappers (`vslam sfm --mapper/--camera-params/--camera-file/--intrinsics`)
on fountain-P11 of the Strecha benchmark, measured against its ground-truth cameras.

Known intrinsics kept fixed must come out exactly as given; refined they move a little; the
global mapper (GLOMAP) must register every image; both stay within a loose accuracy bound. Bad
camera options must fail before any work with a message naming the value.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_data
from typer.testing import CliRunner

from vslam.cli import app
from vslam.eval.sfm_gt import model_accuracy, read_strecha_cameras
from vslam.export.colmap_adapter import read_model
from vslam.io.intrinsics import IntrinsicsError, parse_camera_params, read_k_file
from vslam.sfm import SfmError, run_sfm
from vslam.synthetic.render import RenderConfig, write_sequence

log = logging.getLogger(__name__)

MAX_IMAGE_SIZE = 480  # px: about 12 s per fountain-P11 run on 2 cores
MAX_MEAN_ERROR_PCT = 0.1  # mean camera-centre error, % of the scene extent (measured ~0.02 %)
MAX_REFINED_CHANGE = 0.02  # refined focal lengths stay within 2 % of the given ones

runner = CliRunner()


def invoke(*args: str | Path):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def load_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def fountain() -> Path:
    return require_data("strecha/fountain-P11")


@pytest.fixture(scope="module")
def fountain_k(fountain: Path) -> list[float]:
    """Ground-truth (fx, fy, cx, cy) of fountain-P11 (one camera for all 11 images)."""
    K = read_strecha_cameras(fountain / "gt_cameras").K[0]
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def _accuracy(out: Path, fountain: Path) -> float:
    acc = model_accuracy(out / "sparse" / "0", read_strecha_cameras(fountain / "gt_cameras"))
    assert len(acc.names) == 11
    log.info("fountain-P11 %s: %s", out.name, acc.as_dict())
    return acc.mean_error_pct


@pytest.mark.data
@pytest.mark.slow
def test_global_mapper_with_fixed_known_intrinsics(
    fountain: Path, fountain_k: list[float], tmp_path: Path
) -> None:
    """`--mapper global --camera-params fx,fy,cx,cy`: every image, the params exactly kept."""
    out = tmp_path / "global"
    text = ",".join(repr(v) for v in fountain_k)
    res = invoke(
        "sfm", fountain / "images", "--out", out, "--no-progress", "--matching", "exhaustive",
        "--mapper", "global", "--camera-params", text, "--max-image-size", MAX_IMAGE_SIZE,
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "global mapper; 1 camera(s) (single), PINHOLE, intrinsics fixed" in res.stdout
    summary = load_summary(out)
    assert summary["registered_images"] == summary["total_images"] == 11
    assert summary["mapper"] == "global" and summary["timings_s"]["map"] > 0
    camera = summary["camera"]
    assert camera["mode_requested"] == "auto" and camera["mode"] == "single"
    assert camera["num_cameras"] == 1 and camera["model"] == "PINHOLE"
    assert camera["source"] == "known" and camera["intrinsics"] == "fixed"
    assert camera["given_params"] == fountain_k
    assert camera["final_params"] == [fountain_k]  # exactly: no bundle adjustment touched them
    assert summary["cameras"][0]["params"] == fountain_k
    assert _accuracy(out, fountain) < MAX_MEAN_ERROR_PCT


@pytest.mark.data
@pytest.mark.slow
def test_incremental_mapper_refines_known_intrinsics(
    fountain: Path, fountain_k: list[float], tmp_path: Path
) -> None:
    """`--camera-file K.txt --intrinsics refine`: the focal lengths move a little."""
    k_file = tmp_path / "K.txt"
    lines = (fountain / "gt_cameras" / "0000.jpg.camera").read_text().splitlines()[:3]
    k_file.write_text("# fountain-P11 ground truth\n" + "\n".join(lines) + "\n")
    out = tmp_path / "refine"
    res = invoke(
        "sfm", fountain / "images", "--out", out, "--no-progress", "--matching", "exhaustive",
        "--mapper", "incremental", "--camera-file", k_file, "--intrinsics", "refine",
        "--max-image-size", MAX_IMAGE_SIZE,
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = load_summary(out)
    assert summary["registered_images"] == 11 and summary["mapper"] == "incremental"
    camera = summary["camera"]
    assert camera["source"] == "known" and camera["intrinsics"] == "refined"
    assert camera["given_params"] == fountain_k
    final = np.array(camera["final_params"][0])
    given = np.array(fountain_k)
    assert not np.array_equal(final[:2], given[:2])  # refined ...
    np.testing.assert_allclose(final[:2], given[:2], rtol=MAX_REFINED_CHANGE)  # ... a little
    np.testing.assert_array_equal(final[2:], given[2:])  # the principal point is kept
    assert _accuracy(out, fountain) < MAX_MEAN_ERROR_PCT


@pytest.mark.data
@pytest.mark.slow
def test_global_mapper_repeats_with_one_thread(fountain: Path, tmp_path: Path) -> None:
    """Seeded: two single-threaded global runs give the same cameras, bit for bit."""
    runs = []
    for i in range(2):
        summary = run_sfm(
            fountain / "images",
            tmp_path / str(i),
            mapper="global",
            max_image_size=320,
            num_threads=1,
            seed=7,
        )
        assert summary["registered_images"] == 11
        model = read_model(tmp_path / str(i) / "sparse" / "0")
        runs.append((model.image_names, model.world_from_cam, summary["camera"]["final_params"]))
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]


# ----------------------------------------------------------------------------- camera modes
@pytest.fixture(scope="module")
def frame(tmp_path_factory: pytest.TempPathFactory) -> Path:
    seq = write_sequence(
        RenderConfig(num_frames=1).resized(320, 240), tmp_path_factory.mktemp("cam") / "one"
    )
    return seq / "left" / "000000.png"


@pytest.fixture
def mixed_sizes(frame: Path, tmp_path: Path) -> Path:
    """Two 320x240 images and one 160x120: two cameras."""
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        shutil.copy(frame, images / f"big_{i}.png")
    cv2.imwrite(str(images / "small.png"), cv2.resize(cv2.imread(str(frame)), (160, 120)))
    return images


def test_auto_mode_gives_one_camera_per_group(mixed_sizes: Path, tmp_path: Path) -> None:
    summary = run_sfm(mixed_sizes, tmp_path / "out")
    camera = summary["camera"]
    assert camera["mode_requested"] == "auto" and camera["mode"] == "per_group"
    assert camera["num_cameras"] == 2 and camera["source"] == "estimated"
    assert camera["groups"] == [
        {"images": 2, "camera": "320x240"},
        {"images": 1, "camera": "160x120"},
    ]
    assert "differs" not in summary["unregistered_reasons"].get("small.png", "")  # not skipped
    per_image = run_sfm(mixed_sizes, tmp_path / "out2", camera_mode="per_image")["camera"]
    assert per_image["mode"] == "per_image" and per_image["num_cameras"] == 3


def test_bad_camera_params_fail_precisely(mixed_sizes: Path, frame: Path, tmp_path: Path) -> None:
    same = tmp_path / "same"
    same.mkdir()
    for i in range(2):
        shutil.copy(frame, same / f"{i}.png")
    good = (300.0, 300.0, 160.0, 120.0)
    cases = [
        ({"camera_params": (float("nan"), 300.0, 160.0, 120.0)}, "must be finite"),
        ({"camera_params": (0.0, 300.0, 160.0, 120.0)}, "fx=0"),
        ({"camera_params": (300.0, 300.0, 160.0)}, "4 numbers"),
        ({"camera_params": (300.0, 300.0, 400.0, 120.0)}, "outside the 320x240 image"),
        ({"camera_params": good, "camera_mode": "per_image"}, "'per_image'"),
        ({"camera_params": good, "camera_model": "SIMPLE_RADIAL", "intrinsics": "refine"}, None),
        ({"camera_params": (300.0, 301.0, 160.0, 120.0), "camera_model": "SIMPLE_RADIAL"},
         "fx=300 != fy=301"),
        ({"camera_params": good, "camera_model": "FISHEYE"}, "need one of the models"),
        ({"intrinsics": "fixed"}, "none were given"),
        ({"camera_params": good, "intrinsics": "loose"}, "intrinsics must be one of"),
        ({"mapper": "magic"}, "mapper must be one of"),
    ]  # fmt: skip
    for kwargs, fragment in cases:
        if fragment is None:  # a valid combination: SIMPLE_RADIAL from fx == fy, k = 0
            summary = run_sfm(same, tmp_path / "ok", max_image_size=200, **kwargs)
            assert summary["camera"]["given_params"] == list(good)
            assert summary["camera"]["intrinsics"] == "refined"
            continue
        with pytest.raises(SfmError, match=fragment.replace("(", r"\(")):
            run_sfm(same, tmp_path / "bad", **kwargs)
        assert not (tmp_path / "bad").exists()  # refused before any work
    with pytest.raises(SfmError, match=r"come from 2 cameras \(2 x 320x240; 1 x 160x120\)"):
        run_sfm(mixed_sizes, tmp_path / "bad", camera_params=good)


def test_k_file_and_params_parsing(tmp_path: Path) -> None:
    assert parse_camera_params(" 500, 510.5,320,240 ") == (500.0, 510.5, 320.0, 240.0)
    k = tmp_path / "K.txt"
    k.write_text("500 0 320\n0 510 240\n\n0 0 1\n")
    assert read_k_file(k) == (500.0, 510.0, 320.0, 240.0)
    for text, fragment in [
        ("500 0 320\n0 510 240\n", "found 2 rows"),
        ("500 2 320\n0 510 240\n0 0 1\n", "skew 2"),
        ("500 0 320\n0 510 240\n0 0 2\n", "must be [[fx, 0, cx]"),
        ("500 0 320\n0 x 240\n0 0 1\n", "3 rows of 3 numbers"),
        ("-5 0 320\n0 510 240\n0 0 1\n", "fx=-5"),
    ]:
        k.write_text(text)
        with pytest.raises(IntrinsicsError, match=fragment.replace("[", r"\[")):
            read_k_file(k)
    with pytest.raises(IntrinsicsError, match="cannot read"):
        read_k_file(tmp_path / "missing.txt")
    with pytest.raises(IntrinsicsError, match="4 numbers"):
        parse_camera_params("500,510,320")
    with pytest.raises(IntrinsicsError, match="4 numbers"):
        parse_camera_params("fx,fy,cx,cy")


def test_cli_camera_options_fail_cleanly(frame: Path, tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        shutil.copy(frame, images / f"{i}.png")
    k = tmp_path / "K.txt"
    k.write_text("300 0 160\n0 300 120\n0 0 1\n")
    cases = [
        (["--camera-params", "300,300,160"], "--camera-params: camera params must be 4 numbers"),
        (["--camera-params", "300,300,1600,120"], "outside the 320x240 image"),
        (["--camera-file", tmp_path / "nope.txt"], "--camera-file:"),
        (["--camera-file", k, "--camera-params", "1,1,1,1"], "not both"),
        (["--intrinsics", "refine"], "intrinsics 'refine' applies to known camera params"),
        (["--camera-file", k, "--intrinsics", "loose"], "intrinsics must be one of"),
        (["--mapper", "magic"], "mapper must be one of ['incremental', 'global']"),
        (["--camera-file", k, "--camera-mode", "per_image"], "'per_image'"),
    ]
    for args, fragment in cases:
        res = invoke("sfm", images, "--out", tmp_path / "out", "--no-progress", *args)
        assert res.exit_code == 2, res.output
        assert "error:" in res.stderr and fragment in res.stderr, res.stderr
        assert "Traceback" not in res.output
