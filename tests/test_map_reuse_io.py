"""Map format version 2: the whole SlamMap in map.npz, loaded back to start another run.

A 30-frame rendered arc is run once per module; its keyframes become a real `SlamMap` (ORB
descriptors computed in the rendered images, some observations monocular) saved by
`write_outputs`. Round trip, version-1 files, every malformed file, another camera, and the
`vslam run --map` console path (a subprocess) are checked.
"""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from map_helpers import slam_map_of, with_slam_map, write_map_run, write_version_1

from vslam.export import export_run
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.io import open_sequence
from vslam.map import SlamMap
from vslam.map.codec import SLAM_ENTRIES
from vslam.map.reuse import MapCameraMismatch, load_slam_map
from vslam.mapio import MAP_FILENAME, MAP_FORMAT_VERSION, MapFormatError, load_map, save_map
from vslam.pipeline import PipelineConfig, PipelineResult, run_sequence
from vslam.synthetic.render import RenderConfig, write_sequence

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
#: Another camera: the same renderer at another image size (so other fx, cx, cy too).
OTHER_RENDER = RenderConfig(num_frames=3, turns=0.05).resized(256, 192)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(RENDER, tmp_path_factory.mktemp("reuse") / "seq")


@pytest.fixture(scope="module")
def result(seq_dir: Path) -> PipelineResult:
    return run_sequence(open_sequence(seq_dir), PipelineConfig.preset("synthetic"))


@pytest.fixture(scope="module")
def slam_map(result: PipelineResult, seq_dir: Path) -> SlamMap:
    return slam_map_of(result, open_sequence(seq_dir))


@pytest.fixture(scope="module")
def run_dir(result: PipelineResult, seq_dir: Path, tmp_path_factory) -> Path:
    return write_map_run(result, open_sequence(seq_dir), tmp_path_factory.mktemp("reuse") / "run")


def entries(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def assert_maps_equal(a: SlamMap, b: SlamMap) -> None:
    """Keyframes (order, poses, observations, descriptors), landmarks, covisibility weights."""
    assert a.keyframe_ids == b.keyframe_ids and list(a.keyframes) == list(b.keyframes)
    for kid, ka in a.keyframes.items():
        kb = b.keyframes[kid]
        assert ka.timestamp == kb.timestamp
        assert np.array_equal(ka.world_from_cam, kb.world_from_cam)
        assert np.array_equal(ka.landmark_ids, kb.landmark_ids)
        assert np.array_equal(ka.measurements, kb.measurements, equal_nan=True)
        assert np.array_equal(ka.stereo_mask, kb.stereo_mask)
        assert ka.descriptors.dtype == kb.descriptors.dtype == np.uint8
        assert np.array_equal(ka.descriptors, kb.descriptors)
    la, lb = a.landmarks, b.landmarks
    assert sorted(la.position) == sorted(lb.position)
    for lid, pos in la.position.items():
        assert np.array_equal(pos, lb.position[lid])
    assert sorted(la.descriptor) == sorted(lb.descriptor)
    for lid, desc in la.descriptor.items():
        assert np.array_equal(desc, lb.descriptor[lid])
    assert la.observers == lb.observers
    assert sorted(a.covisibility.edges()) == sorted(b.covisibility.edges())


# ----------------------------------------------------------------------------- round trip
def test_slam_map_round_trip(run_dir: Path, slam_map: SlamMap, result: PipelineResult) -> None:
    assert len(slam_map) == len(result.keyframe_indices) >= 3
    mono = sum(int((~kf.stereo_mask).sum()) for kf in slam_map.keyframes.values())
    assert mono > 0 and slam_map.covisibility.edges()  # both kinds, a real graph
    saved = load_map(run_dir)
    assert saved.info["format_version"] == MAP_FORMAT_VERSION == 2
    assert saved.result.slam_map is not None
    assert_maps_equal(saved.result.slam_map, slam_map)
    first = slam_map.keyframe_ids[0]
    got, want = saved.result.slam_map.local_map(first), slam_map.local_map(first)
    assert np.array_equal(got.ids, want.ids) and np.array_equal(got.descriptors, want.descriptors)
    # saved again from the loaded result: the same map
    again = load_map(save_map(run_dir.parent / "again.npz", saved.result))
    assert_maps_equal(again.result.slam_map, slam_map)
    loaded = load_slam_map(run_dir, result.camera)
    assert_maps_equal(loaded.slam_map, slam_map)
    assert loaded.path == (run_dir / MAP_FILENAME).resolve()
    record = loaded.record()
    assert record["keyframes"] == len(slam_map)
    assert record["landmarks"] == len(slam_map.landmarks) > 100
    assert record["path"] == str(loaded.path) and record["format_version"] == 2


def test_saved_descriptor_wins_over_the_last_observation(
    result: PipelineResult, slam_map: SlamMap, tmp_path: Path
) -> None:
    """A landmark's descriptor is stored, not re-derived (fusion can set another one)."""
    lid = next(iter(slam_map.landmarks.descriptor))
    original = slam_map.landmarks.descriptor[lid].copy()
    slam_map.landmarks.descriptor[lid] = np.full(32, 0xA5, np.uint8)
    try:
        loaded = load_map(save_map(tmp_path / "m.npz", with_slam_map(result, slam_map)))
    finally:
        slam_map.landmarks.descriptor[lid] = original
    assert np.array_equal(loaded.result.slam_map.landmarks.descriptor[lid], np.full(32, 0xA5))


def test_forgotten_landmarks_stay_forgotten(result: PipelineResult, seq_dir: Path, tmp_path: Path):
    fresh = slam_map_of(result, open_sequence(seq_dir))
    gone = list(fresh.landmarks.position)[:5]
    fresh.remove_landmarks(gone)
    loaded = load_map(save_map(tmp_path / "m.npz", with_slam_map(result, fresh))).result.slam_map
    assert not any(lid in loaded.landmarks for lid in gone)
    for kid, kf in fresh.keyframes.items():  # their observations stay in the keyframes
        assert np.array_equal(kf.landmark_ids, loaded.keyframes[kid].landmark_ids)
    assert len(loaded.landmarks) == len(fresh.landmarks)


def test_a_map_with_a_non_finite_pose_is_not_written(
    result: PipelineResult, seq_dir: Path, tmp_path: Path
) -> None:
    fresh = slam_map_of(result, open_sequence(seq_dir))
    fresh.keyframes[fresh.keyframe_ids[1]].world_from_cam[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        save_map(tmp_path / "m.npz", with_slam_map(result, fresh))
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- version 1
def write_v1(run_dir: Path, dest: Path) -> Path:
    """A run folder `dest` whose map.npz is `run_dir`'s as a version-1 writer left it."""
    write_version_1(run_dir / MAP_FILENAME, dest / MAP_FILENAME)
    return dest


def test_version_1_loads_and_exports_but_cannot_start_a_run(
    run_dir: Path, result: PipelineResult, tmp_path: Path
) -> None:
    v1 = write_v1(run_dir, tmp_path / "v1")
    saved = load_map(v1)
    assert saved.info["format_version"] == 1 and saved.result.slam_map is None
    assert np.array_equal(saved.result.world_from_cam, result.world_from_cam)
    for folder in (v1, run_dir):  # exports read both versions
        report = export_run(folder, "colmap", tmp_path / f"colmap_{folder.name}")
        assert report["images"] == len(result.keyframe_indices)
        export_run(folder, "tum", tmp_path / f"tum_{folder.name}")
    with pytest.raises(MapFormatError) as info:
        load_slam_map(v1, result.camera)
    message = str(info.value)
    assert str(v1 / MAP_FILENAME) in message
    assert "version-1 map has no keyframe descriptors" in message
    assert "cannot be reused for relocalisation" in message


# ----------------------------------------------------------------------------- bad files
def _damage(name: str, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A copy of the entries of a good version-2 file with one defect."""
    d = dict(data)
    kf_ids = d["slam_keyframe_ids"]
    if name == "newer":
        d["format_version"] = np.asarray(MAP_FORMAT_VERSION + 1, np.int64)
    elif name == "short_descriptors":
        d["slam_obs_descriptors"] = d["slam_obs_descriptors"][:-1]
    elif name == "float_descriptors":
        d["slam_obs_descriptors"] = d["slam_obs_descriptors"].astype(np.float32)
    elif name == "nan_pose":
        poses = d["slam_keyframe_world_from_cam"].copy()
        poses[1, 0, 3] = np.nan
        d["slam_keyframe_world_from_cam"] = poses
    elif name == "inf_pose":
        poses = d["slam_keyframe_world_from_cam"].copy()
        poses[0, 2, 2] = np.inf
        d["slam_keyframe_world_from_cam"] = poses
    elif name == "skewed_pose":
        poses = d["slam_keyframe_world_from_cam"].copy()
        poses[2, :3, :3] *= 1.1
        d["slam_keyframe_world_from_cam"] = poses
    elif name == "duplicate_keyframes":
        d["slam_keyframe_ids"] = np.r_[kf_ids[:-1], kf_ids[0]]
    elif name == "duplicate_landmarks":
        lm = d["slam_landmark_ids"].copy()
        lm[-1] = lm[0]
        d["slam_landmark_ids"] = lm
    elif name == "counts":
        counts = d["slam_obs_counts"].copy()
        counts[0] += 1
        d["slam_obs_counts"] = counts
    elif name == "missing_entry":
        del d["slam_obs_descriptors"]
    elif name == "nan_landmark":
        pos = d["slam_landmark_positions"].copy()
        pos[3, 1] = np.nan
        d["slam_landmark_positions"] = pos
    return d


BAD_ENTRIES = {
    "newer": "map format version 3 is newer than this vslam reads",
    "short_descriptors": "entry 'slam_obs_descriptors' has dtype uint8 shape",
    "float_descriptors": "entry 'slam_obs_descriptors' has dtype float32",
    "nan_pose": "keyframe world_from_cam has non-finite entries at pose indices \\[1\\]",
    "inf_pose": "keyframe world_from_cam has non-finite entries at pose indices \\[0\\]",
    "skewed_pose": "rotation is not orthonormal at pose indices \\[2\\]",
    "duplicate_keyframes": "duplicate keyframe ids",
    "duplicate_landmarks": "duplicate landmark ids",
    "counts": "observation counts sum to",
    "missing_entry": "incomplete SLAM map, missing entries \\['slam_obs_descriptors'\\]",
    "nan_landmark": "landmark positions are not all finite",
}


@pytest.mark.parametrize("name", sorted(BAD_ENTRIES))
def test_malformed_entries_are_refused(run_dir: Path, tmp_path: Path, name: str) -> None:
    path = tmp_path / f"{name}.npz"
    np.savez_compressed(path, **_damage(name, entries(run_dir / MAP_FILENAME)))
    for load in (load_map, load_slam_map):
        with pytest.raises(MapFormatError, match=BAD_ENTRIES[name]) as info:
            load(path)
        assert str(path) in str(info.value)
        assert "\n" not in str(info.value)


def test_unreadable_files_are_refused(run_dir: Path, tmp_path: Path) -> None:
    good = (run_dir / MAP_FILENAME).read_bytes()
    (tmp_path / "text.npz").write_bytes(b"not a map\n")
    (tmp_path / "truncated.npz").write_bytes(good[: len(good) * 2 // 3])
    np.savez(tmp_path / "foreign.npz", poses=np.eye(4))
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as z:
        z.writestr("readme.txt", "hi")
    cases = {
        "text.npz": "not a vslam map file",
        "truncated.npz": "corrupt map file",
        "foreign.npz": "without the 'magic' entry",
        "other.zip": "not a vslam map",
        "missing.npz": "map file is missing",
    }
    for name, expected in cases.items():
        with pytest.raises(MapFormatError, match=expected) as info:
            load_slam_map(tmp_path / name)
        assert str(tmp_path / name) in str(info.value)


def test_damaged_slam_entries_never_load_silently_wrong(
    run_dir: Path, slam_map: SlamMap, tmp_path: Path
) -> None:
    """Every entry is CRC-checked: flipping bytes inside the slam_* members raises or (when the
    byte was in zip padding) loads the same map."""
    good = (run_dir / MAP_FILENAME).read_bytes()
    with zipfile.ZipFile(run_dir / MAP_FILENAME) as z:
        members = [i for i in z.infolist() if i.filename.removesuffix(".npy") in SLAM_ENTRIES]
    spans = []  # (offset, size) of each member's compressed data, after its local header
    for info in members:
        at = info.header_offset
        name_len, extra_len = (
            int.from_bytes(good[at + k : at + k + 2], "little") for k in (26, 28)
        )
        spans.append((at + 30 + name_len + extra_len, info.compress_size))
    assert len(spans) == len(SLAM_ENTRIES)
    rng = np.random.default_rng(7)
    raised = 0
    for start, size in spans:
        for off in rng.integers(start, start + size, 3).tolist():
            bad = bytearray(good)
            bad[off] ^= 0xFF
            path = tmp_path / "flipped.npz"
            path.write_bytes(bytes(bad))
            try:
                loaded = load_slam_map(path)
            except MapFormatError as exc:
                assert str(path) in str(exc)
                raised += 1
                continue
            assert_maps_equal(loaded.slam_map, slam_map)
    assert raised == 3 * len(spans)


def test_maps_without_a_usable_slam_map(
    run_dir: Path, result: PipelineResult, tmp_path: Path
) -> None:
    none = save_map(tmp_path / "none.npz", with_slam_map(result, None))  # a run without one
    with pytest.raises(MapFormatError, match="holds no SLAM map") as info:
        load_slam_map(none)
    assert str(none) in str(info.value)
    empty = save_map(tmp_path / "empty.npz", with_slam_map(result, SlamMap()))
    with pytest.raises(MapFormatError, match="has no keyframes"):
        load_slam_map(empty)
    assert load_map(empty).result.slam_map is not None  # still a valid file for export
    # keyframes without a single observation: nothing with a descriptor to localise against
    data = entries(run_dir / MAP_FILENAME)
    k = len(data["slam_keyframe_ids"])
    data["slam_obs_counts"] = np.zeros(k, np.int64)
    data["slam_obs_landmark_ids"] = np.zeros(0, np.int64)
    data["slam_obs_measurements"] = np.zeros((0, 3))
    data["slam_obs_descriptors"] = np.zeros((0, 32), np.uint8)
    np.savez_compressed(tmp_path / "blind.npz", **data)
    with pytest.raises(MapFormatError, match="no observations with descriptors"):
        load_slam_map(tmp_path / "blind.npz")


# ----------------------------------------------------------------------------- camera
def test_another_camera_is_refused(run_dir: Path, result: PipelineResult) -> None:
    cam = result.camera
    left = cam.left
    close = StereoCamera(
        PinholeCamera(left.fx * 1.0002, left.fy, left.cx + 0.2, left.cy, left.width, left.height),
        cam.baseline * 1.0005,
    )
    assert load_slam_map(run_dir, close).camera == cam  # calibration files round: tolerated
    other = StereoCamera(
        PinholeCamera(left.fx * 1.1, left.fy, left.cx, left.cy, left.width, left.height),
        cam.baseline * 2,
    )
    with pytest.raises(MapCameraMismatch) as info:
        load_slam_map(run_dir, other)
    message = str(info.value)
    assert "the map was made with another camera (it differs in fx, baseline)" in message
    assert f"map camera fx={left.fx:g}" in message
    assert f"this camera fx={left.fx * 1.1:g}" in message
    assert f"baseline={cam.baseline * 2:g} m" in message
    assert isinstance(info.value, MapFormatError)


# ----------------------------------------------------------------------------- CLI
def vslam(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", *(str(a) for a in args)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def assert_refused(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], proc.stderr


@pytest.fixture(scope="module")
def other_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(OTHER_RENDER, tmp_path_factory.mktemp("reuse") / "other")


def test_cli_refuses_a_bad_map_and_writes_nothing(
    seq_dir: Path, run_dir: Path, other_seq: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}\n')  # an earlier run's: kept as it was
    (tmp_path / "garbage.npz").write_bytes(b"garbage")
    v1 = write_v1(run_dir, tmp_path / "v1")
    newer = tmp_path / "newer.npz"
    np.savez(newer, **_damage("newer", entries(run_dir / MAP_FILENAME)))
    cases = [
        (seq_dir, tmp_path / "garbage.npz", ["garbage.npz", "not a vslam map file"]),
        (seq_dir, newer, ["newer.npz", "is newer than this vslam reads"]),
        (seq_dir, v1, [str(v1 / MAP_FILENAME), "cannot be reused for relocalisation"]),
        (seq_dir, tmp_path / "nowhere", ["nowhere", "missing"]),
        (other_seq, run_dir, ["made with another camera", "map camera fx=", "this camera fx="]),
    ]
    for seq, map_arg, fragments in cases:
        proc = vslam("run", seq, "--out", out, "--map", map_arg, "--no-progress")
        assert_refused(proc, *fragments)
        assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
        assert json.loads((out / "summary.json").read_text()) == {"old": True}
    fresh = tmp_path / "fresh"
    proc = vslam("run", seq_dir, "--out", fresh, "--map", tmp_path / "garbage.npz")
    assert_refused(proc, "not a vslam map file")
    assert not fresh.exists()


def test_cli_localize_only_needs_a_map(seq_dir: Path, tmp_path: Path) -> None:
    proc = vslam("run", seq_dir, "--out", tmp_path / "out", "--localize-only")
    assert_refused(proc, "--localize-only needs --map")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("localize_only", [False, True])
def test_cli_runs_from_a_saved_map(
    seq_dir: Path, run_dir: Path, result: PipelineResult, tmp_path: Path, localize_only: bool
) -> None:
    """A second run of the same frames from the first run's map: poses in the first run's frame
    (within 0.1 m of its pose for the same frame), the map recorded in summary.json."""
    out = tmp_path / "second"
    flags = ["--localize-only"] if localize_only else []
    proc = vslam("run", seq_dir, "--out", out, "--map", run_dir, "--no-progress", *flags)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    first = load_slam_map(run_dir)
    assert summary["start_map"]["path"] == str((run_dir / MAP_FILENAME).resolve())
    assert summary["start_map"]["keyframes"] == len(first.slam_map)
    assert summary["start_map"]["landmarks"] == len(first.slam_map.landmarks)
    assert summary["localize_only"] is localize_only
    second = load_map(out)
    rows = {int(f): r for r, f in enumerate(result.frame_indices.tolist())}
    for row, frame in enumerate(second.result.frame_indices.tolist()):
        a = second.result.world_from_cam[row, :3, 3]
        b = result.world_from_cam[rows[frame], :3, 3]
        assert np.linalg.norm(a - b) < 0.1, frame
    if localize_only:
        assert second.result.slam_map is not None
        assert len(second.result.slam_map) == len(first.slam_map)  # no keyframe added


def test_the_pipelines_own_map_round_trips(result: PipelineResult, tmp_path: Path) -> None:
    """The SlamMap the pipeline kept (local-map tracking's descriptors) is what the file gives
    back."""
    assert result.slam_map is not None and len(result.slam_map) >= 3
    loaded = load_slam_map(save_map(tmp_path / "m.npz", result), result.camera)
    assert_maps_equal(loaded.slam_map, result.slam_map)
