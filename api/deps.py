"""FastAPI dependencies: the service's parts, taken from the app they were built for.

Routes ask for what they use (``store: ArtefactStore = Depends(get_store)``) instead of
importing globals, so a test builds an app over a temporary data dir and a simulated rig.
"""
from __future__ import annotations

from fastapi import Request

from api.errors import InvalidInput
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


def _query_names(dependant) -> set[str]:
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


def reject_unknown_query(request: Request) -> None:
    """App-wide dependency: a query parameter the route does not take is a 422, so a typo
    (``?stat=failed``) is reported instead of silently listing everything."""
    route = request.scope.get("route")
    if route is None or not hasattr(route, "dependant"):
        return
    known = _query_names(route.dependant)
    for name in request.query_params.keys():
        if name not in known:
            raise InvalidInput(f"unknown query parameter {name!r}; this operation takes "
                               f"{sorted(known) or 'none'}", f"query.{name}")
