"""Simulated rig devices over one shared world.

`SimWorld` holds what the four devices share: the scene, the head geometry, the axis positions,
the image the projector shows, the camera settings, a cache of cast viewpoints and a
`FaultPlan`. `SimProjector`, `SimCamera`, `SimTurntable` and `SimArm` implement the `rig`
interfaces over it, so a `Rig` built from ``RigDescription.simulated(...)`` scans a rendered
scene exactly as it would scan a real one::

    rig = Rig.from_description(RigDescription.simulated(mesh="bunny.ply"))
    with rig:
        rig.move_to(turntable_deg=30.0, elevation_deg=20.0)
        frame = rig.project_and_capture(pattern)

Axes move with a trapezoidal velocity profile in real time, scaled by `SimWorld.time_scale`
(simulated seconds per real second). The positions live in the plain attributes
`world.turntable_deg` / `world.elevation_deg`: a simulated axis writes them while it moves,
and reads them when idle, so emulated firmware (`sim.firmware`) driven by a real driver can
set them instead and the camera sees the table turn.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig import registry
from rig.config import RigDescription, SimCameraConfig
from rig.errors import ConfigError, DeviceError, DeviceTimeout
from rig.head import HeadGeometry
from rig.interfaces import Arm, Axis, Camera, DeviceStatus, Projector, Turntable
from sim.faults import Fault, FaultPlan
from sim.render import RenderSettings, ViewGeometry, cast_view, render
from sim.scene import Scene


class SimWorld:
    """The one world the simulated devices of a rig share.

    Parameters
    ----------
    scene : Scene
    head : HeadGeometry
    settings : RenderSettings
        Camera and photometric settings; the camera's setters replace fields of it.
    seed : int
        Seed of the noise generator.
    cache_size : int
        How many cast viewpoints to keep (a full-resolution view holds ~180 MB).
    time_scale : float
        Simulated seconds per real second for axis motion (1 = real time).

    Attributes
    ----------
    turntable_deg, elevation_deg : float
        Current axis positions (degrees); plain attributes, settable from outside.
    projector_image : (H_p, W_p) or (H_p, W_p, 3) uint8
        What the projector shows now (black at start).
    faults : FaultPlan
    """

    def __init__(self, scene: Scene, head: HeadGeometry, settings: RenderSettings = RenderSettings(),
                 *, seed: int = 0, cache_size: int = 2, time_scale: float = 1.0) -> None:
        if cache_size < 1:
            raise ValueError(f"SimWorld: cache_size = {cache_size} must be >= 1")
        if not time_scale > 0:
            raise ValueError(f"SimWorld: time_scale = {time_scale} must be > 0")
        self.scene = scene
        self.head = head
        self.settings = settings
        self.rng = np.random.default_rng(seed)
        self.cache_size = cache_size
        self.time_scale = float(time_scale)
        self.turntable_deg = 0.0
        self.elevation_deg = 0.0
        w, h = head.projector.size
        self.projector_image = np.zeros((h, w), np.uint8)
        self.faults = FaultPlan()
        self._views: OrderedDict[tuple[float, float], ViewGeometry] = OrderedDict()
        self._axes: list[SimAxis] = []
        self._lock = threading.RLock()

    @staticmethod
    def from_description(description: RigDescription) -> "SimWorld":
        """A world for `description`: its head geometry, its ``[sim]`` scene (a mesh file, a
        procedural figure "BODY:POSE", or a bare table; the ``[markers]`` field printed on the
        table with ``print_markers``), noise and seed, and the camera settings of a simulated
        ``[camera]``."""
        sim = description.sim
        if sim.mesh and sim.figure:
            raise ConfigError("[sim] gives both mesh and figure; choose one")
        if sim.mesh:
            try:
                scene = Scene.from_mesh_file(sim.mesh)
            except (OSError, ValueError) as e:
                raise ConfigError(f"[sim] mesh = {sim.mesh!r}: {e}") from None
        elif sim.figure:
            body, _, pose = sim.figure.partition(":")
            try:
                from sim.figures import make_figure

                fig = make_figure(body, pose or None)
            except (ImportError, ValueError) as e:
                raise ConfigError(f"[sim] figure = {sim.figure!r}: {e}") from None
            scene = Scene.from_arrays(fig.vertices, fig.faces, fig.albedo)
        else:
            scene = Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
        if sim.print_markers:
            scene.table_texture = description.markers.field().albedo
        settings = RenderSettings(noise=sim.noise)
        cam = description.camera
        if isinstance(cam, SimCameraConfig):
            settings = dataclasses.replace(settings, exposure_ms=cam.exposure_ms, gain=cam.gain,
                                           bit_depth=cam.bit_depth)
        return SimWorld(scene, description.head.geometry(), settings, seed=sim.seed)

    # -- what the devices call --------------------------------------------------------------

    def view(self, turntable_deg: float | None = None, elevation_deg: float | None = None) -> ViewGeometry:
        """The cast geometry at the given (default: current) axis positions, from the cache
        when that viewpoint was cast before."""
        self.sync_axes()
        tt = self.turntable_deg if turntable_deg is None else turntable_deg
        el = self.elevation_deg if elevation_deg is None else elevation_deg
        key = (round(tt % 360.0, 6) % 360.0, round(el, 6))
        with self._lock:
            scene = self.scene
            view = self._views.get(key)
            if view is not None:
                self._views.move_to_end(key)
                return view
        view = cast_view(scene, self.head, key[0], key[1])
        with self._lock:
            # A cast of a scene `place` replaced meanwhile must not enter the new scene's cache.
            if self.scene is scene:
                self._views[key] = view
                while len(self._views) > self.cache_size:
                    self._views.popitem(last=False)
        return view

    def place(self, scene: Scene, seed: int | None = None) -> None:
        """Put `scene` on the turntable instead of the current one (a new object to scan);
        the cast viewpoints of the old scene are dropped, and with `seed` the noise generator
        starts again from it (so a scan of the new scene is reproducible). Thread-safe: a
        frame being rendered meanwhile shows the old scene or the new one, never a cached cast
        of the old one afterwards."""
        with self._lock:
            self.scene = scene
            self._views.clear()
            if seed is not None:
                self.rng = np.random.default_rng(seed)

    def show(self, image: np.ndarray) -> None:
        """Put `image` (uint8, projector resolution) on the projector."""
        self.projector_image = np.array(image, np.uint8, copy=True)

    def capture(self) -> np.ndarray:
        """Render the current view lit by the current projector image with the current settings."""
        view = self.view()
        with self._lock:  # one generator, so frames are reproducible from the seed
            return render(view, self.projector_image, self.settings, self.rng)

    def attach(self, axis: "SimAxis") -> None:
        with self._lock:
            if axis not in self._axes:
                self._axes.append(axis)

    def detach(self, axis: "SimAxis") -> None:
        with self._lock:
            if axis in self._axes:
                self._axes.remove(axis)

    def sync_axes(self) -> None:
        """Bring the position attributes up to date with any simulated axis in motion."""
        for axis in list(self._axes):
            axis.sync()

    @staticmethod
    def shared(context: dict, description: RigDescription) -> "SimWorld":
        """The world of a rig being built: created by the first simulated device's factory,
        found by the others in the registry's shared `context`."""
        if "sim_world" not in context:  # not setdefault: that would build a world per device
            context["sim_world"] = SimWorld.from_description(description)
        return context["sim_world"]


# -- motion ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrapezoidProfile:
    """Point-to-point motion with bounded speed and acceleration (triangular when short).

    Times are simulated seconds from the start of the motion; positions in degrees.
    """

    start_deg: float
    target_deg: float
    speed_deg_s: float
    accel_deg_s2: float

    @property
    def _shape(self) -> tuple[float, float, float]:
        """(time to reach peak speed, time at peak speed, peak speed)."""
        d, v, a = abs(self.target_deg - self.start_deg), self.speed_deg_s, self.accel_deg_s2
        if d >= v * v / a:
            return v / a, (d - v * v / a) / v, v
        vp = math.sqrt(d * a)
        return vp / a, 0.0, vp

    @property
    def duration_s(self) -> float:
        ta, tc, _ = self._shape
        return 2.0 * ta + tc

    def time_at(self, covered_deg: float) -> float:
        """Time (s) at which the motion has covered `covered_deg` of its distance."""
        ta, tc, vp = self._shape
        a = self.accel_deg_s2
        d = abs(self.target_deg - self.start_deg)
        x = min(max(covered_deg, 0.0), d)
        x_ramp = 0.5 * a * ta * ta
        if x <= x_ramp:
            return math.sqrt(2.0 * x / a)
        if x <= x_ramp + vp * tc:
            return ta + (x - x_ramp) / vp
        return 2.0 * ta + tc - math.sqrt(max(0.0, 2.0 * (d - x) / a))

    def state(self, t: float) -> tuple[float, float]:
        """(position °, velocity °/s) at time `t` (s) after the start."""
        ta, tc, vp = self._shape
        a = self.accel_deg_s2
        d = abs(self.target_deg - self.start_deg)
        s = 1.0 if self.target_deg >= self.start_deg else -1.0
        T = 2.0 * ta + tc
        if t <= 0.0:
            x, v = 0.0, 0.0
        elif t < ta:
            x, v = 0.5 * a * t * t, a * t
        elif t < ta + tc:
            x, v = 0.5 * a * ta * ta + vp * (t - ta), vp
        elif t < T:
            x, v = d - 0.5 * a * (T - t) ** 2, a * (T - t)
        else:
            x, v = d, 0.0
        return self.start_deg + s * x, s * v


@dataclass(frozen=True)
class BrakeProfile:
    """Deceleration at `accel_deg_s2` from (`start_deg`, `velocity_deg_s`) to rest."""

    start_deg: float
    velocity_deg_s: float
    accel_deg_s2: float

    @property
    def duration_s(self) -> float:
        return abs(self.velocity_deg_s) / self.accel_deg_s2

    def state(self, t: float) -> tuple[float, float]:
        t = min(max(t, 0.0), self.duration_s)
        s = math.copysign(1.0, self.velocity_deg_s)
        v = self.velocity_deg_s - s * self.accel_deg_s2 * t
        return self.start_deg + self.velocity_deg_s * t - 0.5 * s * self.accel_deg_s2 * t * t, v


class _Motion:
    """A profile running in scaled real time, optionally stalling part way."""

    def __init__(self, profile: TrapezoidProfile | BrakeProfile, time_scale: float,
                 stall_fraction: float | None = None) -> None:
        self.profile = profile
        self.time_scale = time_scale
        self.t0 = time.monotonic()
        self.stall_t: float | None = None
        if stall_fraction is not None:
            if not isinstance(profile, TrapezoidProfile):
                raise ValueError("only a point-to-point move can stall")
            distance = abs(profile.target_deg - profile.start_deg)
            self.stall_t = profile.time_at(stall_fraction * distance)

    def sim_time(self) -> float:
        return (time.monotonic() - self.t0) * self.time_scale

    def snapshot(self) -> tuple[float, float, bool]:
        """(position °, velocity °/s, done) read at one instant, so that a motion found done
        is at its end (two clock readings could see it done and take the position from
        before the end)."""
        t = self.sim_time()
        if self.stall_t is not None and t >= self.stall_t:
            return self.profile.state(self.stall_t)[0], 0.0, False
        pos, vel = self.profile.state(t)
        return pos, vel, self.stall_t is None and t >= self.profile.duration_s

    def state(self) -> tuple[float, float]:
        return self.snapshot()[:2]

    @property
    def stalled(self) -> bool:
        return self.stall_t is not None and self.sim_time() >= self.stall_t

    @property
    def done(self) -> bool:
        return self.snapshot()[2]


class SimAxis(Axis):
    """A simulated rotary axis over a `SimWorld` position attribute.

    Parameters
    ----------
    name : str
    world : SimWorld
    attribute : {"turntable_deg", "elevation_deg"}
        The world attribute this axis drives.
    limits_deg, move_timeout_s
        As `rig.interfaces.Axis`.
    speed_deg_s, accel_deg_s2 : float
        Trapezoidal profile bounds (simulated time).
    home_deg : float
        Where homing ends.
    reply_timeout_s : float
        How long a connect, position read or stop waits before a scripted timeout or hang
        gives up (real seconds).
    poll_s : float
        Real-time interval at which a waiting move checks the motion.
    """

    driver = "sim"

    def __init__(self, name: str, world: SimWorld, attribute: str, *, limits_deg=None,
                 move_timeout_s: float = 60.0, speed_deg_s: float = 360.0, accel_deg_s2: float = 3600.0,
                 home_deg: float = 0.0, reply_timeout_s: float = 1.0, poll_s: float = 0.002) -> None:
        super().__init__(name, limits_deg, move_timeout_s)
        if attribute not in ("turntable_deg", "elevation_deg"):
            raise ValueError(f"{name}: attribute {attribute!r} is not a SimWorld axis position")
        if not (speed_deg_s > 0 and accel_deg_s2 > 0):
            raise ValueError(f"{name}: speed_deg_s and accel_deg_s2 must be > 0")
        self.world = world
        self.attribute = attribute
        self.speed_deg_s = float(speed_deg_s)
        self.accel_deg_s2 = float(accel_deg_s2)
        self.home_deg = float(home_deg)
        self.reply_timeout_s = reply_timeout_s
        self.poll_s = poll_s
        self._motion: _Motion | None = None
        self._target: float | None = None
        self._lock = threading.RLock()

    @classmethod
    def from_config(cls, kind: str, section: Any, description: RigDescription, context: dict) -> "SimAxis":
        """Registry factory (`rig.registry`): a `SimAxisConfig` section over the rig's shared world."""
        return cls(kind, SimWorld.shared(context, description), limits_deg=section.limits_deg,
                   move_timeout_s=section.move_timeout_s, speed_deg_s=section.speed_deg_s,
                   accel_deg_s2=section.accel_deg_s2)

    # -- life cycle ---------------------------------------------------------------------------

    def _connect(self) -> None:
        self.world.faults.check(self.name, "connect", "connecting", self.reply_timeout_s)
        self.world.attach(self)

    def _close(self) -> None:
        self.world.detach(self)

    def status(self) -> DeviceStatus:
        if not self.connected:
            return DeviceStatus(self.name, self.driver, False, "disconnected")
        self.sync()
        m = self._motion
        state = "idle" if m is None else "stalled" if m.stalled else "moving"
        return DeviceStatus(self.name, self.driver, True, state, {
            "position_deg": getattr(self.world, self.attribute), "target_deg": self._target,
            "speed_deg_s": self.speed_deg_s, "accel_deg_s2": self.accel_deg_s2})

    # -- motion -------------------------------------------------------------------------------

    def sync(self) -> None:
        """Write the current position of a running motion into the world."""
        with self._lock:
            m = self._motion
            if m is None:
                return
            pos, _, done = m.snapshot()
            setattr(self.world, self.attribute, pos)
            if done:
                self._motion = None

    @property
    def position(self) -> float:
        self._require("reading its position")
        self.world.faults.check(self.name, "position", "reading its position", self.reply_timeout_s)
        self.sync()
        return float(getattr(self.world, self.attribute))

    @property
    def moving(self) -> bool:
        self.sync()
        return self._motion is not None and not self._motion.stalled

    def _move_to(self, deg: float, timeout_s: float) -> float:
        return self._run(deg, timeout_s, "move", f"moving to {deg:.3f}°")

    def _home(self, timeout_s: float) -> float:
        return self._run(self.home_deg, timeout_s, "home", "homing")

    def _run(self, target: float, timeout_s: float, operation: str, action: str) -> float:
        deadline = time.monotonic() + timeout_s
        fault: Fault | None = self.world.faults.check(self.name, operation, action, timeout_s)
        # A motion still running (a brake after a stop, a move left by a timeout) ends first.
        while self.moving:
            if time.monotonic() >= deadline:
                raise DeviceTimeout(self.name, action, f"axis still busy after {timeout_s:.3g} s")
            time.sleep(self.poll_s)
        with self._lock:
            start = float(getattr(self.world, self.attribute))
            profile = TrapezoidProfile(start, target, self.speed_deg_s, self.accel_deg_s2)
            motion = _Motion(profile, self.world.time_scale, fault.fraction if fault else None)
            self._motion, self._target = motion, target
        while True:
            self.sync()
            if self._motion is not motion:
                pos = float(getattr(self.world, self.attribute))
                if motion.done:
                    return pos
                raise DeviceError(self.name, action, f"stopped at {pos:.3f}° before reaching the target")
            now = time.monotonic()
            if now >= deadline:
                pos = float(getattr(self.world, self.attribute))
                why = "the axis stalled" if motion.stalled else "the move was still running"
                raise DeviceTimeout(self.name, action,
                                    f"not done within {timeout_s:.3g} s ({why}; at {pos:.3f}°)")
            time.sleep(min(self.poll_s, deadline - now))

    def _stop(self) -> None:
        self.world.faults.check(self.name, "stop", "stopping", self.reply_timeout_s)
        with self._lock:
            self.sync()
            m = self._motion
            if m is None:
                return
            pos, vel = m.state()
            if vel == 0.0:
                self._motion = None
            else:
                self._motion = _Motion(BrakeProfile(pos, vel, self.accel_deg_s2), self.world.time_scale)


class SimTurntable(SimAxis, Turntable):
    """The simulated turntable: drives `world.turntable_deg`, turns freely by default."""

    def __init__(self, name: str, world: SimWorld, **kw: Any) -> None:
        super().__init__(name, world, "turntable_deg", **kw)


class SimArm(SimAxis, Arm):
    """The simulated arm: drives `world.elevation_deg` within its soft limits."""

    def __init__(self, name: str, world: SimWorld, **kw: Any) -> None:
        kw.setdefault("limits_deg", (0.0, 80.0))
        super().__init__(name, world, "elevation_deg", **kw)


# -- projector and camera -------------------------------------------------------------------


class SimProjector(Projector):
    """Shows images into the world; the camera sees them on the scene."""

    driver = "sim"

    def __init__(self, name: str, world: SimWorld, reply_timeout_s: float = 1.0) -> None:
        super().__init__(name)
        self.world = world
        self.reply_timeout_s = reply_timeout_s

    @classmethod
    def from_config(cls, kind: str, section: Any, description: RigDescription, context: dict) -> "SimProjector":
        return cls(kind, SimWorld.shared(context, description))

    @property
    def resolution(self) -> tuple[int, int]:
        return self.world.head.projector.size

    def _connect(self) -> None:
        self.world.faults.check(self.name, "connect", "connecting", self.reply_timeout_s)

    def _close(self) -> None:
        pass

    def _show(self, image: np.ndarray) -> None:
        self.world.faults.check(self.name, "show", "showing an image", self.reply_timeout_s)
        self.world.show(image)

    def blank(self) -> None:
        # Counted apart from "show", so scripted show faults keep their call numbers.
        self.world.faults.check(self.name, "blank", "blanking", self.reply_timeout_s)
        w, h = self.resolution
        self.world.show(np.zeros((h, w), np.uint8))

    def status(self) -> DeviceStatus:
        img = self.world.projector_image
        return DeviceStatus(self.name, self.driver, self.connected,
                            "showing" if self.connected and img.any() else "dark" if self.connected else "disconnected",
                            {"resolution": list(self.resolution), "mean_level": float(img.mean())})


class SimCamera(Camera):
    """Renders what the world's camera sees, with the world's `RenderSettings`."""

    driver = "sim"

    def __init__(self, name: str, world: SimWorld) -> None:
        super().__init__(name)
        self.world = world

    @classmethod
    def from_config(cls, kind: str, section: Any, description: RigDescription, context: dict) -> "SimCamera":
        cam = cls(kind, SimWorld.shared(context, description))
        cam.exposure_ms, cam.gain, cam.bit_depth = section.exposure_ms, section.gain, section.bit_depth
        return cam

    def _set(self, **change: Any) -> None:
        try:
            self.world.settings = dataclasses.replace(self.world.settings, **change)
        except ValueError as e:
            raise ValueError(f"{self.name}: {e}") from None

    @property
    def resolution(self) -> tuple[int, int]:
        return self.world.head.camera.size

    @property
    def bit_depth(self) -> int:
        return self.world.settings.bit_depth

    @bit_depth.setter
    def bit_depth(self, value: int) -> None:
        self._set(bit_depth=value)

    @property
    def exposure_ms(self) -> float:
        return self.world.settings.exposure_ms

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        self._set(exposure_ms=float(value))

    @property
    def gain(self) -> float:
        return self.world.settings.gain

    @gain.setter
    def gain(self, value: float) -> None:
        self._set(gain=float(value))

    def _connect(self) -> None:
        self.world.faults.check(self.name, "connect", "connecting", self.default_timeout_s)

    def _close(self) -> None:
        pass

    def _capture(self, timeout_s: float) -> np.ndarray:
        self.world.faults.check(self.name, "capture", "capturing a frame", timeout_s)
        return self.world.capture()

    def status(self) -> DeviceStatus:
        s = self.world.settings
        return DeviceStatus(self.name, self.driver, self.connected, "idle" if self.connected else "disconnected",
                            {"resolution": list(self.resolution), "exposure_ms": s.exposure_ms,
                             "gain": s.gain, "bit_depth": s.bit_depth})


for _kind, _cls in (("turntable", SimTurntable), ("arm", SimArm), ("camera", SimCamera),
                    ("projector", SimProjector)):
    registry.register(_kind, "sim", _cls.from_config)
