"""Exceptions raised by the dataset readers and the trajectory / point-cloud files."""

from __future__ import annotations


class SequenceError(ValueError):
    """A dataset, calibration, image or trajectory file is missing, malformed or inconsistent.

    The message always names the offending file (or folder) and says what is wrong with it.
    """


class TrajectoryFormatError(SequenceError):
    """A trajectory file (TUM, KITTI, EuRoC CSV) has a malformed line; the message names it."""
