"""The API's routers, one per resource, all under ``/api/v1``.

A new resource is one module here with a ``router`` (or a ``build_router()`` when it depends on
what is registered at start), added to `routers`. Scan sessions (``sessions.py``) take the rig
lease of `api.rig_control.RigControl` while they capture (so moves by anyone else get 409
naming the session) and stream their progress with `api.events.poll_events`.
"""
from __future__ import annotations

from fastapi import APIRouter

from api.routes import artefacts, jobs, rig, service, sessions

PREFIX = "/api/v1"


def routers() -> list[APIRouter]:
    return [service.router, rig.router, artefacts.router, jobs.build_router(), sessions.router]
