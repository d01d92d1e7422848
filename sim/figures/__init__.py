"""Procedural articulated figures with ground truth (mesh, skeleton, skin weights).

>>> from sim.figures import make_figure, list_bodies, sample_cloud
>>> fig = make_figure("humanoid", "hand_on_hip", resolution_mm=2.0)
>>> points, normals = sample_cloud(fig, 20000, noise_mm=0.2, missing_fraction=0.1)
"""
from sim.figures.errors import FigureError
from sim.figures.figure import Figure, list_bodies, make_figure
from sim.figures.sampling import sample_cloud

__all__ = ["Figure", "FigureError", "list_bodies", "make_figure", "sample_cloud"]
