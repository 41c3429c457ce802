"""Service settings: pydantic-settings, every field overridable by an environment variable
`VSLAM_<FIELD>` (e.g. `VSLAM_API_TOKEN`, `VSLAM_DATA_DIR`, `VSLAM_WORKERS`)."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1024 * 1024


def default_data_dir() -> Path:
    """`$XDG_DATA_HOME/vslam` (default `~/.local/share/vslam`)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "vslam"


def is_loopback(host: str) -> bool:
    """True for `localhost` and loopback addresses (127.0.0.0/8, ::1); names are not resolved."""
    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the service can be told. Sizes are in MiB, durations in seconds."""

    model_config = SettingsConfigDict(env_prefix="VSLAM_", extra="ignore", validate_default=True)

    host: str = Field("127.0.0.1", description="Interface to listen on (loopback by default).")
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Field(
        default_factory=default_data_dir, description="SQLite job store, uploads and results."
    )
    workers: int = Field(2, ge=1, le=64, description="Job worker processes (jobs run at once).")
    api_token: SecretStr | None = Field(
        None,
        description="A single shared bearer token: an admin key of tenant 'admin' (as before "
        "several keys were supported).",
    )
    api_keys: SecretStr | None = Field(
        None,
        description="API keys as `NAME:SHA256[:ROLE]` entries (role user or admin), separated "
        "by commas or whitespace.",
    )
    api_keys_file: Path | None = Field(
        None,
        description="JSON Lines keys file written by `vslam keys` (default: "
        "<data_dir>/api_keys.jsonl, used when it exists).",
    )
    viewer_host: str = Field(
        "127.0.0.1",
        description="Interface the per-job browser viewers bind to (they have no authentication).",
    )
    max_viewers: int = Field(4, ge=1, le=64, description="Job viewers kept open at once.")
    max_viewers_per_tenant: int = Field(
        2,
        ge=1,
        le=64,
        description="Job viewers of one tenant's jobs kept open at once (its least recently "
        "used one is closed beyond); a tenant never closes another's.",
    )
    live_viewer: bool = Field(
        True,
        description="A running SLAM job serves a live viewer from its worker (on viewer_host).",
    )
    # Hostile-input limits.
    max_upload_mb: float = Field(1024.0, gt=0, description="Largest accepted upload (the zip).")
    max_uncompressed_mb: float = Field(
        4096.0, gt=0, description="Largest total uncompressed size of a zip's members."
    )
    max_files: int = Field(100_000, ge=1, description="Most members a zip may hold.")
    max_queued_jobs: int = Field(1000, ge=1, description="Uploads refused (429) beyond this.")
    max_queued_jobs_per_tenant: int = Field(
        250, ge=1, description="Queued jobs of one tenant beyond which its uploads are refused."
    )
    max_options_bytes: int = Field(64 * 1024, ge=1024)
    # Jobs.
    cancel_grace_s: float = Field(
        10.0, gt=0, description="A canceled job's worker is killed if it has not stopped by then."
    )
    keep_inputs: bool = Field(False, description="Keep a job's extracted images after it ends.")
    requeue_interrupted: bool = Field(
        True,
        description="Re-queue (instead of failing) jobs that were running when the server stopped.",
    )
    max_attempts: int = Field(
        3, ge=1, description="Attempts of an interrupted job before it is failed."
    )
    max_jobs_per_worker: int = Field(
        50, ge=1, description="A worker process is recycled after this many jobs."
    )
    # Where jobs run.
    executor: Literal["local", "ray"] = Field(
        "local",
        description="local: the service's own worker processes; ray: every job is a task on "
        "the Ray cluster at ray_address (`pip install 'vslam[ray]'`).",
    )
    ray_address: str = Field(
        "auto", description="The Ray cluster to join: 'auto' (this node's) or the head's HOST:PORT."
    )
    ray_node_ip: str | None = Field(
        None, description="This machine's Ray node IP, when Ray cannot tell it."
    )
    ray_num_cpus: float = Field(
        1.0,
        gt=0,
        description="CPUs each job's Ray task declares (2 gives the parallel back end "
        "its own core).",
    )
    ray_memory_mb: float = Field(2048.0, gt=0, description="Memory each job's Ray task declares.")
    ray_max_jobs: int = Field(
        0,
        ge=0,
        description="Jobs in flight on the cluster at once (0: the cluster's CPUs over "
        "ray_num_cpus, following nodes that join or leave).",
    )
    # Live sessions.
    max_sessions: int = Field(4, ge=0, description="Live sessions open at once (429 beyond).")
    max_sessions_per_tenant: int = Field(
        2, ge=0, description="Live sessions one tenant may have open at once (429 beyond)."
    )
    session_queue_size: int = Field(
        1, ge=1, le=16, description="Frames waiting in front of a session's pipeline."
    )
    session_idle_timeout_s: float = Field(
        900.0, gt=0, description="A session with no stream and no request for this long is closed."
    )
    session_start_timeout_s: float = Field(120.0, gt=0)
    session_frame_timeout_s: float = Field(
        60.0, gt=0, description="A session whose pipeline takes longer on one frame is failed."
    )
    max_frame_mb: float = Field(32.0, gt=0, description="Largest WebSocket message (one pair).")
    session_max_frames: int = Field(
        20_000,
        ge=1,
        description="Frames a live session processes at most; later frames get an `error` "
        "reply (its map grows with every frame: start a new session).",
    )
    session_max_memory_mb: float = Field(
        4096.0,
        gt=0,
        description="Memory (RSS of the session's worker and back-end processes) beyond which a "
        "live session takes no more frames.",
    )
    log_level: str = Field("info")

    @field_validator("api_token", "api_keys", "api_keys_file", "ray_node_ip", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        if value is None:
            return None
        if isinstance(value, Path):
            return value
        text = value.get_secret_value() if isinstance(value, SecretStr) else str(value)
        return text.strip() or None

    @field_validator("data_dir", "api_keys_file", mode="after")
    @classmethod
    def _expand(cls, value: Path | None) -> Path | None:
        return value.expanduser() if value is not None else None

    @property
    def token(self) -> str | None:
        """The API token in clear, or None when authentication is off."""
        return self.api_token.get_secret_value() if self.api_token else None

    @property
    def keys_path(self) -> Path:
        """The keys file: `api_keys_file`, or `api_keys.jsonl` in the data folder."""
        return self.api_keys_file or self.data_dir / "api_keys.jsonl"

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * MB)

    @property
    def max_uncompressed_bytes(self) -> int:
        return int(self.max_uncompressed_mb * MB)

    @property
    def max_frame_bytes(self) -> int:
        return int(self.max_frame_mb * MB)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "vslam.db"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"
