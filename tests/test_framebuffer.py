"""FramebufferProjector against plain files laid out like framebuffer memory, fake sysfs trees,
and the kernel's own answer for a character device that is not a framebuffer (/dev/null).

Expected bytes are built here from the pixel formats' definitions, not with the driver's code.
No /dev/fb0 exists on the test machine, so a successful FBIOGET_*SCREENINFO ioctl is not
exercised; the struct layouts the driver unpacks are checked against ctypes' C layout instead.
"""
from __future__ import annotations

import ctypes
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.config import RigDescription
from rig.drivers.framebuffer import (FIX_SCREENINFO, VAR_SCREENINFO, Bitfield,
                                     FramebufferProjector, PixelLayout, parse_fix_screeninfo,
                                     parse_var_screeninfo)
from rig.drivers.opencv_camera import OpenCVCamera
from rig.errors import ConfigError, ConnectionLost, DeviceError, NotConnected
from rig.registry import build_device

H, W = 30, 40
FILL = 0xA5  # what padding and untouched memory hold


def fb_file(path: Path, nbytes: int) -> Path:
    path.write_bytes(bytes([FILL]) * nbytes)
    return path


def read_frame(path: Path, stride: int, bytes_per_pixel: int, offset: int = 0) -> np.ndarray:
    """(H, W, bytes_per_pixel) pixel bytes and (H, stride - W*bpp) padding, from the file."""
    raw = np.fromfile(path, np.uint8)[offset:offset + H * stride].reshape(H, stride)
    return raw[:, :W * bytes_per_pixel].reshape(H, W, bytes_per_pixel), raw[:, W * bytes_per_pixel:]


@pytest.fixture
def rgb() -> np.ndarray:
    img = np.random.default_rng(7).integers(0, 256, (H, W, 3), np.uint8)
    img[0, :5] = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255), (128, 128, 128)]
    return img


def test_32_bpp_xrgb_is_stored_as_b_g_r_x(tmp_path, rgb):
    path = fb_file(tmp_path / "fb0", W * H * 4)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32) as p:
        assert p.resolution == (W, H)
        p.show(rgb)
        st = p.status()
        pixels, _ = read_frame(path, W * 4, 4)
    np.testing.assert_array_equal(pixels[..., 0], rgb[..., 2])  # blue in the lowest byte
    np.testing.assert_array_equal(pixels[..., 1], rgb[..., 1])
    np.testing.assert_array_equal(pixels[..., 2], rgb[..., 0])
    np.testing.assert_array_equal(pixels[..., 3], 0)
    assert st.detail["format"] == "XRGB8888" and st.detail["geometry_source"] == "config"
    assert st.detail["frame_crc32"] == zlib.crc32(pixels.tobytes())
    assert st.detail["frames_shown"] == 1


def test_24_bpp_is_stored_as_b_g_r(tmp_path, rgb):
    path = fb_file(tmp_path / "fb0", W * H * 3)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=24) as p:
        p.show(rgb)
        assert p.status().detail["format"] == "RGB888"
        pixels, _ = read_frame(path, W * 3, 3)
    np.testing.assert_array_equal(pixels, rgb[..., ::-1])


def test_16_bpp_rgb565_rounds_each_channel_to_its_bits(tmp_path, rgb):
    path = fb_file(tmp_path / "fb0", W * H * 2)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=16) as p:
        p.show(rgb)
        assert p.status().detail["format"] == "RGB565"
        pixels, _ = read_frame(path, W * 2, 2)
    words = pixels[..., 0].astype(np.uint16) | (pixels[..., 1].astype(np.uint16) << 8)
    # Red, green, blue, white and the classic mid grey 0x8410, little-endian.
    assert [hex(v) for v in words[0, :5]] == ["0xf800", "0x7e0", "0x1f", "0xffff", "0x8410"]
    r, g, b = (rgb[..., c].astype(np.float64) for c in range(3))
    r5, g6, b5 = (np.rint(v * top / 255).astype(np.uint16) for v, top in ((r, 31), (g, 63), (b, 31)))
    np.testing.assert_array_equal(words, (r5 << 11) | (g6 << 5) | b5)


@pytest.mark.parametrize("bpp", [16, 24, 32])
def test_stride_longer_than_a_line_leaves_the_padding_alone(tmp_path, rgb, bpp):
    nbytes = bpp // 8
    stride = W * nbytes + 24
    path = fb_file(tmp_path / "fb0", H * stride)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=bpp,
                              stride=stride) as p:
        p.show(rgb)
        pixels, padding = read_frame(path, stride, nbytes)
    np.testing.assert_array_equal(padding, FILL)
    if bpp == 32:
        np.testing.assert_array_equal(pixels[..., :3], rgb[..., ::-1])
    elif bpp == 24:
        np.testing.assert_array_equal(pixels, rgb[..., ::-1])
    else:
        assert pixels[0, 0].tolist() == [0x00, 0xF8]  # pure red
        assert pixels[0, 3].tolist() == [0xFF, 0xFF]  # white


def test_grey_images_are_replicated_to_all_channels(tmp_path):
    grey = np.arange(W * H, dtype=np.uint32).reshape(H, W).astype(np.uint8)
    path = fb_file(tmp_path / "fb0", W * H * 4)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32) as p:
        p.show(grey)
        p.show(grey.astype(np.float64) / 255.0)  # float in [0, 1] lands on the same bytes
        pixels, _ = read_frame(path, W * 4, 4)
    for c in range(3):
        np.testing.assert_array_equal(pixels[..., c], grey)


def test_a_layout_read_from_the_device_is_honoured(tmp_path, rgb):
    """XBGR8888, as some drivers report in var_screeninfo: red in the lowest byte."""
    xbgr = PixelLayout(32, red=Bitfield(0, 8), green=Bitfield(8, 8), blue=Bitfield(16, 8))
    assert xbgr.name == "XBGR8888"
    path = fb_file(tmp_path / "fb0", W * H * 4)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32,
                              layout=xbgr) as p:
        p.show(rgb)
        pixels, _ = read_frame(path, W * 4, 4)
    np.testing.assert_array_equal(pixels[..., :3], rgb)


def test_blank_writes_zeros_and_close_blanks(tmp_path, rgb):
    stride = W * 4 + 8
    path = fb_file(tmp_path / "fb0", H * stride)
    p = FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32,
                             stride=stride)
    p.connect()
    p.show(rgb)
    p.blank()
    pixels, padding = read_frame(path, stride, 4)
    np.testing.assert_array_equal(pixels, 0)
    np.testing.assert_array_equal(padding, FILL)
    p.show(rgb)
    p.close()  # make_safe on the way out
    pixels, _ = read_frame(path, stride, 4)
    np.testing.assert_array_equal(pixels, 0)
    assert p.status().state == "disconnected"
    with pytest.raises(NotConnected):
        p.show(rgb)


def make_sysfs(folder: Path, **files: str) -> Path:
    folder.mkdir(parents=True)
    for name, text in files.items():
        (folder / name).write_text(text + "\n")
    return folder


def test_geometry_from_a_fake_sysfs_tree(tmp_path, rgb):
    stride = W * 4 + 16
    sysfs = make_sysfs(tmp_path / "sys/class/graphics/fb0", virtual_size=f"{W},{H}",
                       bits_per_pixel="32", stride=str(stride), pan="0,2")
    (tmp_path / "dev").mkdir()
    path = fb_file(tmp_path / "dev/fb0", (H + 2) * stride)
    with FramebufferProjector("projector", str(path), sysfs_dir=sysfs) as p:
        assert p.resolution == (W, H)
        p.show(rgb)
        st = p.status()
        raw = np.fromfile(path, np.uint8)
        pixels, padding = read_frame(path, stride, 4, offset=2 * stride)
    assert (st.detail["stride"], st.detail["offset"], st.detail["geometry_source"]) == \
        (stride, 2 * stride, "sysfs")
    np.testing.assert_array_equal(raw[:2 * stride], FILL)  # panned: the first two lines unused
    np.testing.assert_array_equal(pixels[..., :3], rgb[..., ::-1])
    np.testing.assert_array_equal(padding, FILL)


def test_configuration_overrides_sysfs_for_a_file(tmp_path, rgb):
    sysfs = make_sysfs(tmp_path / "fb0-sysfs", virtual_size="1920,1080", bits_per_pixel="32")
    path = fb_file(tmp_path / "fb0", W * H * 2)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=16,
                              sysfs_dir=sysfs) as p:
        assert p.resolution == (W, H)
        st = p.status()
    assert st.detail["geometry_source"] == "sysfs+config" and st.detail["format"] == "RGB565"


def test_unreadable_sysfs_values_are_named(tmp_path):
    sysfs = make_sysfs(tmp_path / "fb0-sysfs", virtual_size="wide", bits_per_pixel="32")
    path = fb_file(tmp_path / "fb0", 100)
    with pytest.raises(DeviceError, match=r"virtual_size holds 'wide', expected 2 integer"):
        FramebufferProjector("projector", str(path), sysfs_dir=sysfs).connect()


def test_wrong_image_size_is_refused(tmp_path):
    path = fb_file(tmp_path / "fb0", W * H * 4)
    with FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32) as p:
        with pytest.raises(ValueError, match=r"does not match the projector's 30x40"):
            p.show(np.zeros((H, W + 1), np.uint8))
        with pytest.raises(ValueError, match=r"neither \(h, w\) grey nor \(h, w, 3\) RGB"):
            p.show(np.zeros((H, W, 4), np.uint8))


def test_missing_device_is_a_clear_error(tmp_path):
    p = FramebufferProjector("projector", str(tmp_path / "fb7"), width=W, height=H,
                             bits_per_pixel=32)
    with pytest.raises(ConnectionLost, match=r"projector: while opening .*fb7: no such device"):
        p.connect()
    assert not p.connected


def test_file_too_small_for_the_geometry_is_a_clear_error(tmp_path):
    path = fb_file(tmp_path / "fb0", W * H * 4 - 1)
    p = FramebufferProjector("projector", str(path), width=W, height=H, bits_per_pixel=32)
    with pytest.raises(DeviceError, match=rf"file of {W * H * 4 - 1} bytes is too small for "
                                          rf"40x30 at 32 bpp.*needs {W * H * 4} bytes"):
        p.connect()


def test_plain_file_without_geometry_asks_for_it(tmp_path):
    path = fb_file(tmp_path / "fb0", 100)
    with pytest.raises(ConfigError, match=r"geometry unknown.*width, height, bits_per_pixel"):
        FramebufferProjector("projector", str(path)).connect()


def test_character_device_that_is_not_a_framebuffer(tmp_path):
    with pytest.raises(DeviceError, match=r"/dev/null: not a framebuffer: Inappropriate ioctl"):
        FramebufferProjector("projector", "/dev/null").connect()


# -- the kernel structs, checked against ctypes' C layout ---------------------------------------

class _FbBitfield(ctypes.Structure):
    _fields_ = [("offset", ctypes.c_uint32), ("length", ctypes.c_uint32),
                ("msb_right", ctypes.c_uint32)]


class _FbVarScreeninfo(ctypes.Structure):
    _fields_ = ([(n, ctypes.c_uint32) for n in ("xres", "yres", "xres_virtual", "yres_virtual",
                                                 "xoffset", "yoffset", "bits_per_pixel",
                                                 "grayscale")]
                + [(n, _FbBitfield) for n in ("red", "green", "blue", "transp")]
                + [(n, ctypes.c_uint32) for n in (
                    "nonstd", "activate", "height", "width", "accel_flags", "pixclock",
                    "left_margin", "right_margin", "upper_margin", "lower_margin", "hsync_len",
                    "vsync_len", "sync", "vmode", "rotate", "colorspace")]
                + [("reserved", ctypes.c_uint32 * 4)])


class _FbFixScreeninfo(ctypes.Structure):
    _fields_ = [("id", ctypes.c_char * 16), ("smem_start", ctypes.c_ulong),
                ("smem_len", ctypes.c_uint32), ("type", ctypes.c_uint32),
                ("type_aux", ctypes.c_uint32), ("visual", ctypes.c_uint32),
                ("xpanstep", ctypes.c_uint16), ("ypanstep", ctypes.c_uint16),
                ("ywrapstep", ctypes.c_uint16), ("line_length", ctypes.c_uint32),
                ("mmio_start", ctypes.c_ulong), ("mmio_len", ctypes.c_uint32),
                ("accel", ctypes.c_uint32), ("capabilities", ctypes.c_uint16),
                ("reserved", ctypes.c_uint16 * 2)]


def test_screeninfo_layouts_match_linux_fb_h():
    assert VAR_SCREENINFO.size == ctypes.sizeof(_FbVarScreeninfo) == 160
    assert FIX_SCREENINFO.size == ctypes.sizeof(_FbFixScreeninfo)
    var = _FbVarScreeninfo(xres=1920, yres=1080, xres_virtual=1920, yres_virtual=2160,
                           xoffset=0, yoffset=1080, bits_per_pixel=32,
                           red=_FbBitfield(16, 8, 0), green=_FbBitfield(8, 8, 0),
                           blue=_FbBitfield(0, 8, 0), transp=_FbBitfield(24, 8, 0), nonstd=0,
                           colorspace=9)
    got = parse_var_screeninfo(bytes(var))
    assert (got["xres"], got["yres"], got["yoffset"], got["bits_per_pixel"]) == (1920, 1080, 1080, 32)
    assert got["red"] == {"offset": 16, "length": 8, "msb_right": 0}
    assert got["transp"]["offset"] == 24 and got["nonstd"] == 0
    fix = _FbFixScreeninfo(id=b"simpledrmdrmfb", smem_start=0xDEADBEEF000, smem_len=16588800,
                           type=0, visual=2, xpanstep=1, ypanstep=1, line_length=7680,
                           mmio_start=0xFFFF0000, mmio_len=4096, capabilities=1)
    assert parse_fix_screeninfo(bytes(fix)) == {"id": "simpledrmdrmfb", "smem_len": 16588800,
                                                "type": 0, "visual": 2, "line_length": 7680}


# -- both drivers built from a rig description ---------------------------------------------------

def test_both_drivers_build_from_a_rig_description(tmp_path, rgb):
    frames = tmp_path / "frames"
    frames.mkdir()
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert cv2.imwrite(str(frames / "cap_0000.png"), grey)
    fb = fb_file(tmp_path / "fb0", W * H * 2)
    description = RigDescription.from_toml(f"""
        [camera]
        driver = "opencv"
        device = "{frames / 'cap_%04d.png'}"
        width = {W}
        height = {H}
        exposure_ms = 8.0
        [projector]
        driver = "framebuffer"
        device = "{fb}"
        width = {W}
        height = {H}
        bits_per_pixel = 16
    """, "test-rig.toml")
    context: dict = {}
    camera = build_device("camera", description.camera, description, context)
    projector = build_device("projector", description.projector, description, context)
    assert isinstance(camera, OpenCVCamera) and isinstance(projector, FramebufferProjector)
    assert camera.name == "camera" and projector.name == "projector"
    assert camera.resolution == projector.resolution == (W, H)
    with camera, projector:
        np.testing.assert_array_equal(camera.capture(timeout_s=2.0), grey)
        assert camera.exposure_ms == 8.0
        projector.show(np.full((H, W), 255, np.uint8))
    # Closing blanked the projector: white went out, zeros stayed.
    np.testing.assert_array_equal(np.fromfile(fb, np.uint8), 0)
