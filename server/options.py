"""Run options of jobs and sessions, and how they become a `PipelineConfig`.

Shared by the API (validated when a job is submitted, so a bad value is a 422 and not a failed
job) and by the worker processes (which build the same config from the same dict).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    from vslam.geometry import StereoCamera
    from vslam.pipeline import PipelineConfig

Preset = Literal["kitti", "kitti_accurate", "euroc", "synthetic", "default"]
JobMode = Literal["slam", "sfm"]
#: COLMAP camera models (`vslam.sfm.CAMERA_MODELS`, spelled out so that the API process does not
#: import pycolmap; tests/test_service.py checks that they agree).
CameraModel = Literal[
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL",
    "RADIAL_FISHEYE",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "FOV",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "SIMPLE_DIVISION",
    "DIVISION",
    "SIMPLE_FISHEYE",
    "FISHEYE",
    "EUCM",
    "EQUIRECTANGULAR",
]

#: Options that only apply to one job mode (giving one in the other mode is a 422).
SLAM_ONLY_OPTIONS: tuple[str, ...] = (
    "preset",
    "backend",
    "sync_backend",
    "keyframes",
    "max_frames",
    "map_job_id",
    "localize_only",
)
SFM_ONLY_OPTIONS: tuple[str, ...] = (
    "matching",
    "mapper",
    "camera_model",
    "camera_params",
    "intrinsics",
    "refine_principal_point",
    "max_image_size",
)
#: run_sfm's defaults for the SfM options a job leaves unset (camera_model None: SIMPLE_RADIAL,
#: or PINHOLE with camera_params; intrinsics None: fixed with camera_params; refine_principal_point
#: None: refined when the intrinsics are estimated).
SFM_DEFAULTS: dict[str, Any] = {
    "matching": "hybrid",
    "mapper": "global",
    "camera_model": None,
    "camera_params": None,
    "intrinsics": None,
    "refine_principal_point": None,
    "max_image_size": 1600,
}


class KeyframeOptions(BaseModel):
    """Keyframe policy overrides (unset = the preset's value)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    min_tracked_ratio: float | None = Field(
        None,
        ge=0,
        le=1,
        description="New keyframe when tracked / landmarks-at-last-kf drops below.",
    )
    min_tracked: int | None = Field(None, ge=0, description="New keyframe below this many tracks.")
    max_translation_m: float | None = Field(None, gt=0, description="Metres since last keyframe.")
    max_rotation_deg: float | None = Field(None, gt=0, description="Degrees since last keyframe.")
    max_gap: int | None = Field(None, ge=1, description="Frames since the last keyframe.")


class RunOptions(BaseModel):
    """What both jobs and sessions can tune."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    preset: Preset | None = Field(
        None, description="Pipeline preset; default: chosen from the layout like `vslam run`."
    )
    backend: bool = Field(True, description="Run the iSAM2 back end (False: visual odometry).")
    sync_backend: bool = Field(
        False,
        description="Map every keyframe before the next frame, in the run's own process "
        "(deterministic, slower); by default the back end runs in its own process beside "
        "tracking, like `vslam run` without --sync-backend.",
    )
    keyframes: KeyframeOptions = Field(default_factory=KeyframeOptions)


class JobOptions(RunOptions):
    """The optional `options` JSON form field of `POST /v1/jobs`.

    `mode` "slam" (default): the zip is a stereo sequence; `preset`, `backend`, `keyframes`,
    `max_frames`, `map_job_id` and `localize_only` apply. `mode` "sfm": the zip is a set of
    monocular images reconstructed by structure from motion (pycolmap); `matching`, `mapper`,
    `camera_model`, `camera_params`, `intrinsics` and `max_image_size` apply.

    A SLAM job starts from a saved map when the form carries a `map` file (a `map.npz` of
    `vslam run`) or when `map_job_id` names an earlier succeeded SLAM job of the same tenant
    (its map.npz is used); not both.
    """

    mode: JobMode = Field(
        "slam", description="'slam' (stereo sequence) or 'sfm' (monocular image set, pycolmap)."
    )
    max_frames: int | None = Field(None, ge=1, description="Process at most this many frames.")
    map_job_id: str | None = Field(
        None,
        max_length=64,
        description="Start from the map of this earlier succeeded SLAM job (of the same "
        "tenant); poses are then in that map's frame.",
    )
    localize_only: bool = Field(
        False,
        description="With a start map (`map` file or `map_job_id`): track in it without adding "
        "keyframes.",
    )
    matching: Literal["hybrid", "sequential", "retrieval", "exhaustive"] | None = Field(
        None,
        description="SfM pairs: 'hybrid' (default: the next images plus the most similar by "
        "retrieval), 'sequential' (the next images), 'retrieval' or 'exhaustive' (all pairs).",
    )
    mapper: Literal["incremental", "global"] | None = Field(
        None,
        description="SfM: 'global' (default; GLOMAP: progress only at its start and end, a "
        "cancel is seen when it returns; when it fails or leaves images unregistered the "
        "incremental mapper runs as well and the model with more images is kept) or "
        "'incremental' (COLMAP's mapper alone).",
    )
    camera_model: CameraModel | None = Field(
        None,
        description="SfM: COLMAP camera model (default SIMPLE_RADIAL; PINHOLE with camera_params).",
    )
    camera_params: list[float] | None = Field(
        None,
        description="SfM: known intrinsics [fx, fy, cx, cy] in pixels of the uploaded images, "
        "for the one camera they all come from.",
    )
    intrinsics: Literal["fixed", "refine"] | None = Field(
        None,
        description="SfM, with camera_params: 'fixed' (default; never refined) or 'refine' "
        "(focal length and distortion refined).",
    )
    refine_principal_point: bool | None = Field(
        None,
        description="SfM: refine the principal point too (true) or keep it at the image centre "
        "or the known value (false). Default: refined when the intrinsics are estimated "
        "(no camera_params), kept otherwise; true contradicts fixed known intrinsics.",
    )
    max_image_size: int | None = Field(
        None,
        ge=64,
        le=16384,
        description="SfM: longer image side (px) for feature extraction (default 1600).",
    )

    @model_validator(mode="after")
    def _options_fit_the_mode(self) -> JobOptions:
        wrong = SLAM_ONLY_OPTIONS if self.mode == "sfm" else SFM_ONLY_OPTIONS
        given = [name for name in wrong if name in self.model_fields_set]
        if given:
            other = "slam" if self.mode == "sfm" else "sfm"
            raise ValueError(
                f"{', '.join(given)} only apply to mode '{other}', not to mode '{self.mode}'"
            )
        if self.intrinsics is not None and self.camera_params is None:
            raise ValueError("intrinsics applies to known camera_params; none were given")
        if (
            self.refine_principal_point
            and self.camera_params is not None
            and (self.intrinsics or "fixed") == "fixed"
        ):
            raise ValueError(
                "refine_principal_point contradicts fixed known intrinsics; use intrinsics 'refine'"
            )
        if self.camera_params is not None:
            from vslam.io.intrinsics import IntrinsicsError, check_camera_params, check_known_model

            try:
                params = check_camera_params(self.camera_params)
            except IntrinsicsError as exc:
                raise ValueError(f"camera_params: {exc}") from None
            check_known_model(self.camera_model or "PINHOLE", params)
        return self


class Calibration(BaseModel):
    """A rectified stereo rig: left-camera intrinsics (pixels), baseline (metres), image size."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    baseline: float = Field(gt=0, description="Right camera to the right of the left one, m.")
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)

    def camera(self) -> StereoCamera:
        from vslam.io.base import make_stereo_camera

        return make_stereo_camera(
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.baseline,
            self.width,
            self.height,
            "calibration",
        )


class SessionCreate(RunOptions):
    """Body of `POST /v1/sessions`."""

    calibration: Calibration
    preset: Preset | None = Field(None, description="Pipeline preset (default: 'default').")


def sfm_options(options: dict[str, Any]) -> dict[str, Any]:
    """run_sfm's keyword arguments (the keys of `SFM_DEFAULTS`) from a JobOptions dict."""
    return {
        k: default if options.get(k) is None else options[k] for k, default in SFM_DEFAULTS.items()
    }


_KEYFRAME_FIELDS = {
    "min_tracked_ratio": "kf_min_tracked_ratio",
    "min_tracked": "kf_min_tracked",
    "max_translation_m": "kf_max_translation",
    "max_rotation_deg": "kf_max_rotation_deg",
    "max_gap": "kf_max_gap",
}


def pipeline_config(options: dict[str, Any], preset: str) -> PipelineConfig:
    """The PipelineConfig for validated options (a RunOptions dict) and the preset name.

    Raises:
        ConfigError: an override the front end rejects (e.g. inconsistent keyframe values).
    """
    from vslam.pipeline import PipelineConfig

    config = PipelineConfig.preset(preset).with_(parallel=not options.get("sync_backend", False))
    if not options.get("backend", True):
        config = config.with_(use_backend=False)
    overrides = {
        _KEYFRAME_FIELDS[k]: v
        for k, v in (options.get("keyframes") or {}).items()
        if v is not None and k in _KEYFRAME_FIELDS
    }
    if overrides:
        config = config.with_(frontend=config.frontend.with_(**overrides))
    if options.get("localize_only"):
        config = config.with_(localize_only=True)
    return config
