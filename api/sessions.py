"""Scan sessions run by the service: one at a time on the rig, each in a thread of its own,
each a `reconstruction.session.ScanSession` directory under ``<data_dir>/sessions/<id>``.

A session takes the rig's lease (`api.rig_control.RigControl`, holder ``"session <id>"``)
when it is created or resumed, before its thread starts, so a second session or a move by
anyone else is refused at once with a 409 naming it; the capture then runs inside
`RigControl.run`, so it also holds the operation lock the emergency stop watches. Once every
view is captured the lease is given back (the merge does not touch the rig) and the views are
merged (`reconstruction.merge.merge_session`); the merged ``cloud.ply`` is checked by the
upload reader (`api.validate.check_cloud`) and stored as a "cloud" artefact, so skeleton jobs
take it like an uploaded one.

What can stop a session, and what it leaves (every one resumable from the first view not done):

- cancel: the `threading.Event` the capture checks after every frame; state "cancelled".
- a device fault: the view is marked failed, the views before it stay on disk; "interrupted".
- an emergency stop: the latch is checked with the cancel event, so a session that is
  capturing (not moving, which the stop itself breaks off) stops at its next frame;
  "interrupted", the reason naming who stopped the rig.
- the service stopping: sessions still running are interrupted the same way; one left
  "running" by a killed process is marked "interrupted" when the service next starts
  (`mark_stale`). `ScanSession.recover` adopts or drops what the kill left half-written.
- the merge or storing the cloud failing: "failed"; a resume merges again.

On the simulator a session may name a procedural figure (``sim_figure``): each run of the
session (create, every resume) puts it on the turntable first (`sim.devices.SimWorld.place`,
the table and its printed marker field kept). A session without one scans whatever stands on
the simulated table: the rig configuration's scene, or the figure a session placed last.

The service's record of a session lives in its ``session.json`` under ``"api"``: figure name,
simulated figure, owner, merge options, plan as given, the cloud's artefact id and the start
and end times, so a restarted service serves every session as it was. The latest progress
event of a running session is kept in memory only (`ScanEvent`, plus stage "merging").
"""
from __future__ import annotations

import dataclasses
import logging
import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from api.errors import ApiError, Conflict, InvalidInput, NotFound
from api.rig_control import RigControl
from api.session_schemas import RESUMABLE, SessionCreate
from api.settings import Settings
from api.storage import Artefact, ArtefactStore
from reconstruction.session import (SESSION_FILE, ScanCancelled, ScanEvent, ScanPlan, ScanSession,
                                    SessionError, Viewpoint)

log = logging.getLogger(__name__)

ID_PATTERN = r"^[0-9a-f]{32}$"
_ID = re.compile(ID_PATTERN)
_LEASE_RENEW_S = 5.0
_CHUNK = 1 << 20
#: States of `reconstruction.session` / `reconstruction.merge` the API shows as its own: the
#: views captured, or merged but the cloud not stored yet, are both still "merging".
_API_STATE = {"captured": "merging", "merged": "merging"}
#: What a done session's merge wrote, by the name the API gives it.
MERGED_FILES = {"cloud": "cloud.ply", "preview": "preview.png", "mesh": "mesh.ply"}
_IN_PROGRESS = ("pending", "running", "captured", "merging", "merged")


class EmergencyStopped(Exception):
    """The rig's emergency stop was latched while the session captured."""


class ServiceStopping(Exception):
    """The service is shutting down while the session runs."""


def check_session_id(ident: str, field: str = "path.session_id") -> str:
    if not isinstance(ident, str) or not _ID.match(ident):
        raise InvalidInput(f"{ident!r} is not a session id (32 lowercase hex digits)", field)
    return ident


@dataclass
class _Run:
    """A session's thread and what it checks."""

    thread: threading.Thread | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    stopping: threading.Event = field(default_factory=threading.Event)


class SessionManager:
    """The scan sessions of one service.

    Parameters
    ----------
    root : Path
        ``<data_dir>/sessions``; one directory per session, named by its id.
    rig : RigControl
    store : ArtefactStore
        Where the merged clouds go.
    settings : Settings
        For the cloud check's point limit.
    lease_ttl_s : float
        Lease a session takes, renewed by its progress; a session thread that died without
        releasing it frees the rig after this long.
    cancel_wait_s : float
        How long a cancel request waits for the session to stop before answering.
    """

    def __init__(self, root: Path, rig: RigControl, store: ArtefactStore, settings: Settings,
                 lease_ttl_s: float = 600.0, cancel_wait_s: float = 10.0) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.rig, self.store, self.settings = rig, store, settings
        self.lease_ttl_s, self.cancel_wait_s = lease_ttl_s, cancel_wait_s
        self._lock = threading.Lock()  # guards _live and every session file write outside its thread
        self._live: dict[str, _Run] = {}
        self._progress: dict[str, dict[str, Any]] = {}
        self._renewed: dict[str, float] = {}

    # -- paths ---------------------------------------------------------------------------------
    def directory(self, sid: str) -> Path:
        """The session's directory (the id checked; 404 when there is no such session)."""
        d = self.root / check_session_id(sid)
        if not (d / SESSION_FILE).is_file():
            raise NotFound("session", sid, "path.session_id")
        return d

    def _load(self, sid: str) -> ScanSession:
        d = self.directory(sid)
        try:
            return ScanSession.load(d)
        except SessionError as e:
            raise ApiError(500, "session_unreadable", f"session {sid}: {e}") from None

    # -- life cycle ----------------------------------------------------------------------------
    def mark_stale(self) -> list[str]:
        """Sessions a previous process left pending, running or merging: interrupted
        (resumable). Call at start, before any session runs. Returns their ids."""
        stale = []
        with self._lock:
            for s in self._stored("left as it is"):
                if s.directory.name not in self._live and s.state in _IN_PROGRESS:
                    was = _API_STATE.get(s.state, s.state)
                    s.doc["state"] = "interrupted"
                    s.doc["reason"] = f"the service stopped while the session was {was}"
                    s.doc.setdefault("api", {})["finished_utc"] = _now()
                    s.save()
                    stale.append(s.directory.name)
        if stale:
            log.warning("sessions interrupted by the last shutdown: %s", ", ".join(stale))
        return stale

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Interrupt the running sessions (resumable) and wait up to `timeout_s` for them."""
        with self._lock:
            runs = list(self._live.values())
        for r in runs:
            r.stopping.set()
        deadline = time.monotonic() + timeout_s
        for r in runs:
            if r.thread is not None:
                r.thread.join(max(0.0, deadline - time.monotonic()))

    def _settle(self, timeout_s: float = 10.0) -> None:
        """Wait for the threads of sessions that have saved their end (a cancel, a fault) but
        are still making the rig safe and giving it back, so that a client that saw the
        session end and starts the next one is not refused by the one that ended."""
        with self._lock:
            runs = list(self._live.items())
        for sid, run in runs:
            try:
                state = ScanSession.load(self.root / sid).state
            except SessionError:
                continue
            if state in RESUMABLE and run.thread is not None:
                run.thread.join(timeout_s)

    # -- requests ------------------------------------------------------------------------------
    def create(self, req: SessionCreate, owner: str) -> dict[str, Any]:
        """Check `req`, take the rig, write the session and start it. Returns `get`."""
        plan = self._plan(req, self.rig.rig.projector.resolution)
        merge = self._merge_options(req)
        sim_figure = self._check_sim_figure(req)
        sid = uuid.uuid4().hex
        holder = f"session {sid}"
        self._settle()
        with self._lock:
            self._take_rig(holder, req.figure)
            try:
                session = ScanSession.create(self.root / sid, plan, self.rig.rig.description)
                session.doc["api"] = {
                    "id": sid, "owner": owner, "figure": req.figure, "sim_figure": sim_figure,
                    "plan_spec": req.plan if isinstance(req.plan, str) else None,
                    "merge_options": merge, "cloud_artefact": None, "started_utc": None,
                    "finished_utc": None}
                session.save()
                self._start(sid)
            except BaseException:
                self._release(holder)
                raise
        return self.get(sid)

    def resume(self, sid: str, caller: str) -> dict[str, Any]:
        """Continue a cancelled, interrupted or failed session from its first view not done."""
        self._settle()
        with self._lock:
            if sid in self._live:
                raise Conflict("session_running", f"session {sid} is running already")
            session = self._load(sid)
            if session.state not in RESUMABLE:
                raise Conflict("not_resumable", f"session {sid} is {session.state}; only a "
                               f"{', '.join(RESUMABLE)} session can be resumed")
            holder = f"session {sid}"
            needs_rig = bool(session.missing())
            if needs_rig:
                self._take_rig(holder, session.doc.get("api", {}).get("figure"))
            try:
                session.doc["state"], session.doc["reason"] = "pending", None
                session.doc.setdefault("api", {}).update(resumed_by=caller, finished_utc=None)
                session.save()
                self._progress.pop(sid, None)
                self._start(sid)
            except BaseException:
                if needs_rig:
                    self._release(holder)
                raise
        return self.get(sid)

    def cancel(self, sid: str, caller: str) -> dict[str, Any]:
        """Ask a running session to stop after its current frame; waits briefly for it."""
        with self._lock:
            run = self._live.get(sid)
        if run is None:
            state = self.get(sid)["state"]
            raise Conflict("not_running", f"session {sid} is {state}; there is nothing to cancel")
        if self._load(sid).state in ("captured", "merging", "merged"):
            raise Conflict("not_cancellable", f"session {sid} has captured every view and is merging; "
                           "it cannot be cancelled now")
        log.info("session %s: cancel requested by %s", sid, caller)
        run.cancel.set()
        if run.thread is not None:
            run.thread.join(self.cancel_wait_s)
        return self.get(sid)

    def get(self, sid: str, settle: bool = True) -> dict[str, Any]:
        """The session as the API shows it (`api.session_schemas.SessionOut`).

        A session saves its end (cancelled, interrupted) before its thread has made the rig
        safe and given it back; with `settle` the answer waits for that, so whoever sees the
        end can use the rig at once. Without (on the event loop), see `running`."""
        s = self._load(sid)
        if settle and s.state in RESUMABLE:
            with self._lock:
                run = self._live.get(sid)
            if run is not None and run.thread is not None:
                run.thread.join(self.cancel_wait_s)
                s = self._load(sid)
        return self._out(s, sid)

    def _stored(self, unreadable: str) -> Iterator[ScanSession]:
        """Every readable session on disk, by id; an unreadable one is logged (saying what
        happens to it: `unreadable`) and skipped."""
        for d in sorted(self.root.iterdir()):
            if not (_ID.match(d.name) and (d / SESSION_FILE).is_file()):
                continue
            try:
                yield ScanSession.load(d)
            except SessionError as e:
                log.error("session %s: unreadable, %s: %s", d.name, unreadable, e)

    def running(self, sid: str) -> bool:
        """Whether the session's thread still runs (it may have saved its end already)."""
        with self._lock:
            return sid in self._live

    def list(self, state: str | None = None, limit: int = 50, offset: int = 0
             ) -> tuple[list[dict[str, Any]], int]:
        """Sessions oldest first, optionally of one `state`; and how many there are."""
        out = [(s.doc["created_utc"], s.directory.name, s) for s in self._stored("not listed")
               if state is None or _API_STATE.get(s.state, s.state) == state]
        out.sort(key=lambda t: (t[0], t[1]))
        return [self._out(s, sid) for _, sid, s in out[offset:offset + limit]], len(out)

    # -- files ---------------------------------------------------------------------------------
    def merged_file(self, sid: str, what: str) -> Path:
        """A file of a done session's merge: "cloud" (``cloud.ply``), "preview"
        (``preview.png``) or "mesh" (``mesh.ply``, when the merge options asked for one)."""
        name = MERGED_FILES[what]
        s = self._load(sid)
        path = s.directory / name
        if s.state != "done":
            raise NotFound(f"merged {what} of session", f"{sid} (the session is {_API_STATE.get(s.state, s.state)})",
                           "path.session_id")
        if not path.is_file():
            raise NotFound(f"merged {what} of session", f"{sid} (not asked for: see the merge options)",
                           "path.session_id")
        return path

    def view_dir(self, sid: str, index: int) -> Path:
        """The directory of a done view (index checked against the plan)."""
        s = self._load(sid)
        if not 0 <= index < len(s.views):
            raise NotFound("view", f"{index} of session {sid} ({len(s.views)} views)", "path.index")
        v = s.views[index]
        d = s.view_dir(index)
        if v["state"] != "done" or not d.is_dir():
            raise NotFound("captured view", f"{index} of session {sid} (it is {v['state']})", "path.index")
        return d

    # -- checks --------------------------------------------------------------------------------
    @staticmethod
    def _plan(req: SessionCreate, projector_size: tuple[int, int]) -> ScanPlan:
        try:
            if isinstance(req.plan, str):
                plan = ScanPlan.parse(req.plan, hdr=req.hdr)
            else:
                if not req.plan:
                    raise SessionError("a plan needs at least one viewpoint")
                plan = ScanPlan(viewpoints=[Viewpoint(**v.model_dump()) for v in req.plan], hdr=req.hdr)
        except SessionError as e:
            raise InvalidInput(str(e), "body.plan", "invalid_plan") from None
        if req.patterns is not None:
            from pydantic import ValidationError

            from reconstruction.patterns import PatternSet
            try:
                w, h = (int(x) for x in projector_size)
                plan = plan.model_copy(update={"patterns": PatternSet(width=w, height=h,
                                                                      **req.patterns.model_dump())})
            except (ValueError, ValidationError) as e:
                raise InvalidInput(f"patterns: {e}", "body.patterns", "invalid_patterns") from None
        return plan

    @staticmethod
    def _merge_options(req: SessionCreate) -> dict[str, Any] | None:
        if req.merge is None:
            return None
        from reconstruction.merge import MergeError
        given = req.merge.model_dump(exclude_none=True)
        try:
            _merge_options_of(given)
        except MergeError as e:
            raise InvalidInput(f"merge: {e}", "body.merge", "invalid_merge") from None
        return given

    def _check_sim_figure(self, req: SessionCreate) -> dict[str, Any] | None:
        if req.sim_figure is None:
            return None
        from sim.devices import SimWorld
        from sim.figures import list_bodies

        cam = self.rig.rig.camera
        if not isinstance(getattr(cam, "world", None), SimWorld):
            raise InvalidInput(f"sim_figure places a figure on the simulator, but this rig's camera is "
                               f"not simulated (driver {cam.driver!r})", "body.sim_figure", "not_simulated")
        bodies = list_bodies()
        f = req.sim_figure
        if f.body not in bodies:
            raise InvalidInput(f"unknown body {f.body!r}; bodies are {', '.join(bodies)}",
                               "body.sim_figure.body", "unknown_figure")
        if f.pose not in bodies[f.body]:
            raise InvalidInput(f"{f.body} has no pose {f.pose!r}; poses are {', '.join(bodies[f.body])}",
                               "body.sim_figure.pose", "unknown_figure")
        return f.model_dump()

    def _take_rig(self, holder: str, figure: str | None) -> None:
        """Lease the rig for `holder` or raise the 409 that says who has it. Caller holds _lock."""
        latched = self.rig.latched
        if latched is not None:
            raise Conflict("estop_latched", f"emergency stop by {latched['by']!r} is latched; "
                           "POST /api/v1/rig/reset before scanning")
        self.rig.acquire(holder, _purpose(figure), self.lease_ttl_s)
        op = self.rig.operation
        if op is not None and op.holder != holder:
            self._release(holder)
            raise Conflict("rig_busy", f"the rig is busy: {op.holder!r} is {op.action}; session refused")
        self._renewed[holder] = time.monotonic()

    def _release(self, holder: str) -> None:
        self._renewed.pop(holder, None)
        try:
            self.rig.release(holder)
        except Conflict:  # our lease ran out and someone else took the rig: nothing to give back
            pass

    # -- the session thread --------------------------------------------------------------------
    def _start(self, sid: str) -> None:
        """Start the session's thread (caller holds _lock)."""
        run = _Run()
        run.thread = threading.Thread(target=self._work, args=(sid, run), name=f"session-{sid[:8]}",
                                      daemon=True)
        self._live[sid] = run
        run.thread.start()

    def _work(self, sid: str, run: _Run) -> None:
        holder = f"session {sid}"
        session = ScanSession.load(self.root / sid)
        api = session.doc.setdefault("api", {})
        try:
            api["started_utc"] = _now()
            session.save()
            if session.missing():
                try:
                    self.rig.run(holder, f"scanning (session {sid})",
                                 lambda rig: self._capture(session, rig, run))
                finally:
                    self._release(holder)
            elif session.state != "captured":
                session.doc["state"] = "captured"
            self._merge_and_store(session, sid)
        except ScanCancelled:
            log.info("session %s: cancelled", sid)
        except BaseException as e:
            latched = self.rig.latched
            why = f"{type(e).__name__}: {e}" if not isinstance(e, ApiError) else e.message
            if session.state in ("pending", "running"):
                session.doc["state"], session.doc["reason"] = "interrupted", why
            elif session.state in ("captured", "merging", "merged"):
                session.doc["state"], session.doc["reason"] = "failed", why
            if session.state == "interrupted" and latched is not None and not isinstance(e, EmergencyStopped):
                session.doc["reason"] = f"emergency stop by {latched['by']!r}: {session.doc['reason']}"
            log.warning("session %s: %s (%s)", sid, session.state, session.doc["reason"])
        finally:
            api["finished_utc"] = _now()
            with self._lock:  # saved and gone together: a resume never sees one without the other
                session.save()
                self._live.pop(sid, None)

    def _capture(self, session: ScanSession, rig: Any, run: _Run) -> None:
        sid = session.doc["api"]["id"]
        holder = f"session {sid}"
        fig = session.doc["api"].get("sim_figure")
        if fig:
            # Every run places it again: another session may have scanned something else since.
            _place_figure(rig, fig)

        def check() -> bool:
            latched = self.rig.latched
            if latched is not None:
                raise EmergencyStopped(f"emergency stop by {latched['by']!r}")
            if run.stopping.is_set():
                raise ServiceStopping("the service stopped while the session was running")
            return run.cancel.is_set()

        purpose = _purpose(session.doc["api"].get("figure"))

        def progress(ev: ScanEvent) -> None:
            self._progress[sid] = ev.to_json()
            now = time.monotonic()
            if now - self._renewed.get(holder, 0.0) > _LEASE_RENEW_S:
                self._renewed[holder] = now
                self.rig.acquire(holder, purpose, self.lease_ttl_s)

        session.run(rig, progress=progress, cancel=check)

    def _merge_and_store(self, session: ScanSession, sid: str) -> None:
        from api.validate import check_cloud
        from reconstruction.merge import merge_session

        api = session.doc["api"]
        n = len(session.views)
        session.doc["state"] = "merging"
        session.save()
        self._progress[sid] = ScanEvent(n - 1, n, "merging", 1.0, f"merging {n} views").to_json()
        merge_session(session, _merge_options_of(api.get("merge_options") or {}))
        path = session.directory / "cloud.ply"
        name = f"session-{sid[:12]}-cloud.ply"
        meta = check_cloud(path, name, self.settings)
        meta.update(session=sid, figure=api.get("figure"), sim_figure=api.get("sim_figure"))
        art = self._store_file(path, name, meta)
        api["cloud_artefact"] = art.id
        session.doc["state"], session.doc["reason"] = "done", None
        self._progress[sid] = ScanEvent(n - 1, n, "done", 1.0, f"{meta['points']} points merged").to_json()

    def _store_file(self, path: Path, name: str, meta: dict[str, Any]) -> Artefact:
        up = self.store.begin(max(path.stat().st_size, 1))
        try:
            with open(path, "rb") as f:
                while chunk := f.read(_CHUNK):
                    up.write(chunk)
        except BaseException:
            up.discard()
            raise
        return self.store.commit(up, "cloud", name, meta)

    # -- the API's view ------------------------------------------------------------------------
    def _out(self, s: ScanSession, sid: str) -> dict[str, Any]:
        api = s.doc.get("api", {})
        plan = s.doc["plan"]
        merge = s.doc.get("merge")
        cloud = api.get("cloud_artefact") if s.state == "done" else None
        base = f"/api/v1/sessions/{sid}"
        views = []
        for v in s.views:
            done = v["state"] == "done"
            views.append({
                "index": v["index"], "turntable_deg": v["turntable_deg"], "elevation_deg": v["elevation_deg"],
                "state": v["state"], "reason": v.get("reason"), "attempts": int(v.get("attempts", 0)),
                "pose_source": (v.get("pose") or {}).get("source") if done else None,
                "n_points": v.get("n_points") if done else None,
                "captured": v.get("captured_utc") if done else None,
                "cloud_url": f"{base}/views/{v['index']}/cloud" if done else None})
        return {
            "id": sid, "state": _API_STATE.get(s.state, s.state), "reason": s.doc.get("reason"), "figure": api.get("figure"),
            "sim_figure": api.get("sim_figure"), "owner": api.get("owner", "unknown"),
            "plan": {"spec": api.get("plan_spec"), "hdr": plan.get("hdr"), "n_views": len(plan["viewpoints"]),
                     "viewpoints": plan["viewpoints"]},
            "views": views, "progress": self._progress.get(sid),
            "cloud": cloud, "cloud_url": f"/api/v1/artefacts/{cloud}/content" if cloud else None,
            "merge": None if merge is None else {
                "points": merge.get("points"), "views": merge.get("views"), "icp": merge.get("icp"),
                "pose_sources": merge.get("pose_sources"), "timings_s": merge.get("timings_s")},
            "created": s.doc["created_utc"], "updated": s.doc["updated_utc"],
            "started": api.get("started_utc"), "finished": api.get("finished_utc")}


def _now() -> str:
    """ISO 8601 UTC, as the session file's own times."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _purpose(figure: str | None) -> str:
    return f"scan session of {figure!r}" if figure else "scan session"


def _merge_options_of(given: dict[str, Any]):
    from reconstruction.merge import MergeOptions

    given = dict(given)
    if "icp_distances_mm" in given:
        given["icp_distances_mm"] = tuple(given["icp_distances_mm"])
    return MergeOptions(**given)


def _place_figure(rig: Any, fig: dict[str, Any]) -> None:
    """Put the procedural figure `fig` (`SimFigure` fields) on the rig's simulated turntable,
    keeping the table (and its printed marker field) as it is."""
    from sim.figures import make_figure

    world = rig.camera.world
    f = make_figure(fig["body"], fig["pose"], resolution_mm=fig.get("resolution_mm", 1.5))
    world.place(dataclasses.replace(world.scene, vertices=f.vertices, faces=f.faces, albedo=f.albedo),
                seed=fig.get("seed", 0))
