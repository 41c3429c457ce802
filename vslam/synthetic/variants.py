"""Test sequences made from a real one: there and back (a revisit), a blackout, a disparity offset.

A variant is a lazy `StereoSequence` over another sequence's frames: frame i of the variant
decodes frame `source_index[i]` of the source when it is asked for, changes its exposure,
blacks it out or shifts its right image sideways, and is renumbered `i`. Ground truth follows
the frame order, so a variant of a sequence with ground truth has exact ground truth too. The
variant says which of its frames are the revisit (`is_return`) and which are black
(`is_black`), for tests and benchmarks, and `write_variant` stores it in the project's folder
format with those masks in `variant.json`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame, StereoSequence
from vslam.geometry.camera import StereoCamera
from vslam.io.folder import write_folder_sequence
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = [
    "VARIANT_FILE",
    "SequenceVariant",
    "blackout",
    "disparity_offset",
    "there_and_back",
    "write_variant",
]

#: Name of the file `write_variant` stores the variant's frame masks in.
VARIANT_FILE = "variant.json"


def _frame_period(seq: StereoSequence) -> float:
    """Median time between frames of `seq`, seconds (0.1 s for a single frame)."""
    ts = np.asarray(seq.timestamps, dtype=np.float64)
    if ts.shape[0] < 2:
        return 0.1
    return float(np.median(np.diff(ts)))


class SequenceVariant:
    """A `StereoSequence` showing the frames of another one, reordered, re-exposed or black.

    Frame i is frame `source_index[i]` of `source` with both images multiplied by `gain[i]`,
    plus Gaussian noise of `noise_sigma[i]` grey levels seeded by (seed, i, side), rounded and
    clipped to uint8; or, where `is_black[i]`, two all-zero images. Frames where gain is 1, the
    noise 0 and the frame not black are the source's images byte for byte. A non-zero
    `disparity_shift` moves every right image's content `-disparity_shift` pixels along its rows
    (bilinear, edge pixels replicated), so every measured disparity uL - uR changes by
    `+disparity_shift` pixels: a rectification error as real rigs have them.

    Attributes:
        name: "<source name>+<kind>".
        camera: the source's camera.
        source: the sequence the frames come from.
        timestamps: (N,) float64 seconds, strictly increasing.
        groundtruth: (N, 4, 4) float64 world_from_cam0, the source's poses in the new frame
            order, or None when the source has none.
        source_index: (N,) int64 source frame of each frame.
        gain: (N,) float64 exposure gain of each frame (1 = unchanged).
        noise_sigma: (N,) float64 sensor noise added to each frame, grey levels (0 = none).
        is_return: (N,) bool, True for the frames of the way back of `there_and_back`.
        is_black: (N,) bool, True for the blacked-out frames.
        disparity_shift: pixels added to every disparity by shifting the right images.
        params: the arguments that made the variant (kind and values), JSON-serialisable.
    """

    def __init__(
        self,
        source: StereoSequence,
        kind: str,
        source_index: np.ndarray,
        timestamps: np.ndarray,
        gain: np.ndarray | None = None,
        noise_sigma: np.ndarray | None = None,
        is_return: np.ndarray | None = None,
        is_black: np.ndarray | None = None,
        seed: int = 0,
        params: dict[str, Any] | None = None,
        disparity_shift: float = 0.0,
    ) -> None:
        idx = np.asarray(source_index, dtype=np.int64).reshape(-1)
        n = idx.shape[0]
        if n == 0:
            raise ValueError("a sequence variant needs at least one frame")
        if idx.min() < 0 or idx.max() >= len(source):
            raise ValueError(
                f"source_index must lie in [0, {len(source)}), got {idx.min()}..{idx.max()}"
            )
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if ts.shape != (n,) or not np.isfinite(ts).all() or (np.diff(ts) <= 0).any():
            raise ValueError(f"timestamps must be {n} finite, strictly increasing seconds")

        def per_frame(values: np.ndarray | None, default: float | bool, dtype: type) -> NDArray:
            if values is None:
                return np.full(n, default, dtype=dtype)
            arr = np.asarray(values, dtype=dtype).reshape(-1)
            if arr.shape != (n,):
                raise ValueError(f"per-frame arrays must have shape ({n},), got {arr.shape}")
            return arr

        self.source: StereoSequence = source
        self.name: str = f"{source.name}+{kind}"
        self.camera: StereoCamera = source.camera
        self.timestamps: FloatArray = ts
        gt = source.groundtruth
        self.groundtruth: FloatArray | None = (
            None if gt is None else np.ascontiguousarray(np.asarray(gt)[idx])
        )
        self.source_index: NDArray[np.int64] = idx
        self.gain: FloatArray = per_frame(gain, 1.0, np.float64)
        self.noise_sigma: FloatArray = per_frame(noise_sigma, 0.0, np.float64)
        self.is_return: NDArray[np.bool_] = per_frame(is_return, False, np.bool_)
        self.is_black: NDArray[np.bool_] = per_frame(is_black, False, np.bool_)
        if (self.gain < 0).any() or (self.noise_sigma < 0).any():
            raise ValueError("gain and noise_sigma must be >= 0")
        if not np.isfinite(disparity_shift) or abs(disparity_shift) > 0.25 * source.camera.width:
            raise ValueError(
                f"disparity_shift must be finite and within a quarter of the image width, "
                f"got {disparity_shift}"
            )
        self.disparity_shift = float(disparity_shift)
        self.seed = int(seed)
        self.params: dict[str, Any] = {"kind": kind, **(params or {})}

    def __len__(self) -> int:
        return int(self.source_index.shape[0])

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def __repr__(self) -> str:
        return (
            f"SequenceVariant(name={self.name!r}, frames={len(self)}, "
            f"return={int(self.is_return.sum())}, black={int(self.is_black.sum())})"
        )

    def _expose(self, image: NDArray[np.uint8], index: int, side: int) -> NDArray[np.uint8]:
        gain, sigma = self.gain[index], self.noise_sigma[index]
        if gain == 1.0 and sigma == 0.0:
            return image
        out = image.astype(np.float32) * np.float32(gain)
        if sigma > 0:
            rng = np.random.default_rng([self.seed, index, side])
            out += rng.standard_normal(image.shape, dtype=np.float32) * np.float32(sigma)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    def frame(self, index: int) -> StereoFrame:
        """Frame `index` (negative counts from the end), decoded from the source now.

        Raises:
            IndexError: index out of range.
        """
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        i = int(index) % n
        timestamp = float(self.timestamps[i])
        if self.is_black[i]:
            black = np.zeros((self.camera.height, self.camera.width), np.uint8)
            return StereoFrame(index=i, timestamp=timestamp, left=black, right=black.copy())
        src = self.source.frame(int(self.source_index[i]))
        right = src.right
        if self.disparity_shift != 0.0:
            shift = np.array([[1.0, 0.0, -self.disparity_shift], [0.0, 1.0, 0.0]])
            size = (right.shape[1], right.shape[0])
            right = cv2.warpAffine(
                right, shift, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
        return StereoFrame(
            index=i,
            timestamp=timestamp,
            left=self._expose(src.left, i, 0),
            right=self._expose(right, i, 1),
        )


def there_and_back(
    seq: StereoSequence,
    step: int = 2,
    gain: float = 0.8,
    noise_sigma: float = 2.0,
    seed: int = 0,
) -> SequenceVariant:
    """`seq` forward, then backward to its first frame over every `step`-th frame, re-exposed.

    The way back shows source frames `(0, step, 2 step, ...)` below the last frame, in reverse
    order (the last frame is not repeated, frame 0 is always the final one), with both images
    multiplied by `gain` plus Gaussian noise of `noise_sigma` grey levels, so no revisit image is
    byte-identical to its first visit. Timestamps continue at the source's frame period.

    Args:
        seq: the source sequence (N >= 2 frames).
        step: source frames advanced per frame on the way back (>= 1).
        gain: exposure gain of the way back (> 0).
        noise_sigma: sensor noise of the way back, grey levels (>= 0).
        seed: seeds the noise.
    Returns:
        A variant of N + ceil((N - 1) / step) frames; `is_return` marks the way back.
    """
    n = len(seq)
    if n < 2:
        raise ValueError(f"there_and_back needs at least 2 frames, {seq.name} has {n}")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    if not gain > 0 or noise_sigma < 0:
        raise ValueError(f"gain must be > 0 and noise_sigma >= 0, got {gain}, {noise_sigma}")
    back = np.arange(0, n - 1, step, dtype=np.int64)[::-1]
    index = np.concatenate([np.arange(n, dtype=np.int64), back])
    ts0 = float(np.asarray(seq.timestamps)[0])
    timestamps = ts0 + np.arange(index.shape[0], dtype=np.float64) * _frame_period(seq)
    is_return = np.arange(index.shape[0]) >= n
    return SequenceVariant(
        seq,
        "there_and_back",
        index,
        timestamps,
        gain=np.where(is_return, gain, 1.0),
        noise_sigma=np.where(is_return, noise_sigma, 0.0),
        is_return=is_return,
        seed=seed,
        params={"step": step, "gain": gain, "noise_sigma": noise_sigma, "seed": seed},
    )


def blackout(seq: StereoSequence, start: int, count: int = 5) -> SequenceVariant:
    """`seq` with frames start .. start + count - 1 all black (both images), the rest unchanged.

    Timestamps and ground truth are the source's (the black frames keep their true poses).
    """
    n = len(seq)
    if count < 1 or start < 0 or start + count > n:
        raise ValueError(
            f"blackout of frames {start}..{start + count - 1} does not fit in {n} frames "
            "(start >= 0, count >= 1)"
        )
    index = np.arange(n, dtype=np.int64)
    is_black = (index >= start) & (index < start + count)
    return SequenceVariant(
        seq,
        "blackout",
        index,
        np.asarray(seq.timestamps, dtype=np.float64),
        is_black=is_black,
        params={"start": start, "count": count},
    )


def disparity_offset(seq: StereoSequence, pixels: float) -> SequenceVariant:
    """`seq` with every disparity changed by `pixels` (its right images shifted by -pixels).

    The calibration is left as it is, so the variant is `seq` seen by a rig whose rectification
    is `pixels` of disparity off: depth comes out too far for pixels < 0 and too near for
    pixels > 0, most for far points (Z = f b / d). Timestamps and ground truth are the source's.
    """
    if pixels == 0:
        raise ValueError("a disparity offset of 0 pixels is the source itself")
    index = np.arange(len(seq), dtype=np.int64)
    return SequenceVariant(
        seq,
        "disparity_offset",
        index,
        np.asarray(seq.timestamps, dtype=np.float64),
        params={"pixels": float(pixels)},
        disparity_shift=pixels,
    )


def write_variant(variant: SequenceVariant, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write `variant` in the folder format (`vslam.io.folder.write_folder_sequence`).

    Besides the images, `calib.yaml`, `times.txt` and `groundtruth.txt`, it writes
    `variant.json`: the source name, the variant's parameters and the per-frame `source_index`,
    `is_return` and `is_black` lists (readers of the folder format ignore it).

    Returns:
        The output folder.
    Raises:
        FileExistsError: `out_dir` already holds images and `overwrite` is False.
    """
    out = write_folder_sequence(
        out_dir,
        variant.camera,
        variant,
        variant.timestamps,
        variant.groundtruth,
        overwrite=overwrite,
    )
    meta = {
        "source": variant.source.name,
        **variant.params,
        "source_index": variant.source_index.tolist(),
        "is_return": variant.is_return.tolist(),
        "is_black": variant.is_black.tolist(),
    }
    (out / VARIANT_FILE).write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    logger.info("wrote %s (%d frames) to %s", variant.name, len(variant), out)
    return out
