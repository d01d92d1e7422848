"""The projector through the Linux framebuffer (``/dev/fbN``): a display of a headless machine.

Frames are written straight into the framebuffer memory through ``mmap``; nothing needs a window
system or ``cv2.imshow``. The kernel's framebuffer ABI is in ``linux/fb.h``:

* geometry and pixel format from the ``FBIOGET_VSCREENINFO`` (``struct fb_var_screeninfo``:
  visible and virtual size, pan offset, bits per pixel, red/green/blue/transp bitfields) and
  ``FBIOGET_FSCREENINFO`` (``struct fb_fix_screeninfo``: line length in bytes, memory size)
  ioctls, unpacked with `struct` in the native layout of those C structs;
* or from sysfs (``/sys/class/graphics/fbN/virtual_size``, ``bits_per_pixel``, ``stride``,
  optional ``pan``) for a plain file standing in for the device; sysfs has no channel offsets,
  so the common layout of each depth is assumed (see `PixelLayout.default`);
* or from the rig configuration (``width``, ``height``, ``bits_per_pixel``), which overrides
  sysfs or stands alone for a plain file. For a real device the ioctl is the truth: a
  configured value that disagrees with it is an error, not an override.

Pixels are packed as the bitfields say: each 8-bit channel is rescaled to its field length with
rounding (``(v * (2**n - 1) + 127) // 255``), shifted to its offset, and the pixel word is
stored in the CPU's byte order, ``bits_per_pixel / 8`` bytes a pixel (the framebuffer holds
native-endian pixel values). Lines are ``stride`` bytes apart, which may exceed
``width * bytes_per_pixel``; the padding is never written. Transparency bits are written as 0.
"""
from __future__ import annotations

import fcntl
import mmap
import os
import stat
import struct
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ConfigError, ConnectionLost, DeviceError
from rig.interfaces import DeviceStatus, Projector

FBIOGET_VSCREENINFO = 0x4600
FBIOGET_FSCREENINFO = 0x4602
FB_TYPE_PACKED_PIXELS = 0
FB_VISUAL_TRUECOLOR = 2
FB_VISUAL_DIRECTCOLOR = 4

#: struct fb_var_screeninfo: 8 __u32, 4 fb_bitfield of 3 __u32, 16 __u32, __u32 reserved[4].
VAR_SCREENINFO = struct.Struct("@40I")
#: struct fb_fix_screeninfo; the trailing "0L" pads to the struct's alignment as C does.
FIX_SCREENINFO = struct.Struct("@16sLIIIIHHHILIIH2H0L")


@dataclass(frozen=True)
class Bitfield:
    """One channel's place in the pixel word: `length` bits starting at bit `offset` (LSB 0)."""

    offset: int
    length: int


@dataclass(frozen=True)
class PixelLayout:
    """Where red, green and blue sit in a pixel word of `bits_per_pixel` bits."""

    bits_per_pixel: int
    red: Bitfield
    green: Bitfield
    blue: Bitfield

    @staticmethod
    def default(bits_per_pixel: int) -> "PixelLayout":
        """The usual layout of each depth: 32 → XRGB8888 (bytes B, G, R, X in memory on a
        little-endian machine), 24 → RGB888 (bytes B, G, R), 16 → RGB565."""
        if bits_per_pixel in (24, 32):
            return PixelLayout(bits_per_pixel, Bitfield(16, 8), Bitfield(8, 8), Bitfield(0, 8))
        if bits_per_pixel == 16:
            return PixelLayout(16, Bitfield(11, 5), Bitfield(5, 6), Bitfield(0, 5))
        raise ValueError(f"{bits_per_pixel} bits per pixel is not supported (16, 24 or 32)")

    @property
    def bytes_per_pixel(self) -> int:
        return self.bits_per_pixel // 8

    @property
    def name(self) -> str:
        """A DRM-style name read from the most significant bit down: "XRGB8888", "RGB565"."""
        fields = sorted(((f.offset, f.length, c) for c, f in
                         (("R", self.red), ("G", self.green), ("B", self.blue))), reverse=True)
        letters, lengths, top = [], [], self.bits_per_pixel
        for offset, length, c in fields:
            if offset + length < top:
                letters.append("X"), lengths.append(top - offset - length)
            letters.append(c), lengths.append(length)
            top = offset
        if top > 0:
            letters.append("X"), lengths.append(top)
        return "".join(letters) + "".join(str(n) for n in lengths)

    def check(self, where: str) -> None:
        """Raise `ValueError`, naming `where`, if the depth or a field does not fit."""
        if self.bits_per_pixel not in (16, 24, 32):
            raise ValueError(f"{where}: {self.bits_per_pixel} bits per pixel is not supported "
                             f"(16, 24 or 32)")
        for c, f in (("red", self.red), ("green", self.green), ("blue", self.blue)):
            if not (1 <= f.length <= 16 and f.offset + f.length <= self.bits_per_pixel):
                raise ValueError(f"{where}: {c} bitfield (offset {f.offset}, length {f.length}) "
                                 f"does not fit a {self.bits_per_pixel}-bit pixel")


@dataclass(frozen=True)
class FramebufferGeometry:
    """The visible frame inside framebuffer memory.

    Attributes
    ----------
    width, height : int
        Visible size in pixels.
    stride : int
        Bytes from the start of one line to the next (``line_length``), >= width × bytes/pixel.
    offset : int
        Byte offset of the visible frame's first pixel (panning: yoffset × stride + xoffset ×
        bytes/pixel).
    layout : PixelLayout
        Pixel format.
    memory : int or None
        Size of framebuffer memory in bytes, where known (``smem_len`` or the file's size).
    source : str
        Where the geometry came from: "ioctl", "sysfs", "config", or "sysfs+config".
    """

    width: int
    height: int
    stride: int
    offset: int
    layout: PixelLayout
    memory: int | None
    source: str

    @property
    def needed_bytes(self) -> int:
        """Bytes of memory the visible frame spans."""
        return self.offset + (self.height - 1) * self.stride + self.width * self.layout.bytes_per_pixel


def parse_var_screeninfo(buf: bytes) -> dict[str, Any]:
    """The fields of `struct fb_var_screeninfo` this driver uses, from the ioctl's bytes."""
    v = VAR_SCREENINFO.unpack_from(buf)
    fields = [{"offset": v[8 + 3 * i], "length": v[9 + 3 * i], "msb_right": v[10 + 3 * i]}
              for i in range(4)]
    return {"xres": v[0], "yres": v[1], "xres_virtual": v[2], "yres_virtual": v[3],
            "xoffset": v[4], "yoffset": v[5], "bits_per_pixel": v[6], "grayscale": v[7],
            "red": fields[0], "green": fields[1], "blue": fields[2], "transp": fields[3],
            "nonstd": v[20]}


def parse_fix_screeninfo(buf: bytes) -> dict[str, Any]:
    """The fields of `struct fb_fix_screeninfo` this driver uses, from the ioctl's bytes."""
    f = FIX_SCREENINFO.unpack_from(buf)
    return {"id": f[0].split(b"\0", 1)[0].decode("ascii", "replace"), "smem_len": f[2],
            "type": f[3], "visual": f[5], "line_length": f[9]}


def geometry_from_ioctl(fd: int, where: str) -> FramebufferGeometry:
    """Ask the kernel for the framebuffer's geometry; `ValueError` for formats not handled."""
    var = parse_var_screeninfo(fcntl.ioctl(fd, FBIOGET_VSCREENINFO, bytes(VAR_SCREENINFO.size)))
    fix = parse_fix_screeninfo(fcntl.ioctl(fd, FBIOGET_FSCREENINFO, bytes(FIX_SCREENINFO.size)))
    if fix["type"] != FB_TYPE_PACKED_PIXELS or fix["visual"] not in (FB_VISUAL_TRUECOLOR,
                                                                      FB_VISUAL_DIRECTCOLOR):
        raise ValueError(f"{where} ({fix['id']}): type {fix['type']}, visual {fix['visual']} is "
                         f"not a packed true-colour framebuffer")
    if var["grayscale"] or var["nonstd"]:
        raise ValueError(f"{where} ({fix['id']}): grayscale/FOURCC or non-standard pixel format")
    if any(var[c]["msb_right"] for c in ("red", "green", "blue")):
        raise ValueError(f"{where} ({fix['id']}): bitfields with msb_right are not supported")
    layout = PixelLayout(var["bits_per_pixel"],
                         *(Bitfield(var[c]["offset"], var[c]["length"])
                           for c in ("red", "green", "blue")))
    layout.check(where)
    return FramebufferGeometry(
        var["xres"], var["yres"], fix["line_length"],
        var["yoffset"] * fix["line_length"] + var["xoffset"] * layout.bytes_per_pixel,
        layout, fix["smem_len"], "ioctl")


def _sysfs_ints(folder: Path, name: str, count: int, where: str) -> list[int] | None:
    path = folder / name
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ValueError(f"{where}: cannot read {path}: {e.strerror}") from None
    try:
        values = [int(p) for p in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count:
        raise ValueError(f"{where}: {path} holds {text!r}, expected {count} integer(s)")
    return values


def geometry_from_sysfs(folder: Path, where: str) -> dict[str, Any]:
    """Whatever of width, height, bits_per_pixel, stride and pan offset sysfs tells."""
    if not folder.is_dir():
        raise ValueError(f"{where}: sysfs folder {folder} does not exist")
    found: dict[str, Any] = {}
    if (size := _sysfs_ints(folder, "virtual_size", 2, where)) is not None:
        found["width"], found["height"] = size
    if (bpp := _sysfs_ints(folder, "bits_per_pixel", 1, where)) is not None:
        found["bits_per_pixel"] = bpp[0]
    if (stride := _sysfs_ints(folder, "stride", 1, where)) is not None:
        found["stride"] = stride[0]
    if (pan := _sysfs_ints(folder, "pan", 2, where)) is not None:
        found["pan"] = tuple(pan)
    return found


def channel_lut(field: Bitfield) -> np.ndarray:
    """(256,) uint32: each 8-bit value rescaled to `field.length` bits (rounded) and shifted to
    `field.offset`."""
    top = (1 << field.length) - 1
    return ((np.arange(256, dtype=np.uint32) * top + 127) // 255) << np.uint32(field.offset)


def pack_pixels(image: np.ndarray, layout: PixelLayout) -> np.ndarray:
    """Pack a uint8 image into framebuffer pixel bytes.

    Parameters
    ----------
    image : ndarray, (h, w) grey or (h, w, 3) RGB, uint8
        Grey is replicated to the three channels.
    layout : PixelLayout

    Returns
    -------
    ndarray, (h, w × bytes_per_pixel), uint8, C-contiguous
        Each line's pixels as they lie in memory (native byte order of the pixel word).
    """
    h, w = image.shape[:2]
    nbytes = layout.bytes_per_pixel
    fields = (layout.red, layout.green, layout.blue)
    if all(f.length == 8 and f.offset % 8 == 0 for f in fields):
        # Whole-byte channels (XRGB8888, RGB888, ...): strided byte copies, no pixel words.
        channels = (image,) * 3 if image.ndim == 2 else (image[..., 0], image[..., 1], image[..., 2])
        out = np.zeros((h, w, nbytes), np.uint8)
        for value, f in zip(channels, fields):
            byte = f.offset // 8 if sys.byteorder == "little" else nbytes - 1 - f.offset // 8
            out[:, :, byte] = value
        return out.reshape(h, w * nbytes)
    word_type = np.uint16 if layout.bits_per_pixel == 16 else np.uint32
    luts = [channel_lut(f).astype(word_type) for f in fields]
    # Table look-ups rather than arithmetic per pixel: one gather for grey, three for RGB.
    if image.ndim == 2:
        word = (luts[0] | luts[1] | luts[2])[image]
    else:
        word = luts[0][image[..., 0]] | luts[1][image[..., 1]] | luts[2][image[..., 2]]
    as_bytes = word.view(np.uint8).reshape(h, w, word.itemsize)
    if nbytes < word.itemsize:
        # The pixel word's low bytes come first on little-endian machines, last on big-endian.
        as_bytes = as_bytes[:, :, :nbytes] if sys.byteorder == "little" else as_bytes[:, :, -nbytes:]
    return np.ascontiguousarray(as_bytes).reshape(h, w * nbytes)


class FramebufferProjector(Projector):
    """A projector driven through a Linux framebuffer device (or a file of the same layout).

    Parameters
    ----------
    name : str
        Device name used in errors (``"projector"``).
    device : str
        ``/dev/fbN``, or a plain file standing in for it.
    width, height, bits_per_pixel : int, optional
        Geometry from the configuration: overrides sysfs, must agree with the ioctl.
    stride : int, optional
        Bytes per line, where neither ioctl nor sysfs gives it (default width × bytes/pixel).
    sysfs_dir : str or Path, optional
        Read geometry from this sysfs folder (``/sys/class/graphics/fb0`` or a copy of one)
        instead of the ioctl. Character devices default to the ioctl, plain files to nothing.
    layout : PixelLayout, optional
        Pixel format for a source without bitfields (sysfs, config); default by depth.
    """

    driver = "framebuffer"

    def __init__(self, name: str, device: str = "/dev/fb0", *, width: int | None = None,
                 height: int | None = None, bits_per_pixel: int | None = None,
                 stride: int | None = None, sysfs_dir: str | Path | None = None,
                 layout: PixelLayout | None = None) -> None:
        super().__init__(name)
        for label, value in (("width", width), ("height", height), ("stride", stride)):
            if value is not None and value <= 0:
                raise ValueError(f"{name}: {label} {value} must be positive")
        if bits_per_pixel is not None and bits_per_pixel not in (16, 24, 32):
            raise ValueError(f"{name}: bits_per_pixel {bits_per_pixel} is not 16, 24 or 32")
        if layout is not None:
            layout.check(name)
            if bits_per_pixel is not None and layout.bits_per_pixel != bits_per_pixel:
                raise ValueError(f"{name}: layout is {layout.bits_per_pixel} bpp but "
                                 f"bits_per_pixel = {bits_per_pixel}")
        self.device = str(device)
        self._config = {"width": width, "height": height, "bits_per_pixel": bits_per_pixel,
                        "stride": stride}
        self.sysfs_dir = None if sysfs_dir is None else Path(sysfs_dir)
        self._layout = layout
        self.geometry: FramebufferGeometry | None = None
        self._fd = -1
        self._map: mmap.mmap | None = None
        self._frame: np.ndarray | None = None  # (h, w*Bpp) uint8 view into the mapped memory
        self._shown = 0

    @classmethod
    def from_config(cls, name: str, section: Any, description: Any,
                    context: dict) -> "FramebufferProjector":
        """Build from a `rig.config.FramebufferProjectorConfig` section (see `rig.registry`)."""
        return cls(name, section.device, width=section.width, height=section.height,
                   bits_per_pixel=section.bits_per_pixel)

    @property
    def resolution(self) -> tuple[int, int]:
        if self.geometry is not None:
            return self.geometry.width, self.geometry.height
        w, h = self._config["width"], self._config["height"]
        if w is None or h is None:
            self._require("reading the resolution (known once the framebuffer is open)")
        return w, h

    # -- geometry -----------------------------------------------------------------------------

    def _geometry(self, fd: int, is_char: bool, memory: int | None) -> FramebufferGeometry:
        where = f"{self.name} ({self.device})"
        cfg = {k: v for k, v in self._config.items() if v is not None}
        if self.sysfs_dir is None and is_char:
            geo = geometry_from_ioctl(fd, where)
            for key, actual in (("width", geo.width), ("height", geo.height),
                                ("bits_per_pixel", geo.layout.bits_per_pixel),
                                ("stride", geo.stride)):
                if key in cfg and cfg[key] != actual:
                    raise ValueError(f"{where}: configured {key} = {cfg[key]} but the device "
                                     f"reports {actual} (change the mode with fbset, or drop "
                                     f"the setting)")
            return geo
        found = geometry_from_sysfs(self.sysfs_dir, where) if self.sysfs_dir is not None else {}
        merged = {**found, **cfg}
        missing = [k for k in ("width", "height", "bits_per_pixel") if k not in merged]
        if missing:
            told = f"sysfs folder {self.sysfs_dir}" if self.sysfs_dir else "nothing (a plain file)"
            raise ConfigError(f"[projector] {self.device}: geometry unknown, {told} gives no "
                              f"{', '.join(missing)}; set them in the configuration")
        if merged["width"] <= 0 or merged["height"] <= 0:
            raise ValueError(f"{where}: geometry {merged['width']}x{merged['height']} is empty")
        bpp = merged["bits_per_pixel"]
        layout = self._layout or PixelLayout.default(bpp)
        if layout.bits_per_pixel != bpp:
            raise ValueError(f"{where}: layout is {layout.bits_per_pixel} bpp but the "
                             f"geometry says {bpp}")
        line = merged["width"] * layout.bytes_per_pixel
        stride = merged.get("stride", line)
        if stride < line:
            raise ValueError(f"{where}: stride {stride} bytes is less than one line of "
                             f"{merged['width']} pixels × {layout.bytes_per_pixel} bytes = {line}")
        xoff, yoff = merged.get("pan", (0, 0))
        source = "+".join(s for s, d in (("sysfs", found), ("config", cfg)) if d) or "config"
        return FramebufferGeometry(merged["width"], merged["height"], stride,
                                   yoff * stride + xoff * layout.bytes_per_pixel, layout,
                                   memory, source)

    # -- life cycle ---------------------------------------------------------------------------

    def _connect(self) -> None:
        action = f"opening {self.device}"
        try:
            fd = os.open(self.device, os.O_RDWR)
        except FileNotFoundError:
            raise ConnectionLost(self.name, action, "no such device or file") from None
        except PermissionError:
            raise ConnectionLost(self.name, action, "permission denied (is the user in the "
                                                    "'video' group?)") from None
        except OSError as e:
            raise ConnectionLost(self.name, action, e.strerror or str(e)) from None
        try:
            st = os.fstat(fd)
            is_char = stat.S_ISCHR(st.st_mode)
            if not (is_char or stat.S_ISREG(st.st_mode)):
                raise DeviceError(self.name, action, "neither a framebuffer device nor a file")
            try:
                geo = self._geometry(fd, is_char, None if is_char else st.st_size)
            except OSError as e:
                raise DeviceError(self.name, action, f"not a framebuffer: {e.strerror}") from None
            except ValueError as e:
                raise DeviceError(self.name, action, str(e)) from None
            need = geo.needed_bytes
            if geo.memory is not None and geo.memory < need:
                what = "framebuffer memory" if is_char else "file"
                raise DeviceError(
                    self.name, action,
                    f"{what} of {geo.memory} bytes is too small for {geo.width}x{geo.height} at "
                    f"{geo.layout.bits_per_pixel} bpp, stride {geo.stride}, offset {geo.offset} "
                    f"(needs {need} bytes)")
            try:
                self._map = mmap.mmap(fd, need, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
            except (OSError, ValueError) as e:
                raise DeviceError(self.name, action, f"cannot map {need} bytes: {e}") from None
        except BaseException:
            os.close(fd)
            raise
        self._fd, self.geometry = fd, geo
        self._frame = np.ndarray((geo.height, geo.width * geo.layout.bytes_per_pixel), np.uint8,
                                 buffer=self._map, offset=geo.offset, strides=(geo.stride, 1))
        self._shown = 0

    def _close(self) -> None:
        self._frame = None  # the view must go before the map can close
        if self._map is not None:
            self._map.close()
            self._map = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    # -- frames -------------------------------------------------------------------------------

    def _show(self, image: np.ndarray) -> None:
        self._require("showing an image")
        if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ValueError(f"{self.name}: image of shape {image.shape} is neither (h, w) grey "
                             f"nor (h, w, 3) RGB")
        self._frame[...] = pack_pixels(image, self.geometry.layout)
        self._shown += 1

    def status(self) -> DeviceStatus:
        geo = self.geometry
        detail: dict[str, Any] = {"device": self.device, "frames_shown": self._shown}
        if self._frame is not None:
            # Of what the memory holds now, computed here so that show() does not pay for it.
            detail["frame_crc32"] = zlib.crc32(np.ascontiguousarray(self._frame))
        if geo is not None:
            detail.update(width=geo.width, height=geo.height,
                          bits_per_pixel=geo.layout.bits_per_pixel, format=geo.layout.name,
                          stride=geo.stride, offset=geo.offset, geometry_source=geo.source)
        return DeviceStatus(self.name, self.driver, self._connected,
                            "idle" if self._connected else "disconnected", detail)
