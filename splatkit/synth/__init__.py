"""Procedural change-detection scenes with exact ground truth, written in PASLCD's layout.

Scenes are built from trimesh primitives (:mod:`.shapes`) with solid procedural textures
(:mod:`.textures`), laid out with changes (:mod:`.scene`), photographed along random trajectories
(:mod:`.capture`) with an Open3D ray tracer (:mod:`.render`) and written by :mod:`.generate`.
"""

from .generate import SUITES, change_mask, generate_scene, generate_suite, rebuild_scene
from .lighting import random_lighting
from .scene import PASLCD_SCENES, build_scene

__all__ = [
    "SUITES",
    "PASLCD_SCENES",
    "build_scene",
    "change_mask",
    "generate_scene",
    "generate_suite",
    "random_lighting",
    "rebuild_scene",
]
