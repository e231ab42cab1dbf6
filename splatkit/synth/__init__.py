"""Procedural change-detection scenes with exact ground truth, written in PASLCD's layout.

Scenes are built from trimesh primitives (:mod:`.shapes`) with solid procedural textures
(:mod:`.textures`), laid out with changes (:mod:`.scene`), lit (:mod:`.lighting`: random set-ups and the
harsh relighting), photographed along random trajectories (:mod:`.capture`) with an Open3D ray tracer
(:mod:`.render`) and written by :mod:`.generate`.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> submodule that defines it; loaded on first use, so a submodule such as
#: :mod:`.lighting` can be imported without the ray tracer and the scene builders.
_EXPORTS = {
    "SUITES": "generate", "change_mask": "generate", "generate_scene": "generate", "generate_suite": "generate",
    "rebuild_scene": "generate", "random_lighting": "lighting", "PASLCD_SCENES": "scene", "build_scene": "scene",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'splatkit.synth' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
