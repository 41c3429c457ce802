"""Checks of what `Isam2Backend.add_keyframe` is given, before anything is staged."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vslam.backend.graph import MAX_LANDMARK_ID
from vslam.types import FloatArray

__all__ = ["checked_guesses", "checked_sightings"]


def checked_sightings(
    mode: str,
    landmark_ids: np.ndarray | None,
    measurements: np.ndarray | None,
    mono_ids: np.ndarray | None,
    mono_uv: np.ndarray | None,
) -> tuple[
    NDArray[np.int64] | None, FloatArray | None, NDArray[np.int64] | None, FloatArray | None
]:
    """A keyframe's sightings as arrays: (K,) ids with (K, 3) stereo or, in `mode` "mono",
    (K, 2) measurements, and (J,) ids with (J, 2) monocular pixels (None where not given).

    Raises:
        ValueError: wrongly shaped measurements, or an id outside [0, 2**56).
    """
    ids = meas = extra_ids = extra_uv = None
    if landmark_ids is not None and measurements is not None:
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        meas = np.asarray(measurements, dtype=np.float64)
        width = 3 if mode == "stereo" else 2
        if meas.shape != (len(ids), width):
            raise ValueError(f"{mode} measurements must be (K, {width}), got {meas.shape}")
    if mono_ids is not None and mono_uv is not None:
        extra_ids = np.asarray(mono_ids, dtype=np.int64).reshape(-1)
        extra_uv = np.asarray(mono_uv, dtype=np.float64)
        if extra_uv.shape != (len(extra_ids), 2):
            raise ValueError(f"mono_uv must be (J, 2), got {extra_uv.shape}")
    for name, arr in (("landmark_ids", ids), ("mono_ids", extra_ids)):
        if arr is not None and len(arr) and not (0 <= arr.min() and arr.max() < MAX_LANDMARK_ID):
            raise ValueError(f"{name} must be in [0, 2**56), got {arr.min()}..{arr.max()}")
    return ids, meas, extra_ids, extra_uv


def checked_guesses(landmark_guesses: dict[int, np.ndarray] | None) -> dict[int, FloatArray]:
    """The finite (3,) landmark guesses (a non-finite one counts as none).

    Raises:
        ValueError: a guess that is not a 3-vector.
    """
    guesses: dict[int, FloatArray] = {}
    for lid, guess in (landmark_guesses or {}).items():
        if not 0 <= int(lid) < MAX_LANDMARK_ID:
            raise ValueError(f"landmark_guesses has id {lid}; ids must be in [0, 2**56)")
        point = np.asarray(guess, dtype=np.float64)
        if point.size != 3:
            raise ValueError(
                f"landmark_guesses[{lid}] must be a 3-vector (m, world frame), "
                f"got shape {point.shape}"
            )
        if np.isfinite(point).all():
            guesses[int(lid)] = point.reshape(3)
    return guesses
