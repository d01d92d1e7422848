"""Streaming a request body into the artefact store, bounded, raw or multipart.

A declared ``Content-Length`` over the limit is refused before one byte is read; otherwise the
body is counted as it streams and refused as soon as it passes the limit, so an oversized or
endless upload never sits in memory or on disk beyond the limit. ``multipart/form-data``
(one part named ``file``, as curl ``-F file=@scan.ply`` sends) is parsed incrementally with
python-multipart; any other content type is taken as the raw file.
"""
from __future__ import annotations

import re

from fastapi import Request
from python_multipart.multipart import MultipartParser, parse_options_header

from api.errors import InvalidInput, TooLarge
from api.storage import Upload

_UNSAFE = re.compile(r"[^A-Za-z0-9._ -]")


def name_from_filename(filename: str, field: str = "body.file.filename") -> str:
    """A store name from a client's file name: traversal refused, other odd characters '_'."""
    if "/" in filename or "\\" in filename or ".." in filename or "\x00" in filename:
        raise InvalidInput(f"file name {filename!r} contains a path; send a bare file name", field)
    name = _UNSAFE.sub("_", filename).lstrip("._ -")[:128]
    if not name:
        raise InvalidInput(f"file name {filename!r} has no usable characters", field)
    return name


async def receive(request: Request, upload: Upload) -> str | None:
    """Write the request's file into `upload`; returns the client's file name if it sent one."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise InvalidInput("Content-Length is not a number", "header.content-length")
        # Multipart framing adds a little over the file itself.
        if int(declared) > upload.limit + 16384:
            raise TooLarge(upload.limit)
    ctype, options = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        async for chunk in request.stream():
            upload.write(chunk)
        return None
    boundary = options.get(b"boundary")
    if not boundary:
        raise InvalidInput("multipart body without a boundary", "header.content-type")
    return await _multipart(request, upload, boundary)


async def _multipart(request: Request, upload: Upload, boundary: bytes) -> str | None:
    state: dict = {"headers": {}, "field": b"", "value": b"", "part": None, "files": 0,
                   "filename": None, "error": None}

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["field"].lower()] = state["value"]
        state["field"], state["value"] = b"", b""

    def on_headers_finished() -> None:
        disp, opts = parse_options_header(state["headers"].get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        if name != "file":
            state["error"] = InvalidInput(f"unexpected form field {name!r}; send the file as 'file'",
                                          f"body.{name or '?'}")
            return
        state["files"] += 1
        if state["files"] > 1:
            state["error"] = InvalidInput("more than one 'file' part", "body.file")
            return
        if b"filename" in opts:
            state["filename"] = opts[b"filename"].decode("utf-8", "replace")
        state["part"] = "file"

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if state["part"] == "file" and state["error"] is None:
            upload.write(data[start:end])

    def on_part_begin() -> None:
        state["headers"], state["part"] = {}, None

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_part_data": on_part_data,
        "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_headers_finished": on_headers_finished})
    async for chunk in request.stream():
        try:
            parser.write(chunk)
        except TooLarge:
            raise
        except Exception as e:  # python-multipart raises its own error types for bad framing
            raise InvalidInput(f"malformed multipart body: {e}", "body") from None
        if state["error"] is not None:
            raise state["error"]
    parser.finalize()
    if state["files"] != 1:
        raise InvalidInput("multipart body has no 'file' part", "body.file")
    return state["filename"]
