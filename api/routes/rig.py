"""The rig: status of every device, home, move, emergency stop, and the ownership lease."""
from __future__ import annotations

from fastapi import APIRouter, Depends
from starlette.concurrency import run_in_threadpool

from api.auth import Caller, get_caller
from api.deps import get_rig
from api.rig_control import RigControl
from api.schemas import ERRORS, LeaseOut, LeaseRequest, MoveRequest, Positions, RigStatus, StopReport

router = APIRouter(prefix="/rig", tags=["rig"], responses=ERRORS)


@router.get("", response_model=RigStatus, summary="Status of every device, the lease and the e-stop")
async def status(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)) -> RigStatus:
    return RigStatus.of(await run_in_threadpool(rig.status))


@router.post("/stop", response_model=StopReport,
             summary="Emergency stop: blank the projector and stop both axes now, latch")
async def stop(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)) -> StopReport:
    # Answered on the event loop itself and a thread of its own: never waits for the rig lock,
    # the lease or the threadpool.
    return StopReport(**await rig.stop(caller.name))


@router.post("/reset", status_code=204, summary="Clear a latched emergency stop")
async def reset(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)) -> None:
    rig.reset(caller.name)


@router.post("/home", response_model=Positions, summary="Home the arm, then the turntable")
async def home(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)) -> Positions:
    return Positions.of(await run_in_threadpool(rig.run, caller.name, "homing", lambda r: r.home()))


@router.post("/move", response_model=Positions, summary="Move either or both axes (degrees)")
async def move(req: MoveRequest, rig: RigControl = Depends(get_rig),
               caller: Caller = Depends(get_caller)) -> Positions:
    parts = [f"turntable to {req.turntable_deg}°" if req.turntable_deg is not None else "",
             f"arm to {req.elevation_deg}°" if req.elevation_deg is not None else ""]
    action = "moving " + " and ".join(p for p in parts if p)
    out = await run_in_threadpool(rig.run, caller.name, action,
                                  lambda r: r.move_to(req.turntable_deg, req.elevation_deg))
    return Positions.of(out)


@router.get("/lease", response_model=LeaseOut | None, summary="Who holds the rig, if anyone")
async def get_lease(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)):
    lease = rig.current_lease()
    return None if lease is None else LeaseOut.of(lease)


@router.post("/lease", response_model=LeaseOut, summary="Take or renew the rig for the caller")
async def take_lease(req: LeaseRequest, rig: RigControl = Depends(get_rig),
                     caller: Caller = Depends(get_caller)) -> LeaseOut:
    return LeaseOut.of(rig.acquire(caller.name, req.purpose, req.ttl_s))


@router.delete("/lease", status_code=204, summary="Give the rig back")
async def release_lease(rig: RigControl = Depends(get_rig), caller: Caller = Depends(get_caller)) -> None:
    rig.release(caller.name)
