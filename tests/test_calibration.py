"""Range checks of stereo calibrations at the door (`check_stereo_calibration`).

The same check runs when a sequence is opened (KITTI calib.txt, folder calib.yaml, EuRoC
sensor.yaml after rectification), so `vslam run`, a job upload and `POST /v1/sessions` all reject
an absurd calibration with a message naming the field (the service side is in
tests/test_service_input.py). Real calibrations still pass.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import REPO_ROOT, require_data
from sequence_helpers import vslam_run, write_kitti_with_fx

from vslam.geometry.camera import CalibrationError, check_stereo_calibration
from vslam.io import SequenceError, open_sequence
from vslam.io.base import make_stereo_camera

KITTI = {"fx": 707.0912, "fy": 707.0912, "cx": 601.8873, "cy": 183.1104, "baseline": 0.5372}
KITTI_SIZE = {"width": 1226, "height": 370}
#: The EuRoC MAV dataset's cam0 (MH_01 sensor.yaml) and its 11 cm stereo baseline.
EUROC = {"fx": 458.654, "fy": 457.296, "cx": 367.215, "cy": 248.375, "baseline": 0.110}
EUROC_SIZE = {"width": 752, "height": 480}
SAMPLE = REPO_ROOT / "sample_sequences" / "synthetic_circle"

#: (field, value, words in the message): the values issue 17 found accepted, and their kin.
ABSURD: list[tuple[str, float, str]] = [
    ("fx", 1e300, "fx = 1e+300 px is outside 0.1 to 100 times the larger image side"),
    ("fx", 5e-324, "fx = 5e-324 px is outside 0.1 to 100 times the larger image side"),
    ("fy", 5e-324, "fy = 5e-324 px is outside"),
    ("baseline", 5e-324, "baseline = 5e-324 m is outside 0.001 to 10 m"),
    ("baseline", 537.2, "baseline = 537.2 m is outside 0.001 to 10 m (metres, not millimetres?)"),
    ("cx", 1e308, "cx = 1e+308 px is outside the image (-0.5 to 1225.5 px)"),
    ("cy", -3.0, "cy = -3 px is outside the image (-0.5 to 369.5 px)"),
    ("fx", math.nan, "fx = nan is not a finite number"),
    ("cx", math.inf, "cx = inf is not a finite number"),
    ("fx", -707.0, "fx = -707 px must be positive"),
    ("baseline", -0.5372, "baseline = -0.5372 m must be positive"),
    ("fx", 0.0, "fx = 0 px must be positive"),
]


@pytest.mark.parametrize(("field", "value", "words"), ABSURD)
def test_absurd_values_are_named(field: str, value: float, words: str) -> None:
    values = KITTI | KITTI_SIZE | {field: value}
    with pytest.raises(CalibrationError) as info:
        check_stereo_calibration(**values)
    assert info.value.field == field
    assert words in str(info.value)
    with pytest.raises(SequenceError, match="calib.txt: " + words.split(" ", 1)[0]):
        make_stereo_camera(**values, source="calib.txt")


@pytest.mark.parametrize(("width", "height"), [(0, 370), (1226, -1), (12.5, 370)])
def test_image_size_must_be_a_positive_integer(width: float, height: float) -> None:
    with pytest.raises(CalibrationError, match="must be a positive whole number of pixels"):
        check_stereo_calibration(**KITTI, width=width, height=height)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "values",
    [
        KITTI | KITTI_SIZE,
        EUROC | EUROC_SIZE,
        # the sample sequence, and the test cameras of the other suites
        {"fx": 225.0, "fy": 225.0, "cx": 159.5, "cy": 119.5, "baseline": 0.12}
        | {"width": 320}
        | {"height": 240},
        {"fx": 700.0, "fy": 700.0, "cx": 31.5, "cy": 23.5, "baseline": 0.54}
        | {"width": 64}
        | {"height": 48},
        # the edges of the ranges
        KITTI | KITTI_SIZE | {"fx": 123.0, "fy": 122000.0, "cx": -0.5, "cy": 369.5},
        KITTI | KITTI_SIZE | {"baseline": 0.001},
        KITTI | KITTI_SIZE | {"baseline": 10.0},
    ],
)
def test_real_calibrations_pass(values: dict) -> None:
    check_stereo_calibration(**values)
    make_stereo_camera(**values, source="calib")


@pytest.mark.data
def test_real_sequences_open() -> None:
    kitti = open_sequence(require_data("kitti_seqA"))
    assert kitti.camera.baseline == pytest.approx(0.5372, abs=1e-4)
    assert open_sequence(SAMPLE).camera.fx == 225.0


@pytest.mark.data
def test_cli_rejects_an_absurd_kitti_calibration(tmp_path: Path) -> None:
    seq = write_kitti_with_fx(tmp_path / "seq", 1e300)
    proc = vslam_run(seq, tmp_path / "out")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "calib.txt: fx = 1e+300 px is outside 0.1 to 100 times" in proc.stderr


def test_cli_rejects_an_absurd_folder_calibration(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq)
    calib = yaml.safe_load((seq / "calib.yaml").read_text()) | {"cx": 1e308}
    (seq / "calib.yaml").write_text(yaml.safe_dump(calib))
    proc = vslam_run(seq, tmp_path / "out")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "calib.yaml: cx = 1e+308 px is outside the image (-0.5 to 319.5 px)" in proc.stderr
