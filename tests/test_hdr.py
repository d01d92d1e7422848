"""HDR structured light: weight maps and exposure fusion, in closed form and in the simulator.

The simulated scene is a plane of eight albedo stripes from 0.05 to 1 facing the head, the
camera exposed so that albedo 0.05 reaches about a fifth of full scale: albedo above about
0.3 saturates under full light. Ground truth is the renderer's per-pixel projector (u, v) and
camera-frame hit points.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reconstruction.acquisition import acquire_view, decode_view, reconstruct_view
from reconstruction.decode import Correspondence
from reconstruction.hdr import (HDRError, WeightMap, apply_weights, full_light_signal,
                                fuse_exposures, splat_max, weight_at_camera,
                                weights_from_signal)
from reconstruction.patterns import PatternSet
from reconstruction.response import ProjectorResponse
from rig.config import HeadConfig, RigDescription, SimCameraConfig, SimSceneConfig
from rig.rig import Rig
from sim.render import OBJECT

from sim.targets import stripe_plane


@pytest.fixture(scope="module")
def stripes_ply(tmp_path_factory):
    path = tmp_path_factory.mktemp("hdr") / "stripes.ply"
    stripe_plane(path)
    return str(path)


def stripe_rig(ply: str, noise: bool = True) -> Rig:
    return Rig.from_description(RigDescription(
        head=HeadConfig(resolution_scale=0.25),
        camera=SimCameraConfig(driver="sim", exposure_ms=50.0),
        sim=SimSceneConfig(mesh=ply, noise=noise)))


def score(stack, world) -> dict:
    """Decoded fraction of lit object pixels, projector (u, v) error and depth error."""
    view = world.view()
    lit = view.mask & (view.surface == OBJECT)
    corr = decode_view(stack)
    m = corr.mask & lit
    err = np.hypot(corr.u - view.proj_uv[..., 0], corr.v - view.proj_uv[..., 1])[m]
    cloud = reconstruct_view(stack, world.head, normals_knn=None)
    on = lit[cloud.pixels[:, 1], cloud.pixels[:, 0]]
    truth = view.points_camera[cloud.pixels[on, 1], cloud.pixels[on, 0]]
    d = np.linalg.norm(cloud.points[on] - truth, axis=1)
    return {"fraction": m.sum() / lit.sum(), "uv_rms": float(np.sqrt(np.mean(err ** 2))),
            "depth_rms": float(np.sqrt(np.mean(d ** 2))), "depth_max": float(d.max()),
            "points_fraction": on.sum() / lit.sum(), "lit": lit, "corr": corr}


# -- closed form -------------------------------------------------------------------------


def test_full_light_signal_takes_the_brightest_unsaturated_frame():
    black = np.full((1, 4), 10.0)
    truth = np.array([[100.0, 400.0, 1500.0, 9000.0]])   # signal above black at full light
    levels = (0.25, 0.0625)
    sat = 250.0
    white = np.minimum(black + truth, 255)
    uniform = np.stack([np.minimum(black + level * truth, 255) for level in levels])
    signal, unbounded = full_light_signal(white, black, uniform, levels, sat)
    assert np.allclose(signal[0, :3], truth[0, :3])
    # 9000 saturates even at 1/16: the lower bound (sat - black) * 16.
    assert unbounded.tolist() == [[False, False, False, True]]
    assert signal[0, 3] == pytest.approx((sat - 10.0) * 16)
    with pytest.raises(HDRError, match="levels"):
        full_light_signal(white, black, uniform, (0.25, 1.5), sat)


def identity_correspondence(h: int, w: int, mask: np.ndarray | None = None) -> Correspondence:
    v, u = np.mgrid[:h, :w].astype(np.float32)
    mask = np.ones((h, w), bool) if mask is None else mask
    return Correspondence(np.where(mask, u, np.nan), np.where(mask, v, np.nan), mask,
                          mask.astype(np.float32), (w, h))


def test_weights_bring_each_surface_to_the_target_and_fill_only_small_holes():
    h, w = 40, 80
    signal = np.full((h, w), 100.0, np.float32)
    signal[:, 30:] = 800.0                                   # a bright half
    mask = np.ones((h, w), bool)
    mask[10:12, 5:7] = False                                 # a small hole in the dark half
    mask[:, 50:] = False                                     # a region no camera pixel sees
    corr = identity_correspondence(h, w, mask)
    sig_p, hit = splat_max(corr, signal)
    assert hit[10, 5] and not hit[20, 55]                    # 4-neighbour splat fills 1-px gaps
    wmap = weights_from_signal(sig_p, hit, target=200.0, w_min=0.1, fill_px=3, spread_px=2,
                               blur_sigma_px=1.0)
    assert wmap.dtype == np.float32 and wmap.shape == (h, w)
    assert np.allclose(wmap[:, :22], 1.0)                    # target above the dark signal
    assert np.allclose(wmap[:, 33:45], 0.25, atol=1e-6)      # 200 / 800
    # Brightest neighbour wins within spread_px: the blur's tail from the dark side adds at
    # most a couple of percent on the bright edge, well inside the target's headroom.
    assert wmap[:, 30:33].max() <= 0.25 * 1.02
    # Unseen projector pixels beyond the fill radius get full light.
    assert np.allclose(wmap[:, 62:], 1.0, atol=1e-3)
    # At w_min where the target cannot be reached.
    assert weights_from_signal(np.full((4, 4), 1e5, np.float32), np.ones((4, 4), bool), 200.0,
                               w_min=0.05, spread_px=0, blur_sigma_px=0).min() == pytest.approx(0.05)
    at_cam = weight_at_camera(corr, wmap)
    assert np.isnan(at_cam[~mask]).all() and at_cam[5, 40] == pytest.approx(0.25)


def test_weighted_patterns_are_linear_light_through_the_response():
    frames = np.stack([np.full((4, 4), 255, np.uint8), np.arange(16, dtype=np.uint8).reshape(4, 4) * 16])
    weights = np.full((4, 4), 0.3, np.float32)
    linear = apply_weights(frames, weights)
    assert np.array_equal(linear, np.rint(frames * np.float32(0.3)).astype(np.uint8))
    gamma = ProjectorResponse(np.linspace(0, 1, 5), np.linspace(0, 1, 5) ** 2.2, 2.2, model="gamma")
    shown = apply_weights(frames, weights, gamma)
    emitted = gamma(shown / 255.0)
    assert np.allclose(emitted, frames * 0.3 / 255.0, atol=0.01)
    with pytest.raises(HDRError, match="weight map"):
        apply_weights(frames, np.ones((3, 4), np.float32))


def test_fusion_recovers_radiance_beyond_the_longest_exposures_range():
    rng = np.random.default_rng(1)
    radiance = rng.uniform(0.0, 60.0, (5, 30, 40))          # DN per ms, 5 frames
    exposures = [16.0, 4.0, 1.0]
    stacks = [np.clip(np.rint(radiance * t), 0, 255).astype(np.uint8) for t in exposures]
    for mode in ("longest", "weighted"):
        fused, valid, chosen = fuse_exposures(stacks, exposures, 250.0, mode)
        assert valid.all()
        expected = radiance * 16.0
        if mode == "longest":
            # Each pixel from its longest unsaturated exposure: rounding error times the ratio.
            bound = 0.5 * 16.0 / np.array(exposures)[chosen]
        else:
            # Summed values over summed times: the rounding errors add up over the exposures.
            unsat = np.stack([s.max(axis=0) < 250.0 for s in stacks])
            total = (unsat * np.array(exposures)[:, None, None]).sum(axis=0)
            bound = 0.5 * unsat.sum(axis=0) * 16.0 / total
        assert np.all(np.abs(fused - expected) <= bound[None] + 1e-3)
        assert (chosen[np.max(radiance, axis=0) * 16 < 250] == 0).all()
    with pytest.raises(HDRError, match="fusion mode"):
        fuse_exposures(stacks, exposures, 250.0, "median")


def test_weight_map_file_round_trip(tmp_path):
    wm = WeightMap(np.linspace(0.1, 1, 12, dtype=np.float32).reshape(3, 4), 204.0, 1 / 32, 2, 4, [0.01, 0.0])
    wm.save(tmp_path / "w.npz")
    back = WeightMap.load(tmp_path / "w.npz")
    assert np.array_equal(back.weights, wm.weights) and back.saturated_fraction == [0.01, 0.0]
    (tmp_path / "bad.npz").write_text("no")
    with pytest.raises(HDRError, match="bad.npz"):
        WeightMap.load(tmp_path / "bad.npz")


# -- in the simulator --------------------------------------------------------------------


def test_weight_maps_recover_a_scene_beyond_the_cameras_range(stripes_ply, tmp_path):
    with stripe_rig(stripes_ply) as rig:
        world = rig.camera.world
        w, h = rig.projector.resolution
        ps = PatternSet(width=w, height=h)
        n = ps.layout().n_frames
        plain = score(acquire_view(rig, ps), world)
        stack = acquire_view(rig, ps, tmp_path / "weights", hdr="weights")
        weighted = score(stack, world)
    # Without HDR everything brighter than about albedo 0.3 saturates and is rejected.
    assert 0.2 < plain["fraction"] < 0.6
    assert weighted["fraction"] >= 0.98
    assert weighted["points_fraction"] >= 0.98
    assert weighted["uv_rms"] < 0.1
    assert weighted["depth_rms"] < 0.35 and weighted["depth_max"] < 2.0
    hdr = stack.meta["hdr"]
    # The normal stack, two uniform levels and at least one weighted-white check on top.
    assert hdr["frames_total"] == 2 * n + 2 + hdr["iterations"]
    assert hdr["saturated_fraction"][-1] < 0.002
    # Albedo 1 at four times full scale needs about a fifth of the light.
    assert 0.15 < hdr["weight_min"] < 0.3
    wm = WeightMap.load(tmp_path / "weights" / "hdr_weights.npz")
    assert wm.weights.shape == (h, w)
    assert (tmp_path / "weights" / "hdr_probe" / "stack.json").is_file()


def test_multi_exposure_fusion_recovers_the_scene_at_three_times_the_frames(stripes_ply, tmp_path):
    with stripe_rig(stripes_ply) as rig:
        world = rig.camera.world
        w, h = rig.projector.resolution
        ps = PatternSet(width=w, height=h)
        n = ps.layout().n_frames
        stack = acquire_view(rig, ps, tmp_path / "exp", hdr="exposures", fusion="weighted")
        assert rig.camera.exposure_ms == 50.0                 # restored
    fused = score(stack, world)
    assert fused["fraction"] >= 0.98 and fused["uv_rms"] < 0.1
    assert stack.meta["hdr"]["frames_total"] == 3 * n
    assert stack.frames.dtype == np.uint16 and stack.frames.max() > 255
    assert all((tmp_path / "exp" / f"exposure_{k:02d}" / "stack.json").is_file() for k in range(3))


def test_weights_are_applied_in_linear_light_on_a_gamma_projector(stripes_ply):
    gamma = ProjectorResponse(np.linspace(0, 1, 5), np.linspace(0, 1, 5) ** 2.2, 2.2, model="gamma")
    with stripe_rig(stripes_ply, noise=False) as rig:
        world = rig.camera.world
        world.settings = dataclasses.replace(world.settings, gamma=2.2)
        w, h = rig.projector.resolution
        ps = PatternSet(width=w, height=h)
        stack = acquire_view(rig, ps, hdr="weights", response=gamma)
        result = score(stack, world)
        view = world.view()
        bright = result["lit"] & (view.albedo > 0.95)
        white = stack.frames[ps.layout().white].astype(float)
        target = stack.meta["hdr"]["target_dn"]
        assert abs(np.median(white[bright]) - target) < 0.08 * target
        # In linear light the first weight map is right: nothing saturates under it (with the
        # weights sent as plain input levels a quarter of the surface would, and the map
        # would need refining).
        assert stack.meta["hdr"]["saturated_fraction"][0] < 0.002
    assert result["fraction"] >= 0.98 and result["uv_rms"] < 0.1
