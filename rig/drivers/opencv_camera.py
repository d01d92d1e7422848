"""The camera through OpenCV `VideoCapture`: a V4L2 device, a video file or an image sequence.

Sources
-------
``device`` selects the source and the OpenCV backend:

* an int index, a string of digits, ``"/dev/videoN"`` or any character device: a live camera,
  opened with ``cv2.CAP_V4L2``;
* a path with a printf pattern (``"frames/img_%04d.png"``) or a single image file: an image
  sequence, opened with ``cv2.CAP_IMAGES`` (OpenCV's image-sequence reader, which keeps 16-bit
  PNG/TIFF frames 16-bit; FFmpeg's image2 reader in OpenCV 5.1 mis-decodes rgb24 frames);
* a FIFO carrying a stream (y4m, MJPEG, ...): ``cv2.CAP_FFMPEG``;
* any other path (a video file): ``cv2.CAP_ANY`` (FFmpeg here).

Threading and timeouts
----------------------
`VideoCapture.read` can block forever (a dead V4L2 device, a stream whose writer stopped) and
opening a FIFO blocks until a writer appears. Every call on the capture object therefore runs in
one daemon worker thread that owns it (OpenCV captures are not thread safe), and the caller waits
on a future with a time bound. A timed-out read is abandoned: if its frame comes later it is
dropped, because it is stale by then. While an abandoned call is still blocked the camera reports
state "fault"; the next call first waits for it within its own bound (raising `DeviceTimeout`
again if it is still blocked) instead of queueing more reads behind it. A V4L2 device that
stops delivering makes OpenCV's read give up by itself after its select timeout
(``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT``, 10 s by default); that surfaces as `ConnectionLost`.

Stale frames
------------
Structured light needs a frame exposed after the pattern went up. Devices get
``CAP_PROP_BUFFERSIZE = buffer_size`` (1 by default, so the driver queues as little as it can)
and `flush_frames` frames grabbed and dropped before each capture (1 by default for devices,
0 for recordings).

End of a file or sequence
-------------------------
Frames after the last one of a file never come. `capture` raises `EndOfStream`, a subclass of
`DeviceTimeout`, at once rather than after `timeout_s`: callers that treat "no frame in time"
as one failure need not know the source was a file, and callers that care can catch the subclass.

Exposure and gain mapping (V4L2)
--------------------------------
OpenCV's V4L2 backend passes property values in the driver's raw units (unless the environment
sets ``OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED``, which this driver does not support):

* ``CAP_PROP_AUTO_EXPOSURE`` → ``V4L2_CID_EXPOSURE_AUTO``; 1 = ``V4L2_EXPOSURE_MANUAL``, set
  before any exposure so the camera keeps it;
* ``CAP_PROP_EXPOSURE`` → ``V4L2_CID_EXPOSURE_ABSOLUTE`` in 100 µs units: value = ms × 10;
* ``CAP_PROP_GAIN`` → ``V4L2_CID_GAIN`` in driver-specific units: value = gain ×
  ``gain_units_per_unity`` (give the camera's value for unity gain; the default 1 passes the
  linear factor through unchanged, which is right only for drivers that use that scale).

A recording's frames are exposed already: for files, sequences and streams nothing is sent. The
driver keeps the requested value (the `exposure_ms` / `gain` getters return it) and `status()`
reports it as not applied. On V4L2 "applied" is what ``VideoCapture.set`` answered (False for
a control the camera lacks), beside the value read back from the device.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import re
import stat
import threading
import time
from concurrent.futures import Future, TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from rig.errors import ConnectionLost, DeviceError, DeviceTimeout
from rig.interfaces import Camera, DeviceStatus

log = logging.getLogger(__name__)

#: V4L2_EXPOSURE_MANUAL in the V4L2_CID_EXPOSURE_AUTO menu.
V4L2_EXPOSURE_MANUAL = 1
#: V4L2_CID_EXPOSURE_ABSOLUTE counts in units of 100 µs.
V4L2_EXPOSURE_UNITS_PER_MS = 10.0

_IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm",
                   ".pbm", ".webp", ".jp2", ".exr", ".hdr", ".sr", ".ras"}
_PRINTF_PATTERN = re.compile(r"%0?\d*d")


class EndOfStream(DeviceTimeout):
    """A video file or image sequence has no more frames; the frame asked for never comes."""


@dataclass(frozen=True)
class _Source:
    """Where frames come from: what to pass to `VideoCapture` and how to treat it."""

    target: int | str
    api: int
    live: bool  # a camera (fresh frames, stale ones must be flushed) rather than a recording


def _classify(device: int | str) -> _Source:
    if isinstance(device, int):
        return _Source(device, cv2.CAP_V4L2, True)
    text = str(device)
    if text.isdigit():
        return _Source(int(text), cv2.CAP_V4L2, True)
    try:
        mode = os.stat(text).st_mode
    except OSError:
        mode = 0
    if stat.S_ISCHR(mode) or text.startswith("/dev/video"):
        return _Source(text, cv2.CAP_V4L2, True)
    if stat.S_ISFIFO(mode):
        # Only FFmpeg reads streams; under CAP_ANY each backend in turn would reopen the pipe
        # and swallow the head of the stream.
        return _Source(text, cv2.CAP_FFMPEG, False)
    if _PRINTF_PATTERN.search(text) or Path(text).suffix.lower() in _IMAGE_SUFFIXES:
        return _Source(text, cv2.CAP_IMAGES, False)
    return _Source(text, cv2.CAP_ANY, False)


class _CaptureThread:
    """One daemon thread that owns a `VideoCapture` and runs calls on it in order.

    A daemon thread (not a `ThreadPoolExecutor`, whose workers are joined at interpreter exit)
    so that a read blocked for ever never keeps the process alive."""

    def __init__(self, name: str) -> None:
        self.cap: cv2.VideoCapture | None = None
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"{name}-capture", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, fut = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except BaseException as e:  # handed to the waiting caller, not swallowed
                fut.set_exception(e)

    def submit(self, fn: Callable[[], Any]) -> Future:
        fut: Future = Future()
        self._jobs.put((fn, fut))
        return fut

    def stop(self, join_s: float) -> bool:
        """Release the capture and end the thread; False if it is still blocked after `join_s`."""
        def release() -> None:
            if self.cap is not None:
                self.cap.release()
                self.cap = None
        self.submit(release)
        self._jobs.put(None)
        self._thread.join(join_s)
        return not self._thread.is_alive()


@dataclass
class _Setting:
    """A requested capture property and what the backend made of it."""

    requested: float | None = None
    applied: bool = False
    device_value: float | None = None

    def report(self) -> dict[str, Any]:
        return {"requested": self.requested, "applied": self.applied,
                "device_value": self.device_value}


class OpenCVCamera(Camera):
    """A camera read through OpenCV, delivering grey frames.

    Parameters
    ----------
    name : str
        Device name used in errors (``"camera"``).
    device : int or str
        Camera index, ``"/dev/videoN"``, a video file or an image-sequence pattern such as
        ``"frames/img_%04d.png"`` (see the module docstring for the backend each one gets).
    width, height : int, optional
        Frame size to request (devices only; files deliver what they hold). If given, the first
        frame must have this size, else `connect` fails: calibration is tied to a resolution.
    exposure_ms : float, optional
        Exposure time in milliseconds, applied at connect; `None` leaves the camera's own.
    gain : float, optional
        Analogue gain as a linear factor, scaled by `gain_units_per_unity` for the backend.
    bit_depth : {8, 16}
        Expected frame depth: 8 → uint8 frames, 16 → uint16 frames. For devices 16 requests the
        ``Y16`` pixel format with RGB conversion off. A source delivering the other depth fails
        at connect.
    gain_units_per_unity : float
        The backend's ``CAP_PROP_GAIN`` value that means unity gain.
    buffer_size : int
        ``CAP_PROP_BUFFERSIZE`` for devices: how many frames the driver queues.
    flush_frames : int, optional
        Frames grabbed and dropped before each capture, so the frame returned was exposed after
        `capture` was called (after the pattern was shown). Default 1 for devices, 0 for files
        (a recording made with one stale frame per pattern can set 1 too).
    open_timeout_s : float
        Bound on opening the source and reading its first frame in `connect`.
    """

    driver = "opencv"

    def __init__(self, name: str, device: int | str = 0, *, width: int | None = None,
                 height: int | None = None, exposure_ms: float | None = None,
                 gain: float | None = None, bit_depth: int = 8,
                 gain_units_per_unity: float = 1.0, buffer_size: int = 1,
                 flush_frames: int | None = None, open_timeout_s: float = 10.0) -> None:
        super().__init__(name)
        if bit_depth not in (8, 16):
            raise ValueError(f"{name}: bit_depth {bit_depth} is neither 8 nor 16")
        if (width is None) != (height is None):
            raise ValueError(f"{name}: give both width and height or neither "
                             f"(got width={width}, height={height})")
        for label, value in (("width", width), ("height", height)):
            if value is not None and value <= 0:
                raise ValueError(f"{name}: {label} {value} must be positive")
        if buffer_size < 1:
            raise ValueError(f"{name}: buffer_size {buffer_size} must be at least 1")
        if flush_frames is not None and flush_frames < 0:
            raise ValueError(f"{name}: flush_frames {flush_frames} must be >= 0")
        if not gain_units_per_unity > 0:
            raise ValueError(f"{name}: gain_units_per_unity {gain_units_per_unity} must be > 0")
        self.device = device
        self._source = _classify(device)
        self._requested_size = None if width is None else (int(width), int(height))
        self._bit_depth = bit_depth
        self._gain_units = float(gain_units_per_unity)
        self._buffer_size = int(buffer_size)
        self.flush_frames = (1 if self._source.live else 0) if flush_frames is None else flush_frames
        self.open_timeout_s = float(open_timeout_s)
        self._exposure = _Setting(None if exposure_ms is None else self._check_exposure(exposure_ms))
        self._gain = _Setting(None if gain is None else self._check_gain(gain))
        self._worker: _CaptureThread | None = None
        self._backend = ""
        self._size: tuple[int, int] | None = None
        self._pending: np.ndarray | None = None  # a file's first frame, read at connect
        self._frames = 0
        self._ended = False
        self._stuck: Future | None = None

    @classmethod
    def from_config(cls, name: str, section: Any, description: Any, context: dict) -> "OpenCVCamera":
        """Build from a `rig.config.OpenCVCameraConfig` section (see `rig.registry`)."""
        return cls(name, section.device, width=section.width, height=section.height,
                   exposure_ms=section.exposure_ms, gain=section.gain,
                   bit_depth=section.bit_depth)

    # -- properties ---------------------------------------------------------------------------

    @property
    def resolution(self) -> tuple[int, int]:
        if self._size is None and self._requested_size is None:
            self._require("reading the resolution (known once the first frame came)")
        return self._size or self._requested_size

    @property
    def bit_depth(self) -> int:
        return self._bit_depth

    @property
    def exposure_ms(self) -> float:
        """The requested exposure (ms); if none was requested, the device's own value when the
        backend reports one, else NaN. `status()` says whether the request was applied."""
        if self._exposure.requested is not None:
            return self._exposure.requested
        if self._exposure.device_value is not None:
            return self._exposure.device_value
        return math.nan

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        self._exposure.requested = self._check_exposure(value)
        if self._connected:
            self._call(self._apply_exposure, 2.0, f"setting exposure to {value} ms")

    @property
    def gain(self) -> float:
        """The requested linear gain; if none was requested, the device's own value divided by
        `gain_units_per_unity` when the backend reports one, else NaN."""
        if self._gain.requested is not None:
            return self._gain.requested
        if self._gain.device_value is not None:
            return self._gain.device_value
        return math.nan

    @gain.setter
    def gain(self, value: float) -> None:
        self._gain.requested = self._check_gain(value)
        if self._connected:
            self._call(self._apply_gain, 2.0, f"setting gain to {value}")

    def _check_exposure(self, value: float) -> float:
        value = float(value)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{self.name}: exposure {value} ms must be a positive number")
        return value

    def _check_gain(self, value: float) -> float:
        value = float(value)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{self.name}: gain {value} must be a positive linear factor")
        return value

    # -- worker-side calls (run in the capture thread) ------------------------------------------

    def _cap(self) -> cv2.VideoCapture:
        assert self._worker is not None and self._worker.cap is not None
        return self._worker.cap

    def _apply_exposure(self) -> None:
        # Only V4L2 has a defined unit; a recording's frames are exposed already, so nothing
        # is sent to the other backends and the request stays "not applied".
        if self._source.api != cv2.CAP_V4L2:
            return
        cap, s = self._cap(), self._exposure
        if s.requested is not None:
            # Manual mode first, or the camera's auto-exposure overrides the value at once.
            manual = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)
            s.applied = manual and cap.set(
                cv2.CAP_PROP_EXPOSURE, round(s.requested * V4L2_EXPOSURE_UNITS_PER_MS))
        raw = cap.get(cv2.CAP_PROP_EXPOSURE)
        s.device_value = raw / V4L2_EXPOSURE_UNITS_PER_MS if raw >= 0 else None

    def _apply_gain(self) -> None:
        if self._source.api != cv2.CAP_V4L2:
            return
        cap, s = self._cap(), self._gain
        if s.requested is not None:
            s.applied = cap.set(cv2.CAP_PROP_GAIN, s.requested * self._gain_units)
        raw = cap.get(cv2.CAP_PROP_GAIN)
        s.device_value = raw / self._gain_units if raw >= 0 else None

    def _open(self) -> np.ndarray:
        src = self._source
        cap = cv2.VideoCapture(src.target, src.api)
        self._worker.cap = cap
        if not cap.isOpened():
            raise ConnectionLost(self.name, f"opening {self.device!r}",
                                 f"OpenCV ({self._api_name()}) could not open it")
        self._backend = cap.getBackendName()
        if src.live:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, self._buffer_size)
            if self._bit_depth == 16:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"Y16 "))
                cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            if self._requested_size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self._requested_size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self._requested_size[1])
        self._apply_exposure()
        self._apply_gain()
        ok, frame = cap.read()
        if not ok or frame is None:
            raise ConnectionLost(self.name, f"opening {self.device!r}",
                                 f"{self._backend} opened it but delivered no first frame")
        return frame

    def _read(self, skip: int) -> np.ndarray | None:
        cap = self._cap()
        for _ in range(skip):
            if not cap.grab():
                return None
        ok, frame = cap.read()
        return frame if ok and frame is not None else None

    # -- life cycle ---------------------------------------------------------------------------

    def _api_name(self) -> str:
        return {cv2.CAP_V4L2: "V4L2", cv2.CAP_IMAGES: "CAP_IMAGES",
                cv2.CAP_FFMPEG: "FFMPEG"}.get(self._source.api, "CAP_ANY")

    def _call(self, fn: Callable[[], Any], timeout_s: float, action: str) -> Any:
        """Run `fn` in the capture thread; raise `DeviceTimeout` if it does not return in time.

        A call abandoned earlier that is still blocked is waited for first (within the same
        bound) rather than queued behind, so a stalled source never piles up reads; what the
        abandoned call returns is dropped."""
        deadline = time.monotonic() + timeout_s
        source = f"{self._backend or self._api_name()} ({self.device!r})"
        if self._stuck is not None:
            try:
                self._stuck.exception(timeout=timeout_s)
            except FutureTimeout:
                raise DeviceTimeout(self.name, action,
                                    f"{source} is still blocked in an earlier call that timed "
                                    f"out; waited {timeout_s:g} s more") from None
            self._stuck = None
        fut = self._worker.submit(fn)
        try:
            return fut.result(timeout=max(0.0, deadline - time.monotonic()))
        except FutureTimeout:
            self._stuck = fut
            raise DeviceTimeout(self.name, action,
                                f"no answer from {source} within {timeout_s:g} s") from None

    def _connect(self) -> None:
        self._check_exists()
        self._worker = _CaptureThread(self.name)
        self._frames, self._ended, self._stuck, self._pending = 0, False, None, None
        self._size = None
        try:
            frame = self._call(self._open, self.open_timeout_s, f"opening {self.device!r}")
            frame = self._to_grey(frame, f"opening {self.device!r}")
            h, w = frame.shape
            if self._requested_size is not None and self._requested_size != (w, h):
                rw, rh = self._requested_size
                raise DeviceError(self.name, f"opening {self.device!r}",
                                  f"frames are {w}x{h} but {rw}x{rh} (width x height) was "
                                  f"requested and {self._backend} did not deliver it")
        except BaseException:
            self._release()
            raise
        self._size = (w, h)
        # A recording's first frame is the first capture; a live one is stale by then.
        self._pending = None if self._source.live else frame

    def _check_exists(self) -> None:
        """Fail early, with the reason, where OpenCV would only say "could not open"."""
        src, action = self._source, f"opening {self.device!r}"
        if src.live:
            node = f"/dev/video{src.target}" if isinstance(src.target, int) else src.target
            if not os.path.exists(node):
                raise ConnectionLost(self.name, action, f"no such device {node}")
        elif _PRINTF_PATTERN.search(str(src.target)):
            parent = Path(src.target).parent
            if not parent.is_dir():
                raise ConnectionLost(self.name, action,
                                     f"the image-sequence folder {str(parent)!r} does not exist")
        elif not Path(src.target).exists():
            raise ConnectionLost(self.name, action, "no such file")

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        worker, self._worker = self._worker, None
        if worker is not None and not worker.stop(join_s=0.0 if self._stuck else 2.0):
            log.warning("%s: capture thread of %r is blocked in OpenCV; left to finish alone",
                        self.name, self.device)
        self._stuck = None

    # -- frames -------------------------------------------------------------------------------

    def _to_grey(self, frame: np.ndarray, action: str) -> np.ndarray:
        """(h, w) uint8/uint16 from what the backend gave: BGR, BGRA or single channel."""
        if frame.dtype not in (np.uint8, np.uint16):
            raise DeviceError(self.name, action,
                              f"{self._backend} delivered {frame.dtype} frames; expected uint8 "
                              f"or uint16")
        if frame.ndim == 3 and frame.shape[2] == 1:
            frame = frame[:, :, 0]
        elif frame.ndim == 3 and frame.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            frame = cv2.cvtColor(frame, code)
        elif frame.ndim != 2:
            raise DeviceError(self.name, action,
                              f"{self._backend} delivered frames of shape {frame.shape}")
        depth = 16 if frame.dtype == np.uint16 else 8
        if depth != self._bit_depth:
            raise DeviceError(self.name, action,
                              f"{self._backend} delivers {depth}-bit frames but bit_depth = "
                              f"{self._bit_depth} is configured")
        if self._size is not None and frame.shape != (self._size[1], self._size[0]):
            raise DeviceError(self.name, action,
                              f"frame of {frame.shape[1]}x{frame.shape[0]} after frames of "
                              f"{self._size[0]}x{self._size[1]} (width x height)")
        return frame

    def _capture(self, timeout_s: float) -> np.ndarray:
        action = "capturing a frame"
        skip = self.flush_frames
        if self._pending is not None:
            # A recording's first frame, read at connect, is the first one it holds.
            frame, self._pending = self._pending, None
            if skip == 0:
                return self._count(self._to_grey(frame, action))
            skip -= 1
        frame = self._call(lambda: self._read(skip), timeout_s, action)
        if frame is None:
            if self._source.live:
                raise ConnectionLost(self.name, action,
                                     f"{self._backend} returned no frame from {self.device!r} "
                                     f"(unplugged or stream stopped)")
            self._ended = True
            raise EndOfStream(self.name, action, f"end of {self.device!r} after {self._frames} "
                                                 f"frames; no further frame will come")
        return self._count(self._to_grey(frame, action))

    def _count(self, frame: np.ndarray) -> np.ndarray:
        self._frames += 1
        return frame

    def status(self) -> DeviceStatus:
        if not self._connected:
            state = "disconnected"
        elif self._stuck is not None and not self._stuck.done():
            state = "fault"
        elif self._ended:
            state = "ended"
        else:
            state = "idle"
        size = self._size or self._requested_size
        return DeviceStatus(self.name, self.driver, self._connected, state, {
            "device": self.device,
            "backend": self._backend or self._api_name(),
            "resolution": None if size is None else list(size),
            "bit_depth": self._bit_depth,
            "frames": self._frames,
            "flush_frames": self.flush_frames,
            "exposure_ms": self._exposure.report(),
            "gain": self._gain.report(),
        })
