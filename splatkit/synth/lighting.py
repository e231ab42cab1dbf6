"""Lighting of the synthetic benchmark: random set-ups per scene, the harsh relighting, and how far two are apart.

Lighting is no part of an object's identity, so it never counts as change (:mod:`splatkit.synth.scene`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:
    from .scene import Scene

#: The lighting change of each instance of the synthetic suite: its reference capture's lighting against its
#: inference capture's (``scene.json`` ``lighting_change``). Instance_2 is PASLCD's different lighting,
#: Instance_3 the harsh relighting of ``splatkit synth --lighting harsh`` (:func:`harsh_lighting`).
LIGHTING_CHANGE = {"Instance_1": "none", "Instance_2": "mild", "Instance_3": "harsh"}


def _json_vector(d: dict, key: str, what: str) -> np.ndarray:
    """``d[key]`` as 3 finite floats, or :class:`InputError` naming the field."""
    try:
        value = np.asarray(d[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        value = np.zeros(0)
    if value.shape != (3,) or not np.isfinite(value).all():
        raise InputError(f"scene.json {what} field {key!r} must be 3 finite numbers, got {str(d.get(key))[:80]}; "
                         "regenerate the instance with `splatkit synth`")
    return value


@dataclass(frozen=True)
class Light:
    """A directional (``direction`` = where light travels) or point light; linear RGB ``color``."""

    kind: str
    vector: np.ndarray
    color: np.ndarray

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "vector": np.round(self.vector, 4).tolist(),
            "color": np.round(self.color, 4).tolist(),
        }

    @classmethod
    def from_json(cls, d: dict) -> Light:
        """The light of a ``scene.json`` entry; raises :class:`InputError` naming a wrong field."""
        if not isinstance(d, dict) or d.get("kind") not in ("directional", "point"):
            raise InputError(f"scene.json light {str(d)[:80]}: 'kind' must be 'directional' or 'point'")
        return cls(d["kind"], _json_vector(d, "vector", "light"), _json_vector(d, "color", "light"))


@dataclass(frozen=True)
class Lighting:
    ambient: np.ndarray
    lights: tuple[Light, ...]

    def to_json(self) -> dict:
        return {"ambient": np.round(self.ambient, 4).tolist(), "lights": [lt.to_json() for lt in self.lights]}

    @classmethod
    def from_json(cls, d: dict) -> Lighting:
        """The lighting a ``scene.json`` records (values rounded to 4 decimals by :meth:`to_json`).

        Raises
        ------
        InputError
            A field is missing or has the wrong type (named in the message).
        """
        if not isinstance(d, dict) or not isinstance(d.get("lights"), list):
            raise InputError(f"scene.json lighting {str(d)[:80]}: expected an object with 'ambient' and a 'lights' "
                             "list; regenerate the instance with `splatkit synth`")
        return cls(_json_vector(d, "ambient", "lighting"), tuple(Light.from_json(lt) for lt in d["lights"]))


def random_lighting(rng: np.random.Generator, scene: Scene) -> Lighting:
    """A lighting set-up for ``scene``: sun + sky ambient outdoors, 1-2 point lights (+ window) indoors."""
    temp = rng.uniform(-0.25, 0.25)  # colour temperature: > 0 warm, < 0 cool
    tint = np.array([1 + temp, 1.0, 1 - temp])
    if scene.environment == "outdoor":
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.deg2rad(20), np.deg2rad(65))
        d = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        sun = Light("directional", d, tint * rng.uniform(1.6, 2.6))
        return Lighting(np.array([0.55, 0.62, 0.75]) * rng.uniform(0.5, 0.9), (sun,))
    lights: list[Light] = []
    for _ in range(int(rng.integers(1, 3))):
        pos = (
            scene.target + np.array([*rng.uniform(-2.0, 2.0, 2), 0]) + np.array([0, 0, rng.uniform(1.8, 2.3)])
        )
        lights.append(Light("point", pos, tint * rng.uniform(4.0, 8.0) / len(lights or [0])))
    if rng.random() < 0.5:
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.deg2rad(30), np.deg2rad(60))
        d = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        lights.append(Light("directional", d, tint * rng.uniform(0.4, 0.9)))
    return Lighting(np.array([0.3, 0.3, 0.32]) * rng.uniform(0.6, 1.0), tuple(lights))


#: Least change between a reference and an inference lighting of the harsh instance: angle (degrees)
#: between the dominant lights' directions, colour-temperature difference, ambient level ratio.
HARSH_MIN_ANGLE_DEG = 40.0
HARSH_MIN_TEMPERATURE = 0.25
HARSH_MIN_AMBIENT_RATIO = 1.5


def light_temperature(lighting: Lighting) -> float:
    """Colour temperature of the dominant light, ``(r - b) / (r + b)`` of its colour (> 0 warm)."""
    color = dominant_light(lighting).color
    return float((color[0] - color[2]) / max(color[0] + color[2], 1e-9))


def dominant_light(lighting: Lighting, at: np.ndarray | None = None) -> Light:
    """The light with the largest irradiance at ``at`` (a point light's falls off as 1 / d², min 0.25 m²)."""
    point = np.zeros(3) if at is None else np.asarray(at, float)

    def strength(light: Light) -> float:
        if light.kind == "directional":
            return float(light.color.sum())
        return float(light.color.sum() / max(np.sum((light.vector - point) ** 2), 0.25))

    return max(lighting.lights, key=strength)


def light_direction(light: Light, at: np.ndarray) -> np.ndarray:
    """(3,) unit direction the light travels when it reaches the point ``at``."""
    d = light.vector if light.kind == "directional" else np.asarray(at, float) - light.vector
    return d / np.linalg.norm(d)


def lighting_difference(a: Lighting, b: Lighting, at: np.ndarray) -> tuple[float, float, float]:
    """How far two lightings are apart at the point ``at``.

    Returns
    -------
    angle : float
        Degrees between the directions of the dominant lights (cast shadows move by this much).
    temperature : float
        Absolute difference of :func:`light_temperature`.
    ambient_ratio : float
        Ratio of the brighter to the darker mean ambient level, >= 1.
    """
    da, db = light_direction(dominant_light(a, at), at), light_direction(dominant_light(b, at), at)
    angle = float(np.degrees(np.arccos(np.clip(da @ db, -1.0, 1.0))))
    levels = sorted([float(a.ambient.mean()), float(b.ambient.mean())])
    return angle, abs(light_temperature(a) - light_temperature(b)), levels[1] / max(levels[0], 1e-9)


def _rescaled_ambient(rng: np.random.Generator, base: Lighting) -> np.ndarray:
    """``base``'s ambient made 1.6-2.2x darker or brighter (brighter only when it stays below 0.9)."""
    factor = rng.uniform(1.6, 2.2)
    brighter = rng.random() < 0.5 and base.ambient.max() * factor < 0.9
    return base.ambient * factor if brighter else base.ambient / factor


def harsh_lighting(rng: np.random.Generator, scene: Scene, base: Lighting, tries: int = 500) -> Lighting:
    """A lighting that differs strongly from ``base``: light direction, light colour and ambient level.

    A fresh :func:`random_lighting` is drawn until its dominant light's direction at the scene's
    target is at least :data:`HARSH_MIN_ANGLE_DEG` from ``base``'s (cast shadows move) and its colour
    temperature at least :data:`HARSH_MIN_TEMPERATURE` apart; its ambient is ``base``'s scaled by
    1.6-2.2 (up or down), so every surface's shading changes too.

    Parameters
    ----------
    rng : numpy.random.Generator
    scene : Scene
    base : Lighting
        The lighting to differ from (the inference capture's).
    tries : int
        Draws before giving up.

    Raises
    ------
    RuntimeError
        No draw met the bounds within ``tries`` (does not happen for the suite's scenes).
    """
    for _ in range(tries):
        candidate = random_lighting(rng, scene)
        angle, temperature, _ = lighting_difference(base, candidate, scene.target)
        if angle >= HARSH_MIN_ANGLE_DEG and temperature >= HARSH_MIN_TEMPERATURE:
            return Lighting(_rescaled_ambient(rng, base), candidate.lights)
    raise RuntimeError(f"{scene.name}: no harsh relighting found in {tries} draws")
