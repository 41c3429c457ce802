"""The persistent SLAM map as plain arrays: the version-2 entries of `map.npz`.

`encode_slam_map` turns a `SlamMap` into the entries below; `decode_slam_map` checks them and
rebuilds the map through its public API (`SlamMap.add_keyframe` in the saved insertion order,
each landmark positioned by the first keyframe that observes it), so the covisibility graph and
the landmarks' observer lists are rebuilt from the observations rather than stored.

================================  ============  ===============================================
entry                             dtype, shape  meaning
================================  ============  ===============================================
``slam_keyframe_ids``             i8 (K,)       keyframe ids (frame index), insertion order
``slam_keyframe_timestamps``      f8 (K,)       seconds
``slam_keyframe_world_from_cam``  f8 (K, 4, 4)  pose of each keyframe (left camera), metres
``slam_obs_counts``               i8 (K,)       observations of each keyframe
``slam_obs_landmark_ids``         i8 (M,)       observed landmark, keyframes concatenated
``slam_obs_measurements``         f8 (M, 3)     (uL, uR, v) pixels; uR NaN when monocular
``slam_obs_descriptors``          u1 (M, 32)    upright ORB descriptor of each observation
``slam_landmark_ids``             i8 (L,)       landmarks the map holds
``slam_landmark_positions``       f8 (L, 3)     metres, world frame
``slam_landmark_descriptors``     u1 (L, 32)    each landmark's descriptor (zeros when none)
``slam_landmark_has_descriptor``  b1 (L,)       whether the landmark has a descriptor
================================  ============  ===============================================

Observations of landmarks the map has since forgotten (culled by the back end) stay in their
keyframes, as in the live map, and are not positioned again on load.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vslam.geometry.se3 import check_poses
from vslam.map.keyframes import MapKeyframe
from vslam.map.slam_map import SlamMap

__all__ = ["SLAM_ENTRIES", "MapFormatError", "decode_slam_map", "encode_slam_map"]

DESCRIPTOR_BYTES = 32

#: Every entry of a stored SlamMap (all or none are present in a file).
SLAM_ENTRIES = (
    "slam_keyframe_ids",
    "slam_keyframe_timestamps",
    "slam_keyframe_world_from_cam",
    "slam_obs_counts",
    "slam_obs_landmark_ids",
    "slam_obs_measurements",
    "slam_obs_descriptors",
    "slam_landmark_ids",
    "slam_landmark_positions",
    "slam_landmark_descriptors",
    "slam_landmark_has_descriptor",
)


class MapFormatError(ValueError):
    """A map file is missing, foreign, corrupt, too new or inconsistent."""


def encode_slam_map(slam_map: SlamMap) -> dict[str, np.ndarray]:
    """The version-2 entries (table above) of `slam_map`.

    Raises:
        ValueError: a keyframe pose or a landmark position is not finite (nothing a later run
            could start from).
    """
    ids = slam_map.keyframe_ids
    kfs = [slam_map.keyframes[i] for i in ids]
    lm = slam_map.landmarks
    lm_ids = np.fromiter(lm.position, dtype=np.int64, count=len(lm))
    positions = np.array([lm.position[i] for i in lm_ids.tolist()]).reshape(-1, 3)
    has_desc = np.array([i in lm.descriptor for i in lm_ids.tolist()], dtype=bool)
    descriptors = np.zeros((len(lm_ids), DESCRIPTOR_BYTES), np.uint8)
    for row in np.flatnonzero(has_desc).tolist():
        descriptors[row] = lm.descriptor[int(lm_ids[row])]
    poses = np.array([kf.world_from_cam for kf in kfs], dtype=np.float64).reshape(-1, 4, 4)
    if not np.isfinite(poses).all():
        raise ValueError("the SLAM map has a keyframe pose with non-finite entries")
    if not np.isfinite(positions).all():
        raise ValueError("the SLAM map has a landmark with a non-finite position")

    def cat(parts: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
        return np.concatenate(parts) if parts else empty

    return {
        "slam_keyframe_ids": np.asarray(ids, dtype=np.int64),
        "slam_keyframe_timestamps": np.array([kf.timestamp for kf in kfs], dtype=np.float64),
        "slam_keyframe_world_from_cam": poses,
        "slam_obs_counts": np.array([kf.num_observations for kf in kfs], dtype=np.int64),
        "slam_obs_landmark_ids": cat(
            [np.asarray(kf.landmark_ids, np.int64) for kf in kfs], np.zeros(0, np.int64)
        ),
        "slam_obs_measurements": cat(
            [np.asarray(kf.measurements, np.float64) for kf in kfs], np.zeros((0, 3))
        ),
        "slam_obs_descriptors": cat(
            [np.asarray(kf.descriptors, np.uint8) for kf in kfs],
            np.zeros((0, DESCRIPTOR_BYTES), np.uint8),
        ),
        "slam_landmark_ids": lm_ids,
        "slam_landmark_positions": positions.astype(np.float64),
        "slam_landmark_descriptors": descriptors,
        "slam_landmark_has_descriptor": has_desc,
    }


def _entry(
    data: Mapping[str, np.ndarray], name: str, kind: str, shape: tuple[int | None, ...], where: str
) -> np.ndarray:
    """`data[name]` after checking its dtype kind ("i", "f", "u", "b") and shape (None: any)."""
    a = data[name]
    ok = a.ndim == len(shape) and all(
        s is None or s == d for s, d in zip(shape, a.shape, strict=True)
    )
    if not ok or a.dtype.kind != kind or (kind == "u" and a.dtype != np.uint8):
        wanted = tuple("N" if s is None else s for s in shape)
        raise MapFormatError(
            f"{where}: entry {name!r} has dtype {a.dtype} shape {a.shape}, expected kind "
            f"{kind!r} shape {wanted}"
        )
    return a


def _no_duplicates(ids: np.ndarray, what: str, where: str) -> None:
    unique, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise MapFormatError(f"{where}: duplicate {what} ids {unique[counts > 1][:10].tolist()}")


def decode_slam_map(data: Mapping[str, np.ndarray], where: str) -> SlamMap:
    """Check the version-2 entries of `data` and rebuild the `SlamMap` they hold.

    Args:
        data: the archive's entries (every name of `SLAM_ENTRIES`).
        where: the file, for messages.
    Raises:
        MapFormatError: an entry is missing or has the wrong dtype or shape, ids repeat,
            observation counts do not add up, a pose is not a finite rigid transform, a
            landmark position or a left-image measurement is not finite.
    """
    missing = [n for n in SLAM_ENTRIES if n not in data]
    if missing:
        raise MapFormatError(f"{where}: incomplete SLAM map, missing entries {missing}")
    kf_ids = _entry(data, "slam_keyframe_ids", "i", (None,), where)
    k = len(kf_ids)
    stamps = _entry(data, "slam_keyframe_timestamps", "f", (k,), where)
    poses = _entry(data, "slam_keyframe_world_from_cam", "f", (k, 4, 4), where)
    counts = _entry(data, "slam_obs_counts", "i", (k,), where)
    obs_ids = _entry(data, "slam_obs_landmark_ids", "i", (None,), where)
    m = len(obs_ids)
    meas = _entry(data, "slam_obs_measurements", "f", (m, 3), where)
    obs_desc = _entry(data, "slam_obs_descriptors", "u", (m, DESCRIPTOR_BYTES), where)
    lm_ids = _entry(data, "slam_landmark_ids", "i", (None,), where)
    n = len(lm_ids)
    positions = _entry(data, "slam_landmark_positions", "f", (n, 3), where)
    lm_desc = _entry(data, "slam_landmark_descriptors", "u", (n, DESCRIPTOR_BYTES), where)
    has_desc = _entry(data, "slam_landmark_has_descriptor", "b", (n,), where)
    _no_duplicates(kf_ids, "keyframe", where)
    _no_duplicates(lm_ids, "landmark", where)
    if (counts < 0).any() or int(counts.sum()) != m:
        raise MapFormatError(
            f"{where}: SLAM map observation counts sum to {int(counts.sum())} for {m} observations"
        )
    try:
        check_poses(poses, "keyframe world_from_cam")
    except ValueError as exc:
        raise MapFormatError(f"{where}: SLAM map {exc} (rows of slam_keyframe_ids)") from None
    if not np.isfinite(stamps).all():
        raise MapFormatError(f"{where}: keyframe timestamps are not all finite")
    if not np.isfinite(positions).all():
        raise MapFormatError(f"{where}: landmark positions are not all finite")
    if not np.isfinite(meas[:, [0, 2]]).all() or np.isinf(meas[:, 1]).any():
        raise MapFormatError(
            f"{where}: observation measurements must have finite uL and v, and uR finite or NaN"
        )
    checked = {
        "kf_ids": kf_ids, "stamps": stamps, "poses": poses, "counts": counts,
        "obs_ids": obs_ids, "meas": meas, "obs_desc": obs_desc, "lm_ids": lm_ids,
        "positions": positions, "lm_desc": lm_desc, "has_desc": has_desc,
    }  # fmt: skip
    return _rebuild(checked)


def _rebuild(v: dict[str, np.ndarray]) -> SlamMap:
    """SlamMap.add_keyframe in the saved order; each landmark enters with its first observer."""
    kf_ids, stamps, poses, counts = v["kf_ids"], v["stamps"], v["poses"], v["counts"]
    obs_ids, meas, obs_desc = v["obs_ids"], v["meas"], v["obs_desc"]
    lm_ids, positions = v["lm_ids"], v["positions"]
    position = dict(zip(lm_ids.tolist(), positions, strict=True))
    placed: set[int] = set()
    slam_map = SlamMap()
    start = 0
    for row, count in enumerate(counts.tolist()):
        ids = obs_ids[start : start + count].astype(np.int64)
        new = {}
        for lid in ids.tolist():
            if lid in position and lid not in placed:
                new[lid] = position[lid]
                placed.add(lid)
        keyframe = MapKeyframe(
            id=int(kf_ids[row]),
            timestamp=float(stamps[row]),
            world_from_cam=poses[row].astype(np.float64).copy(),
            landmark_ids=ids.copy(),
            measurements=meas[start : start + count].astype(np.float64).copy(),
            descriptors=obs_desc[start : start + count].copy(),
        )
        slam_map.add_keyframe(keyframe, new_landmarks=new)
        start += count
    unobserved = [lid for lid in lm_ids.tolist() if lid not in placed]
    if unobserved:  # positioned landmarks no keyframe observes (kept as they were)
        slam_map.landmarks.set_positions(unobserved, [position[i] for i in unobserved])
    # the saved descriptor is authoritative (fusion may have set another than the last seen)
    for lid, desc, has in zip(lm_ids.tolist(), v["lm_desc"], v["has_desc"].tolist(), strict=True):
        if has:
            slam_map.landmarks.descriptor[lid] = desc.copy()
        else:
            slam_map.landmarks.descriptor.pop(lid, None)
    return slam_map
