"""Which image pairs SfM matches, and matching them with pycolmap.

`match_features` fills the feature database's matches and verified two-view geometries for the
pairs a mode chooses:

- "hybrid" (default): each image against the next `overlap` ones in name order (COLMAP's
  sequential pairing, with its quadratic steps beyond) plus the `retrieval_images` images most
  like it by vocabulary-tree retrieval, which finds the loop pairs of a closed capture path and
  the neighbours of an unordered set. The vocabulary is trained on the run's own descriptors
  (`build_vocabulary`), so it needs no file and suits every scene.
- "sequential": the overlap only (ordered captures without loops; cheapest).
- "retrieval": retrieval only (unordered sets whose names say nothing about overlap).
- "exhaustive": every pair (quadratic in the number of images).

Pairs grow linearly with the number of images except in "exhaustive".
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap

log = logging.getLogger(__name__)

Matching = Literal["hybrid", "sequential", "retrieval", "exhaustive"]
MATCHING_MODES: tuple[str, ...] = ("hybrid", "sequential", "retrieval", "exhaustive")
#: Modes that need a vocabulary tree.
RETRIEVAL_MODES: tuple[str, ...] = ("hybrid", "retrieval")
#: SIFT descriptors are 128 bytes; the tree's Hamming embedding has COLMAP's 64 bits.
SIFT_DIM, EMBEDDING_BITS = 128, 64
#: Training descriptors per visual word, and the tree's size bounds: enough words to tell
#: views apart, few enough that training stays a small part of matching.
DESCRIPTORS_PER_WORD, MIN_WORDS, MAX_WORDS = 30, 64, 1024
#: Training descriptors in all (sampled evenly from every image).
MAX_TRAINING_DESCRIPTORS = 40_000


def build_vocabulary(
    db: Path, path: Path, *, seed: int = 0, num_threads: int = -1
) -> dict[str, Any]:
    """Train a vocabulary tree on a sample of the database's SIFT descriptors; write it to `path`.

    Every image gives the same number of descriptors (a seeded random sample), at most
    `MAX_TRAINING_DESCRIPTORS` in all; the tree has one word per `DESCRIPTORS_PER_WORD` of them,
    within [`MIN_WORDS`, `MAX_WORDS`].

    Returns:
        `{"words", "training_descriptors", "time_s"}`.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    with pycolmap.Database.open(str(db)) as database:
        ids = [im.image_id for im in database.read_all_images()]
        counts = [int(database.num_descriptors_for_image(i)) for i in ids]
        per_image = max(1, MAX_TRAINING_DESCRIPTORS // max(len(ids), 1))
        sample = []
        for image_id, count in zip(ids, counts, strict=True):
            if count == 0:
                continue
            data = np.asarray(database.read_descriptors(image_id).data)
            keep = rng.choice(count, size=min(count, per_image), replace=False)
            sample.append(data[np.sort(keep)])
    if not sample:
        raise ValueError("no descriptors to train a vocabulary on")
    train = np.ascontiguousarray(np.concatenate(sample).astype(np.float32))
    words = int(np.clip(len(train) // DESCRIPTORS_PER_WORD, MIN_WORDS, MAX_WORDS))
    index = pycolmap.VisualIndex.create(SIFT_DIM, EMBEDDING_BITS)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = words
    options.num_iterations = 10
    options.num_rounds = 1
    options.num_threads = int(num_threads)
    sift = pycolmap.FeatureExtractorType.SIFT
    index.build(options, pycolmap.FeatureDescriptorsFloat(sift, train))
    index.write(str(path))
    return {
        "words": int(index.num_visual_words()),
        "training_descriptors": int(len(train)),
        "time_s": round(time.perf_counter() - t0, 3),
    }


def match_features(
    db: Path,
    matching: str,
    *,
    overlap: int,
    num_threads: int,
    token: pycolmap.CancellationToken,
    retrieval_images: int = 5,
    work_dir: Path | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Match and verify the pairs `matching` chooses; return figures for the summary.

    Args:
        db: the pycolmap feature database (keypoints and descriptors extracted).
        matching: one of `MATCHING_MODES`.
        overlap: "hybrid", "sequential": images each image is matched with ahead of it.
        num_threads: matcher threads (-1: all cores).
        token: cancels pycolmap's matching when cancelled.
        retrieval_images: "hybrid", "retrieval": most similar images each image is matched with.
        work_dir: where the vocabulary tree is written (default: next to `db`).
        seed: seeds the vocabulary's descriptor sample.
    Returns:
        `{"mode", "pairs_matched", "pairs_verified", "time_s"}`, plus `overlap`,
        `retrieval_images` and `vocabulary` (words, training descriptors, time) where they apply.
    """
    if matching not in MATCHING_MODES:
        raise ValueError(f"unknown matching mode {matching!r}")
    t0 = time.perf_counter()
    stats: dict[str, Any] = {"mode": matching}
    match_opts = pycolmap.FeatureMatchingOptions()
    match_opts.num_threads = int(num_threads)
    vocab_path = (work_dir or db.parent) / "vocabulary.bin"
    if matching in RETRIEVAL_MODES:
        stats["vocabulary"] = build_vocabulary(db, vocab_path, seed=seed, num_threads=num_threads)
        stats["retrieval_images"] = int(retrieval_images)
    if matching in ("hybrid", "sequential"):
        stats["overlap"] = int(overlap)
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(overlap)
        pairing.num_threads = int(num_threads)
        if matching == "hybrid":
            pairing.loop_detection = True
            pairing.loop_detection_period = 1
            pairing.loop_detection_num_images = int(retrieval_images) + 1  # it retrieves itself
            pairing.vocab_tree_path = vocab_path
        pycolmap.match_sequential(
            str(db), matching_options=match_opts, pairing_options=pairing, cancellation_token=token
        )
    elif matching == "retrieval":
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = vocab_path
        pairing.num_images = int(retrieval_images) + 1  # the query image retrieves itself
        pairing.num_threads = int(num_threads)
        pycolmap.match_vocabtree(
            str(db), matching_options=match_opts, pairing_options=pairing, cancellation_token=token
        )
    else:
        pycolmap.match_exhaustive(str(db), matching_options=match_opts, cancellation_token=token)
    vocab_path.unlink(missing_ok=True)
    with pycolmap.Database.open(str(db)) as database:
        stats["pairs_matched"] = int(database.num_matched_image_pairs())
        stats["pairs_verified"] = int(database.num_verified_image_pairs())
    stats["time_s"] = round(time.perf_counter() - t0, 3)
    log.info(
        "matched %d pairs (%d verified, %s) in %.1f s",
        stats["pairs_matched"],
        stats["pairs_verified"],
        matching,
        stats["time_s"],
    )
    return stats
