"""Hostile files read by the library and the CLI (issue 28 rows 2, 3, 4, 12): malformed and
bomb map.npz files, YAML alias bombs in calibration files, malformed PLY files.

Real files made in a temporary folder from a real run of the sample sequence; the CLI runs as
a subprocess (`python -m vslam.cli`), as a user runs it.
"""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hostile_inputs import bomb_map, hostile_maps, ply_text, yaml_bomb

from vslam.io import SequenceError, open_sequence, read_ply
from vslam.io.safe_npz import NpzLimits, check_npz
from vslam.map.codec import MapFormatError
from vslam.mapio import load_map

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"


def cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run of the first 12 frames of the sample sequence (map.npz and all)."""
    out = tmp_path_factory.mktemp("hostile_run") / "run"
    r = cli("run", str(SAMPLE), "--out", str(out), "--max-frames", "12", "--no-progress")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def maps(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return hostile_maps(run_dir / "map.npz", tmp_path_factory.mktemp("hostile_maps"))


MAP_VARIANTS = (
    "encrypted",
    "unknown_method",
    "object_array",
    "declared_shape",
    "fps_string",
    "timings_list",
    "timings_strings",
    "extra_string",
    "meta_deep",
    "meta_deep_valid",
)


# ---------------------------------------------------------------------------- maps
@pytest.mark.parametrize("variant", MAP_VARIANTS)
def test_a_malformed_map_is_a_map_format_error_naming_the_file(
    maps: dict[str, Path], variant: str
) -> None:
    path = maps[variant]
    with pytest.raises(MapFormatError) as info:
        load_map(path)
    message = str(info.value)
    assert str(path) in message and len(message) < 600, message


def test_a_decompression_bomb_is_refused_from_the_zip_directory(
    run_dir: Path, tmp_path: Path
) -> None:
    bomb = bomb_map(run_dir / "map.npz", tmp_path / "bomb.npz")
    assert bomb.stat().st_size < 2_000_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(MapFormatError, match="inflates 10[0-9][0-9] times"):
        load_map(bomb)
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 64, f"peak memory grew {grown_mib:.0f} MiB reading a refused bomb"


def test_npz_limits_hold_from_the_directory(run_dir: Path) -> None:
    entries = check_npz(run_dir / "map.npz")
    assert "landmarks" in entries and entries["landmarks"].shape[1] == 3
    with pytest.raises(ValueError, match="entries; the limit is 3"):
        check_npz(run_dir / "map.npz", NpzLimits(max_entries=3))
    with pytest.raises(ValueError, match="MiB; that is the limit"):
        check_npz(run_dir / "map.npz", NpzLimits(max_uncompressed_bytes=1000))


def test_a_real_map_still_loads(run_dir: Path) -> None:
    saved = load_map(run_dir / "map.npz")
    assert len(saved.result.timestamps) == 12


@pytest.mark.parametrize("variant", ["fps_string", "object_array"])
def test_cli_export_and_run_with_a_malformed_map_exit_2_naming_it(
    maps: dict[str, Path], run_dir: Path, tmp_path: Path, variant: str
) -> None:
    bad_run = tmp_path / "bad_run"
    shutil.copytree(run_dir, bad_run)
    shutil.copy(maps[variant], bad_run / "map.npz")
    r = cli("export", str(bad_run), "--format", "ply", "--out", str(tmp_path / "ply"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and str(bad_run / "map.npz") in r.stderr, r.stderr
    r = cli(
        "run", str(SAMPLE), "--out", str(tmp_path / "o"), "--map", str(maps[variant]),
        "--max-frames", "3", "--no-progress",
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and str(maps[variant]) in r.stderr, r.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


# ---------------------------------------------------------------------------- YAML
def _folder_with_calib(tmp_path: Path, text: str) -> Path:
    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq)
    (seq / "calib.yaml").write_text(text)
    return seq


def test_a_yaml_alias_bomb_in_calib_yaml_is_refused_in_a_short_message(tmp_path: Path) -> None:
    calib = (SAMPLE / "calib.yaml").read_text().replace("fx:", "fx_was:")
    seq = _folder_with_calib(tmp_path, calib + yaml_bomb(8))
    with pytest.raises(SequenceError, match="alias") as info:
        open_sequence(seq)
    assert len(str(info.value)) < 400 and "calib.yaml" in str(info.value)
    r = cli("run", str(seq), "--out", str(tmp_path / "o"), "--no-progress", timeout=60)
    assert r.returncode == 2 and len(r.stderr) < 2000, r.stderr[:2000]
    assert "calib.yaml" in r.stderr


def test_a_yaml_with_many_aliases_is_refused(tmp_path: Path) -> None:
    text = "a: &a 1\n" + "".join(f"k{i}: *a\n" for i in range(200)) + "fx: 1\n"
    seq = _folder_with_calib(tmp_path, text)
    with pytest.raises(SequenceError, match="more than 100 YAML aliases"):
        open_sequence(seq)


def test_a_long_wrong_value_is_quoted_short(tmp_path: Path) -> None:
    calib = (SAMPLE / "calib.yaml").read_text()
    seq = _folder_with_calib(tmp_path, calib.replace("fx:", "fx: [" + "1, " * 50_000 + "1]\nx:"))
    with pytest.raises(SequenceError) as info:
        open_sequence(seq)
    assert len(str(info.value)) < 400, str(info.value)[:500]


def test_a_yaml_alias_bomb_in_euroc_sensor_yaml_is_refused(tmp_path: Path) -> None:
    from vslam.io.euroc import load_sensor_yaml

    path = tmp_path / "sensor.yaml"
    path.write_text("%YAML:1.0\n" + yaml_bomb(8, key="intrinsics"))
    with pytest.raises(SequenceError, match="alias") as info:
        load_sensor_yaml(path)
    assert len(str(info.value)) < 400


# ---------------------------------------------------------------------------- PLY
PLYS = {
    "not_numbers": (ply_text("2", ["0 0 0 1 2 3", "zz 0 0 1 2 3"]), "vertex 1 is not numbers"),
    "negative_count": (ply_text("-5", []), "vertex count -5 is out of range"),
    "count_not_a_number": (ply_text("many", []), "vertex count 'many' is not a whole number"),
    "short_row": (ply_text("1", ["0 0"]), "vertex 0 has 2 values"),
    "too_few_rows": (ply_text("3", ["0 0 0 1 2 3"]), "expected 3 vertices, found 1"),
    "no_newline": ("ply\nformat ascii 1.0\nelement vertex 0\nend_header", "malformed PLY"),
}


@pytest.mark.parametrize("name", sorted(PLYS))
def test_a_malformed_ply_is_an_error_naming_the_file(tmp_path: Path, name: str) -> None:
    text, message = PLYS[name]
    path = tmp_path / "map.ply"
    path.write_bytes(text.encode())
    with pytest.raises(SequenceError, match=message) as info:
        read_ply(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("name", ["not_numbers", "negative_count"])
def test_vslam_view_of_a_malformed_map_ply_exits_2_naming_it(
    run_dir: Path, tmp_path: Path, name: str
) -> None:
    bad_run = tmp_path / "run"
    shutil.copytree(run_dir, bad_run)
    (bad_run / "map.ply").write_text(PLYS[name][0])
    r = cli("view", str(bad_run), "--port", "0", timeout=120)
    assert r.returncode == 2, r.stderr
    assert str(bad_run / "map.ply") in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_timestamps_out_of_order_are_quoted_as_plain_numbers(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq)
    times = (seq / "times.txt").read_text().splitlines()
    times[2] = "0.05"  # before frame 1's 0.1
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    with pytest.raises(SequenceError) as info:
        open_sequence(seq)
    assert "frame 2 has 0.05 after 0.1" in str(info.value) and "np." not in str(info.value)
