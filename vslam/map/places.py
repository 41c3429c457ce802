"""Place recognition: which earlier keyframes look like this one?

A `PlaceDatabase` keeps every keyframe's upright ORB descriptors (256-bit) in a faiss binary
index whose labels are keyframe ids. A query looks up the `neighbours` nearest stored
descriptors (Hamming distance) of each of its descriptors; every neighbour within `max_hamming`
bits is a vote for its keyframe, at most one vote per keyframe per query descriptor. A vote is
weighted by how distinctive the query descriptor is (tf-idf's idea: a descriptor that is near
descriptors of many keyframes says little about any one of them), and a keyframe's score is its
weighted votes over sqrt(n_query * n_keyframe), so a keyframe with many descriptors is not
favoured for its size alone. Candidates under `min_score`, with fewer than `min_votes` votes,
or under `min_ratio` of the best score are dropped. A candidate is only a hypothesis: the
caller verifies it geometrically (`vslam.map.verify`).

The index is exact (`IndexBinaryFlat`) up to `ivf_threshold` descriptors; beyond it the
database switches once to an inverted-file index (`IndexBinaryIVF`, trained on a seeded sample
of the stored descriptors), which scans about `ivf_nprobe / ivf_nlist` of them per query
descriptor. Both take keyframe ids as labels and remove a keyframe in place. Excluded keyframes
(the query's own neighbourhood) are dropped from an over-fetched neighbour list.

The database keeps the descriptors it indexes, so `to_arrays` / `from_arrays` save it as plain
arrays and rebuild it (map reuse).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from vslam.config import Config, ConfigError, lookup_preset

logger = logging.getLogger(__name__)

__all__ = ["DESCRIPTOR_BITS", "PRESETS", "PlaceCandidate", "PlaceConfig", "PlaceDatabase"]

#: Bits per ORB descriptor; descriptors are (N, DESCRIPTOR_BITS // 8) uint8 rows.
DESCRIPTOR_BITS = 256
_BYTES = DESCRIPTOR_BITS // 8


@dataclass(frozen=True)
class PlaceConfig(Config):
    """Thresholds of place recognition and of its geometric verification.

    Database query (`PlaceDatabase.query`):
        max_hamming: a stored descriptor within this Hamming distance (bits, of 256) of a query
            descriptor is a vote for its keyframe.
        neighbours: nearest stored descriptors looked up per query descriptor.
        idf: weight each vote by log(1 + K / k_q), K the keyframes in the database and k_q the
            keyframes the query descriptor votes for; off counts every vote as 1.
        min_votes: a candidate needs at least this many voting query descriptors.
        min_score: and a normalised score of at least this.
        min_ratio: and at least this fraction of the best candidate's score.
        max_candidates: at most this many candidates, best first.

    Index (`PlaceDatabase`):
        ivf_threshold: descriptors above which the exact flat index is replaced by an IVF index.
        ivf_nlist: inverted lists of the IVF index (k-means centroids).
        ivf_nprobe: lists visited per query descriptor.
        overfetch: the search looks up `overfetch * neighbours` descriptors, drops those of
            excluded keyframes and keeps the nearest `neighbours` (faiss's own id filter slows
            the flat search down several times, and the IVF index has none).
        seed: seeds the IVF training sample and k-means.
        num_threads: faiss's OpenMP threads, set when a database is made (None leaves faiss's
            default, every core; OpenMP threads that compete with the rest of the pipeline for
            the cores spin and slow each other down).

    Verification (`vslam.map.verify.verify_place`):
        match_max_hamming: a descriptor match needs a Hamming distance of at most this, bits.
        match_ratio: Lowe's ratio test: best distance < match_ratio * second-best distance.
        min_inliers: PnP inliers needed to accept a place.
        min_inlier_ratio: and inliers / descriptor matches at least this.
        ransac_iterations: RANSAC iteration cap (matches to an old place have more outliers than
            frame-to-frame tracks).
        max_rms: largest accepted RMS stereo reprojection error of the inliers, px.
    """

    max_hamming: int = 40
    neighbours: int = 10
    idf: bool = True
    min_votes: int = 15
    min_score: float = 0.02
    min_ratio: float = 0.5
    max_candidates: int = 5
    ivf_threshold: int = 100_000
    ivf_nlist: int = 256
    ivf_nprobe: int = 16
    overfetch: int = 4
    seed: int = 0
    num_threads: int | None = 1
    match_max_hamming: int = 50
    match_ratio: float = 0.8
    min_inliers: int = 30
    min_inlier_ratio: float = 0.25
    ransac_iterations: int = 1000
    max_rms: float = 1.5

    def __post_init__(self) -> None:
        for name in ("max_hamming", "match_max_hamming"):
            if not 0 <= getattr(self, name) <= DESCRIPTOR_BITS:
                raise ConfigError(f"{name} must be in [0, {DESCRIPTOR_BITS}] bits")
        for name in ("neighbours", "max_candidates", "ivf_nlist", "ivf_nprobe", "overfetch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.min_votes < 1:
            raise ConfigError(f"min_votes must be >= 1, got {self.min_votes}")
        if self.min_score < 0 or not 0 <= self.min_ratio <= 1:
            raise ConfigError("min_score must be >= 0 and min_ratio in [0, 1]")
        if self.num_threads is not None and self.num_threads < 1:
            raise ConfigError(f"num_threads must be >= 1 or None, got {self.num_threads}")
        if self.ivf_threshold < 40 * self.ivf_nlist:
            raise ConfigError(
                f"ivf_threshold ({self.ivf_threshold}) must be at least 40 descriptors per IVF "
                f"list ({40 * self.ivf_nlist} for ivf_nlist={self.ivf_nlist})"
            )
        if not 0 < self.match_ratio <= 1:
            raise ConfigError(f"match_ratio must be in (0, 1], got {self.match_ratio}")
        if self.min_inliers < 4:
            raise ConfigError(f"min_inliers must be >= 4 (P3P + check), got {self.min_inliers}")
        if not 0 <= self.min_inlier_ratio <= 1:
            raise ConfigError(f"min_inlier_ratio must be in [0, 1], got {self.min_inlier_ratio}")
        if self.ransac_iterations < 1 or self.max_rms <= 0:
            raise ConfigError("ransac_iterations must be >= 1 and max_rms > 0")

    @classmethod
    def preset(cls, name: str) -> PlaceConfig:
        """The named preset: a key of :data:`PRESETS`."""
        return lookup_preset(PRESETS, name, "place-recognition")


PRESETS: dict[str, Callable[[], PlaceConfig]] = {"default": PlaceConfig}
"""Preset name -> factory returning the :class:`PlaceConfig` (the defaults were measured on
kitti_seqA, kitti_raw_0001 and the rendered room)."""


@dataclass(frozen=True)
class PlaceCandidate:
    """A keyframe that looks like the query.

    Attributes:
        keyframe_id: the stored keyframe.
        score: normalised (idf-weighted) votes / sqrt(n_query * n_keyframe), in [0, ~log K].
        votes: query descriptors that voted for it.
    """

    keyframe_id: int
    score: float
    votes: int


def check_descriptors(descriptors: np.ndarray, what: str = "descriptors") -> NDArray[np.uint8]:
    """`descriptors` as a C-contiguous (N, 32) uint8 array; ValueError naming `what` otherwise."""
    arr = np.asarray(descriptors)
    if arr.dtype != np.uint8 or arr.ndim != 2 or arr.shape[1] != _BYTES:
        raise ValueError(f"{what} must be (N, {_BYTES}) uint8, got {arr.shape} {arr.dtype}")
    return np.ascontiguousarray(arr)


class PlaceDatabase:
    """Keyframe descriptors in a faiss binary index, queried by voting.

    Args:
        config: thresholds and index parameters.
    """

    def __init__(self, config: PlaceConfig | None = None) -> None:
        self.config = config or PlaceConfig()
        if self.config.num_threads is not None:
            faiss.omp_set_num_threads(int(self.config.num_threads))
        self._descriptors: dict[int, NDArray[np.uint8]] = {}
        self._index: Any = faiss.IndexBinaryIDMap(faiss.IndexBinaryFlat(DESCRIPTOR_BITS))
        self._ivf = False

    # ---------------------------------------------------------------------------------------
    # Contents
    # ---------------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Number of keyframes stored."""
        return len(self._descriptors)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._descriptors

    def __iter__(self) -> Iterator[int]:
        return iter(self._descriptors)

    @property
    def num_descriptors(self) -> int:
        """Descriptors in the index."""
        return int(self._index.ntotal)

    @property
    def index_kind(self) -> str:
        """ "flat" (exact) or "ivf"."""
        return "ivf" if self._ivf else "flat"

    @property
    def nbytes(self) -> int:
        """Approximate memory of the index and the stored copies, bytes (32 B codes + 8 B labels
        in the index, the 32 B copy kept for rebuilding)."""
        return self.num_descriptors * (2 * _BYTES + 8)

    def add(self, keyframe_id: int, descriptors: np.ndarray) -> None:
        """Index a keyframe's (N, 32) uint8 descriptors under `keyframe_id`.

        Raises:
            ValueError: the id is already stored, or the descriptors have the wrong shape/type.
        """
        kf = int(keyframe_id)
        if kf in self._descriptors:
            raise ValueError(f"keyframe {kf} is already in the place database")
        desc = check_descriptors(descriptors, f"descriptors of keyframe {kf}").copy()
        self._descriptors[kf] = desc
        if len(desc):
            self._index.add_with_ids(desc, np.full(len(desc), kf, np.int64))
        if not self._ivf and self.num_descriptors > self.config.ivf_threshold:
            self._build_ivf()

    def remove(self, keyframe_id: int) -> bool:
        """Forget a keyframe (culled from the map); False when it was not stored."""
        kf = int(keyframe_id)
        if self._descriptors.pop(kf, None) is None:
            return False
        self._index.remove_ids(faiss.IDSelectorBatch(np.array([kf], np.int64)))
        return True

    def descriptors(self, keyframe_id: int) -> NDArray[np.uint8]:
        """(N, 32) uint8 descriptors stored for a keyframe (KeyError when absent)."""
        return self._descriptors[int(keyframe_id)]

    def to_arrays(self) -> tuple[NDArray[np.int64], NDArray[np.uint8]]:
        """Everything stored as plain arrays: (D,) int64 keyframe id per row, (D, 32) uint8."""
        if not self._descriptors:
            return np.zeros(0, np.int64), np.zeros((0, _BYTES), np.uint8)
        ids = np.concatenate([np.full(len(d), kf, np.int64) for kf, d in self._descriptors.items()])
        return ids, np.concatenate(list(self._descriptors.values()))

    @classmethod
    def from_arrays(
        cls,
        keyframe_ids: np.ndarray,
        descriptors: np.ndarray,
        config: PlaceConfig | None = None,
    ) -> PlaceDatabase:
        """Rebuild a database from (D,) keyframe ids and (D, 32) uint8 rows (`to_arrays`).

        Keyframes are added in order of first appearance of their id.

        Raises:
            ValueError: mismatched lengths or bad descriptors.
        """
        ids = np.asarray(keyframe_ids).reshape(-1)
        desc = check_descriptors(descriptors)
        if ids.shape[0] != desc.shape[0] or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(
                f"need one integer keyframe id per descriptor row, got {ids.shape} {ids.dtype} "
                f"ids for {desc.shape[0]} rows"
            )
        db = cls(config)
        order = np.argsort(ids, kind="stable")
        kfs, starts = np.unique(ids[order], return_index=True)
        groups = np.split(order, starts[1:])
        for i in np.argsort(order[starts], kind="stable").tolist():
            db.add(int(kfs[i]), desc[groups[i]])
        return db

    def _build_ivf(self) -> None:
        """Replace the flat index by an IVF index trained on a seeded sample of the contents."""
        cfg = self.config
        ids, desc = self.to_arrays()
        rng = np.random.default_rng(cfg.seed)
        sample = min(len(desc), 40 * cfg.ivf_nlist)
        train = desc[np.sort(rng.choice(len(desc), sample, replace=False))]
        ivf = faiss.IndexBinaryIVF(
            faiss.IndexBinaryFlat(DESCRIPTOR_BITS), DESCRIPTOR_BITS, cfg.ivf_nlist
        )
        ivf.cp.seed = int(cfg.seed)
        ivf.cp.niter = 10
        ivf.train(train)
        ivf.nprobe = int(cfg.ivf_nprobe)
        ivf.add_with_ids(desc, ids)
        self._index = ivf
        self._ivf = True
        logger.info(
            "place database: %d descriptors of %d keyframes moved to an IVF index (%d lists)",
            len(desc),
            len(self),
            cfg.ivf_nlist,
        )

    # ---------------------------------------------------------------------------------------
    # Query
    # ---------------------------------------------------------------------------------------

    def _neighbours(
        self, query: NDArray[np.uint8], exclude: NDArray[np.int64]
    ) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
        """(n_q, k) Hamming distances and keyframe labels (-1: none) of the nearest stored
        descriptors, excluded keyframes left out."""
        k = self.config.neighbours
        dist, labels = self._index.search(query, k * self.config.overfetch)
        if len(exclude):
            labels = np.where(np.isin(labels, exclude), -1, labels)
        # Keep the k nearest survivors of each row (stable: distances stay sorted).
        order = np.argsort(labels < 0, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(dist, order, 1), np.take_along_axis(labels, order, 1)

    def _score(
        self, query: NDArray[np.uint8], exclude: Collection[int]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """Keyframes that got a vote (K,), their votes (K,) and normalised scores (K,)."""
        cfg = self.config
        none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
        if len(query) == 0 or self.num_descriptors == 0:
            return none
        excl = np.unique(np.fromiter((int(e) for e in exclude), np.int64))
        dist, labels = self._neighbours(query, excl)
        # One vote per (query descriptor, keyframe): sort each row's labels, keep first ones.
        labels = np.sort(np.where(dist <= cfg.max_hamming, labels, -1), axis=1)
        ok = labels >= 0
        ok[:, 1:] &= labels[:, 1:] != labels[:, :-1]
        if not ok.any():
            return none
        q_rows = np.broadcast_to(np.arange(len(query))[:, None], labels.shape)[ok]
        kfs = labels[ok]
        if cfg.idf:
            per_query = np.bincount(q_rows, minlength=len(query))
            weight = np.log1p(len(self) / per_query[q_rows])
        else:
            weight = np.ones(len(kfs))
        cand, inverse = np.unique(kfs, return_inverse=True)
        votes = np.bincount(inverse, minlength=len(cand))
        sums = np.bincount(inverse, weights=weight, minlength=len(cand))
        sizes = np.array([len(self._descriptors[int(c)]) for c in cand], np.float64)
        return cand, votes, sums / np.sqrt(len(query) * sizes)

    def query(
        self,
        descriptors: np.ndarray,
        exclude: Collection[int] = (),
        max_candidates: int | None = None,
    ) -> list[PlaceCandidate]:
        """Stored keyframes that look like the query, best first.

        Args:
            descriptors: (n_q, 32) uint8 descriptors of the query frame.
            exclude: keyframe ids that may not be candidates (the query's own neighbourhood);
                their descriptors are dropped from each over-fetched neighbour list before the
                nearest `neighbours` are kept, so they crowd out older keyframes less.
            max_candidates: overrides `config.max_candidates`.
        Returns:
            At most `max_candidates` `PlaceCandidate`s passing `min_votes`, `min_score` and
            `min_ratio`, by decreasing score (ties by keyframe id).
        """
        cfg = self.config
        limit = cfg.max_candidates if max_candidates is None else int(max_candidates)
        cand, votes, scores = self._score(check_descriptors(descriptors, "query"), exclude)
        keep = (votes >= cfg.min_votes) & (scores >= cfg.min_score)
        if limit < 1 or not keep.any():
            return []
        keep &= scores >= cfg.min_ratio * scores[keep].max()
        order = sorted(np.flatnonzero(keep).tolist(), key=lambda i: (-scores[i], int(cand[i])))
        return [
            PlaceCandidate(int(cand[i]), float(scores[i]), int(votes[i])) for i in order[:limit]
        ]

    def scores(self, descriptors: np.ndarray, exclude: Collection[int] = ()) -> dict[int, float]:
        """{keyframe id: score} of every keyframe that got a vote, thresholds ignored (for
        diagnostics and tuning)."""
        cand, _, scores = self._score(check_descriptors(descriptors, "query"), exclude)
        return dict(zip(cand.tolist(), scores.tolist(), strict=True))
