"""Scan sessions: create (one at a time on the rig), list, get with per-view state, cancel,
resume, follow as server-sent events, and download the merged cloud (its preview, its mesh), a
view's cloud and a view's captures.

Only the session id (32 hex digits) and the view index (an integer checked against the plan)
come from the request; every file path is built from them by `api.sessions.SessionManager`.
"""
from __future__ import annotations

import tempfile
import zipfile
from collections.abc import Iterator

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import FileResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from api.auth import Caller, get_caller
from api.events import poll_events, sse_response
from api.schemas import ERRORS
from api.session_schemas import (
    TERMINAL,
    SessionCreate,
    SessionList,
    SessionOut,
    SessionState,
)
from api.sessions import ID_PATTERN, SessionManager

router = APIRouter(prefix="/sessions", tags=["sessions"], responses=ERRORS)

_SESSION_ID = Path(pattern=ID_PATTERN, description="session id (32 hex digits)")
_INDEX = Path(ge=0, le=99999, description="0-based view index in the plan")
_CHUNK = 1 << 20


def get_sessions(request: Request) -> SessionManager:
    return request.app.state.sessions


@router.post("", response_model=SessionOut, status_code=201,
             summary="Start a scan session on the rig (409 naming whoever holds it)")
def create(req: SessionCreate, sessions: SessionManager = Depends(get_sessions),
           caller: Caller = Depends(get_caller)) -> SessionOut:
    return SessionOut(**sessions.create(req, caller.name))


@router.get("", response_model=SessionList, summary="List sessions, oldest first")
def list_sessions(state: SessionState | None = None, limit: int = Query(50, ge=1, le=1000),
                  offset: int = Query(0, ge=0, le=2**53), sessions: SessionManager = Depends(get_sessions),
                  caller: Caller = Depends(get_caller)) -> SessionList:
    items, total = sessions.list(state, limit, offset)
    return SessionList(items=[SessionOut(**s) for s in items], total=total, limit=limit, offset=offset)


@router.get("/{session_id}", response_model=SessionOut, summary="A session, with each view's state")
def get_session(session_id: str = _SESSION_ID, sessions: SessionManager = Depends(get_sessions),
                caller: Caller = Depends(get_caller)) -> SessionOut:
    return SessionOut(**sessions.get(session_id))


@router.post("/{session_id}/cancel", response_model=SessionOut,
             summary="Stop a running session after its current frame (the views done are kept)")
def cancel(session_id: str = _SESSION_ID, sessions: SessionManager = Depends(get_sessions),
           caller: Caller = Depends(get_caller)) -> SessionOut:
    return SessionOut(**sessions.cancel(session_id, caller.name))


@router.post("/{session_id}/resume", response_model=SessionOut,
             summary="Continue a cancelled, interrupted or failed session from its first view not done")
def resume(session_id: str = _SESSION_ID, sessions: SessionManager = Depends(get_sessions),
           caller: Caller = Depends(get_caller)) -> SessionOut:
    return SessionOut(**sessions.resume(session_id, caller.name))


@router.get("/{session_id}/events", summary="Follow a session: server-sent events until it ends",
            response_class=StreamingResponse, responses={200: {"content": {"text/event-stream": {}}}})
async def events(session_id: str = _SESSION_ID, poll_s: float = Query(0.2, ge=0.05, le=10),
                 sessions: SessionManager = Depends(get_sessions), caller: Caller = Depends(get_caller)):
    await run_in_threadpool(sessions.get, session_id)  # 404 before the stream starts

    def snapshot() -> dict:
        return SessionOut(**sessions.get(session_id, settle=False)).model_dump(mode="json")

    def ended(s: dict) -> bool:
        # Its last save (the finish time) comes as the thread ends: the stream ends with it.
        return s["state"] in TERMINAL and not sessions.running(session_id)

    return sse_response(poll_events(snapshot, ended, "session", poll_s, ignore=("updated",)))


#: The merged files of a done session: (route and `SessionManager.merged_file` name, media type,
#: download name suffix, summary).
_MERGED = (("cloud", "application/octet-stream", ".ply", "The merged cloud (PLY, world frame, mm), once done"),
           ("preview", "image/png", ".png", "A PNG rendering of the merged cloud, once done"),
           ("mesh", "application/octet-stream", "-mesh.ply",
            "The Poisson mesh of the merge (PLY, mm), if the merge options asked for one"))


def _merged_route(what: str, media_type: str, suffix: str, summary: str) -> None:
    def download(session_id: str = _SESSION_ID, sessions: SessionManager = Depends(get_sessions),
                 caller: Caller = Depends(get_caller)) -> FileResponse:
        return FileResponse(sessions.merged_file(session_id, what), media_type=media_type,
                            filename=f"session-{session_id}{suffix}")

    router.add_api_route(f"/{{session_id}}/{what}", download, methods=["GET"], name=what, summary=summary,
                         response_class=FileResponse, responses={200: {"content": {media_type: {}}}})


for _route in _MERGED:
    _merged_route(*_route)


@router.get("/{session_id}/views/{index}/cloud", summary="One view's cloud (PLY, camera frame, mm)",
            response_class=FileResponse, responses={200: {"content": {"application/octet-stream": {}}}})
def view_cloud(session_id: str = _SESSION_ID, index: int = _INDEX,
               sessions: SessionManager = Depends(get_sessions),
               caller: Caller = Depends(get_caller)) -> FileResponse:
    return FileResponse(sessions.view_dir(session_id, index) / "cloud.ply", media_type="application/octet-stream",
                        filename=f"session-{session_id}-view-{index:03d}.ply")


@router.get("/{session_id}/views/{index}/captures",
            summary="One view's captures as a zip: the frames, stack.json, correspondence, view.json",
            response_class=StreamingResponse, responses={200: {"content": {"application/zip": {}}}})
def view_captures(session_id: str = _SESSION_ID, index: int = _INDEX,
                  sessions: SessionManager = Depends(get_sessions),
                  caller: Caller = Depends(get_caller)) -> StreamingResponse:
    d = sessions.view_dir(session_id, index)
    tmp = tempfile.TemporaryFile()
    try:
        # Stored, not deflated: the frames are PNG and the arrays npz, compressed already.
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
            for p in sorted(d.rglob("*")):
                if p.is_file() and not p.is_symlink():
                    z.write(p, p.relative_to(d).as_posix())
        size = tmp.tell()
        tmp.seek(0)
    except BaseException:
        tmp.close()
        raise

    def chunks() -> Iterator[bytes]:
        try:
            while chunk := tmp.read(_CHUNK):
                yield chunk
        finally:
            tmp.close()

    name = f"session-{session_id}-view-{index:03d}.zip"
    return StreamingResponse(chunks(), media_type="application/zip",
                             headers={"Content-Disposition": f'attachment; filename="{name}"',
                                      "Content-Length": str(size)})

