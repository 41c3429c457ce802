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

import contextlib
import logging
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap

log = logging.getLogger(__name__)

Matching = Literal["hybrid", "sequential", "retrieval", "exhaustive"]
MATCHING_MODES: tuple[str, ...] = ("hybrid", "sequential", "retrieval", "exhaustive")
#: The pairing options of the non-exhaustive modes.
PairingOptions = pycolmap.SequentialPairingOptions | pycolmap.VocabTreePairingOptions
#: Modes that need a vocabulary tree.
RETRIEVAL_MODES: tuple[str, ...] = ("hybrid", "retrieval")
#: SIFT descriptors are 128 bytes; the tree's Hamming embedding has COLMAP's 64 bits.
SIFT_DIM, EMBEDDING_BITS = 128, 64
#: Training descriptors per visual word, and the tree's size bounds: enough words to tell
#: views apart, few enough that training stays a small part of matching.
DESCRIPTORS_PER_WORD, MIN_WORDS, MAX_WORDS = 30, 64, 1024
#: Training descriptors in all (sampled evenly from every image).
MAX_TRAINING_DESCRIPTORS = 20_000


#: The start of what faiss's k-means prints to the process's stderr (C stdio, past Python's
#: logging) when it has fewer than 39 training points per centroid: expected for a tree trained
#: on one run's descriptors, whose coarse quantiser has ~2 sqrt(words) centroids over the words.
FAISS_CLUSTERING_WARNING = "WARNING clustering "


@contextlib.contextmanager
def _faiss_warnings_to_log() -> Iterator[None]:
    """Route what native code writes to file descriptor 2 meanwhile through a temporary file:
    faiss's clustering warnings go to this module's log at DEBUG, anything else is written back
    to stderr unchanged. (The descriptor is the process's: another thread's stderr output in the
    meantime is delayed, not lost.)"""
    with tempfile.TemporaryFile() as sink:
        saved = os.dup(2)
        try:
            os.dup2(sink.fileno(), 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            other = []
            for line in sink.read().decode(errors="replace").splitlines(keepends=True):
                if line.startswith(FAISS_CLUSTERING_WARNING):
                    log.debug("faiss: %s", line.rstrip())
                else:
                    other.append(line)
            if other:
                os.write(2, "".join(other).encode())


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
    with _faiss_warnings_to_log():  # they say the tree is small, which it is by design
        index.build(options, pycolmap.FeatureDescriptorsFloat(sift, train))
    index.write(str(path))
    return {
        "words": int(index.num_visual_words()),
        "training_descriptors": int(len(train)),
        "time_s": round(time.perf_counter() - t0, 3),
    }


def _pairing_options(
    matching: str, overlap: int, retrieval_images: int, vocab_path: Path, num_threads: int
) -> PairingOptions:
    """COLMAP's pairing options for a non-exhaustive mode: vocabulary-tree retrieval for
    "retrieval", sequential pairing (with loop detection by retrieval for "hybrid") otherwise."""
    if matching == "retrieval":
        vocab = pycolmap.VocabTreePairingOptions()
        vocab.vocab_tree_path = vocab_path
        vocab.num_images = int(retrieval_images) + 1  # the query image retrieves itself
        vocab.num_threads = int(num_threads)
        return vocab
    options = pycolmap.SequentialPairingOptions()
    options.overlap = int(overlap)
    options.num_threads = int(num_threads)
    if matching == "hybrid":
        options.loop_detection = True
        options.loop_detection_period = 1
        options.loop_detection_num_images = int(retrieval_images) + 1  # and itself
        options.vocab_tree_path = vocab_path
    return options


def choose_pairs(db: Path, options: PairingOptions) -> list[tuple[str, str]]:
    """The image-name pairs `options` (from `_pairing_options`) choose, each once, from COLMAP's
    pair generators."""
    retrieval = isinstance(options, pycolmap.VocabTreePairingOptions)
    with pycolmap.Database.open(str(db)) as database:
        names = {im.image_id: str(im.name) for im in database.read_all_images()}
        generator = (
            pycolmap.VocabTreePairGenerator(options, database)
            if retrieval
            else pycolmap.SequentialPairGenerator(options, database)
        )
        ids = {(min(a, b), max(a, b)) for a, b in generator.all_pairs() if a != b}
    return sorted((names[a], names[b]) for a, b in ids)


def _match_unlisted(
    db: Path,
    options: PairingOptions,
    match_opts: pycolmap.FeatureMatchingOptions,
    token: pycolmap.CancellationToken,
) -> None:
    """The same pairs as `choose_pairs`, matched by pycolmap's pairing entry points (image by
    image: slower, but with no list file, for image names with spaces)."""
    match = (
        pycolmap.match_vocabtree
        if isinstance(options, pycolmap.VocabTreePairingOptions)
        else pycolmap.match_sequential
    )
    match(str(db), matching_options=match_opts, pairing_options=options, cancellation_token=token)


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
    if matching == "exhaustive":
        pycolmap.match_exhaustive(str(db), matching_options=match_opts, cancellation_token=token)
    else:
        options = _pairing_options(matching, overlap, retrieval_images, vocab_path, num_threads)
        pairs = choose_pairs(db, options)
        pair_file = vocab_path.with_name("pairs.txt")
        if any(any(c.isspace() for c in a + b) for a, b in pairs):
            # a pair list separates names by spaces: let pycolmap's own pairing run instead
            _match_unlisted(db, options, match_opts, token)
        else:
            pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = pair_file
            # one call over the whole list: pycolmap matches it in large parallel blocks,
            # about twice as fast per pair as the image-by-image batches of match_sequential
            try:
                pycolmap.match_image_pairs(
                    str(db),
                    matching_options=match_opts,
                    pairing_options=imported,
                    cancellation_token=token,
                )
            finally:
                pair_file.unlink(missing_ok=True)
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
