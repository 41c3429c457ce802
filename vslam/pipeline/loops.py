"""Loop closing and relocalisation: ask the place database, verify geometrically, act.

Every keyframe is a query before it joins the database. Candidates must be older than
`min_separation` keyframes and not already well connected to the query in the covisibility
graph (those are the local map's business). A candidate is verified by stereo PnP RANSAC of the
query's observations against the landmarks of the candidate and its covisible neighbours, and a
loop is closed only when verified places agree over `consecutive` keyframes. Closing fuses the
query's landmarks with the old ones they matched and adds a relative-pose factor, in the same
iSAM2 graph (or, for a large correction, through the keyframes' pose graph first).

Relocalisation asks the same database with a lost frame's features and verifies the same way;
one verified frame is enough there, since the pose is then tracked and checked frame to frame.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.config import Config, ConfigError
from vslam.frontend.config import FrontendConfig
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3
from vslam.map import MapKeyframe, MapPoints, SlamMap
from vslam.map.places import PlaceConfig, PlaceDatabase
from vslam.map.verify import ConsistencyGate, PlaceMatch, verify_place
from vslam.types import FloatArray

log = logging.getLogger(__name__)

__all__ = ["LoopConfig", "LoopDetector", "PlaceHit"]


@dataclass(frozen=True)
class LoopConfig(Config):
    """Loop closure and relocalisation parameters.

    Attributes:
        enabled: look for loops at every keyframe (needs the back end).
        relocalize: after a tracking loss, localise frames in the map before starting a new
            map segment.
        min_separation: a loop candidate is at least this many keyframes older than the query.
        max_shared: candidates sharing more than this fraction of the query's observations are
            already connected (no loop to close).
        group_size: the candidate and its most covisible neighbours whose landmarks verify it.
        consecutive: verified places must agree over this many consecutive keyframes.
        min_fused: a loop needs at least this many inliers that are duplicates (other ids than
            the old landmarks they match); fewer means the query already tracks that place.
        max_candidates: candidates verified per query.
        query_descriptors: descriptors a query asks the database with (an even sample; the
            verification uses them all).
        rotation_sigma_deg, translation_sigma_m: the relative-pose loop factor's noise.
        max_relocalize_frames: lost frames tried for relocalisation before a new map segment
            starts (when a saved map is being localised in, or in localise-only mode, it never
            starts).
        places: place database and geometric verification parameters.
    """

    enabled: bool = True
    relocalize: bool = True
    min_separation: int = 8
    max_shared: float = 0.1
    group_size: int = 5
    consecutive: int = 2
    min_fused: int = 20
    max_candidates: int = 3
    query_descriptors: int = 250
    rotation_sigma_deg: float = 1.0
    translation_sigma_m: float = 0.1
    max_relocalize_frames: int = 30
    places: PlaceConfig = field(default_factory=PlaceConfig)

    def __post_init__(self) -> None:
        if self.min_separation < 1:
            raise ConfigError(f"min_separation must be >= 1 keyframe, got {self.min_separation}")
        if not 0 <= self.max_shared <= 1:
            raise ConfigError(f"max_shared must be a fraction in [0, 1], got {self.max_shared}")
        if self.group_size < 1 or self.max_candidates < 1 or self.query_descriptors < 1:
            raise ConfigError("group_size, max_candidates and query_descriptors must be >= 1")
        if self.min_fused < 0:
            raise ConfigError(f"min_fused must be >= 0, got {self.min_fused}")
        if self.consecutive < 1:
            raise ConfigError(f"consecutive must be >= 1, got {self.consecutive}")
        if self.rotation_sigma_deg <= 0 or self.translation_sigma_m <= 0:
            raise ConfigError("loop factor sigmas must be > 0")
        if self.max_relocalize_frames < 0:
            raise ConfigError(
                f"max_relocalize_frames must be >= 0, got {self.max_relocalize_frames}"
            )

    @property
    def sigmas(self) -> FloatArray:
        """(6,) rotation (rad) then translation (m) sigmas of the loop factor."""
        r = np.deg2rad(self.rotation_sigma_deg)
        t = self.translation_sigma_m
        return np.array([r, r, r, t, t, t])


@dataclass(frozen=True)
class PlaceHit:
    """A query verified against an earlier place.

    Attributes:
        query: frame index of the query (keyframe or lost frame).
        match: frame index of the candidate keyframe.
        group: the candidate and the neighbours whose landmarks verified it.
        world_from_cam: (4, 4) query pose in the map, from the verification.
        match_from_query: (4, 4) relative pose from the candidate to the query.
        pairs: (P, 2) int64 (query landmark id, map landmark id) of the inliers with different
            ids (duplicates to fuse); for a lost frame the first column is the query row.
        num_inliers: PnP inliers.
        points: the candidate group's landmarks (the local map to continue with).
    """

    query: int
    match: int
    group: frozenset[int]
    world_from_cam: FloatArray
    match_from_query: FloatArray
    pairs: NDArray[np.int64]
    num_inliers: int
    points: MapPoints


class LoopDetector:
    """Place database over the map's keyframes, with verification and the consistency gate."""

    def __init__(
        self,
        camera: StereoCamera,
        slam_map: SlamMap,
        config: LoopConfig,
        frontend: FrontendConfig | None = None,
    ) -> None:
        self.camera = camera
        self.frontend = frontend
        self.map = slam_map
        self.config = config
        self.places = PlaceDatabase(config.places)
        self.gate = ConsistencyGate(config.consecutive)
        for kf in slam_map.keyframe_ids:  # a reused map: its keyframes are places already
            self.places.add(kf, slam_map.keyframes[kf].descriptors)

    def _verify(
        self, query_id: int, meas: FloatArray, desc: NDArray[np.uint8], candidates: list[int]
    ) -> list[PlaceHit]:
        hits = []
        for cand in candidates:
            group = self.map.local_keyframes(cand, self.config.group_size)
            points = self.map.points(self.map.observed_by(group))
            if len(points) == 0:
                continue
            found: PlaceMatch | None = verify_place(
                self.camera,
                meas,
                desc,
                points.ids,
                points.positions,
                points.descriptors,
                self.config.places,
                self.frontend,
            )
            if found is None:
                continue
            match_from_query = invert_se3(self.map.pose(cand)) @ found.world_from_cam
            hits.append(
                PlaceHit(
                    query_id,
                    cand,
                    frozenset(group),
                    found.world_from_cam,
                    match_from_query,
                    np.stack([found.query_rows, found.map_ids], axis=1).astype(np.int64),
                    found.num_inliers,
                    points,
                )
            )
        return hits

    def _query_sample(self, descriptors: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """At most `query_descriptors` rows, evenly spread (the search is linear in them)."""
        n, m = len(descriptors), self.config.query_descriptors
        if n <= m:
            return descriptors
        return descriptors[np.linspace(0, n - 1, m).astype(np.int64)]

    def verify(self, keyframe: MapKeyframe, candidates: list[int]) -> list[PlaceHit]:
        """Verify a keyframe's observations against given candidate keyframes' places."""
        return self._verify(keyframe.id, keyframe.measurements, keyframe.descriptors, candidates)

    def detect_loop(self, keyframe: MapKeyframe) -> PlaceHit | None:
        """Query with a new keyframe (already in the map), then add it to the database.

        Returns the verified, consistent loop to close, or None.
        """
        cfg = self.config
        order = self.map.keyframe_ids
        pos = order.index(keyframe.id) if keyframe.id in self.map.keyframes else len(order)
        recent = set(order[max(0, pos - cfg.min_separation) :])
        # Keyframes sharing more than max_shared of the query's observations are connected.
        most = int(np.floor(cfg.max_shared * max(keyframe.num_observations, 1)))
        connected = set(self.map.covisibility.neighbours(keyframe.id, min_shared=most + 1))
        hits: list[PlaceHit] = []
        if len(self.places) and cfg.enabled:
            cands = self.places.query(
                self._query_sample(keyframe.descriptors),
                exclude=recent | connected,
                max_candidates=cfg.max_candidates,
            )
            ids = [c.keyframe_id for c in cands]
            hits = self._verify(keyframe.id, keyframe.measurements, keyframe.descriptors, ids)
        self.places.add(keyframe.id, keyframe.descriptors)
        confirmed = self.gate.update(keyframe.id, [set(h.group) for h in hits])
        if not confirmed:
            return None
        best = max((hits[i] for i in confirmed), key=lambda h: h.num_inliers)
        rows, map_ids = best.pairs[:, 0], best.pairs[:, 1]
        query_ids = keyframe.landmark_ids[rows]
        differ = query_ids != map_ids
        pairs = np.stack([query_ids[differ], map_ids[differ]], axis=1)
        if len(pairs) < cfg.min_fused:
            # The inliers are mostly landmarks the query already tracks (far points seen all
            # the way): the place is connected already, there is no loop to close.
            log.debug(
                "keyframe %d: place %d verified but only %d of %d inliers are duplicates",
                keyframe.id,
                best.match,
                len(pairs),
                best.num_inliers,
            )
            return None
        log.info(
            "keyframe %d: loop with keyframe %d (%d inliers, %d landmarks to fuse)",
            keyframe.id,
            best.match,
            best.num_inliers,
            len(pairs),
        )
        return dataclasses.replace(best, pairs=pairs.astype(np.int64))

    def relocalize(
        self, frame_index: int, meas: FloatArray, desc: NDArray[np.uint8]
    ) -> PlaceHit | None:
        """Localise a lost frame's (N, 3) stereo measurements with (N, 32) descriptors in the
        map; the best verified place, or None."""
        if not len(self.places):
            return None
        cands = self.places.query(
            self._query_sample(desc), max_candidates=self.config.max_candidates
        )
        hits = self._verify(frame_index, meas, desc, [c.keyframe_id for c in cands])
        return max(hits, key=lambda h: h.num_inliers) if hits else None
