"""Scan sessions: drive a rig through a plan of viewpoints, one view on disk at a time, so
that nothing captured is lost to a fault, a cancel or a killed process.

Directory layout::

    DIR/session.json          {"format": "scanrig.session/v1", "state", "plan", "rig",
                               "models", "views": [...], "merge": {...} | null}
    DIR/views/NNN/            one complete view: the stack (`reconstruction.stack`), its
                              ``correspondence.npz``, HDR side files, ``cloud.ply``
                              (`reconstruction.partial_cloud`, camera frame) and ``view.json``
                              (the view's record: pose, encoder positions, timings)
    DIR/cloud.ply, preview.png  the merge (`reconstruction.merge`), once every view is done

Crash safety. A view is captured into ``views/.NNN.partial/`` and renamed to ``views/NNN``
only once its stack, correspondence, cloud and ``view.json`` are written: the rename is
atomic, so a ``views/NNN`` is always a whole view. ``session.json`` is replaced atomically
(temp file + ``os.replace``) after every change of state. A process killed between the
rename and the session update leaves a whole view the session still calls pending;
`resume` adopts it from its ``view.json`` instead of capturing it again, and removes any
``.partial`` directory. A device fault marks the view failed with the fault's message, a
cancel leaves it pending; both save the session and raise, and `resume` (or `resume_scan`)
continues from the first view not done.

Progress. ``progress(ScanEvent)`` is called as each view moves, captures (per frame),
decodes, triangulates and is done; `progress_bar` turns the events into a tqdm bar for the
command line, and the API can forward them as job events.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import threading
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from reconstruction.acquisition import acquire_view, reconstruct_view
from reconstruction.errors import ReconstructionError
from reconstruction.partial_cloud import save_partial
from reconstruction.patterns import PatternSet
from reconstruction.view_pose import PoseSource, ViewPose, default_pose_source

SESSION_FORMAT = "scanrig.session/v1"
SESSION_FILE = "session.json"
VIEWS_DIR = "views"
VIEW_FILE = "view.json"
PARTIAL_SUFFIX = ".partial"
STAGES = ("moving", "capturing", "decoding", "triangulating", "done")
# Share of one view's progress each stage ends at (capture dominates the time).
_STAGE_END = {"moving": 0.05, "capturing": 0.85, "decoding": 0.9, "triangulating": 1.0, "done": 1.0}


class SessionError(ReconstructionError, ValueError):
    """A session directory, file or plan is invalid (the message names which and why)."""


class ScanCancelled(ReconstructionError):
    """The session was cancelled; the views done so far are kept and it can be resumed."""


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


# -- the plan ---------------------------------------------------------------------------------

class Viewpoint(BaseModel):
    """One viewpoint: axis positions in degrees (as the rig takes them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    turntable_deg: float
    elevation_deg: float


#: Arm elevations (degrees) a grid plan uses for 1, 2, 3 ... rows when none are given.
def default_elevations(n: int) -> tuple[float, ...]:
    """``(30,)`` for one row, else evenly from 15° to 45° (``(15, 45)`` for two)."""
    if n < 1:
        raise SessionError(f"a plan needs at least one elevation, got {n}")
    return (30.0,) if n == 1 else tuple(float(e) for e in np.linspace(15.0, 45.0, n))


class ScanPlan(BaseModel):
    """What a session captures: viewpoints in order, HDR mode, pattern set.

    Attributes
    ----------
    viewpoints : list of Viewpoint
        Visited in this order (a grid plan goes round the table at each elevation in turn,
        so the arm moves rarely).
    hdr : {None, "weights", "exposures"}
        As `reconstruction.acquisition.acquire_view`.
    patterns : PatternSet or None
        None: the default `PatternSet` at the projector's resolution, fixed when the session
        starts (and stored, so a resume uses the same patterns).
    """

    model_config = ConfigDict(extra="forbid")
    viewpoints: list[Viewpoint] = Field(min_length=1)
    hdr: Literal["weights", "exposures"] | None = None
    patterns: PatternSet | None = None

    @staticmethod
    def grid(n_turntable: int, elevations_deg: tuple[float, ...] | int = 2, *, start_deg: float = 0.0,
             hdr: str | None = None, patterns: PatternSet | None = None) -> "ScanPlan":
        """`n_turntable` evenly spaced turntable angles at each of the elevations (a count
        takes `default_elevations`)."""
        if n_turntable < 1:
            raise SessionError(f"a plan needs at least one turntable angle, got {n_turntable}")
        els = default_elevations(elevations_deg) if isinstance(elevations_deg, int) else tuple(elevations_deg)
        if not els:
            raise SessionError("a plan needs at least one elevation")
        angles = [(start_deg + 360.0 * k / n_turntable) % 360.0 for k in range(n_turntable)]
        return ScanPlan(viewpoints=[Viewpoint(turntable_deg=a, elevation_deg=e) for e in els for a in angles],
                        hdr=hdr, patterns=patterns)

    @staticmethod
    def parse(spec: str, *, hdr: str | None = None, patterns: PatternSet | None = None) -> "ScanPlan":
        """A plan from the command line's ``--plan``.

        ``"12x2"``: 12 turntable angles at 2 default elevations; ``"8"``: 8 angles at one;
        ``"12@10,40"``: 12 angles at 10° and 40°; ``"0:15;90:15;180:45"``: an explicit list
        of ``turntable:elevation`` viewpoints (degrees).
        """
        s = spec.strip()
        try:
            if m := re.fullmatch(r"(\d+)\s*(?:x\s*(\d+))?", s):
                return ScanPlan.grid(int(m[1]), int(m[2] or 1), hdr=hdr, patterns=patterns)
            if m := re.fullmatch(r"(\d+)\s*@\s*([-+0-9.,\s]+)", s):
                return ScanPlan.grid(int(m[1]), tuple(float(e) for e in m[2].split(",")), hdr=hdr,
                                     patterns=patterns)
            if ":" in s:
                vps = []
                for item in s.split(";"):
                    tt, el = item.split(":")
                    vps.append(Viewpoint(turntable_deg=float(tt), elevation_deg=float(el)))
                return ScanPlan(viewpoints=vps, hdr=hdr, patterns=patterns)
        except (ValueError, ValidationError) as e:
            raise SessionError(f"plan {spec!r}: {e}") from None
        raise SessionError(f"plan {spec!r}: expected NxM (e.g. 12x2), N@E1,E2, or "
                           "turntable:elevation;... in degrees")


# -- progress ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScanEvent:
    """One step of a session.

    Attributes
    ----------
    view : int
        0-based index of the view in the plan.
    n_views : int
    stage : {"moving", "capturing", "decoding", "triangulating", "done"}
    fraction : float
        Of the whole session, in [0, 1].
    message : str
    """

    view: int
    n_views: int
    stage: str
    fraction: float
    message: str = ""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


ScanProgress = Callable[[ScanEvent], None]


def progress_bar(**tqdm_kw: Any) -> tuple[ScanProgress, Callable[[], None]]:
    """A tqdm bar (in per cent of the session) driven by `ScanEvent`s.

    Returns ``(progress, close)``: pass `progress` to `run_scan`/`resume_scan`, call
    `close` when it returns or raises.
    """
    from tqdm import tqdm

    bar = tqdm(total=100.0, unit="%", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f}% [{elapsed}<{remaining}]",
               **tqdm_kw)

    def progress(ev: ScanEvent) -> None:
        bar.set_description(f"view {ev.view + 1}/{ev.n_views} {ev.stage}", refresh=False)
        bar.n = round(100.0 * ev.fraction, 1)
        bar.refresh()

    return progress, bar.close


# -- the session ------------------------------------------------------------------------------

def _write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _rig_summary(description: Any) -> dict[str, Any]:
    return description.model_dump(mode="json") if hasattr(description, "model_dump") else {}


class ScanSession:
    """A scan session's state, backed by ``session.json`` in its directory.

    Make one with `ScanSession.create` (new directory) or `ScanSession.load`; run it with
    `run` (also what `resume` does).

    Attributes
    ----------
    directory : Path
    doc : dict
        The session file's content (see the module docstring).
    """

    def __init__(self, directory: Path, doc: dict[str, Any]) -> None:
        self.directory = directory
        self.doc = doc

    # -- files ------------------------------------------------------------------------------

    @staticmethod
    def create(directory: str | Path, plan: ScanPlan, description: Any = None,
               models: str = "head geometry of the rig description") -> "ScanSession":
        """A new session in `directory` (created; must not hold a session already)."""
        d = Path(directory)
        if (d / SESSION_FILE).exists():
            raise SessionError(f"{d}: already holds a scan session; resume it or choose another directory")
        if d.exists() and not d.is_dir():
            raise SessionError(f"{d}: exists and is not a directory")
        (d / VIEWS_DIR).mkdir(parents=True, exist_ok=True)
        views = [{"index": k, "turntable_deg": vp.turntable_deg, "elevation_deg": vp.elevation_deg,
                  "state": "pending", "reason": None, "attempts": 0}
                 for k, vp in enumerate(plan.viewpoints)]
        doc = {"format": SESSION_FORMAT, "created_utc": _utc_now(), "updated_utc": _utc_now(),
               "state": "pending", "reason": None, "plan": plan.model_dump(mode="json"),
               "rig": _rig_summary(description), "models": models, "views": views, "merge": None}
        s = ScanSession(d, doc)
        s.save()
        return s

    @staticmethod
    def load(directory: str | Path) -> "ScanSession":
        d = Path(directory)
        path = d / SESSION_FILE
        try:
            doc = json.loads(path.read_text())
        except OSError as e:
            raise SessionError(f"{path}: cannot read the session file: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise SessionError(f"{path}: invalid JSON: {e}") from None
        if not isinstance(doc, dict) or doc.get("format") != SESSION_FORMAT:
            raise SessionError(f"{path}: not a {SESSION_FORMAT} file")
        try:
            ScanPlan.model_validate(doc["plan"])
        except (KeyError, ValidationError) as e:
            raise SessionError(f"{path}: invalid plan: {e}") from None
        if not isinstance(doc.get("views"), list) or len(doc["views"]) != len(doc["plan"]["viewpoints"]):
            raise SessionError(f"{path}: 'views' does not list one record per planned viewpoint")
        return ScanSession(d, doc)

    def save(self) -> None:
        self.doc["updated_utc"] = _utc_now()
        _write_json_atomic(self.directory / SESSION_FILE, self.doc)

    @property
    def plan(self) -> ScanPlan:
        return ScanPlan.model_validate(self.doc["plan"])

    @property
    def views(self) -> list[dict[str, Any]]:
        return self.doc["views"]

    @property
    def state(self) -> str:
        return self.doc["state"]

    def view_dir(self, index: int) -> Path:
        return self.directory / VIEWS_DIR / f"{index:03d}"

    def _partial_dir(self, index: int) -> Path:
        final = self.view_dir(index)
        return final.with_name(f".{final.name}{PARTIAL_SUFFIX}")

    def missing(self) -> list[int]:
        """Indices of the views not done, in plan order."""
        return [v["index"] for v in self.views if v["state"] != "done"]

    def pose(self, index: int) -> ViewPose:
        v = self.views[index]
        if v["state"] != "done":
            raise SessionError(f"{self.directory}: view {index} is {v['state']}, it has no pose")
        return ViewPose.from_json(v["pose"], f"{self.directory / SESSION_FILE}: view {index}")

    def recover(self) -> list[int]:
        """Adopt whole views a killed process left unrecorded; drop half-written ones.

        Returns the indices adopted."""
        views_root = self.directory / VIEWS_DIR
        views_root.mkdir(parents=True, exist_ok=True)
        for partial in views_root.glob(f".*{PARTIAL_SUFFIX}"):
            shutil.rmtree(partial, ignore_errors=True)
        adopted = []
        for v in self.views:
            d = self.view_dir(v["index"])
            if v["state"] == "done":
                if not (d / VIEW_FILE).is_file():
                    raise SessionError(f"{self.directory / SESSION_FILE}: view {v['index']} is marked "
                                       f"done but {d / VIEW_FILE} is missing")
                continue
            if (d / VIEW_FILE).is_file():
                v.clear()
                v.update(json.loads((d / VIEW_FILE).read_text()))
                adopted.append(v["index"])
            elif d.exists():            # not ours: a view dir is only ever renamed in whole
                raise SessionError(f"{d}: a view directory without {VIEW_FILE}; remove it to recapture")
        if adopted:
            self.save()
        return adopted

    # -- running ----------------------------------------------------------------------------

    def run(self, rig: Any, *, models: Any = None, pose_source: PoseSource | None = None,
            progress: ScanProgress | None = None,
            cancel: threading.Event | Callable[[], bool] | None = None,
            acquire_options: dict[str, Any] | None = None) -> "ScanSession":
        """Capture every view not done yet on a connected `rig`, each to disk at once.

        Parameters
        ----------
        rig : rig.rig.Rig
            Connected.
        models : Calibration, HeadGeometry or (camera, projector, proj_from_cam), optional
            For triangulation; default the head geometry of ``rig.description``.
        pose_source : PoseSource, optional
            Default (`reconstruction.view_pose.default_pose_source`): the marker field of
            ``rig.description`` in each stack's white frame, else the encoders with its head;
            each view records which (``pose.source``) and why the field was not used.
        progress : callable, optional
            ``progress(ScanEvent)``.
        cancel : threading.Event or callable returning bool, optional
            Checked before each view and after each frame.
        acquire_options : dict, optional
            Extra keyword arguments of `acquire_view` (response, exposures_ms, checks, ...).

        Raises
        ------
        ScanCancelled
            On cancel (the session is saved with state "cancelled").
        rig.errors.DeviceError, reconstruction.errors.ReconstructionError
            A fault during a view: the view is marked failed with the message, the session
            saved with state "interrupted", the rig made safe.
        """
        head = rig.description.head.geometry()
        models = head if models is None else models
        pose_source = pose_source or default_pose_source(rig.description, models)
        is_cancelled = (cancel.is_set if isinstance(cancel, threading.Event)
                        else cancel if cancel is not None else (lambda: False))
        plan = self.plan
        if plan.patterns is None:
            w, h = rig.projector.resolution
            plan = plan.model_copy(update={"patterns": PatternSet(width=int(w), height=int(h))})
            self.doc["plan"] = plan.model_dump(mode="json")
        self.recover()
        self.doc["state"], self.doc["reason"] = "running", None
        self.save()
        for index in self.missing():
            view = self.views[index]
            try:
                if is_cancelled():
                    raise ScanCancelled(f"{self.directory}: cancelled before view {index}")
                self._capture_view(rig, view, plan, models, pose_source, progress, is_cancelled,
                                   acquire_options or {})
            except ScanCancelled as e:
                rig.make_safe()
                shutil.rmtree(self._partial_dir(index), ignore_errors=True)
                self.doc["state"], self.doc["reason"] = "cancelled", str(e)
                self.save()
                raise
            except Exception as e:
                rig.make_safe()
                shutil.rmtree(self._partial_dir(index), ignore_errors=True)
                view.update({"state": "failed", "reason": f"{type(e).__name__}: {e}"})
                self.doc["state"] = "interrupted"
                self.doc["reason"] = f"view {index}: {type(e).__name__}: {e}"
                self.save()
                raise
        self.doc["state"], self.doc["reason"] = "captured", None
        self.save()
        return self

    def _capture_view(self, rig: Any, view: dict[str, Any], plan: ScanPlan, models: Any,
                      pose_source: PoseSource, progress: ScanProgress | None,
                      is_cancelled: Callable[[], bool], acquire_options: dict[str, Any]) -> None:
        index, n = view["index"], len(self.views)
        done_before = sum(v["state"] == "done" for v in self.views)

        def emit(stage: str, within: float, message: str = "") -> None:
            if progress is not None:
                start = 0.0 if stage == "moving" else _STAGE_END[STAGES[STAGES.index(stage) - 1]]
                f = start + within * (_STAGE_END[stage] - start)
                progress(ScanEvent(index, n, stage, min(1.0, (done_before + f) / n), message))

        def on_frame(done: int, planned: int, name: str) -> None:
            if is_cancelled():
                raise ScanCancelled(f"{self.directory}: cancelled during view {index} (frame {name!r})")
            emit("capturing", done / max(planned, 1), name)
            if done >= planned:
                emit("decoding", 0.0)

        view["attempts"] = int(view.get("attempts", 0)) + 1
        final, tmp = self.view_dir(index), self._partial_dir(index)
        shutil.rmtree(tmp, ignore_errors=True)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        emit("moving", 0.0, f"to {view['turntable_deg']:.1f}°, {view['elevation_deg']:.1f}°")
        rig.move_to(view["turntable_deg"], view["elevation_deg"])
        timings["move"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        stack = acquire_view(rig, plan.patterns, tmp, hdr=plan.hdr, progress=on_frame, **acquire_options)
        timings["capture_and_decode"] = time.perf_counter() - t0
        positions = {k: float(v) for k, v in stack.meta["positions_deg"].items()}
        t0 = time.perf_counter()
        emit("triangulating", 0.0)
        pose = pose_source(stack, positions)
        timings["pose"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cloud = reconstruct_view(stack, models)
        save_partial(tmp / "cloud.ply", cloud)
        timings["triangulate"] = time.perf_counter() - t0
        rel = final.relative_to(self.directory).as_posix()
        record = {**view, "state": "done", "reason": None, "dir": rel, "stack": f"{rel}/stack.json",
                  "correspondence": f"{rel}/correspondence.npz", "cloud": f"{rel}/cloud.ply",
                  "n_points": len(cloud), "pose": pose.to_json(), "positions_deg": positions,
                  "hdr": stack.meta.get("hdr"), "captured_utc": _utc_now(),
                  "timings_s": {k: round(v, 4) for k, v in timings.items()}}
        _write_json_atomic(tmp / VIEW_FILE, record)
        os.rename(tmp, final)
        view.clear()
        view.update(record)
        self.save()
        emit("done", 1.0, f"{len(cloud)} points, pose from {pose.source}")


# -- entry points ------------------------------------------------------------------------------

def _connected(rig: Any) -> bool:
    return all(d.connected for d in rig.devices.values())


def _run_on(session: ScanSession, rig_or_description: Any, **run_kw: Any) -> ScanSession:
    from rig.config import RigDescription
    from rig.rig import Rig

    rig = (Rig.from_description(rig_or_description) if isinstance(rig_or_description, RigDescription)
           else rig_or_description)
    if _connected(rig):
        return session.run(rig, **run_kw)
    with rig:
        return session.run(rig, **run_kw)


def _finish(session: ScanSession, merge: bool, merge_options: Any) -> ScanSession:
    if merge:
        from reconstruction.merge import merge_session

        merge_session(session, merge_options)
    return session


def run_scan(out_dir: str | Path, rig_or_description: Any, plan: ScanPlan, *, models: Any = None,
             models_note: str | None = None, pose_source: PoseSource | None = None,
             progress: ScanProgress | None = None,
             cancel: threading.Event | Callable[[], bool] | None = None,
             merge: bool = True, merge_options: Any = None,
             acquire_options: dict[str, Any] | None = None) -> ScanSession:
    """Create a session in `out_dir`, capture every view, then merge them into
    ``out_dir/cloud.ply`` (see `reconstruction.merge.merge_session`).

    What ``scanrig scan --rig sim --mesh PATH --plan 12x2 [--hdr] --out DIR`` does.

    Parameters
    ----------
    rig_or_description : rig.rig.Rig or rig.config.RigDescription
        A rig (connected or not; connected and closed here if not) or its description.
    plan : ScanPlan
    models, pose_source, progress, cancel, acquire_options
        As `ScanSession.run`. `models_note` is recorded in the session (e.g. the calibration
        file's path) and is needed to resume with the same models.
    merge : bool
        Merge once every view is done.
    merge_options : reconstruction.merge.MergeOptions, optional
    """
    from rig.config import RigDescription

    desc = (rig_or_description if isinstance(rig_or_description, RigDescription)
            else getattr(rig_or_description, "description", None))
    session = ScanSession.create(out_dir, plan, desc,
                                 models_note or ("head geometry of the rig description" if models is None
                                                 else type(models).__name__))
    _run_on(session, rig_or_description, models=models, pose_source=pose_source, progress=progress,
            cancel=cancel, acquire_options=acquire_options)
    return _finish(session, merge, merge_options)


def resume(directory: str | Path, rig: Any, **run_kw: Any) -> ScanSession:
    """Continue a session from its first view not done, on a connected `rig`.

    Whole views a killed process left unrecorded are adopted, half-written ones dropped
    (`ScanSession.recover`). Keywords as `ScanSession.run`."""
    return ScanSession.load(directory).run(rig, **run_kw)


def resume_scan(out_dir: str | Path, rig_or_description: Any = None, *, merge: bool = True,
                merge_options: Any = None, **run_kw: Any) -> ScanSession:
    """What ``scanrig scan resume DIR`` does: finish the session's views (on the rig its
    file describes unless one is given), then merge.

    Keywords as `ScanSession.run`."""
    from rig.config import RigDescription

    session = ScanSession.load(out_dir)
    if rig_or_description is None:
        if not session.doc.get("rig"):
            raise SessionError(f"{out_dir}: the session records no rig description; give the rig")
        rig_or_description = RigDescription.model_validate(session.doc["rig"])
    if session.missing():
        _run_on(session, rig_or_description, **run_kw)
    elif session.state != "captured" and session.doc.get("merge") is None:
        session.doc["state"] = "captured"
        session.save()
    return _finish(session, merge, merge_options)
