"""Tests of the sequence variants (vslam.synthetic.variants) on the bundled sample, kitti_seqA."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE

from vslam.frames import StereoFrame, StereoSequence
from vslam.io import FolderSequence, open_sequence
from vslam.synthetic.variants import (
    VARIANT_FILE,
    SequenceVariant,
    blackout,
    disparity_offset,
    there_and_back,
    write_variant,
)


class CountingSequence:
    """A real sequence that records which frames were decoded (to check variants are lazy)."""

    def __init__(self, inner: StereoSequence) -> None:
        self.inner = inner
        self.name, self.camera = inner.name, inner.camera
        self.timestamps, self.groundtruth = inner.timestamps, inner.groundtruth
        self.decoded: list[int] = []

    def __len__(self) -> int:
        return len(self.inner)

    def __iter__(self) -> Iterator[StereoFrame]:
        return (self.frame(i) for i in range(len(self)))

    def frame(self, index: int) -> StereoFrame:
        self.decoded.append(index)
        return self.inner.frame(index)


@pytest.fixture(scope="module")
def sample() -> FolderSequence:
    """The bundled 40-frame rendered arc with exact ground truth."""
    return FolderSequence(SAMPLE)


def test_there_and_back_order_ground_truth_and_timestamps(sample: FolderSequence) -> None:
    n = len(sample)
    v = there_and_back(sample)
    assert isinstance(v, StereoSequence)
    assert len(v) == n + len(range(0, n - 1, 2))  # forward, then 38, 36, ..., 0
    back = list(range(0, n - 1, 2))[::-1]
    assert v.source_index.tolist() == list(range(n)) + back
    assert v.source_index[-1] == 0 and v.source_index[n] == n - 2  # last frame not repeated
    assert v.is_return.tolist() == [False] * n + [True] * len(back)
    assert not v.is_black.any()
    assert sample.groundtruth is not None and v.groundtruth is not None
    assert np.array_equal(v.groundtruth, sample.groundtruth[v.source_index])
    assert np.allclose(v.groundtruth[-1], sample.groundtruth[0])
    period = np.median(np.diff(sample.timestamps))
    assert np.allclose(np.diff(v.timestamps), period) and v.timestamps[0] == sample.timestamps[0]
    assert v.camera == sample.camera and v.name == f"{sample.name}+there_and_back"
    frames = list(v)
    assert [f.index for f in frames] == list(range(len(v)))
    assert [f.timestamp for f in frames] == v.timestamps.tolist()
    assert v.frame(-1).index == len(v) - 1
    with pytest.raises(IndexError):
        v.frame(len(v))


def test_there_and_back_re_exposes_the_way_back(sample: FolderSequence) -> None:
    n = len(sample)
    v = there_and_back(sample, gain=0.8, noise_sigma=2.0, seed=3)
    for i in (0, n - 1):  # forward frames are the source's bytes
        f, s = v.frame(i), sample.frame(i)
        assert np.array_equal(f.left, s.left) and np.array_equal(f.right, s.right)
    for i in (n, n + 5, len(v) - 1):
        f, s = v.frame(i), sample.frame(int(v.source_index[i]))
        for got, src in ((f.left, s.left), (f.right, s.right)):
            assert got.shape == src.shape and got.dtype == np.uint8
            assert not np.array_equal(got, src)
            residual = got.astype(float) - 0.8 * src.astype(float)
            assert abs(residual.mean()) < 0.2 and 1.7 < residual.std() < 2.3
            assert got.mean() / src.mean() == pytest.approx(0.8, abs=0.01)
        assert not np.array_equal(f.left, f.right)
    # a revisit of frame 0 differs from frame 0 itself, and left and right noise differ
    assert not np.array_equal(v.frame(len(v) - 1).left, v.frame(0).left)


def test_there_and_back_is_deterministic(sample: FolderSequence) -> None:
    a, b = there_and_back(sample, seed=5), there_and_back(sample, seed=5)
    c = there_and_back(sample, seed=6)
    i = len(sample) + 3
    assert np.array_equal(a.frame(i).left, b.frame(i).left)
    assert np.array_equal(a.frame(i).right, b.frame(i).right)
    assert not np.array_equal(a.frame(i).left, c.frame(i).left)
    # the noise depends on the frame, not on the order frames are read in
    late = there_and_back(sample, seed=5)
    assert np.array_equal(late.frame(i).left, a.frame(i).left)


def test_variants_decode_lazily(sample: FolderSequence) -> None:
    counting = CountingSequence(sample)
    v = there_and_back(counting)
    assert counting.decoded == []  # building it reads no image
    v.frame(len(sample) + 2)
    assert counting.decoded == [len(sample) - 6]
    b = blackout(counting, 10, 5)
    b.frame(12)
    assert counting.decoded == [len(sample) - 6]  # a black frame decodes nothing


def test_blackout(sample: FolderSequence) -> None:
    v = blackout(sample, 10, 5)
    assert len(v) == len(sample) and v.name == f"{sample.name}+blackout"
    assert np.flatnonzero(v.is_black).tolist() == [10, 11, 12, 13, 14]
    assert np.array_equal(v.timestamps, sample.timestamps)
    assert v.groundtruth is not None and np.array_equal(v.groundtruth, sample.groundtruth)
    for i in (9, 15):
        assert np.array_equal(v.frame(i).left, sample.frame(i).left)
        assert np.array_equal(v.frame(i).right, sample.frame(i).right)
    for i in range(10, 15):
        f = v.frame(i)
        assert f.index == i and f.left.shape == (sample.camera.height, sample.camera.width)
        assert not f.left.any() and not f.right.any()
    assert int(blackout(sample, 0).is_black.sum()) == 5


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda s: blackout(s, 38, 5), "does not fit"),
        (lambda s: blackout(s, -1), "does not fit"),
        (lambda s: blackout(s, 3, 0), "does not fit"),
        (lambda s: there_and_back(s, step=0), "step"),
        (lambda s: disparity_offset(s, 0.0), "0 pixels"),
        (lambda s: disparity_offset(s, float("nan")), "finite"),
        (lambda s: disparity_offset(s, 400.0), "quarter"),
        (lambda s: there_and_back(s, gain=0.0), "gain"),
        (lambda s: there_and_back(s, noise_sigma=-1.0), "noise_sigma"),
        (lambda s: SequenceVariant(s, "x", np.array([0, 40]), np.array([0.0, 0.1])), "[0, 40)"),
        (lambda s: SequenceVariant(s, "x", np.array([0, 1]), np.array([0.1, 0.1])), "increasing"),
    ],
)
def test_bad_arguments_are_refused(sample: FolderSequence, make, fragment: str) -> None:
    with pytest.raises(ValueError) as info:
        make(sample)
    assert fragment in str(info.value)


def test_write_variant_round_trip(sample: FolderSequence, tmp_path: Path) -> None:
    v = there_and_back(sample, step=4)
    out = write_variant(v, tmp_path / "tab")
    back = open_sequence(out)
    assert len(back) == len(v) and back.camera == v.camera
    assert np.allclose(back.timestamps, v.timestamps, atol=1e-9)
    assert back.groundtruth is not None and v.groundtruth is not None
    assert np.allclose(back.groundtruth, v.groundtruth, atol=1e-6)
    for i in (0, len(sample), len(v) - 1):
        assert np.array_equal(back.frame(i).left, v.frame(i).left)
        assert np.array_equal(back.frame(i).right, v.frame(i).right)
    meta = json.loads((out / VARIANT_FILE).read_text())
    assert meta["kind"] == "there_and_back" and meta["step"] == 4
    assert meta["source_index"] == v.source_index.tolist()
    assert meta["is_return"] == v.is_return.tolist()
    with pytest.raises(FileExistsError):
        write_variant(v, out)
    assert len(open_sequence(write_variant(blackout(sample, 2), out, overwrite=True))) == 40


@pytest.mark.data
def test_variants_of_kitti_seq_a(kitti_seq_a: Path) -> None:
    seq = open_sequence(kitti_seq_a)
    assert len(seq) == 51
    v = there_and_back(seq)
    assert len(v) == 51 + 25
    assert v.groundtruth is not None
    assert np.allclose(v.groundtruth[-1], np.eye(4), atol=1e-6)  # back at frame 0
    gt_path = v.groundtruth[:, :3, 3]
    assert np.linalg.norm(gt_path[50] - gt_path[0]) > 40.0  # far away at the turning point
    f, s = v.frame(60), seq.frame(int(v.source_index[60]))
    assert f.left.shape == (370, 1226)
    assert f.left.mean() / s.left.mean() == pytest.approx(0.8, abs=0.01)
    b = blackout(seq, 23)
    assert not b.frame(25).left.any() and np.array_equal(b.frame(28).left, seq.frame(28).left)


def test_disparity_offset_shifts_measured_disparities(sample: FolderSequence) -> None:
    """Block-matched disparities of the variant are the source's plus the offset (sub-pixel)."""
    import cv2

    def disparities(seq: StereoSequence) -> np.ndarray:
        f = seq.frame(5)
        sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=96, blockSize=7)
        return sgbm.compute(f.left, f.right).astype(np.float64) / 16.0

    for pixels in (-1.0, 1.5):
        v = disparity_offset(sample, pixels)
        assert v.name == f"{sample.name}+disparity_offset" and v.params["pixels"] == pixels
        assert np.array_equal(v.frame(5).left, sample.frame(5).left)
        assert v.groundtruth is not None and sample.groundtruth is not None
        assert np.array_equal(v.groundtruth, sample.groundtruth)
        d0, d1 = disparities(sample), disparities(v)
        valid = (d0 > 4) & (d1 > 4)
        valid[:, :120] = False  # the left band the right camera does not see
        assert valid.mean() > 0.3
        assert float(np.median(d1[valid] - d0[valid])) == pytest.approx(pixels, abs=0.15)
