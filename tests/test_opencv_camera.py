"""OpenCVCamera against files OpenCV itself reads: PNG sequences, AVI videos, and FIFOs.

No camera is attached to the test machine, so live V4L2 capture is not exercised here; the
V4L2 paths tested are the ones that fail (missing devices).
"""
from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.drivers.opencv_camera import EndOfStream, OpenCVCamera
from rig.errors import ConnectionLost, DeviceError, DeviceTimeout, NotConnected

H, W = 48, 64


def bt601_grey(bgr: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma, the weights OpenCV documents for COLOR_BGR2GRAY, as float."""
    b, g, r = (bgr[..., i].astype(np.float64) for i in range(3))
    return 0.299 * r + 0.587 * g + 0.114 * b


def write_sequence(folder: Path, frames: list[np.ndarray], stem: str = "img") -> str:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        assert cv2.imwrite(str(folder / f"{stem}_{i:04d}.png"), frame)
    return str(folder / f"{stem}_%04d.png")


def write_video(path: Path, frames: list[np.ndarray], fourcc: str) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (W, H))
    assert writer.isOpened(), f"no {fourcc} encoder in this OpenCV build"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return str(path)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def test_grey_png_sequence_comes_back_exactly(tmp_path, rng):
    frames = [rng.integers(0, 256, (H, W), np.uint8) for _ in range(3)]
    pattern = write_sequence(tmp_path / "seq", frames)
    with OpenCVCamera("camera", pattern) as cam:
        assert cam.resolution == (W, H)
        assert cam.bit_depth == 8
        for expected in frames:
            got = cam.capture(timeout_s=2.0)
            assert got.dtype == np.uint8 and got.shape == (H, W)
            np.testing.assert_array_equal(got, expected)
        st = cam.status()
    assert st.detail["backend"] == "CV_IMAGES"
    assert st.detail["frames"] == 3
    assert st.detail["resolution"] == [W, H]


def test_colour_png_sequence_is_converted_to_bt601_grey(tmp_path, rng):
    frame = rng.integers(0, 256, (H, W, 3), np.uint8)
    frame[:8] = rng.integers(0, 256, (8, W, 1), np.uint8)  # grey rows: R = G = B
    pattern = write_sequence(tmp_path / "seq", [frame])
    with OpenCVCamera("camera", pattern) as cam:
        got = cam.capture(timeout_s=2.0)
    assert got.shape == (H, W) and got.dtype == np.uint8
    # Neutral pixels convert exactly; colour ones within OpenCV's fixed-point rounding.
    np.testing.assert_array_equal(got[:8], frame[:8, :, 0])
    assert np.abs(got.astype(np.float64) - bt601_grey(frame)).max() <= 1.0


def test_16_bit_png_sequence_keeps_all_16_bits(tmp_path, rng):
    frames = [rng.integers(0, 65536, (H, W), np.uint16) for _ in range(2)]
    frames[0][0, :3] = (0, 255, 65535)
    pattern = write_sequence(tmp_path / "seq16", frames)
    with OpenCVCamera("camera", pattern, bit_depth=16) as cam:
        assert cam.bit_depth == 16
        for expected in frames:
            got = cam.capture(timeout_s=2.0)
            assert got.dtype == np.uint16
            np.testing.assert_array_equal(got, expected)


def test_bit_depth_that_the_source_does_not_give_is_refused(tmp_path, rng):
    pattern = write_sequence(tmp_path / "seq16", [rng.integers(0, 65536, (H, W), np.uint16)])
    cam = OpenCVCamera("camera", pattern, bit_depth=8)
    with pytest.raises(DeviceError, match=r"16-bit frames but bit_depth = 8"):
        cam.connect()
    assert not cam.connected


def test_end_of_sequence_raises_end_of_stream_at_once(tmp_path, rng):
    frames = [rng.integers(0, 256, (H, W), np.uint8) for _ in range(2)]
    pattern = write_sequence(tmp_path / "seq", frames)
    with OpenCVCamera("camera", pattern) as cam:
        cam.capture(), cam.capture()
        t0 = time.monotonic()
        with pytest.raises(EndOfStream, match=r"after 2 frames") as info:
            cam.capture(timeout_s=5.0)
        assert time.monotonic() - t0 < 1.0  # nothing to wait for
        assert isinstance(info.value, DeviceTimeout)
        assert cam.status().state == "ended"
        with pytest.raises(EndOfStream):
            cam.capture(timeout_s=5.0)


def test_flush_frames_drops_frames_before_each_capture(tmp_path):
    frames = [np.full((H, W), 10 * i, np.uint8) for i in range(6)]
    pattern = write_sequence(tmp_path / "seq", frames)
    with OpenCVCamera("camera", pattern, flush_frames=1) as cam:
        got = [int(cam.capture()[0, 0]) for _ in range(3)]
        with pytest.raises(EndOfStream):
            cam.capture()
    assert got == [10, 30, 50]


def test_lossless_video_file_reads_back_as_grey(tmp_path, rng):
    frames = [rng.integers(0, 256, (H, W, 3), np.uint8) for _ in range(4)]
    path = write_video(tmp_path / "clip.avi", frames, "FFV1")
    with OpenCVCamera("camera", path) as cam:
        assert cam.resolution == (W, H)
        for expected in frames:
            got = cam.capture(timeout_s=2.0)
            assert np.abs(got.astype(np.float64) - bt601_grey(expected)).max() <= 1.0
        with pytest.raises(EndOfStream, match="after 4 frames"):
            cam.capture()
        assert cam.status().detail["backend"] == "FFMPEG"


def test_mjpeg_video_file_reads_back_within_jpeg_error(tmp_path):
    # Smooth content so that JPEG's error is small and the bound says something.
    yy, xx = np.mgrid[0:H, 0:W]
    frames = []
    for i in range(3):
        grey = ((xx * 3 + yy * 2 + 40 * i) % 256).astype(np.uint8)
        frames.append(cv2.cvtColor(cv2.GaussianBlur(grey, (7, 7), 2), cv2.COLOR_GRAY2BGR))
    path = write_video(tmp_path / "clip.avi", frames, "MJPG")
    with OpenCVCamera("camera", path) as cam:
        for expected in frames:
            got = cam.capture(timeout_s=2.0).astype(np.float64)
            assert np.mean(np.abs(got - expected[:, :, 0])) < 3.0
        with pytest.raises(EndOfStream):
            cam.capture()


def test_requested_size_that_the_file_does_not_have_is_refused(tmp_path, rng):
    pattern = write_sequence(tmp_path / "seq", [rng.integers(0, 256, (H, W), np.uint8)])
    with pytest.raises(DeviceError, match=r"frames are 64x48 but 640x480"):
        OpenCVCamera("camera", pattern, width=640, height=480).connect()
    with OpenCVCamera("camera", pattern, width=W, height=H) as cam:
        assert cam.capture().shape == (H, W)


def test_exposure_and_gain_refused_by_a_file_are_kept_and_reported(tmp_path, rng):
    pattern = write_sequence(tmp_path / "seq", [rng.integers(0, 256, (H, W), np.uint8)] * 2)
    with OpenCVCamera("camera", pattern, exposure_ms=12.5, gain=2.0) as cam:
        assert cam.exposure_ms == 12.5 and cam.gain == 2.0
        detail = cam.status().detail
        assert detail["exposure_ms"] == {"requested": 12.5, "applied": False, "device_value": None}
        assert detail["gain"]["applied"] is False
        cam.exposure_ms = 3.0
        assert cam.exposure_ms == 3.0
        assert cam.status().detail["exposure_ms"]["applied"] is False
        with pytest.raises(ValueError, match="exposure"):
            cam.exposure_ms = -1.0
    with OpenCVCamera("camera", pattern) as cam:
        assert math.isnan(cam.exposure_ms) and math.isnan(cam.gain)


@pytest.mark.parametrize("device, reason", [
    ("/dev/video97", r"'/dev/video97': no such device /dev/video97"),
    (97, r"while opening 97: no such device /dev/video97"),
    ("missing.avi", r"'.*missing.avi': no such file"),
    ("nowhere/img_%04d.png", r"image-sequence folder .*nowhere' does not exist"),
    ("empty/img_%04d.png", r"'.*empty/img_%04d.png': OpenCV \(CAP_IMAGES\) could not open it"),
    ("garbage.avi", r"'.*garbage.avi': OpenCV \(CAP_ANY\) could not open it"),
])
def test_sources_that_cannot_be_opened_give_a_clear_error(tmp_path, device, reason):
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.avi").write_bytes(b"not a video" * 100)
    if isinstance(device, str) and not device.startswith("/dev"):
        device = str(tmp_path / device)
    cam = OpenCVCamera("camera", device)
    with pytest.raises(ConnectionLost, match=reason):
        cam.connect()
    assert not cam.connected
    with pytest.raises(NotConnected):
        cam.capture()


def _capture_threads(name: str) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == f"{name}-capture"]


def test_fifo_without_a_writer_times_out_in_connect(tmp_path):
    fifo = tmp_path / "nobody.y4m"
    os.mkfifo(fifo)
    cam = OpenCVCamera("fifo-open", str(fifo), open_timeout_s=0.4)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"opening .*nobody.y4m.*within 0.4 s"):
        cam.connect()
    assert 0.4 <= time.monotonic() - t0 < 2.0
    assert not cam.connected
    # The capture thread is still blocked in open(2); a writer that closes at once unblocks it.
    os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    for t in _capture_threads("fifo-open"):
        t.join(5.0)
        assert not t.is_alive()


def y4m_frame(level: int) -> bytes:
    return b"FRAME\n" + bytes([level]) * (W * H) + bytes([128]) * (W * H // 2)


def limited_to_full(y: int) -> float:
    """Studio-range luma (16..235) as FFmpeg expands it to 0..255."""
    return (y - 16) * 255 / 219


def test_stream_that_stops_sending_times_out_in_capture(tmp_path):
    """A y4m stream through a FIFO: one frame, then the writer keeps the pipe open and sends
    nothing. `read` blocks for ever in FFmpeg; `capture` must come back after its timeout, a
    second capture must not queue behind the blocked read, and once frames flow again the
    late one is dropped and the next one returned."""
    fifo = tmp_path / "stream.y4m"
    os.mkfifo(fifo)
    send_more, release_writer = threading.Event(), threading.Event()

    def writer() -> None:
        fd = os.open(fifo, os.O_WRONLY)  # blocks until the camera opens the pipe
        try:
            os.write(fd, f"YUV4MPEG2 W{W} H{H} F10:1 Ip A1:1 C420jpeg\n".encode())
            os.write(fd, y4m_frame(200))
            if send_more.wait(10.0):
                os.write(fd, y4m_frame(60) + y4m_frame(120))
            release_writer.wait(10.0)
        finally:
            os.close(fd)

    feeder = threading.Thread(target=writer, daemon=True)
    feeder.start()
    cam = OpenCVCamera("fifo-read", str(fifo), open_timeout_s=5.0)
    cam.connect()
    try:
        first = cam.capture(timeout_s=1.0)
        assert first.shape == (H, W)
        assert abs(float(first.mean()) - limited_to_full(200)) < 2.0
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"capturing a frame: no answer .*within 0.3 s"):
            cam.capture(timeout_s=0.3)
        assert 0.3 <= time.monotonic() - t0 < 1.5
        assert cam.status().state == "fault"
        with pytest.raises(DeviceTimeout, match=r"still blocked in an earlier call"):
            cam.capture(timeout_s=0.2)
        send_more.set()
        recovered = cam.capture(timeout_s=5.0)
        # The frame the abandoned read got (60) is stale and dropped; the next one is returned.
        assert abs(float(recovered.mean()) - limited_to_full(120)) < 2.0
        assert cam.status().state == "idle"
        assert cam.status().detail["frames"] == 2
    finally:
        send_more.set()
        release_writer.set()  # EOF ends any blocked read
        feeder.join(5.0)
        cam.close()
    for t in _capture_threads("fifo-read"):
        t.join(5.0)
        assert not t.is_alive()
