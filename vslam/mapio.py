"""Map files: save a run's map (keyframes, poses, landmarks, observations, config) and load it back.

The file (`map.npz`, written by `vslam run` next to summary.json) is a NumPy ``.npz`` archive, so
any NumPy can read it without vslam, and it never needs pickle. Its entries:

==========================  ============  =====================================================
entry                       dtype, shape  meaning
==========================  ============  =====================================================
``magic``                   str           ``"vslam-map"``: identifies the file
``format_version``          int64         ``MAP_FORMAT_VERSION`` (2; version 1 is read too)
``meta``                    uint8 (B,)    UTF-8 JSON: camera, config, run flags, provenance
``timestamps``              f8 (N,)       seconds, every processed frame
``world_from_cam``          f8 (N, 4, 4)  pose of every frame (left camera), metres
``keyframe_indices``        i8 (K,)       rows of the keyframes in the two arrays above
``keyframe_frame_ids``      i8 (K,)       frame index of each keyframe (the observation keys)
``landmark_ids``            i8 (L,)       landmark identifiers
``landmarks``               f8 (L, 3)     landmark positions, metres, world frame
``landmark_colors``         u1 (L,)       grey level of each landmark
``statuses``                str (N,)      per-frame tracking status
``lost_frames``             i8 (F,)       frame indices where tracking was lost
``obs_keyframes``           i8 (Q,)       keyframes that have an observation list
``obs_counts``              i8 (Q,)       length of each list
``obs_landmark_ids``        i8 (M,)       observed landmark, lists concatenated
``obs_measurements``        f8 (M, 3)     stereo measurement (uL, uR, v), pixels
``image_names``             str (K,)      optional: left image of each keyframe, relative path
``keyframe_covariances``    f8 (K, 6, 6)  optional: each keyframe's marginal covariance (rx,
                                          ry, rz rad, tx, ty, tz m, camera frame); NaN: none
``descriptors``             (L, D)        optional: one descriptor per landmark
==========================  ============  =====================================================

Version 2 adds the persistent SLAM map (`vslam.map.SlamMap`) when the run kept one
(``meta["slam_map"]`` gives its counts, null otherwise): the ``slam_*`` entries of
`vslam.map.codec` (keyframes in insertion order with their timestamps, poses and per-observation
measurements and upright ORB descriptors, monocular ones with NaN uR; landmarks with positions
and descriptors). The covisibility graph is rebuilt from the observations on load. Only such a
map can start another run (`vslam.map.reuse.load_slam_map`); a version-1 file (no descriptors)
loads for export only. The optional per-landmark ``descriptors`` entry of version 1 is still
written when a producer passes it.

A file that is not a zip archive, a zip/npz without the magic entry, a truncated or corrupted
archive (every entry is CRC-checked on read), a newer format version or inconsistent shapes all
raise `MapFormatError` with a message naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam import __version__
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.io.atomic import atomic_write
from vslam.io.safe_npz import NpzLimitError, NpzLimits, check_npz
from vslam.map import SlamMap
from vslam.map.codec import SLAM_ENTRIES, MapFormatError, decode_slam_map, encode_slam_map
from vslam.map.meta import check_meta
from vslam.pipeline import PipelineConfig, PipelineResult
from vslam.types import FloatArray

log = logging.getLogger(__name__)

MAP_MAGIC = "vslam-map"
MAP_FORMAT_VERSION = 2
MAP_FILENAME = "map.npz"
_ZIP_MAGIC = b"PK\x03\x04"

_REQUIRED = (
    "magic",
    "format_version",
    "meta",
    "timestamps",
    "world_from_cam",
    "keyframe_indices",
    "keyframe_frame_ids",
    "landmark_ids",
    "landmarks",
    "landmark_colors",
    "statuses",
    "lost_frames",
    "obs_keyframes",
    "obs_counts",
    "obs_landmark_ids",
    "obs_measurements",
)


@dataclass
class SavedMap:
    """What a map file holds.

    Attributes:
        result: the run (poses, keyframes, landmarks, observations, ...), as `run_sequence`
            returned it; `result.slam_map` is the stored SlamMap of a version-2 file (None when
            the run kept none, and for version 1).
        config: the PipelineConfig of the run, or None when the writer did not know it.
        image_names: (K,) left image of each keyframe relative to the sequence folder (POSIX
            separators), or None when unknown.
        descriptors: (L, D) one descriptor per landmark (row order of `result.landmark_ids`),
            or None (the KLT front end has none).
        descriptor_type: name of the descriptor (e.g. "orb"), None without descriptors.
        info: the rest of the metadata: format version, vslam version, creation time (UTC),
            `extra` (what `write_outputs` got: sequence, layout, preset, ...), `config_source`.
        keyframe_frame_ids: (K,) frame index of each keyframe (the keys of
            `result.keyframe_observations`), aligned with `result.keyframe_indices`.
    """

    result: PipelineResult
    config: PipelineConfig | None = None
    image_names: list[str] | None = None
    descriptors: np.ndarray | None = None
    descriptor_type: str | None = None
    info: dict[str, Any] = field(default_factory=dict)
    keyframe_frame_ids: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        if self.keyframe_frame_ids is None:
            self.keyframe_frame_ids = keyframe_frame_ids(self.result)


# ---------------------------------------------------------------------------- config <-> dict
def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested) frozen config dataclass as a JSON-ready dict (tuples become lists)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a config dataclass instance, got {type(config).__name__}")
    return dataclasses.asdict(config)


def config_from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
    """Rebuild a config dataclass of type `cls` from `config_to_dict` output.

    Nested dataclass fields are rebuilt recursively; lists become tuples where the default is a
    tuple; keys this version does not know raise (a map from a newer vslam), missing keys take
    their defaults (a map from an older vslam).

    Raises:
        MapFormatError: unknown keys or values the dataclass rejects.
    """
    if not isinstance(data, dict):
        raise MapFormatError(f"{where}: expected an object, got {type(data).__name__}")
    default = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MapFormatError(f"{where}: unknown parameter(s) {unknown} (written by a newer vslam?)")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        current = getattr(default, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[name] = config_from_dict(type(current), value, f"{where}.{name}")
        elif isinstance(current, tuple) and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise MapFormatError(f"{where}: invalid value: {exc}") from exc


# ---------------------------------------------------------------------------- helpers
def keyframe_frame_ids(result: PipelineResult) -> NDArray[np.int64]:
    """(K,) frame index of every keyframe, aligned with `result.keyframe_indices` (rows).

    `PipelineResult.keyframe_observations` is keyed by frame index while `keyframe_indices` holds
    rows; the pipeline builds both from the same sorted keyframe list, so the sorted keys line up
    with the rows. A result without observations (or with a different count) falls back to the
    frame index of each row (`frame_indices`; rows themselves when it is absent).
    """
    rows = np.asarray(result.keyframe_indices, dtype=np.int64)
    explicit = getattr(result, "keyframe_frame_ids", None)
    if explicit is not None:
        return np.asarray(explicit, dtype=np.int64)
    keys = sorted(int(k) for k in result.keyframe_observations)
    if len(keys) == len(rows):
        return np.asarray(keys, dtype=np.int64)
    frames = getattr(result, "frame_indices", None)
    return np.asarray(frames, dtype=np.int64)[rows] if frames is not None else rows.copy()


def _camera_to_dict(camera: StereoCamera) -> dict[str, Any]:
    left = camera.left
    return {
        "fx": left.fx,
        "fy": left.fy,
        "cx": left.cx,
        "cy": left.cy,
        "width": left.width,
        "height": left.height,
        "baseline": camera.baseline,
    }


def _camera_from_dict(data: dict[str, Any], where: str) -> StereoCamera:
    try:
        left = PinholeCamera(
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            width=int(data["width"]),
            height=int(data["height"]),
        )
        return StereoCamera(left=left, baseline=float(data["baseline"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise MapFormatError(f"{where}: invalid camera in the metadata: {exc!r}") from exc


def _jsonable(value: Any) -> Any:
    """Make `extra` values JSON-ready (paths to str, numpy scalars to Python)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


# ---------------------------------------------------------------------------- save
def save_map(
    path: str | Path,
    result: PipelineResult,
    *,
    config: PipelineConfig | None = None,
    image_names: Sequence[str] | None = None,
    descriptors: np.ndarray | None = None,
    descriptor_type: str | None = None,
    extra: dict[str, Any] | None = None,
    config_source: str | None = None,
    keyframe_frame_ids: Sequence[int] | None = None,
) -> Path:
    """Write `result` (and its config) to a map file, atomically (temporary name + rename).

    Args:
        path: output file, conventionally `<run dir>/map.npz`.
        result: the run.
        config: the PipelineConfig used (stored as JSON); None stores null.
        image_names: (K,) left image of each keyframe, relative to the sequence folder.
        descriptors: (L, D) one row per landmark (order of `result.landmark_ids`), any numeric
            dtype; None when the front end has no descriptors.
        descriptor_type: descriptor name, required with `descriptors`.
        extra: JSON-ready provenance (sequence path, layout, preset, ...); a `sequence` path
            is also stored resolved to an absolute path (`sequence_resolved`).
        config_source: how `config` was obtained ("explicit", "preset", ...), for the record.
        keyframe_frame_ids: (K,) frame index of each keyframe when it differs from what
            `keyframe_frame_ids(result)` infers (e.g. `SavedMap.keyframe_frame_ids`).
    Returns:
        the path written.
    `result.slam_map`, when the run kept one, is stored too (the ``slam_*`` entries).

    Raises:
        ValueError: inconsistent shapes, a non-finite pose or position in the SLAM map
            (nothing is written).
    """
    arrays = _result_arrays(result)
    k = len(arrays["keyframe_indices"])
    if keyframe_frame_ids is not None:
        ids = np.asarray(keyframe_frame_ids, dtype=np.int64).reshape(-1)
        if len(ids) != k:
            raise ValueError(f"keyframe_frame_ids has {len(ids)} entries for {k} keyframes")
        arrays["keyframe_frame_ids"] = ids
    covs = np.full((k, 6, 6), np.nan)
    for row, frame in enumerate(arrays["keyframe_frame_ids"].tolist()):
        cov = result.keyframe_covariances.get(int(frame))
        if cov is not None:
            covs[row] = cov
    arrays["keyframe_covariances"] = covs
    if image_names is not None:
        names = [str(n) for n in image_names]
        if len(names) != k:
            raise ValueError(f"image_names has {len(names)} entries for {k} keyframes")
        arrays["image_names"] = np.asarray(names, dtype=np.str_).reshape(k)
    if descriptors is not None:
        desc = np.asarray(descriptors)
        if desc.ndim != 2 or desc.shape[0] != len(arrays["landmark_ids"]):
            raise ValueError(
                f"descriptors must have shape (L={len(arrays['landmark_ids'])}, D), "
                f"got {desc.shape}"
            )
        if desc.dtype.kind not in "uif":
            raise ValueError(f"descriptors must be numeric, got {desc.dtype}")
        if not descriptor_type:
            raise ValueError("descriptor_type is required with descriptors")
        arrays["descriptors"] = desc
    slam_counts = None
    if result.slam_map is not None:
        slam = encode_slam_map(result.slam_map)
        arrays.update(slam)
        slam_counts = {
            "keyframes": len(slam["slam_keyframe_ids"]),
            "landmarks": len(slam["slam_landmark_ids"]),
            "observations": len(slam["slam_obs_landmark_ids"]),
            "descriptor": "orb_upright",
        }
    meta = {
        "format": MAP_MAGIC,
        "format_version": MAP_FORMAT_VERSION,
        "vslam_version": __version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "camera": _camera_to_dict(result.camera),
        "config": None if config is None else config_to_dict(config),
        "config_source": config_source or ("explicit" if config is not None else None),
        "complete": bool(result.complete),
        "fps": float(result.fps),
        "tracking_fps": float(result.tracking_fps),
        "timings_ms": {str(k): float(v) for k, v in result.timings_ms.items()},
        "descriptors": None
        if descriptors is None
        else {"type": descriptor_type, "dtype": str(arrays["descriptors"].dtype)},
        "counts": {
            "frames": len(arrays["timestamps"]),
            "keyframes": k,
            "landmarks": len(arrays["landmark_ids"]),
            "observations": len(arrays["obs_landmark_ids"]),
        },
        "slam_map": slam_counts,
        "extra": _jsonable(extra or {}),
    }
    if isinstance(meta["extra"].get("sequence"), str):  # relative paths break in another cwd
        meta["extra"]["sequence_resolved"] = str(Path(meta["extra"]["sequence"]).resolve())
    meta_bytes = json.dumps(meta, allow_nan=False).encode("utf-8")
    header = {
        "magic": np.asarray(MAP_MAGIC),
        "format_version": np.asarray(MAP_FORMAT_VERSION, dtype=np.int64),
        "meta": np.frombuffer(meta_bytes, dtype=np.uint8),
    }
    out = Path(path)

    def _write(tmp: Path) -> None:
        with tmp.open("wb") as fh:
            np.savez_compressed(fh, **header, **arrays)

    atomic_write(out, _write)
    log.info(
        "saved map %s: %d frames, %d keyframes, %d landmarks, %d observations",
        out,
        meta["counts"]["frames"],
        k,
        meta["counts"]["landmarks"],
        meta["counts"]["observations"],
    )
    return out


def _result_arrays(result: PipelineResult) -> dict[str, np.ndarray]:
    n = len(result.timestamps)
    poses = np.asarray(result.world_from_cam, dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise ValueError(f"world_from_cam has shape {poses.shape} for {n} timestamps")
    lm_ids = np.asarray(result.landmark_ids, dtype=np.int64).reshape(-1)
    lm = np.asarray(result.landmarks, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(result.landmark_colors, dtype=np.uint8).reshape(-1)
    if not len(lm_ids) == len(lm) == len(colors):
        raise ValueError(
            f"landmark_ids ({len(lm_ids)}), landmarks ({len(lm)}) and landmark_colors "
            f"({len(colors)}) differ in length"
        )
    if len(result.statuses) != n:
        raise ValueError(f"{len(result.statuses)} statuses for {n} frames")
    obs_keys = sorted(int(k) for k in result.keyframe_observations)
    counts, ids, meas = [], [], []
    for key in obs_keys:
        o_ids, o_meas = result.keyframe_observations[key]
        o_ids = np.asarray(o_ids, dtype=np.int64).reshape(-1)
        o_meas = np.asarray(o_meas, dtype=np.float64).reshape(-1, 3)
        if len(o_ids) != len(o_meas):
            raise ValueError(
                f"keyframe {key}: {len(o_ids)} landmark ids for {len(o_meas)} measurements"
            )
        counts.append(len(o_ids))
        ids.append(o_ids)
        meas.append(o_meas)
    return {
        "timestamps": np.asarray(result.timestamps, dtype=np.float64).reshape(n),
        "world_from_cam": poses,
        "keyframe_indices": np.asarray(result.keyframe_indices, dtype=np.int64).reshape(-1),
        "keyframe_frame_ids": keyframe_frame_ids(result),
        "landmark_ids": lm_ids,
        "landmarks": lm,
        "landmark_colors": colors,
        "statuses": np.asarray(list(result.statuses), dtype=np.str_).reshape(n),
        "lost_frames": np.asarray(list(result.lost_frames), dtype=np.int64).reshape(-1),
        "obs_keyframes": np.asarray(obs_keys, dtype=np.int64),
        "obs_counts": np.asarray(counts, dtype=np.int64),
        "obs_landmark_ids": np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64),
        "obs_measurements": np.concatenate(meas) if meas else np.zeros((0, 3)),
    }


# ---------------------------------------------------------------------------- load
def map_path(path: str | Path) -> Path:
    """The map file `path` names: `path` itself, or `path/map.npz` when it is a folder."""
    p = Path(path)
    return p / MAP_FILENAME if p.is_dir() else p


def load_map(path: str | Path, limits: NpzLimits | None = None) -> SavedMap:
    """Read a map file written by `save_map`.

    The archive's directory and array headers are checked against `limits` (default
    `NpzLimits()`: entry count, uncompressed size, inflation ratio, no object arrays; see
    `vslam.io.safe_npz`) before any entry is read, and the metadata's types before use.

    Args:
        path: the map file, or a run output folder holding `map.npz`.
        limits: the archive's budgets.
    Raises:
        MapFormatError: missing, not a vslam map, corrupt, a newer format, inconsistent.
    """
    p = map_path(path)
    if not p.is_file():
        raise MapFormatError(f"{p}: map file is missing")
    with p.open("rb") as fh:
        head = fh.read(4)
    if head != _ZIP_MAGIC:
        raise MapFormatError(
            f"{p}: not a vslam map file (a map is a NumPy .npz archive starting with a zip "
            f"header; this file starts with {head!r})"
        )
    try:
        check_npz(p, limits)
    except NpzLimitError as exc:
        raise MapFormatError(f"{p}: refused: {exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, OSError, EOFError) as exc:
        raise MapFormatError(f"{p}: corrupt map file ({type(exc).__name__}: {exc})") from exc
    try:
        with np.load(p, allow_pickle=False) as archive:
            names = set(archive.files)
            if "magic" not in names:
                listed = ", ".join(sorted(names)[:8]) or "none"
                raise MapFormatError(
                    f"{p}: not a vslam map (a zip/npz archive without the 'magic' entry; "
                    f"entries: {listed})"
                )
            magic = archive["magic"]
            if magic.shape != () or magic.dtype.kind != "U" or str(magic) != MAP_MAGIC:
                raise MapFormatError(f"{p}: not a vslam map (magic is {magic!r})")
            version = int(archive["format_version"]) if "format_version" in names else -1
            if version > MAP_FORMAT_VERSION:
                raise MapFormatError(
                    f"{p}: map format version {version} is newer than this vslam reads "
                    f"({MAP_FORMAT_VERSION}); upgrade vslam"
                )
            if version < 1:
                raise MapFormatError(f"{p}: invalid map format version {version}")
            missing = [n for n in _REQUIRED if n not in names]
            if missing:
                raise MapFormatError(f"{p}: incomplete map, missing entries {missing}")
            data = {name: archive[name] for name in sorted(names)}
    except MapFormatError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
        raise MapFormatError(f"{p}: corrupt map file ({type(exc).__name__}: {exc})") from exc
    return _saved_map_from_arrays(data, p)


def _saved_map_from_arrays(data: dict[str, np.ndarray], p: Path) -> SavedMap:
    raw = data["meta"]
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise MapFormatError(f"{p}: entry 'meta' must be UTF-8 JSON bytes (uint8), got {raw.dtype}")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapFormatError(f"{p}: corrupt metadata ({str(exc)[:200]})") from exc
    except RecursionError:
        raise MapFormatError(f"{p}: corrupt metadata (nested too deep)") from None
    except ValueError as exc:  # a number of more than sys.get_int_max_str_digits() digits
        raise MapFormatError(f"{p}: corrupt metadata ({str(exc)[:200]})") from None
    if not isinstance(meta, dict) or meta.get("format") != MAP_MAGIC:
        raise MapFormatError(f"{p}: metadata is not a vslam map header")
    check_meta(meta, p)

    def arr(name: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
        a = data[name]
        ok = a.ndim == len(shape) and all(
            s is None or s == d for s, d in zip(shape, a.shape, strict=True)
        )
        if not ok or np.dtype(a.dtype).kind != np.dtype(dtype).kind:
            raise MapFormatError(
                f"{p}: entry {name!r} has dtype {a.dtype} shape {a.shape}, expected {dtype} "
                f"{tuple('N' if s is None else s for s in shape)}"
            )
        return a

    ts = arr("timestamps", "f8", (None,))
    n = len(ts)
    poses = arr("world_from_cam", "f8", (n, 4, 4))
    kf = arr("keyframe_indices", "i8", (None,))
    kf_ids = arr("keyframe_frame_ids", "i8", (len(kf),))
    if len(kf) and (kf.min() < 0 or kf.max() >= n):
        raise MapFormatError(f"{p}: keyframe_indices out of range for {n} frames")
    lm_ids = arr("landmark_ids", "i8", (None,))
    lm = arr("landmarks", "f8", (len(lm_ids), 3))
    colors = arr("landmark_colors", "u1", (len(lm_ids),))
    statuses = arr("statuses", "U", (n,))
    lost = arr("lost_frames", "i8", (None,))
    obs_keys = arr("obs_keyframes", "i8", (None,))
    obs_counts = arr("obs_counts", "i8", (len(obs_keys),))
    obs_ids = arr("obs_landmark_ids", "i8", (None,))
    obs_meas = arr("obs_measurements", "f8", (len(obs_ids), 3))
    if obs_counts.sum() != len(obs_ids) or (obs_counts < 0).any():
        raise MapFormatError(
            f"{p}: observation counts sum to {int(obs_counts.sum())} for {len(obs_ids)} entries"
        )
    observations: dict[int, tuple[NDArray[np.int64], FloatArray]] = {}
    start = 0
    for key, count in zip(obs_keys.tolist(), obs_counts.tolist(), strict=True):
        observations[int(key)] = (obs_ids[start : start + count], obs_meas[start : start + count])
        start += count
    covariances: dict[int, FloatArray] = {}
    if "keyframe_covariances" in data:
        covs = arr("keyframe_covariances", "f8", (len(kf), 6, 6))
        for frame, cov in zip(kf_ids.tolist(), covs, strict=True):
            if np.isfinite(cov).all():
                covariances[int(frame)] = cov
    camera = _camera_from_dict(meta.get("camera") or {}, str(p))
    result = PipelineResult(
        camera=camera,
        timestamps=ts,
        world_from_cam=poses,
        keyframe_indices=kf,
        landmark_ids=lm_ids,
        landmarks=lm,
        landmark_colors=colors,
        statuses=[str(s) for s in statuses.tolist()],
        lost_frames=[int(i) for i in lost.tolist()],
        timings_ms={str(k): float(v) for k, v in (meta.get("timings_ms") or {}).items()},
        fps=float(meta.get("fps", 0.0)),
        tracking_fps=float(meta.get("tracking_fps", 0.0)),
        complete=bool(meta.get("complete", True)),
        keyframe_observations=observations,
        slam_map=_slam_map_of(data, meta, p),
        keyframe_covariances=covariances,
    )
    config = None
    if meta.get("config") is not None:
        config = config_from_dict(PipelineConfig, meta["config"], f"{p}: config")
    image_names = None
    if "image_names" in data:
        image_names = [str(s) for s in arr("image_names", "U", (len(kf),)).tolist()]
    descriptors = None
    descriptor_type = None
    if "descriptors" in data:
        descriptors = data["descriptors"]
        if descriptors.ndim != 2 or descriptors.shape[0] != len(lm_ids):
            raise MapFormatError(
                f"{p}: descriptors have shape {descriptors.shape} for {len(lm_ids)} landmarks"
            )
        descriptor_type = (meta.get("descriptors") or {}).get("type")
    info = {
        k: meta.get(k)
        for k in ("format_version", "vslam_version", "created_utc", "config_source", "extra")
    }
    return SavedMap(
        result=result,
        config=config,
        image_names=image_names,
        descriptors=descriptors,
        descriptor_type=descriptor_type,
        info=info,
        keyframe_frame_ids=kf_ids,
    )


def _slam_map_of(data: dict[str, np.ndarray], meta: dict[str, Any], p: Path) -> SlamMap | None:
    """The stored SlamMap of a version-2 file (None when the run kept none, and in version 1)."""
    if int(data["format_version"]) < 2:
        return None
    present = [n for n in SLAM_ENTRIES if n in data]
    if meta.get("slam_map") is None and not present:
        return None
    return decode_slam_map(data, str(p))
