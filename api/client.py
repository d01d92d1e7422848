"""A small HTTP client of the scanrig API (what `scanrig jobs …` and scripts call).

    c = ScanrigClient("http://127.0.0.1:8000", token=None)
    sk = c.upload("skeleton", "pose1.json")
    job = c.submit("match", skeleton_a=a["id"], skeleton_b=b["id"])
    done = c.wait(job["id"])
    c.download(done["result"], "match.json")
    s = c.create_session("12x2", hdr="weights", figure="walk", sim_figure={"body": "humanoid", "pose": "walk"})
    for snap in c.session_events(s["id"]):
        print(snap["progress"])
    cloud = c.wait_session(s["id"])["cloud"]       # an artefact id, for c.submit("skeleton", cloud=...)

Every error answer becomes `ApiClientError` carrying the status and the server's one-line
message, so a CLI can print it as it is.
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

TERMINAL = ("succeeded", "failed", "cancelled")
SESSION_TERMINAL = ("done", "cancelled", "interrupted", "failed")


class ApiClientError(Exception):
    def __init__(self, status: int, message: str, body: dict | None = None) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message, self.body = status, message, body or {}


class ScanrigClient:
    """Client of one scanrig service.

    Parameters
    ----------
    base_url : str
        e.g. ``http://127.0.0.1:8000`` (the ``/api/v1`` prefix is added).
    token : str, optional
        Bearer token; default ``$SCANRIG_TOKEN``.
    client_name : str, optional
        Sent as ``X-Scanrig-Client`` (who holds the rig, when auth is off).
    timeout_s : float
    """

    def __init__(self, base_url: str, token: str | None = None, client_name: str | None = None,
                 timeout_s: float = 30.0) -> None:
        token = token if token is not None else os.environ.get("SCANRIG_TOKEN")
        headers = {}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        if client_name:
            headers["X-Scanrig-Client"] = client_name
        self._http = httpx.Client(base_url=base_url.rstrip("/") + "/api/v1", headers=headers,
                                  timeout=timeout_s)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "ScanrigClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, path: str, **kw: Any) -> Any:
        r = self._http.request(method, path, **kw)
        if r.status_code >= 400:
            try:
                body = r.json()
                message = body.get("message", r.text)
            except ValueError:
                body, message = None, r.text or r.reason_phrase
            raise ApiClientError(r.status_code, message, body)
        if r.status_code == 204 or not r.content:
            return None
        return r.json()

    # -- jobs ---------------------------------------------------------------------------------
    def submit(self, kind: str, **params: Any) -> dict:
        return self._call("POST", "/jobs", json={"kind": kind, **params})

    def jobs(self, kind: str | None = None, state: str | None = None, limit: int = 50,
             offset: int = 0) -> dict:
        q = {k: v for k, v in {"kind": kind, "state": state, "limit": limit, "offset": offset}.items()
             if v is not None}
        return self._call("GET", "/jobs", params=q)

    def job(self, job_id: str) -> dict:
        return self._call("GET", f"/jobs/{job_id}")

    def cancel(self, job_id: str) -> dict:
        return self._call("POST", f"/jobs/{job_id}/cancel")

    def retry(self, job_id: str) -> dict:
        return self._call("POST", f"/jobs/{job_id}/retry")

    def wait(self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.2) -> dict:
        """Poll until the job ends; the final job (whatever its state)."""
        return self._poll(lambda: self.job(job_id), TERMINAL, f"job {job_id}", timeout_s, poll_s)

    @staticmethod
    def _poll(fetch, terminal: tuple[str, ...], what: str, timeout_s: float, poll_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            record = fetch()
            if record["state"] in terminal:
                return record
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} still {record['state']} after {timeout_s} s")
            time.sleep(poll_s)

    def kinds(self) -> list[dict]:
        return self._call("GET", "/jobs/kinds")

    # -- artefacts ----------------------------------------------------------------------------
    def upload(self, kind: str, path: str | Path, name: str | None = None) -> dict:
        """Upload a cloud (PLY) or skeleton (JSON) file, streamed."""
        route = {"cloud": "/clouds", "skeleton": "/skeletons"}[kind]
        path = Path(path)
        with open(path, "rb") as f:
            return self._call("POST", route, params={"name": name or path.name}, content=f,
                              headers={"Content-Type": "application/octet-stream"})

    def artefacts(self, kind: str | None = None, limit: int = 50, offset: int = 0) -> dict:
        q = {"limit": limit, "offset": offset, **({"kind": kind} if kind else {})}
        return self._call("GET", "/artefacts", params=q)

    def artefact(self, artefact_id: str) -> dict:
        """An artefact's metadata: id, kind, name, size, created, meta."""
        return self._call("GET", f"/artefacts/{artefact_id}")

    def download(self, artefact_id: str, dest: str | Path) -> Path:
        return self._fetch(f"/artefacts/{artefact_id}/content", dest)

    def _fetch(self, path: str, dest: str | Path) -> Path:
        dest = Path(dest)
        with self._http.stream("GET", path) as r:
            if r.status_code >= 400:
                r.read()
                self._raise(r)
            tmp = dest.with_name(dest.name + ".part")
            with open(tmp, "wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
            os.replace(tmp, dest)
        return dest

    def _raise(self, r: httpx.Response) -> None:
        try:
            body = r.json()
        except ValueError:
            body = {"message": r.text}
        raise ApiClientError(r.status_code, body.get("message", r.text), body)

    # -- scan sessions ------------------------------------------------------------------------
    # Each returns the session JSON (`api.session_schemas.SessionOut`):
    #   id           32 hex digits
    #   state        pending | running | merging | done | cancelled | interrupted | failed
    #                (the last three resumable; "done" means merged and stored)
    #   reason       why it was cancelled / interrupted / failed, else None
    #   figure       the name given for the record; sim_figure {body, pose, seed, resolution_mm}
    #   owner        who created it
    #   plan         {spec, hdr, n_views, viewpoints: [{turntable_deg, elevation_deg}]}
    #   views        [{index, turntable_deg, elevation_deg, state (pending|done|failed), reason,
    #                  attempts, pose_source (markers|encoders, once done), n_points, captured,
    #                  cloud_url}]
    #   progress     {view, n_views, stage, fraction (of the session), message} or None
    #                (stages moving, capturing, decoding, triangulating, done; merging)
    #   cloud        artefact id (kind "cloud") of the merged cloud once done, else None;
    #                cloud_url its download path
    #   merge        {points, views, icp, pose_sources, timings_s} once merged
    #   created, updated, started, finished   ISO 8601 UTC strings (started/finished may be None)
    def create_session(self, plan: str | list[dict], *, hdr: str | None = None, figure: str | None = None,
                       sim_figure: dict | None = None, patterns: dict | None = None,
                       merge: dict | None = None) -> dict:
        """Start a scan session; it runs in the service (follow it with `session_events` or
        `wait_session`). 409 (`ApiClientError`) while another session or person holds the rig.

        Parameters
        ----------
        plan : str or list of {"turntable_deg", "elevation_deg"}
            ``"12x2"``, ``"8"``, ``"12@10,40"``, ``"0:15;90:15"`` or explicit viewpoints.
        hdr : {None, "weights", "exposures"}
        figure : str, optional
            What is scanned, for the record.
        sim_figure : dict, optional
            Simulator only: ``{"body": "humanoid", "pose": "walk", "seed": 0}`` is put on the
            turntable first.
        patterns : dict, optional
            ``{"period_px": 8}`` etc. (`api.session_schemas.PatternOptions`).
        merge : dict, optional
            Merge options (`api.session_schemas.MergeParams`), e.g. ``{"poisson_depth": 8}``.
        """
        body = {"plan": plan, "hdr": hdr, "figure": figure, "sim_figure": sim_figure,
                "patterns": patterns, "merge": merge}
        return self._call("POST", "/sessions", json={k: v for k, v in body.items() if v is not None})

    def session(self, session_id: str) -> dict:
        return self._call("GET", f"/sessions/{session_id}")

    def sessions(self, state: str | None = None, limit: int = 50, offset: int = 0) -> dict:
        """``{"items": [session, ...], "total", "limit", "offset"}``, oldest first."""
        q = {"limit": limit, "offset": offset, **({"state": state} if state else {})}
        return self._call("GET", "/sessions", params=q)

    def cancel_session(self, session_id: str) -> dict:
        """Stop a running session after its current frame; the session (normally "cancelled")."""
        return self._call("POST", f"/sessions/{session_id}/cancel")

    def resume_session(self, session_id: str) -> dict:
        """Continue a cancelled / interrupted / failed session from its first view not done."""
        return self._call("POST", f"/sessions/{session_id}/resume")

    def session_events(self, session_id: str, poll_s: float = 0.2) -> Iterator[dict]:
        """The session each time it changes (server-sent events), until it has ended (the
        last one done, cancelled, interrupted or failed, with its finish time; an interrupted
        session may show its end once more as it gives the rig back)."""
        with self._http.stream("GET", f"/sessions/{session_id}/events", params={"poll_s": poll_s}) as r:
            if r.status_code >= 400:
                r.read()
                self._raise(r)
            data: list[str] = []
            for line in r.iter_lines():
                if line.startswith("data:"):
                    data.append(line[5:].lstrip(" "))
                elif not line and data:
                    yield json.loads("\n".join(data))
                    data = []

    def wait_session(self, session_id: str, timeout_s: float = 3600.0, poll_s: float = 0.2) -> dict:
        """Poll until the session ends (done, cancelled, interrupted or failed); the session."""
        return self._poll(lambda: self.session(session_id), SESSION_TERMINAL, f"session {session_id}",
                          timeout_s, poll_s)

    def download_session(self, session_id: str, dest: str | Path, what: str = "cloud") -> Path:
        """A done session's merge into `dest`: ``"cloud"`` (PLY, world frame, mm; the same
        bytes as its cloud artefact), ``"preview"`` (PNG) or ``"mesh"`` (Poisson mesh PLY, when
        created with ``merge={"poisson_depth": ...}``)."""
        if what not in ("cloud", "preview", "mesh"):
            raise ValueError(f"what = {what!r}: 'cloud', 'preview' or 'mesh'")
        return self._fetch(f"/sessions/{session_id}/{what}", dest)

    def download_view(self, session_id: str, index: int, dest: str | Path, what: str = "cloud") -> Path:
        """A view's cloud (``what="cloud"``, PLY, camera frame) or its captures
        (``what="captures"``, a zip of the frames, stack.json, correspondence and view.json)."""
        if what not in ("cloud", "captures"):
            raise ValueError(f"what = {what!r}: 'cloud' or 'captures'")
        return self._fetch(f"/sessions/{session_id}/views/{int(index)}/{what}", dest)

    # -- rig ----------------------------------------------------------------------------------
    def rig_status(self) -> dict:
        return self._call("GET", "/rig")

    def rig_move(self, turntable_deg: float | None = None, elevation_deg: float | None = None) -> dict:
        return self._call("POST", "/rig/move", json={"turntable_deg": turntable_deg,
                                                     "elevation_deg": elevation_deg})

    def rig_home(self) -> dict:
        return self._call("POST", "/rig/home")

    def rig_stop(self) -> dict:
        return self._call("POST", "/rig/stop")

    def rig_reset(self) -> None:
        self._call("POST", "/rig/reset")

    def upload_animation(self, path: str | Path, name: str | None = None) -> dict:
        """Upload an animation file (BVH, or glTF binary with a skin and animations), streamed;
        the artefact, kind "animation", meta {format, joints, frames, duration_s, fps}."""
        path = Path(path)
        with open(path, "rb") as f:
            return self._call("POST", "/animations", params={"name": name or path.name}, content=f,
                              headers={"Content-Type": "application/octet-stream"})
