"""Projector response estimation and pattern pre-distortion, against closed-form gamma data."""
from __future__ import annotations

import numpy as np
import pytest

from reconstruction.response import ProjectorResponse, ResponseError, correct_pattern, estimate_response

GAMMA = 2.2


def _uniform_captures(levels: np.ndarray, gamma: float, rng: np.random.Generator,
                      shape=(60, 80), noise=1.0) -> np.ndarray:
    """A linear camera seeing a surface of varying albedo under ambient light + the projector."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    albedo = 120.0 + 100.0 * np.sin(xx / 13.0) * np.cos(yy / 17.0)  # 20..220 camera units
    ambient = 8.0 + 0.05 * xx
    light = (levels / 255.0) ** gamma
    img = ambient + albedo * light[:, None, None] + rng.normal(0.0, noise, (levels.size, *shape))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_gamma_recovered_from_noisy_uniform_levels():
    rng = np.random.default_rng(1)
    levels = np.arange(0, 256, 15)
    levels[-1] = 255
    resp = estimate_response(levels, _uniform_captures(levels, GAMMA, rng))
    assert resp.gamma == pytest.approx(GAMMA, abs=0.01)
    # The LUT itself follows the true curve to better than 0.5 % of full scale.
    assert np.max(np.abs(resp.output - resp.levels ** GAMMA)) < 5e-3


def test_corrected_pattern_emits_linear_light():
    rng = np.random.default_rng(2)
    levels = np.linspace(0, 255, 18).round()
    resp = estimate_response(levels, _uniform_captures(levels, GAMMA, rng))
    ramp = np.arange(256, dtype=np.uint8)[None, :]
    emitted = (correct_pattern(ramp, resp).astype(float) / 255.0) ** GAMMA
    # Without correction the ramp is off by up to 0.28 of full scale; with it, by what
    # 8-bit rounding and interpolating an 18-node LUT leave.
    assert np.max(np.abs((ramp / 255.0) ** GAMMA - ramp / 255.0)) > 0.25
    assert np.max(np.abs(emitted - ramp / 255.0)) < 0.008


def _phase_error(pattern_fn, steps=4, period=64.0, width=1024) -> float:
    """Peak phase error (rad) of N-step phase shifting through a gamma-2.2 projector."""
    x = np.arange(width, dtype=float)
    true_phase = 2 * np.pi * x / period
    shifts = 2 * np.pi * np.arange(steps) / steps
    ideal = 0.5 + 0.5 * np.cos(true_phase[None, :] + shifts[:, None])
    emitted = (pattern_fn(ideal) / 255.0) ** GAMMA
    phase = np.arctan2(-(emitted * np.sin(shifts)[:, None]).sum(0), (emitted * np.cos(shifts)[:, None]).sum(0))
    return float(np.max(np.abs(np.angle(np.exp(1j * (phase - true_phase))))))


def test_correction_removes_phase_shifting_ripple():
    # Three steps: the second harmonic that x**2.2 creates goes straight into the phase
    # (four steps cancel it and see only the far weaker third and fifth).
    steps = 3
    rng = np.random.default_rng(3)
    levels = np.linspace(0, 255, 18).round()
    resp = estimate_response(levels, _uniform_captures(levels, GAMMA, rng))
    plain = _phase_error(lambda p: np.round(255 * p).astype(np.uint8), steps)
    fixed = _phase_error(lambda p: correct_pattern(np.round(255 * p).astype(np.uint8), resp), steps)
    assert plain > 0.25         # the waviness an uncorrected projector gives
    assert fixed < 0.01         # what is left is 8-bit quantisation


def test_gamma_model_and_lut_model_agree():
    levels = np.linspace(0, 1, 11)
    resp = ProjectorResponse(levels, levels ** 1.8, 1.8, "gamma")
    lut = ProjectorResponse(levels, levels ** 1.8, 1.8, "lut")
    y = np.linspace(0, 1, 101)
    assert np.allclose(resp(resp.inverse(y)), y, atol=1e-12)
    assert np.allclose(lut(lut.inverse(y)), y, atol=1e-12)
    assert np.max(np.abs(resp.inverse(y) - lut.inverse(y))) < 0.06


def test_float_pattern_keeps_dtype():
    resp = ProjectorResponse(np.array([0.0, 1.0]), np.array([0.0, 1.0]), 1.0)
    img = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    out = correct_pattern(img, resp)
    assert out.dtype == np.float32 and np.allclose(out, img, atol=1e-6)


def test_bad_inputs_are_named():
    levels = np.array([0, 128, 255])
    with pytest.raises(ResponseError, match="3 levels but 2 captures"):
        estimate_response(levels, np.zeros((2, 4, 4), np.uint8))
    with pytest.raises(ResponseError, match="include 0 and max_level"):
        estimate_response(np.array([10, 128, 255]), np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(ResponseError, match="no pixel has contrast"):
        estimate_response(levels, np.full((3, 4, 4), 7, np.uint8))
    with pytest.raises(ResponseError, match="strictly increasing"):
        ProjectorResponse(np.array([0.0, 0.5, 1.0]), np.array([0.0, 0.6, 0.5]), 1.0)


def test_simulated_projector_gamma_is_recovered_and_linearised():
    """The renderer's projector has R(p) = black + (1 - black) p**gamma; uniform levels on
    the table, captured with sensor noise, give back its gamma, and corrected levels come
    out linear in the camera."""
    from rig.head import HeadGeometry
    from sim.render import RenderSettings, cast_view, render
    from sim.scene import Scene

    head = HeadGeometry.default().scaled(0.25)
    view = cast_view(Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32), table_radius_mm=400.0,
                                       table_albedo=0.7), head, 0.0, 35.0)
    settings = RenderSettings(gamma=GAMMA, bit_depth=12)
    rng = np.random.default_rng(5)
    pw, ph = head.projector.size
    levels = np.linspace(0, 255, 18).round()
    frames = np.stack([render(view, np.full((ph, pw), int(x), np.uint8), settings, rng) for x in levels])
    lit = view.mask
    resp = estimate_response(levels, frames[:, lit], saturation=settings.max_dn)
    assert resp.gamma == pytest.approx(GAMMA, abs=0.02)
    wanted = np.array([0.1, 0.25, 0.5, 0.75])
    inputs = correct_pattern(np.round(255 * wanted).astype(np.uint8), resp)
    seen = np.stack([render(view, np.full((ph, pw), int(x), np.uint8), settings, rng)[lit] for x in inputs])
    norm = (seen.mean(axis=1) - frames[0][lit].mean()) / (frames[-1][lit].mean() - frames[0][lit].mean())
    assert np.max(np.abs(norm - wanted)) < 0.01
