"""Hand-eye calibration of the rig: what the encoders' nominal camera pose misses.

The encoders give the camera pose through the nominal head geometry
(`rig.head.HeadGeometry.world_from_camera`): right only as far as the head is mounted as
designed and the turntable's zero lies where the marker field's x axis does. Views that see
the marker field have their true pose, so the two fixed errors can be estimated from them,

    world_from_camera = Z · world_from_nominal_camera · X,

with Z the marker-field frame from the encoders' world (table zero, centre) and X the real
camera from the nominal one (mounting). This is the robot-world/hand-eye problem AX = ZB,
solved by OpenCV's `calibrateRobotWorldHandEye` (Shah's method); views where the field is not
seen then take ``Z · T · X`` instead of the nominal pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from reconstruction.errors import ReconstructionError


class HandEyeError(ReconstructionError, ValueError):
    """Too few or degenerate views for a hand-eye calibration."""


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass(frozen=True)
class HandEye:
    """The two fixed corrections of the encoder poses (see the module docstring).

    Attributes
    ----------
    world_from_encoder_world : (4, 4) float ndarray  (Z)
    nominal_from_camera : (4, 4) float ndarray  (X)
    rms_rotation_deg, rms_translation_mm : float
        Residual of the corrected encoder poses against the marker poses used, camera centre.
    n_views : int
    """

    world_from_encoder_world: np.ndarray
    nominal_from_camera: np.ndarray
    rms_rotation_deg: float
    rms_translation_mm: float
    n_views: int

    def apply(self, world_from_nominal_camera: np.ndarray) -> np.ndarray:
        """The corrected camera-to-world pose of an encoder pose (4×4)."""
        return self.world_from_encoder_world @ np.asarray(world_from_nominal_camera, float) @ self.nominal_from_camera

    def to_json(self) -> dict:
        return {"world_from_encoder_world": self.world_from_encoder_world.tolist(),
                "nominal_from_camera": self.nominal_from_camera.tolist(),
                "rms_rotation_deg": self.rms_rotation_deg, "rms_translation_mm": self.rms_translation_mm,
                "n_views": self.n_views}


def calibrate_hand_eye(encoder_poses: list[np.ndarray], marker_poses: list[np.ndarray]) -> HandEye:
    """Estimate Z and X from views posed both ways.

    Parameters
    ----------
    encoder_poses : list of (4, 4)
        world_from_camera of each view from the encoders and the nominal head.
    marker_poses : list of (4, 4)
        world_from_camera of the same views from the marker field.

    Raises
    ------
    HandEyeError
        Fewer than 3 views, or views whose rotations do not span two axes (the problem is
        then underdetermined).
    """
    if len(encoder_poses) != len(marker_poses):
        raise HandEyeError(f"hand-eye: {len(encoder_poses)} encoder poses but {len(marker_poses)} marker poses")
    if len(marker_poses) < 3:
        raise HandEyeError(f"hand-eye: needs at least 3 views seen by the marker field, got {len(marker_poses)}")
    enc = [np.asarray(T, float) for T in encoder_poses]
    mk = [np.asarray(T, float) for T in marker_poses]
    # Relative rotations must turn about more than one axis (turntable and arm both move).
    axes = []
    for T in enc[1:]:
        rvec, _ = cv2.Rodrigues(T[:3, :3] @ enc[0][:3, :3].T)
        if np.linalg.norm(rvec) > np.radians(2.0):
            axes.append(rvec.ravel() / np.linalg.norm(rvec))
    if len(axes) < 2 or np.linalg.matrix_rank(np.array(axes), tol=np.sin(np.radians(2.0))) < 2:
        raise HandEyeError("hand-eye: the views' rotations do not span two axes (move both the "
                           "turntable and the arm between views seen by the field)")
    # OpenCV solves cTw · wTb = cTg · gTb: c the real camera, w the marker field, b the
    # encoders' world, g the nominal camera. So wTb is Z, and X = gTc is the inverse of cTg.
    cam_from_world = [_inv(T) for T in mk]
    nominal_from_encworld = [_inv(T) for T in enc]
    R_wb, t_wb, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3] for T in cam_from_world], [T[:3, 3].reshape(3, 1) for T in cam_from_world],
        [T[:3, :3] for T in nominal_from_encworld], [T[:3, 3].reshape(3, 1) for T in nominal_from_encworld])
    Z = np.eye(4)
    Z[:3, :3], Z[:3, 3] = R_wb, np.ravel(t_wb)
    cam_from_nominal = np.eye(4)
    cam_from_nominal[:3, :3], cam_from_nominal[:3, 3] = R_cg, np.ravel(t_cg)
    X = _inv(cam_from_nominal)
    rot, tr = [], []
    for Te, Tm in zip(enc, mk):
        T = Z @ Te @ X
        rot.append(_angle_deg(T[:3, :3].T @ Tm[:3, :3]))
        tr.append(np.linalg.norm(T[:3, 3] - Tm[:3, 3]))
    rms_r, rms_t = float(np.sqrt(np.mean(np.square(rot)))), float(np.sqrt(np.mean(np.square(tr))))
    return HandEye(Z, X, rms_r, rms_t, len(mk))
