"""FastAPI dependencies: the service's parts, taken from the app they were built for.

Routes ask for what they use (``store: ArtefactStore = Depends(get_store)``) instead of
importing globals, so a test builds an app over a temporary data dir and a simulated rig.
"""
from __future__ import annotations

from fastapi import Request

from api.jobs import JobTable
from api.settings import Settings
from api.storage import ArtefactStore


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request):
    """The `api.queue.JobQueue`."""
    return request.app.state.queue


def get_store(request: Request) -> ArtefactStore:
    return request.app.state.queue.store


def get_table(request: Request) -> JobTable:
    return request.app.state.queue.table


def get_rig(request: Request):
    """The `api.rig_control.RigControl`."""
    return request.app.state.rig
