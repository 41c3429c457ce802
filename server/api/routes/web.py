"""The page for people: job list, upload, viewer links, downloads.

GET    /                              (needs no key: the page asks for it and sends it as a
                                      bearer token with every API call it makes)
"""

from __future__ import annotations

from functools import cache
from importlib.resources import files

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

router = APIRouter()


@cache
def page() -> str:
    """The page's HTML (`server/static/index.html`, package data), read once."""
    return files("server").joinpath("static", "index.html").read_text(encoding="utf-8")


@router.get("/", include_in_schema=False, response_class=HTMLResponse)
async def index() -> HTMLResponse:
    """The jobs page: enter a key, upload a zip, follow the jobs, open viewers, download."""
    return HTMLResponse(page(), headers={"Cache-Control": "no-cache"})
