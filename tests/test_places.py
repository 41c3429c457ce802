"""Place recognition and verification on real images: rendered stereo pairs in the textured room
(exact ground truth) and real KITTI frames (../shared/data/kitti_seqA).

Keyframes are described as the map describes them: the front end's corners, stereo-matched on
the rectified rows, upright ORB at octave 0 (`OrbDescriber`), landmarks triangulated from the
stereo match and placed in the world with the keyframe's ground-truth pose.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from conftest import require_data
from numpy.typing import NDArray

from vslam.config import ConfigError
from vslam.frontend.config import FrontendConfig
from vslam.frontend.descriptors import OrbDescriber
from vslam.frontend.features import detect_features
from vslam.frontend.stereo import match_stereo
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import exp_se3, pose_error
from vslam.io import open_sequence
from vslam.map.places import PlaceCandidate, PlaceConfig, PlaceDatabase
from vslam.map.verify import ConsistencyGate, PlaceMatch, match_descriptors, verify_place
from vslam.synthetic.render import RenderConfig, render_stereo_pair, stereo_camera, trajectory

log = logging.getLogger("test.places")

#: Rendered keyframes: once around the r = 2 m circle, 10 degrees (0.35 m) apart.
RENDER = RenderConfig(num_frames=36, num_pillars=0, seed=3)
#: Rendered keyframes covering only the first half of the circle (for the unvisited place).
HALF = 18


@dataclass(frozen=True)
class Described:
    """One stereo frame's features: (N, 3) (uL, uR, v) px and (N, 32) uint8 descriptors."""

    meas: NDArray[np.float64]
    desc: NDArray[np.uint8]

    def landmarks(
        self, camera: StereoCamera, world_from_cam: np.ndarray, base_id: int, max_depth: float
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
        """Stereo features as map landmarks: ids (M,), world points (M, 3) m, descriptors."""
        ok = np.flatnonzero(np.isfinite(self.meas[:, 1]))
        pc = camera.triangulate(self.meas[ok])
        near = pc[:, 2] < max_depth
        pw = pc[near] @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        return base_id + ok[near].astype(np.int64), pw, self.desc[ok[near]]


def describe(left: np.ndarray, right: np.ndarray, config: FrontendConfig) -> Described:
    kp = detect_features(left, config).keypoints
    stereo = match_stereo(left, right, kp, config)
    return Described(stereo.measurements, OrbDescriber().compute(left, kp))


def exposed(image: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
    """`image` x gain plus Gaussian noise (sigma 2 grey levels), uint8."""
    out = image.astype(np.float32) * gain + rng.normal(0.0, 2.0, image.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def landmark_set(
    frames: dict[int, Described],
    poses: np.ndarray,
    camera: StereoCamera,
    keyframes: list[int],
    max_depth: float,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
    """Landmarks of several keyframes, concatenated (ids are frame * 100000 + feature row)."""
    parts = [frames[k].landmarks(camera, poses[k], 100_000 * k, max_depth) for k in keyframes]
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
    )


def degrees(rad: float) -> float:
    return math.degrees(rad)


# ------------------------------------------------------------------------------------------
# Rendered room
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def room() -> tuple[StereoCamera, np.ndarray, dict[int, Described], PlaceDatabase]:
    """Keyframes 0 .. HALF - 1 of the rendered circle, described and in a place database."""
    fc = FrontendConfig.synthetic()
    _, poses = trajectory(RENDER)
    frames = {k: describe(*render_stereo_pair(RENDER, poses[k], k), fc) for k in range(HALF)}
    db = PlaceDatabase()
    for k, f in frames.items():
        db.add(k, f.desc)
    return stereo_camera(RENDER), poses, frames, db


def render_query(pose: np.ndarray, index: int, gain: float, seed: int) -> Described:
    left, right = render_stereo_pair(RENDER, pose, index)
    rng = np.random.default_rng(seed)
    return describe(exposed(left, gain, rng), exposed(right, gain, rng), FrontendConfig.synthetic())


def nudged(world_from_cam: np.ndarray, seed: int) -> np.ndarray:
    """The pose moved by 5 cm and turned by 2 degrees in seeded random directions."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    t = rng.normal(size=3)
    xi = np.concatenate([w / np.linalg.norm(w) * math.radians(2.0), t / np.linalg.norm(t) * 0.05])
    return world_from_cam @ exp_se3(xi)


def test_rendered_revisit_finds_the_keyframe_and_recovers_the_pose(room) -> None:
    camera, poses, frames, db = room
    for kf, seed in ((3, 11), (12, 12)):
        truth = nudged(poses[kf], seed)
        query = render_query(truth, 1000 + kf, gain=0.8, seed=seed)
        cands = db.query(query.desc)
        assert cands and isinstance(cands[0], PlaceCandidate)
        log.info("query near keyframe %d: candidates %s", kf, cands)
        assert cands[0].keyframe_id == kf
        group = [k for k in (kf - 1, kf, kf + 1) if k in frames]
        ids, pts, desc = landmark_set(frames, poses, camera, group, max_depth=20.0)
        match = verify_place(camera, query.meas, query.desc, ids, pts, desc)
        assert isinstance(match, PlaceMatch)
        dt, dr = pose_error(match.world_from_cam, truth)
        log.info(
            "keyframe %d: %d inliers of %d matches, rms %.2f px, error %.1f mm %.3f deg",
            kf,
            match.num_inliers,
            match.num_matches,
            match.rms,
            1000 * dt,
            degrees(dr),
        )
        assert dt < 0.01 and degrees(dr) < 0.1
        assert match.num_inliers >= PlaceConfig().min_inliers
        # Inliers point at landmarks of the group, each query row at most once.
        assert len(np.unique(match.query_rows)) == match.num_inliers
        assert np.isin(match.map_ids, ids).all()


def test_rendered_unvisited_place_is_not_verified(room) -> None:
    camera, _, frames, db = room
    _, poses = trajectory(RENDER)
    rejected = 0
    for k in (24, 30):  # the other half of the circle: walls the keyframes never saw
        query = render_query(poses[k], k, gain=1.0, seed=k)
        for cand in db.query(query.desc):
            kf = cand.keyframe_id
            ids, pts, desc = landmark_set(frames, poses, camera, [kf], max_depth=20.0)
            assert verify_place(camera, query.meas, query.desc, ids, pts, desc) is None
            rejected += 1
    log.info("unvisited place: %d candidates, all rejected by verification", rejected)


def test_consistency_gate_needs_consecutive_agreement(room) -> None:
    camera, poses, frames, db = room
    gate = ConsistencyGate(min_consecutive=2)

    def verified_groups(kf: int, seed: int) -> list[set[int]]:
        query = render_query(nudged(poses[kf], seed), 2000 + kf, gain=0.9, seed=seed)
        groups = []
        for cand in db.query(query.desc):
            group = {k for k in (cand.keyframe_id - 1, cand.keyframe_id, cand.keyframe_id + 1)}
            group &= set(frames)
            ids, pts, desc = landmark_set(frames, poses, camera, sorted(group), max_depth=20.0)
            if verify_place(camera, query.meas, query.desc, ids, pts, desc) is not None:
                groups.append(group)
        return groups

    first, second = verified_groups(5, 21), verified_groups(6, 22)
    assert first and second
    assert gate.update(100, first) == []  # one frame alone never closes a loop
    overlapping = [i for i, g in enumerate(second) if any(g & f for f in first)]
    assert overlapping  # keyframes 5 and 6 see the same place
    assert gate.update(101, second) == overlapping
    # A break (a query keyframe with nothing verified) restarts the count.
    assert gate.update(102, []) == []
    assert gate.update(103, second) == []
    with pytest.raises(ValueError, match="does not follow"):
        gate.update(103, second)


def test_consistency_gate_logic() -> None:
    gate = ConsistencyGate(min_consecutive=3)
    assert gate.update(1, [{10, 11}]) == []
    assert gate.update(2, [{11, 12}, {50}]) == []
    assert gate.update(3, [{40}, {12, 13}]) == [1]  # {10,11} -> {11,12} -> {12,13}
    assert gate.update(4, [{50}]) == []  # {50} was last seen two keyframes ago
    gate.reset()
    assert gate.update(1, [{12, 13}]) == []
    assert ConsistencyGate(1).update(0, [{1}, set()]) == [0, 1]
    with pytest.raises(ValueError):
        ConsistencyGate(0)


# ------------------------------------------------------------------------------------------
# Database mechanics (on the rendered keyframes' real descriptors)
# ------------------------------------------------------------------------------------------


def test_database_round_trip_remove_and_ivf_agree(room) -> None:
    _, _, frames, db = room
    rng = np.random.default_rng(5)
    query = frames[7].desc[rng.permutation(len(frames[7].desc))[:400]]
    ref = db.query(query, exclude=[7])
    assert ref and ref[0].keyframe_id in (6, 8)
    assert all(c.keyframe_id != 7 for c in ref)

    ids, desc = db.to_arrays()
    assert ids.dtype == np.int64 and desc.shape == (db.num_descriptors, 32)
    rebuilt = PlaceDatabase.from_arrays(ids, desc)
    assert len(rebuilt) == len(db) and rebuilt.query(query, exclude=[7]) == ref

    # The IVF index (forced by a low threshold) ranks the same keyframe first.
    ivf_cfg = PlaceConfig(ivf_threshold=40 * 16, ivf_nlist=16, ivf_nprobe=4)
    ivf = PlaceDatabase.from_arrays(ids, desc, ivf_cfg)
    assert ivf.index_kind == "ivf" and db.index_kind == "flat"
    assert ivf.query(query, exclude=[7])[0].keyframe_id == ref[0].keyframe_id

    best = ref[0].keyframe_id
    for d in (rebuilt, ivf):
        assert d.remove(best) and not d.remove(best) and best not in d
        assert all(c.keyframe_id != best for c in d.query(query, exclude=[7]))
        assert d.num_descriptors == db.num_descriptors - len(frames[best].desc)


def test_database_rejects_bad_input(room) -> None:
    _, _, frames, _ = room
    db = PlaceDatabase()
    db.add(1, frames[1].desc)
    with pytest.raises(ValueError, match="already"):
        db.add(1, frames[1].desc)
    with pytest.raises(ValueError, match="uint8"):
        db.add(2, frames[1].desc.astype(np.int32))
    with pytest.raises(ValueError, match=r"\(N, 32\)"):
        db.query(np.zeros((3, 16), np.uint8))
    with pytest.raises(ValueError, match="one integer keyframe id"):
        PlaceDatabase.from_arrays(np.zeros(2, np.int64), frames[1].desc)
    assert db.query(np.zeros((0, 32), np.uint8)) == []
    assert PlaceDatabase().query(frames[1].desc) == []
    with pytest.raises(ConfigError):
        PlaceConfig(max_hamming=300)
    with pytest.raises(ConfigError, match="unknown place-recognition preset"):
        PlaceConfig.preset("nope")
    assert PlaceConfig.preset("DEFAULT") == PlaceConfig()
    with pytest.raises(ConfigError):
        PlaceConfig(ivf_nlist=4096, ivf_threshold=1000)
    with pytest.raises(ValueError, match="one row per descriptor"):
        verify_place(
            stereo_camera(RENDER),
            frames[1].meas[:5],
            frames[1].desc,
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros((0, 32), np.uint8),
        )


def test_match_descriptors_ratio_and_one_to_one(room) -> None:
    _, _, frames, _ = room
    d = frames[2].desc[:200]
    pairs = match_descriptors(d, d, max_hamming=40, ratio=0.8)
    assert (pairs[:, 0] == pairs[:, 1]).mean() > 0.95
    twice = match_descriptors(np.concatenate([d, d]), d, max_hamming=40, ratio=0.8)
    assert len(np.unique(twice[:, 1])) == len(twice)  # one query row per map row
    assert len(match_descriptors(d, d[:0], 40, 0.8)) == 0


def test_query_cost_at_scale() -> None:
    """1,000 keyframes x 500 descriptors: flat and IVF query time and size (logged, not
    asserted; README gives the measured figures). The IVF index must keep the right place."""
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (1000, 500, 32), dtype=np.uint8)
    ids = np.repeat(np.arange(1000, dtype=np.int64), 500)
    # The query: keyframe 123 seen again, 10 % of its bits flipped.
    flips = np.packbits(rng.random((500, 256)) < 0.1, axis=1)
    query = np.bitwise_xor(base[123], flips)
    for cfg in (PlaceConfig(ivf_threshold=10**9), PlaceConfig()):
        start = time.perf_counter()
        db = PlaceDatabase.from_arrays(ids, base.reshape(-1, 32), cfg)
        built = time.perf_counter() - start
        start = time.perf_counter()
        cands = db.query(query, exclude=range(990, 1000))
        took = time.perf_counter() - start
        log.info(
            "%s index, 1000 keyframes x 500: build %.2f s, query (500 descriptors) %.3f s, %.1f MB",
            db.index_kind,
            built,
            took,
            db.nbytes / 1e6,
        )
        assert cands[0].keyframe_id == 123


# ------------------------------------------------------------------------------------------
# Real KITTI frames
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti() -> tuple[StereoCamera, np.ndarray, dict[int, Described], dict[int, Described]]:
    """kitti_seqA described as it is and with exposure changed (gain 0.8 plus noise)."""
    seq = open_sequence(require_data("kitti_seqA"))
    assert seq.groundtruth is not None
    fc = FrontendConfig.kitti()
    rng = np.random.default_rng(8)
    frames: dict[int, Described] = {}
    darker: dict[int, Described] = {}
    for i in range(len(seq)):
        f = seq.frame(i)
        frames[i] = describe(f.left, f.right, fc)
        darker[i] = describe(exposed(f.left, 0.8, rng), exposed(f.right, 0.8, rng), fc)
    return seq.camera, seq.groundtruth, frames, darker


def test_kitti_forward_only_has_no_verified_place(kitti) -> None:
    """Frame k against the keyframes of frames >= k + 20 (never revisited): candidates come
    back (look-alike street), none passes verification."""
    camera, gt, frames, darker = kitti
    db = PlaceDatabase()
    for i, f in frames.items():
        db.add(i, f.desc)
    n = len(frames)
    false_scores, candidates = [], 0
    for k in range(0, n - 20, 2):
        for cand in db.query(darker[k].desc, exclude=range(k + 20)):
            candidates += 1
            false_scores.append(cand.score)
            ids, pts, desc = landmark_set(frames, gt, camera, [cand.keyframe_id], max_depth=80.0)
            match = verify_place(camera, darker[k].meas, darker[k].desc, ids, pts, desc)
            assert match is None, f"frame {k} verified against keyframe {cand.keyframe_id}"
    # Separation: the same queries against the database holding their neighbours.
    true_scores = [
        db.scores(darker[k].desc, exclude=[k]).get(k + 1, 0.0) for k in range(0, n - 20, 2)
    ]
    log.info(
        "kitti_seqA forward-only: %d candidates, none verified; score of the neighbour k+1 "
        "min %.3f, of the false candidates (same database minus frames < k+20) max %.3f",
        candidates,
        min(true_scores),
        max(false_scores),
    )
    assert candidates > 0


def test_kitti_neighbour_with_changed_exposure_is_verified(kitti) -> None:
    camera, gt, frames, darker = kitti
    for k in (5, 25, 45):
        query = darker[k]
        ids, pts, desc = landmark_set(frames, gt, camera, [k + 1], max_depth=80.0)
        match = verify_place(camera, query.meas, query.desc, ids, pts, desc)
        assert match is not None
        dt, dr = pose_error(match.world_from_cam, gt[k])
        log.info(
            "kitti frame %d (gain 0.8) against frame %d: %d inliers of %d, rms %.2f px, "
            "error %.3f m %.3f deg",
            k,
            k + 1,
            match.num_inliers,
            match.num_matches,
            match.rms,
            dt,
            degrees(dr),
        )
        assert dt < 0.05 and degrees(dr) < 0.3


def kitti_raw_frames() -> tuple[StereoCamera, list[Described]]:
    """kitti_raw_0001 (real traffic, no ground truth): the camera from P_rect_00 / P_rect_01 and
    every frame described, with exposure changed (gain 0.8 plus noise) for queries."""
    root = require_data("kitti_raw_0001")
    rows = {}
    for line in (root / "calib_cam_to_cam.txt").read_text().splitlines():
        key, _, values = line.partition(":")
        if key in ("P_rect_00", "P_rect_01"):
            rows[key] = np.array(values.split(), dtype=np.float64).reshape(3, 4)
    left_paths = sorted((root / "image_00" / "data").glob("*.png"))
    right_paths = sorted((root / "image_01" / "data").glob("*.png"))
    assert len(left_paths) == len(right_paths) > 40
    p0, p1 = rows["P_rect_00"], rows["P_rect_01"]
    first = cv2.imread(str(left_paths[0]), cv2.IMREAD_GRAYSCALE)
    left_cam = PinholeCamera(p0[0, 0], p0[1, 1], p0[0, 2], p0[1, 2], first.shape[1], first.shape[0])
    camera = StereoCamera(left_cam, -p1[0, 3] / p1[0, 0])
    fc = FrontendConfig.kitti()
    rng = np.random.default_rng(9)
    frames = []
    for lp, rp in zip(left_paths, right_paths, strict=True):
        left = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        frames.append(
            (
                describe(left, right, fc),
                describe(*(exposed(i, 0.8, rng) for i in (left, right)), fc),
            )
        )
    return camera, frames


def test_kitti_raw_traffic_has_no_verified_place() -> None:
    """Real traffic (a tram, cyclists), forward only: frame k against the keyframes of frames
    >= k + 20, landmarks in each keyframe's own camera frame (no ground truth needed)."""
    camera, frames = kitti_raw_frames()
    db = PlaceDatabase()
    for i, (f, _) in enumerate(frames):
        db.add(i, f.desc)
    candidates = 0
    for k in range(0, len(frames) - 20, 3):
        query = frames[k][1]
        for cand in db.query(query.desc, exclude=range(k + 20)):
            candidates += 1
            ids, pts, desc = frames[cand.keyframe_id][0].landmarks(camera, np.eye(4), 0, 80.0)
            match = verify_place(camera, query.meas, query.desc, ids, pts, desc)
            assert match is None, f"frame {k} verified against keyframe {cand.keyframe_id}"
    log.info("kitti_raw_0001 forward-only: %d candidates, none verified", candidates)
    assert candidates > 0
