"""Geometry of the scan head: camera and projector models and where the arm puts them.

Frames
------
- World = marker-field frame = turntable frame: origin at the turntable centre, z up, table
  top at z = 0, millimetres. It turns with the turntable.
- Lab frame: fixed to the rig's base; it coincides with the world frame at turntable angle 0.
  The arm moves the head in the lab's x–z half-plane (x > 0) on a sphere of radius
  `radius_mm` around the point (0, 0, `centre_height_mm`), looking at that point.
- Camera and projector frames: OpenCV's (x right, y down, z along the optical axis).

A turntable angle α rotates the table (and everything on it) by +α about z in the lab, so in
the world frame the head sits at azimuth −α.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PinholeModel:
    """OpenCV pinhole model with OpenCV distortion (k1, k2, p1, p2, k3); pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def scaled(self, s: float) -> "PinholeModel":
        """The same optics sampled at `s` times the resolution (for fast tests)."""
        w, h = int(round(self.width * s)), int(round(self.height * s))
        # Pixel centres: OpenCV puts pixel i's centre at coordinate i.
        return PinholeModel(w, h, self.fx * s, self.fy * s,
                            (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5, self.dist)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """4×4 camera-to-world transform of an OpenCV camera at `eye` looking at `target`."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, eye
    return T


def rot_z(angle_rad: float) -> np.ndarray:
    """4×4 rotation about the world z axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


@dataclass(frozen=True)
class HeadGeometry:
    """Camera, projector and their mounting on the arm.

    Attributes
    ----------
    camera, projector : PinholeModel
    proj_from_cam : (4, 4) ndarray
        Rigid transform taking camera-frame points (mm) to projector-frame points.
    radius_mm : float
        Distance from the sphere centre to the camera's centre of projection.
    centre_height_mm : float
        Height of the sphere centre above the table top.
    """

    camera: PinholeModel
    projector: PinholeModel
    proj_from_cam: np.ndarray = field(repr=False)
    radius_mm: float = 500.0
    centre_height_mm: float = 150.0

    @staticmethod
    def default(baseline_mm: float = 150.0, radius_mm: float = 500.0,
                centre_height_mm: float = 150.0) -> "HeadGeometry":
        """The simulator's standard head: a 1920×1080 camera and a 1280×800 projector
        mounted `baseline_mm` to the camera's right, both aimed at the sphere centre."""
        camera = PinholeModel(1920, 1080, 1500.0, 1500.0, 959.5, 539.5)
        projector = PinholeModel(1280, 800, 1100.0, 1100.0, 639.5, 399.5)
        # Build both poses in a frame where the camera looks at the centre from distance r.
        centre = np.zeros(3)
        cam_eye = np.array([radius_mm, 0.0, 0.0])
        cam = look_at(cam_eye, centre)
        proj = look_at(cam_eye + baseline_mm * cam[:3, 0], centre)
        proj_from_cam = np.linalg.inv(proj) @ cam
        return HeadGeometry(camera, projector, proj_from_cam, radius_mm, centre_height_mm)

    def scaled(self, s: float) -> "HeadGeometry":
        """Camera and projector at `s` times their resolution, same mounting."""
        return HeadGeometry(self.camera.scaled(s), self.projector.scaled(s), self.proj_from_cam,
                            self.radius_mm, self.centre_height_mm)

    def world_from_camera(self, turntable_deg: float, elevation_deg: float) -> np.ndarray:
        """4×4 camera-to-world transform for the given axis positions (degrees)."""
        el = math.radians(elevation_deg)
        centre = np.array([0.0, 0.0, self.centre_height_mm])
        eye = centre + self.radius_mm * np.array([math.cos(el), 0.0, math.sin(el)])
        lab_from_cam = look_at(eye, centre)
        return rot_z(-math.radians(turntable_deg)) @ lab_from_cam

    def world_from_projector(self, turntable_deg: float, elevation_deg: float) -> np.ndarray:
        """4×4 projector-to-world transform for the given axis positions (degrees)."""
        return self.world_from_camera(turntable_deg, elevation_deg) @ np.linalg.inv(self.proj_from_cam)
