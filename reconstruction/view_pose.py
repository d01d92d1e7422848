"""Where the camera was for one view: the marker-field pose, or the encoders' when the field
is not seen.

A `PoseSource` turns a captured stack and the rig's encoder positions into a `ViewPose`:
``world_from_camera`` (camera → world = marker-field frame, mm) and which source gave it.
`encoder_pose_source` uses the head's nominal mounting on the arm
(`rig.head.HeadGeometry.world_from_camera`); `marker_pose_source` estimates the pose from the
coded marker field seen in the white frame (`reconstruction.markers.estimate_pose`) and falls
back on another source (normally the encoders) where the field is not seen, recording why.
The merge (`reconstruction.merge`) weights each view's pose prior by its source.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from reconstruction.errors import ReconstructionError
from reconstruction.stack import CaptureStack
from rig.head import HeadGeometry

POSE_SOURCES = ("markers", "encoders")


@dataclass
class ViewPose:
    """Pose of one view's camera in the world (marker-field) frame.

    Attributes
    ----------
    world_from_camera : (4, 4) float64
        Camera-to-world rigid transform, mm.
    source : {"markers", "encoders"}
    marker : dict or None
        For "markers": ``rms_px``, ``n_markers``, ``rotation_std_deg`` (about world x, y, z),
        ``translation_std_mm`` (camera centre x, y, z) and ``covariance`` (6x6, rotation about
        world x, y, z in rad then camera centre in mm), as `reconstruction.markers.MarkerPose`.
    note : str or None
        Why the marker field was not used (the `MarkerError` message), when it was tried.
    """

    world_from_camera: np.ndarray
    source: str
    marker: dict[str, float] | None = None
    note: str | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.world_from_camera, np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ReconstructionError(f"ViewPose: world_from_camera must be a 4x4 rigid transform, "
                                      f"got shape {T.shape}")
        if self.source not in POSE_SOURCES:
            raise ReconstructionError(f"ViewPose: source {self.source!r} is not one of {POSE_SOURCES}")
        self.world_from_camera = T

    def to_json(self) -> dict[str, Any]:
        return {"world_from_camera": self.world_from_camera.tolist(), "source": self.source,
                "marker": self.marker, "note": self.note}

    @staticmethod
    def from_json(doc: dict[str, Any], where: str = "pose") -> "ViewPose":
        try:
            return ViewPose(np.asarray(doc["world_from_camera"], np.float64), str(doc["source"]),
                            doc.get("marker"), doc.get("note"))
        except (KeyError, TypeError, ValueError) as e:
            raise ReconstructionError(f"{where}: not a view pose: {e}") from None


#: ``source(stack, positions_deg) -> ViewPose``; positions as ``Rig.positions()`` gives them.
PoseSource = Callable[[CaptureStack, dict[str, float]], ViewPose]


def encoder_pose_source(head: HeadGeometry) -> PoseSource:
    """Poses from the encoder positions and the head's mounting on the arm."""

    def pose(stack: CaptureStack, positions_deg: dict[str, float]) -> ViewPose:
        try:
            tt, el = float(positions_deg["turntable"]), float(positions_deg["elevation"])
        except (KeyError, TypeError, ValueError):
            raise ReconstructionError(f"encoder pose: positions {positions_deg!r} lack "
                                      "'turntable' and 'elevation' degrees") from None
        return ViewPose(head.world_from_camera(tt, el), "encoders")

    return pose


def default_pose_source(description: Any, models: Any) -> PoseSource:
    """The marker field of `description` (its ``[markers]``) seen by the camera of `models`
    (`reconstruction.acquisition.head_models`), falling back on the encoders with the head of
    `description`."""
    from reconstruction.acquisition import head_models

    camera = head_models(models)[0]
    return marker_pose_source(camera, description.markers.field(),
                              encoder_pose_source(description.head.geometry()))


def marker_pose_source(camera: Any, field: Any, fallback: PoseSource) -> PoseSource:
    """Poses from the coded marker field in the stack's white frame, else from `fallback`.

    Parameters
    ----------
    camera : rig.head.PinholeModel
        The camera model the stack was taken with.
    field : rig.markers.MarkerField
        The marker field printed on the table.
    fallback : PoseSource
        Used where the field is not seen (`MarkerError`); the error goes to ``note``.
    """
    from reconstruction.markers import MarkerError, estimate_pose

    def pose(stack: CaptureStack, positions_deg: dict[str, float]) -> ViewPose:
        white = stack.frames[stack.patterns.layout().white]
        try:
            est = estimate_pose(white, camera, field=field)
        except MarkerError as e:
            out = fallback(stack, positions_deg)
            out.note = f"marker field not used: {e}"
            return out
        return ViewPose(np.asarray(est.world_from_camera, np.float64), "markers",
                        {"rms_px": float(est.rms_px), "n_markers": int(est.n_markers),
                         "rotation_std_deg": np.asarray(est.rotation_std_deg, float).tolist(),
                         "translation_std_mm": np.asarray(est.translation_std_mm, float).tolist(),
                         "covariance": np.asarray(est.covariance, float).tolist()})

    return pose
