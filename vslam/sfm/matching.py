"""Which image pairs SfM matches, and matching them with pycolmap.

`match_features` fills the feature database's matches and verified two-view geometries for the
pairs a mode chooses:

- "exhaustive": every pair (quadratic in the number of images);
- "sequential": each image against the next `overlap` ones in name order (ordered captures).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Literal

import pycolmap

log = logging.getLogger(__name__)

Matching = Literal["sequential", "exhaustive"]
MATCHING_MODES: tuple[str, ...] = ("sequential", "exhaustive")


def match_features(
    db: Path,
    matching: str,
    *,
    overlap: int,
    num_threads: int,
    token: pycolmap.CancellationToken,
) -> dict[str, Any]:
    """Match and verify the pairs `matching` chooses; return figures for the summary.

    Args:
        db: the pycolmap feature database (keypoints and descriptors extracted).
        matching: one of `MATCHING_MODES`.
        overlap: "sequential": images each image is matched with ahead of it.
        num_threads: matcher threads (-1: all cores).
        token: cancels pycolmap's matching when cancelled.
    Returns:
        `{"mode", "pairs_matched", "pairs_verified", "time_s"}`.
    """
    t0 = time.perf_counter()
    match_opts = pycolmap.FeatureMatchingOptions()
    match_opts.num_threads = int(num_threads)
    if matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(overlap)
        pycolmap.match_sequential(
            str(db), matching_options=match_opts, pairing_options=pairing, cancellation_token=token
        )
    elif matching == "exhaustive":
        pycolmap.match_exhaustive(str(db), matching_options=match_opts, cancellation_token=token)
    else:
        raise ValueError(f"unknown matching mode {matching!r}")
    with pycolmap.Database.open(str(db)) as database:
        matched = int(database.num_matched_image_pairs())
        verified = int(database.num_verified_image_pairs())
    return {
        "mode": matching,
        "pairs_matched": matched,
        "pairs_verified": verified,
        "time_s": round(time.perf_counter() - t0, 3),
    }
