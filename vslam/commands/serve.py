"""`vslam serve`: run the HTTP service (FastAPI under uvicorn)."""

from __future__ import annotations

import logging
import logging.config
from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail


def register(app: typer.Typer) -> None:
    """Add the `serve` command to the `vslam` CLI."""

    @app.command()
    def serve(
        host: Annotated[
            str | None,
            typer.Option(help="Interface to listen on (default 127.0.0.1, env VSLAM_HOST)."),
        ] = None,
        port: Annotated[
            int | None, typer.Option(min=0, max=65535, help="TCP port (default 8000).")
        ] = None,
        data_dir: Annotated[
            Path | None,
            typer.Option(help="Job store, uploads, results (default ~/.local/share/vslam)."),
        ] = None,
        workers: Annotated[
            int | None, typer.Option(min=1, help="Job worker processes (default 2).")
        ] = None,
        executor: Annotated[
            str | None,
            typer.Option(help="local | ray: where jobs run (default local, env VSLAM_EXECUTOR)."),
        ] = None,
        ray_address: Annotated[
            str | None,
            typer.Option(
                help="With --executor ray: 'auto' or the Ray head's HOST:PORT (env "
                "VSLAM_RAY_ADDRESS)."
            ),
        ] = None,
        insecure: Annotated[
            bool,
            typer.Option(
                "--insecure", help="Allow a non-loopback host without VSLAM_API_TOKEN set."
            ),
        ] = False,
        log_level: Annotated[
            str | None, typer.Option(help="debug | info | warning | error")
        ] = None,
    ) -> None:
        """Serve the REST job API and live WebSocket sessions (API keys: `vslam keys`, env
        VSLAM_API_KEYS or VSLAM_API_TOKEN)."""
        from pydantic import ValidationError

        from server.keys import ApiKeyError, load_keyring
        from server.settings import Settings, is_loopback

        overrides = {
            k: v
            for k, v in {
                "host": host,
                "port": port,
                "data_dir": data_dir,
                "workers": workers,
                "executor": executor,
                "ray_address": ray_address,
                "log_level": log_level,
            }.items()
            if v is not None
        }
        try:
            settings = Settings(**overrides)
        except ValidationError as exc:
            raise fail(f"invalid settings: {exc}") from None
        try:
            keyring = load_keyring(settings)
            secured = keyring.enabled
        except ApiKeyError as exc:
            raise fail(str(exc)) from None
        if not is_loopback(settings.host) and not secured and not insecure:
            raise fail(
                f"refusing to listen on {settings.host} without an API token or key; "
                "add a key with `vslam keys add NAME` or set VSLAM_API_TOKEN (or pass "
                "--insecure to serve without authentication)"
            )
        from server.logs import log_config

        level = settings.log_level.lower()
        logging_config = log_config(level)  # tokens in URLs masked on every handler
        logging.config.dictConfig(logging_config)
        if not is_loopback(settings.host) and not secured:
            logging.getLogger("vslam.serve").warning(
                "serving on %s WITHOUT authentication (--insecure)", settings.host
            )
        if settings.executor == "ray":  # join the cluster now: a clear error, not a traceback
            from vslam.cluster.ray_adapter import RayUnavailable, connect

            try:
                connect(settings.ray_address, settings.ray_node_ip)
            except RayUnavailable as exc:
                raise fail(str(exc)) from None
        from server.db import StoreError, check_store

        try:
            check_store(settings.db_path, settings.jobs_dir)
        except StoreError as exc:
            raise fail(str(exc)) from None
        import uvicorn

        from server.app import create_app

        uvicorn.run(
            create_app(settings, keyring),
            log_config=logging_config,
            host=settings.host,
            port=settings.port,
            log_level=level,
            ws_max_size=settings.max_frame_bytes + 65536,
            # Frames are PNG/JPEG already: deflating them again only costs CPU and latency.
            ws_per_message_deflate=False,
            timeout_graceful_shutdown=10,
        )
