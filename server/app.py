"""The FastAPI application: `create_app(settings)` builds the service context (job store,
worker processes, live sessions, viewers) in the app's lifespan and mounts one router per
resource (`server.api.routes`: jobs, viewers, sessions, health, and `web`: the jobs page at
`/`). Every route but `/healthz`, `/`, `/docs` and `/openapi.json` needs an API key when one is
configured (`server.keys`), and each key sees only its tenant's
jobs and sessions; error bodies are `server.api.errors`'."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from server.api.deps import ServiceContext
from server.api.errors import install_error_handlers
from server.api.routes import health, jobs, sessions, viewers, web
from server.db import JobStore
from server.events import EventHub
from server.keys import Keyring, load_keyring
from server.ray_jobs import make_job_manager
from server.sessions import SessionManager
from server.settings import Settings
from server.uploads import remove_tree
from server.viewers import ViewerRegistry

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, keyring: Keyring | None = None) -> FastAPI:
    """The service as an ASGI app. Worker processes start with the app's lifespan.

    `keyring` is the settings' keys, when the caller has loaded them already.

    Raises:
        server.keys.ApiKeyError: the API keys configured are malformed.
    """
    settings = settings or Settings()
    keyring = keyring or load_keyring(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.jobs_dir.mkdir(parents=True, exist_ok=True)
        remove_tree(settings.uploads_dir)  # partial uploads of a previous run
        settings.uploads_dir.mkdir(parents=True, exist_ok=True)
        store = JobStore(settings.db_path)
        hub = EventHub()
        hub.bind(asyncio.get_running_loop())
        manager = make_job_manager(settings, store, hub)
        await asyncio.to_thread(manager.start)
        session_manager = SessionManager(settings)
        session_manager.start()
        app.state.ctx = ServiceContext(
            settings=settings,
            store=store,
            hub=hub,
            jobs=manager,
            sessions=session_manager,
            validation=asyncio.Semaphore(max(1, min(4, settings.workers))),
            viewers=ViewerRegistry(
                settings.viewer_host, settings.max_viewers, settings.max_viewers_per_tenant
            ),
            keyring=keyring,
        )
        keys = keyring.keys
        log.info(
            "vslam service: data %s, %d worker(s), auth %s",
            settings.data_dir,
            settings.workers,
            f"on ({len(keys)} key(s), {len({k.name for k in keys})} tenant(s))" if keys else "off",
        )
        try:
            yield
        finally:
            await asyncio.to_thread(app.state.ctx.viewers.close_all)
            await session_manager.close_all()
            await asyncio.to_thread(manager.stop)
            store.close()

    from vslam import __version__

    app = FastAPI(
        title="vslam",
        version=__version__,
        summary="Stereo visual SLAM as a service: batch jobs and live sessions.",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.settings = settings
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(web.router)
    app.include_router(jobs.router)
    app.include_router(viewers.router)
    app.include_router(jobs.streams)
    app.include_router(sessions.router)
    app.include_router(sessions.streams)
    return app
