"""Patterns and decoding against ground truth.

The synthetic camera here sees the projector through a known smooth map camera pixel ->
projector (u, v) (a homography plus a gentle warp): each frame is the pattern image sampled
bilinearly at (u, v) (cv2.remap), times an albedo map, plus ambient light, times a gain, plus
Gaussian noise, quantised to 8 bits. The decoded coordinates are compared with the map.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from reconstruction.decode import Correspondence, decode, decode_opencv_graycode, save_previews
from reconstruction.errors import DecodeError, PatternError, StackError
from reconstruction.patterns import (OpenCVGrayCodeSet, PatternSet, generate,
                                     generate_opencv_graycode, opencv_graycode_layout)
from reconstruction.stack import load_stack, save_stack

CAM_W, CAM_H = 480, 320


def synthetic_map(cam_w: int, cam_h: int, proj_w: int, proj_h: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float32 (cam_h, cam_w): a perspective view of the projector image with a warp
    of a few projector pixels, covering most of the projector."""
    src = np.float32([[0, 0], [cam_w - 1, 0], [cam_w - 1, cam_h - 1], [0, cam_h - 1]])
    dst = np.float32([[0.06, 0.08], [0.93, 0.03], [0.97, 0.95], [0.04, 0.90]]) * [proj_w, proj_h]
    H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    y, x = np.mgrid[:cam_h, :cam_w].astype(np.float64)
    p = np.stack([x, y, np.ones_like(x)], -1) @ H.T
    u = p[..., 0] / p[..., 2] + 3.0 * np.sin(2 * np.pi * y / 210.0)
    v = p[..., 1] / p[..., 2] + 2.5 * np.sin(2 * np.pi * x / 330.0)
    return u.astype(np.float32), v.astype(np.float32)


def render(patterns: np.ndarray, u: np.ndarray, v: np.ndarray, rng: np.random.Generator, *,
           noise: float, albedo: np.ndarray | None = None, ambient: float = 0.04,
           gain: float = 230.0, blur_px: float = 0.0, shadow: np.ndarray | None = None) -> np.ndarray:
    """Camera frames (M, H, W) uint8 of `patterns` (M, Hp, Wp) seen through the map (u, v).

    `blur_px` is the projector's defocus: a Gaussian of that sigma in projector pixels."""
    if albedo is None:
        albedo = np.ones(u.shape, np.float32)
    frames = np.empty((len(patterns),) + u.shape, np.uint8)
    for i, pattern in enumerate(patterns):
        shown = pattern.astype(np.float32) / 255.0
        if blur_px > 0:
            shown = cv2.GaussianBlur(shown, (0, 0), blur_px)
        light = cv2.remap(shown, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if shadow is not None:
            light[shadow] = 0.0
        image = gain * albedo * (light + ambient) + rng.normal(0.0, noise, u.shape) if noise else \
            gain * albedo * (light + ambient)
        frames[i] = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return frames


def rms_error(corr: Correspondence, u: np.ndarray, v: np.ndarray) -> float:
    m = corr.mask
    return float(np.sqrt(np.mean((corr.u[m] - u[m]) ** 2 + (corr.v[m] - v[m]) ** 2)))


# ----------------------------------------------------------------------------- patterns

@pytest.mark.parametrize("size", [(20, 10), (1280, 800), (1024, 768), (37, 5), (1920, 1080)])
def test_opencv_layout_is_bit_exact_with_opencv(size):
    w, h = size
    gc = cv2.structured_light.GrayCodePattern.create(w, h)
    ok, patterns = gc.generate()
    assert ok
    black, white = gc.getImagesForShadowMasks(np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8))
    frames, names = generate_opencv_graycode(w, h)
    assert np.array_equal(generate(OpenCVGrayCodeSet(width=w, height=h))[0], frames)
    layout = opencv_graycode_layout(w, h)
    assert frames.shape == (len(patterns) + 2, h, w) == (layout.n_frames, h, w)
    for i, p in enumerate(patterns):
        assert np.array_equal(frames[i], p), f"frame {i} ({names[i]}) differs from OpenCV's"
    assert np.array_equal(frames[layout.white], white)
    assert np.array_equal(frames[layout.black], black)
    assert len(layout.col.gray) == int(np.ceil(np.log2(w)))
    assert layout.row.gray[0] == (2 * len(layout.col.gray), 2 * len(layout.col.gray) + 1)


def test_pattern_set_structure_and_roundtrip(tmp_path):
    ps = PatternSet(width=1280, height=800, period_px=16, phase_steps=5)
    frames, names = generate(ps)
    lay = ps.layout()
    assert frames.dtype == np.uint8 and frames.shape == (lay.n_frames, 800, 1280)
    assert len(names) == len(set(names)) == lay.n_frames
    # 1280 / 16 = 80 periods -> 7 bits; 800 / 16 = 50 -> 6 bits.
    assert (len(lay.col.gray), len(lay.row.gray)) == (7, 6)
    assert frames[lay.white].min() == 255 and frames[lay.black].max() == 0
    for p, q in lay.col.gray + (lay.col.extra,) + lay.row.gray + (lay.row.extra,):
        assert np.all(frames[p].astype(int) + frames[q] == 255)
    # Columns vary along x only, rows along y only.
    assert np.all(frames[lay.col.phase[0]] == frames[lay.col.phase[0]][:1])
    assert np.all(frames[lay.row.phase[0]] == frames[lay.row.phase[0]][:, :1])
    # The phase (0 in frame 0's cosine) wraps where the Gray codeword changes: frame 0 is
    # brightest across the boundary x = 15|16 and darkest at the codeword centre x = 7.5.
    row = frames[lay.col.phase[0]][0].astype(int)
    assert row[15] == row[16] == row[:32].max() and row[7] == row[8] == row[:16].min()
    # Finest Gray bit changes every 2 periods; the extra bit is centred on codeword boundaries.
    finest = frames[lay.col.gray[-1][0]][0]
    assert np.all(finest[:16] == 0) and np.all(finest[16:48] == 255)
    extra = frames[lay.col.extra[0]][0]
    assert np.all(extra[:8] == 0) and np.all(extra[8:24] == 255) and np.all(extra[24:40] == 0)

    path = tmp_path / "ps.json"
    ps.save(path)
    assert PatternSet.load(path) == ps
    assert PatternSet.from_json(ps.to_json()) == ps


@pytest.mark.parametrize("W, H, period, steps, complementary", [
    (100, 60, 6, 5, True), (333, 211, 10, 7, False), (64, 64, 4, 4, True), (1000, 37, 12, 4, True),
    (1280, 800, 16, 4, True)])
def test_patterns_seen_directly_decode_to_their_own_pixels(W, H, period, steps, complementary):
    """A camera that is the projector: every pixel decodes to itself, for periods that are not
    powers of two, step counts other than 4, sizes that are not multiples of the period."""
    ps = PatternSet(width=W, height=H, period_px=period, phase_steps=steps, complementary=complementary)
    frames, _ = generate(ps)
    corr = decode(frames, ps)
    assert corr.mask.all()
    y, x = np.mgrid[:H, :W]
    # Only the projector's own 8-bit rounding of the sinusoids remains.
    assert np.abs(corr.u - x).max() < 0.01 * period and np.abs(corr.v - y).max() < 0.01 * period


@pytest.mark.parametrize("kwargs, word", [
    (dict(width=640, height=400, period_px=15), "even"),
    (dict(width=640, height=400, phase_steps=3), "phase_steps"),
    (dict(width=64, height=32, period_px=64), "exceeds"),
])
def test_pattern_set_rejects_bad_parameters(kwargs, word):
    with pytest.raises(ValueError, match=word):
        PatternSet(**kwargs)


def test_pattern_set_load_names_the_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"width": 640}))
    with pytest.raises(PatternError, match="bad.json"):
        PatternSet.load(path)


# ----------------------------------------------------------------------------- OpenCV layout

def test_decode_opencv_graycode_matches_getprojpixel_and_shadow_mask():
    pw, ph = 640, 400
    frames, _ = generate_opencv_graycode(pw, ph)
    u, v = synthetic_map(CAM_W, CAM_H, pw, ph)
    rng = np.random.default_rng(1)
    albedo = np.clip(rng.uniform(0.0, 1.0, (CAM_H // 8, CAM_W // 8)), 0, 1)
    albedo = cv2.resize(albedo.astype(np.float32), (CAM_W, CAM_H), interpolation=cv2.INTER_LINEAR)
    stack = render(frames, u, v, rng, noise=2.0, albedo=albedo, blur_px=0.8)
    corr = decode_opencv_graycode(stack, pw, ph)
    # A mix of decoded and rejected pixels, so both branches are exercised.
    assert 0.3 < corr.mask.mean() < 0.95

    gc = cv2.structured_light.GrayCodePattern.create(pw, ph)
    images = list(stack[:-2])
    white, black = stack[-2].astype(int), stack[-1].astype(int)
    ys, xs = rng.integers(0, CAM_H, 3000), rng.integers(0, CAM_W, 3000)
    for x, y in zip(xs, ys):
        error, pix = gc.getProjPixel(images, int(x), int(y))
        lit = abs(white[y, x] - black[y, x]) > 40
        assert corr.mask[y, x] == (lit and not error), (x, y)
        if corr.mask[y, x]:
            assert (corr.u[y, x], corr.v[y, x]) == tuple(pix), (x, y)
    assert np.isnan(corr.u[~corr.mask]).all() and (corr.quality[~corr.mask] == 0).all()


def test_decode_opencv_graycode_whole_pixel_accuracy_without_noise():
    pw, ph = 640, 400
    frames, _ = generate_opencv_graycode(pw, ph)
    u, v = synthetic_map(CAM_W, CAM_H, pw, ph)
    corr = decode_opencv_graycode(render(frames, u, v, np.random.default_rng(0), noise=0.0), pw, ph)
    # Where the finest bits change between neighbouring projector pixels, sampling lands
    # on a transition often enough that OpenCV's |pattern - inverse| >= 5 rule drops ~4 %.
    assert corr.mask.mean() > 0.93
    m = corr.mask
    # Whole pixels: the decoded pixel is the one whose footprint holds the true (u, v).
    assert np.mean(np.abs(corr.u[m] - np.rint(u[m])) <= 1) > 0.995
    assert 0.2 < rms_error(corr, u, v) < 0.6  # ~ quantisation to whole pixels (0.41 rms)


def test_decode_rejects_wrong_stack():
    frames, _ = generate_opencv_graycode(64, 32)
    with pytest.raises(DecodeError, match="frames"):
        decode_opencv_graycode(frames[:-1], 64, 32)
    with pytest.raises(DecodeError, match="height, width"):
        decode_opencv_graycode(frames[:, 0], 64, 32)


# ----------------------------------------------------------------------------- scanrig set

@pytest.fixture(scope="module")
def scanrig_case():
    ps = PatternSet(width=640, height=400, period_px=16, phase_steps=4)
    frames, _ = generate(ps)
    u, v = synthetic_map(CAM_W, CAM_H, ps.width, ps.height)
    return ps, frames, u, v


def test_decode_scanrig_without_noise_is_subpixel(scanrig_case):
    ps, frames, u, v = scanrig_case
    corr = decode(render(frames, u, v, np.random.default_rng(0), noise=0.0), ps)
    assert corr.mask.mean() > 0.99
    err = rms_error(corr, u, v)
    assert err < 0.1, err
    # No period-count (unwrapping) errors survive at codeword boundaries.
    assert np.abs(corr.u[corr.mask] - u[corr.mask]).max() < 0.5


def test_decode_scanrig_with_realistic_noise(scanrig_case):
    ps, frames, u, v = scanrig_case
    rng = np.random.default_rng(2)
    albedo = cv2.resize(rng.uniform(0.25, 1.0, (CAM_H // 16, CAM_W // 16)).astype(np.float32),
                        (CAM_W, CAM_H), interpolation=cv2.INTER_CUBIC).clip(0.2, 1.0)
    shadow = np.zeros(u.shape, bool)
    shadow[40:100, 300:400] = True
    stack = render(frames, u, v, rng, noise=2.5, albedo=albedo, blur_px=0.8, shadow=shadow)
    corr = decode(stack, ps)
    assert not corr.mask[shadow].any()
    assert corr.mask[~shadow].mean() > 0.97
    err = rms_error(corr, u, v)
    assert err < 0.3, err
    assert np.mean(np.abs(corr.u[corr.mask] - u[corr.mask]) > 2.0) < 1e-3  # gross errors
    assert (corr.quality[corr.mask] > 15).all()


def naive_column_unwrap(stack: np.ndarray, ps: PatternSet) -> np.ndarray:
    """u from the wrapped phase plus the plain Gray period count k1, with no correction."""
    lay = ps.layout()
    frames = stack.astype(np.float64)
    k1 = np.zeros(stack.shape[1:], np.int64)
    bit = np.zeros(stack.shape[1:], bool)
    for p, q in lay.col.gray:
        bit ^= frames[p] > frames[q]
        k1 = 2 * k1 + bit
    delta = 2 * np.pi * np.arange(ps.phase_steps) / ps.phase_steps
    shifted = frames[list(lay.col.phase)]
    phi = np.arctan2(np.tensordot(np.sin(delta), shifted, 1),
                     np.tensordot(np.cos(delta), shifted, 1)) % (2 * np.pi)
    return (phi / (2 * np.pi) + k1) * ps.period_px - 0.5


@pytest.mark.parametrize("complementary", [True, False])
def test_boundary_period_errors_are_repaired(scanrig_case, complementary):
    """Plain Gray unwrapping is off by a whole period along the codeword boundaries of a
    defocused, noisy view; the complementary bit (or, without it, the median fallback)
    leaves no such error."""
    ps, frames, u, v = scanrig_case
    if not complementary:
        ps = PatternSet(width=ps.width, height=ps.height, period_px=ps.period_px,
                        complementary=False)
        frames, _ = generate(ps)
    stack = render(frames, u, v, np.random.default_rng(3), noise=2.0, blur_px=1.5)
    naive_gross = np.abs(naive_column_unwrap(stack, ps) - u) > ps.period_px / 2
    assert naive_gross.mean() > 1e-3  # the problem is real in this view
    corr = decode(stack, ps)
    assert corr.mask.mean() > 0.99
    assert np.abs(corr.u - u)[corr.mask].max() < 0.5
    assert rms_error(corr, u, v) < 0.15


def test_correspondence_and_stack_roundtrip(tmp_path, scanrig_case):
    ps, frames, u, v = scanrig_case
    stack = render(frames, u, v, np.random.default_rng(4), noise=1.0)
    save_stack(tmp_path / "stack", stack, ps, {"exposure_ms": 20.0, "turntable_deg": 30.0})
    loaded = load_stack(tmp_path / "stack")
    assert loaded.patterns == ps and loaded.meta["turntable_deg"] == 30.0
    assert np.array_equal(loaded.frames, stack) and loaded.layout_name == "scanrig"
    corr = decode(loaded.frames, loaded.patterns)
    corr.save(tmp_path / "corr.npz")
    back = Correspondence.load(tmp_path / "corr.npz")
    assert np.array_equal(back.mask, corr.mask) and back.proj_size == (640, 400)
    assert np.array_equal(back.u[back.mask], corr.u[corr.mask])
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(DecodeError, match="junk.npz"):
        Correspondence.load(tmp_path / "junk.npz")
    paths = save_previews(corr, tmp_path / "preview")
    mask_png = cv2.imread(str(paths["mask"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(mask_png > 0, corr.mask)
    assert cv2.imread(str(paths["u"])).shape == (CAM_H, CAM_W, 3)


def test_stack_16_bit_and_opencv_layout(tmp_path):
    frames, _ = generate_opencv_graycode(64, 32)
    stack16 = frames.astype(np.uint16) * 257
    save_stack(tmp_path, stack16, OpenCVGrayCodeSet(width=64, height=32))
    loaded = load_stack(tmp_path)
    assert loaded.frames.dtype == np.uint16 and loaded.layout_name == "opencv-graycode"
    corr = decode_opencv_graycode(loaded.frames, 64, 32, white_thresh=5 * 257, black_thresh=40 * 257)
    assert corr.mask.all()
    assert np.array_equal(corr.u, np.broadcast_to(np.arange(64, dtype=np.float32), (32, 64)))


def test_stack_errors_name_the_problem(tmp_path):
    frames, _ = generate_opencv_graycode(64, 32)
    with pytest.raises(StackError, match="do not fit"):
        save_stack(tmp_path, frames[:-1], OpenCVGrayCodeSet(width=64, height=32))
    save_stack(tmp_path, frames, OpenCVGrayCodeSet(width=64, height=32))
    (tmp_path / "003_col_gray01_inv.png").unlink()
    with pytest.raises(StackError, match="003_col_gray01_inv.png"):
        load_stack(tmp_path)
    (tmp_path / "stack.json").write_text("{}")
    with pytest.raises(StackError, match="not a scanrig.stack/v1"):
        load_stack(tmp_path)


# ----------------------------------------------------------------------------- renderer

@pytest.fixture(scope="module")
def sim_sphere():
    """A 70 mm sphere on the table seen by the default head at half resolution (camera
    960x540, projector 640x400), about 495 mm away."""
    o3d = pytest.importorskip("open3d")
    from rig.head import HeadGeometry
    from sim.render import cast_view
    from sim.scene import Scene

    head = HeadGeometry.default().scaled(0.5)
    mesh = o3d.geometry.TriangleMesh.create_sphere(70.0, resolution=120)
    mesh.translate([0.0, 0.0, 100.0])
    return head, cast_view(Scene.from_open3d(mesh, constant_albedo=0.7), head, 20.0, 15.0)


@pytest.mark.parametrize("noise, bound", [(False, 0.1), (True, 0.3)])
def test_decode_on_the_renderer_recovers_ground_truth(sim_sphere, noise, bound):
    from sim.render import RenderSettings, render

    head, view = sim_sphere
    ps = PatternSet(width=head.projector.width, height=head.projector.height)
    frames, _ = generate(ps)
    rng = np.random.default_rng(5)
    stack = np.stack([render(view, f, RenderSettings(noise=noise), rng) for f in frames])
    corr = decode(stack, ps)
    assert not (corr.mask & ~view.mask).any()  # nothing decoded where the projector is not seen
    assert corr.mask[view.mask].mean() > 0.97
    truth = view.proj_uv
    e = np.hypot(corr.u - truth[..., 0], corr.v - truth[..., 1])[corr.mask]
    rms = float(np.sqrt(np.mean(e ** 2)))
    assert rms < bound, rms
    assert e.max() < 1.0  # no period-count error anywhere


def test_decode_capture_scales_thresholds_to_the_bit_depth(tmp_path, scanrig_case):
    from reconstruction.decode import decode_capture
    from reconstruction.stack import CaptureStack

    ps, frames, u, v = scanrig_case
    stack8 = render(frames, u, v, np.random.default_rng(7), noise=1.0)
    # A 12-bit camera delivering uint16 frames.
    stack12 = (stack8.astype(np.uint16) * 16)
    ref = decode(stack8, ps)
    corr = decode_capture(CaptureStack(stack12, ps, {"bit_depth": 12}))
    assert abs(corr.mask.mean() - ref.mask.mean()) < 0.01
    assert rms_error(corr, u, v) < 0.1
    ocv, _ = generate_opencv_graycode(64, 32)
    corr = decode_capture(CaptureStack(ocv, OpenCVGrayCodeSet(width=64, height=32)))
    assert corr.mask.all() and corr.proj_size == (64, 32)
    with pytest.raises(DecodeError, match="bit_depth"):
        decode_capture(CaptureStack(ocv.astype(np.float32), OpenCVGrayCodeSet(width=64, height=32)))
