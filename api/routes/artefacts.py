"""Artefacts: upload clouds (PLY), skeletons (scanrig.skeleton/v1 JSON) and animations (BVH or
glTF binary), list, download.

Uploads are the file itself as the body (``--data-binary @scan.ply``) or one multipart part
named ``file`` (``-F file=@scan.ply``); ``?name=`` overrides the stored name. Animations are
bounded by `Settings.max_animation_bytes` as well, and checked by `api.animations`. Job results
(matches, joints, extracted skeletons, transferred animations, skinned ``model`` .glb files)
are artefacts too and download the same way.
"""
from __future__ import annotations

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from api.auth import Caller, get_caller
from api.deps import get_settings, get_store
from api.errors import ApiError
from api.schemas import ERRORS, ArtefactList, ArtefactOut
from api.settings import Settings
from api.storage import ID_PATTERN, KIND_PATTERN, ArtefactStore, check_name
from api.upload import name_from_filename, receive
from api.validate import CHECKS

router = APIRouter(tags=["artefacts"], responses=ERRORS)

_DEFAULT_NAMES = {"cloud": "cloud.ply", "skeleton": "skeleton.json", "animation": "animation"}


def _limit(kind: str, settings: Settings) -> int:
    if kind == "animation":
        return min(settings.max_upload_bytes, settings.max_animation_bytes)
    return settings.max_upload_bytes


async def _upload(kind: str, request: Request, name: str | None, store: ArtefactStore,
                  settings: Settings) -> ArtefactOut:
    if name is not None:
        check_name(name)
    up = store.begin(_limit(kind, settings))
    try:
        filename = await receive(request, up)
        if up.size == 0:
            raise ApiError(422, "empty", "the upload is empty", "body")
        final = name or (name_from_filename(filename) if filename else _DEFAULT_NAMES[kind])
        up.finish()
        meta = await run_in_threadpool(CHECKS[kind], up.path, final, settings)
        if kind == "animation" and not final.lower().endswith("." + meta["format"]):
            final = f"{final[:123]}.{meta['format']}"  # so the download's name says what it holds
        art = await run_in_threadpool(store.commit, up, kind, final, meta)
    finally:
        up.discard()
    return ArtefactOut.of(art)


def _list(kind: str | None, limit: int, offset: int, store: ArtefactStore) -> ArtefactList:
    items, total = store.list(kind, limit, offset)
    return ArtefactList(items=[ArtefactOut.of(a) for a in items], total=total, limit=limit, offset=offset)


_ID = Path(pattern=ID_PATTERN, description="artefact id: sha256 of the content, 64 lowercase hex digits")
_NAME_Q = Query(None, description="stored name (default: the multipart file name)")
_LIMIT_Q = Query(50, ge=1, le=1000)
_OFFSET_Q = Query(0, ge=0, le=2**53)


@router.post("/clouds", response_model=ArtefactOut, status_code=201,
             summary="Upload a point cloud (PLY, mm)",
             openapi_extra={"requestBody": {"content": {"application/octet-stream": {
                 "schema": {"type": "string", "format": "binary"}}}}})
async def upload_cloud(request: Request, name: str | None = _NAME_Q,
                       store: ArtefactStore = Depends(get_store), settings: Settings = Depends(get_settings),
                       caller: Caller = Depends(get_caller)) -> ArtefactOut:
    return await _upload("cloud", request, name, store, settings)


@router.post("/skeletons", response_model=ArtefactOut, status_code=201,
             summary="Upload a skeleton (scanrig.skeleton/v1 JSON)",
             openapi_extra={"requestBody": {"content": {"application/json": {
                 "schema": {"type": "object"}}}}})
async def upload_skeleton(request: Request, name: str | None = _NAME_Q,
                          store: ArtefactStore = Depends(get_store),
                          settings: Settings = Depends(get_settings),
                          caller: Caller = Depends(get_caller)) -> ArtefactOut:
    return await _upload("skeleton", request, name, store, settings)


@router.post("/animations", response_model=ArtefactOut, status_code=201,
             summary="Upload an animation (BVH, or glTF binary with a skin and animations)",
             openapi_extra={"requestBody": {"content": {"application/octet-stream": {
                 "schema": {"type": "string", "format": "binary"}}}}})
async def upload_animation(request: Request, name: str | None = _NAME_Q,
                           store: ArtefactStore = Depends(get_store),
                           settings: Settings = Depends(get_settings),
                           caller: Caller = Depends(get_caller)) -> ArtefactOut:
    return await _upload("animation", request, name, store, settings)


@router.get("/clouds", response_model=ArtefactList, summary="List point clouds")
def list_clouds(limit: int = _LIMIT_Q, offset: int = _OFFSET_Q, store: ArtefactStore = Depends(get_store),
                caller: Caller = Depends(get_caller)) -> ArtefactList:
    return _list("cloud", limit, offset, store)


@router.get("/skeletons", response_model=ArtefactList, summary="List skeletons")
def list_skeletons(limit: int = _LIMIT_Q, offset: int = _OFFSET_Q, store: ArtefactStore = Depends(get_store),
                   caller: Caller = Depends(get_caller)) -> ArtefactList:
    return _list("skeleton", limit, offset, store)


@router.get("/animations", response_model=ArtefactList, summary="List animations")
def list_animations(limit: int = _LIMIT_Q, offset: int = _OFFSET_Q, store: ArtefactStore = Depends(get_store),
                    caller: Caller = Depends(get_caller)) -> ArtefactList:
    return _list("animation", limit, offset, store)


@router.get("/artefacts", response_model=ArtefactList, summary="List artefacts of any kind")
def list_artefacts(kind: str | None = Query(None, pattern=KIND_PATTERN, description="cloud, skeleton, match, "
                                             "joints, animation, model, or a kind a job plugin registered"),
                   limit: int = _LIMIT_Q, offset: int = _OFFSET_Q, store: ArtefactStore = Depends(get_store),
                   caller: Caller = Depends(get_caller)) -> ArtefactList:
    return _list(kind, limit, offset, store)


@router.get("/artefacts/{artefact_id}", response_model=ArtefactOut, summary="An artefact's metadata")
def get_artefact(artefact_id: str = _ID, store: ArtefactStore = Depends(get_store),
                 caller: Caller = Depends(get_caller)) -> ArtefactOut:
    return ArtefactOut.of(store.get(artefact_id))


@router.get("/artefacts/{artefact_id}/content", summary="Download an artefact",
            response_class=FileResponse)
def download(artefact_id: str = _ID, store: ArtefactStore = Depends(get_store),
             caller: Caller = Depends(get_caller)) -> FileResponse:
    art = store.get(artefact_id)
    return FileResponse(store.path(art.id), media_type=art.media_type, filename=art.name,
                        headers={"ETag": f'"{art.id}"', "Cache-Control": "immutable, max-age=31536000"})
