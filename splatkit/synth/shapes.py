"""Object builders: furniture-like composites and small items made of trimesh primitives.

Every builder works in a local frame with the object's footprint centred on the origin and its
base at ``z = 0`` (z up, metres) and returns a :class:`Shape`. The scene generator places it with
a yaw and a translation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import trimesh

from .textures import Material, random_material


@dataclass
class Part:
    """One mesh with one material.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Triangles in the object's local frame (metres).
    material : Material
    smooth : bool
        Shade with interpolated vertex normals (curved surfaces) instead of face normals.
    """

    mesh: trimesh.Trimesh
    material: Material
    smooth: bool = False


@dataclass
class Shape:
    """A built object before placement.

    Attributes
    ----------
    kind : str
        Builder name, e.g. ``"table"``.
    parts : list[Part]
    radius : float
        Footprint radius in metres (for non-overlapping placement).
    top : float or None
        Height of a flat top that can carry items (None: nothing can stand on it).
    top_half : (2,) float or None
        Half extents (x, y) of that top in the local frame.
    """

    kind: str
    parts: list[Part]
    radius: float
    top: float | None = None
    top_half: tuple[float, float] | None = None


def _box(ex, ey, ez, x=0.0, y=0.0, z=0.0) -> trimesh.Trimesh:
    """Axis-aligned box of extents (ex, ey, ez) whose base centre is at (x, y, z)."""
    return trimesh.creation.box((ex, ey, ez), trimesh.transformations.translation_matrix((x, y, z + ez / 2)))


def _cyl(r, h, x=0.0, y=0.0, z=0.0, sections=32, taper=1.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    m.apply_translation((0, 0, h / 2))
    if taper != 1.0:  # flower-pot profile: the top ring is wider than the base
        v = m.vertices.copy()
        v[:, :2] *= 1 + (taper - 1) * v[:, 2:3] / h
        m = trimesh.Trimesh(v, m.faces, process=False)
    m.apply_translation((x, y, z))
    return m


def _blob(rng, r, subdivisions=2, roughness=0.25) -> trimesh.Trimesh:
    """A lumpy sphere (rock, bush) of mean radius r sitting on z = 0."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = m.vertices * (1 + roughness * (rng.random((len(m.vertices), 1)) - 0.5))
    v *= r * rng.uniform(0.7, 1.2, 3)
    v[:, 2] -= v[:, 2].min()
    return trimesh.Trimesh(v, m.faces, process=False)


def _merge(*meshes) -> trimesh.Trimesh:
    return cast(trimesh.Trimesh, trimesh.util.concatenate(list(meshes)))  # Trimesh in, Trimesh out


def _mat(rng, **kw) -> Material:
    return random_material(rng, **kw)


# --------------------------------------------------------------------------- furniture
def table(rng) -> Shape:
    w, d, h = rng.uniform(0.9, 1.6), rng.uniform(0.55, 0.9), rng.uniform(0.7, 0.78)
    t = 0.04
    legs = [
        _box(0.05, 0.05, h - t, sx * (w / 2 - 0.06), sy * (d / 2 - 0.06)) for sx in (-1, 1) for sy in (-1, 1)
    ]
    mat = _mat(rng, kinds=("wood", "marble", "speckle", "noise"), scale=(0.1, 0.4))
    return Shape(
        "table", [Part(_merge(_box(w, d, t, z=h - t), *legs), mat)], np.hypot(w, d) / 2, h, (w / 2, d / 2)
    )


def bench(rng) -> Shape:
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(0.3, 0.45), rng.uniform(0.4, 0.48)
    t = 0.05
    legs = [_box(0.06, d, h - t, sx * (w / 2 - 0.1)) for sx in (-1, 1)]
    mat = _mat(rng, kinds=("wood", "stripes", "noise"), scale=(0.1, 0.3))
    return Shape(
        "bench", [Part(_merge(_box(w, d, t, z=h - t), *legs), mat)], np.hypot(w, d) / 2, h, (w / 2, d / 2)
    )


def shelf(rng) -> Shape:
    w, d, h = rng.uniform(0.7, 1.2), rng.uniform(0.3, 0.4), rng.uniform(0.9, 1.5)
    boards = [_box(w, d, 0.03, z=z) for z in np.linspace(0.05, h - 0.03, 4)]
    sides = [_box(0.03, d, h, sx * (w / 2 - 0.015)) for sx in (-1, 1)]
    back = _box(w, 0.02, h, y=d / 2 - 0.01)
    mat = _mat(rng, kinds=("wood", "noise", "checker"), scale=(0.05, 0.2))
    return Shape("shelf", [Part(_merge(*boards, *sides, back), mat)], np.hypot(w, d) / 2, h, (w / 2, d / 2))


def chair(rng) -> Shape:
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    legs = [
        _box(0.04, 0.04, h - 0.04, sx * (s / 2 - 0.03), sy * (s / 2 - 0.03))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    back = _box(s, 0.04, rng.uniform(0.35, 0.5), y=s / 2 - 0.02, z=h)
    mat = _mat(rng, kinds=("noise", "stripes", "wood", "checker"), scale=(0.04, 0.15))
    return Shape("chair", [Part(_merge(_box(s, s, 0.04, z=h - 0.04), *legs, back), mat)], s * 0.75)


def sofa(rng) -> Shape:
    w, d = rng.uniform(1.4, 2.0), rng.uniform(0.7, 0.9)
    mat = _mat(rng, kinds=("noise", "checker", "stripes"), scale=(0.05, 0.15), specular=(0.0, 0.05))
    m = _merge(
        _box(w, d, 0.42),
        _box(w, 0.2, 0.45, y=d / 2 - 0.1, z=0.42),
        _box(0.2, d, 0.2, -w / 2 + 0.1, z=0.42),
        _box(0.2, d, 0.2, w / 2 - 0.1, z=0.42),
    )
    return Shape("sofa", [Part(m, mat)], np.hypot(w, d) / 2)


def crate(rng) -> Shape:
    e = rng.uniform(0.2, 0.5, 3) * (1, 1, 0.8)
    mat = _mat(rng, kinds=("wood", "checker", "stripes", "noise"), scale=(0.03, 0.12))
    return Shape("crate", [Part(_box(*e), mat)], np.hypot(e[0], e[1]) / 2, e[2], (e[0] / 2, e[1] / 2))


# --------------------------------------------------------------------------- items
def box_item(rng) -> Shape:
    e = rng.uniform(0.06, 0.25, 3)
    return Shape("box", [Part(_box(*e), _mat(rng, scale=(0.02, 0.08)))], np.hypot(e[0], e[1]) / 2)


def book(rng) -> Shape:
    e = (rng.uniform(0.15, 0.3), rng.uniform(0.12, 0.22), rng.uniform(0.02, 0.05))
    return Shape(
        "book",
        [Part(_box(*e), _mat(rng, kinds=("stripes", "checker", "noise"), scale=(0.02, 0.06)))],
        np.hypot(e[0], e[1]) / 2,
    )


def cup(rng) -> Shape:
    r, h = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.12)
    body = trimesh.creation.annulus(r_min=r * 0.85, r_max=r, height=h, sections=32)
    body.apply_translation((0, 0, h / 2))
    handle = trimesh.creation.torus(
        major_radius=h * 0.28, minor_radius=0.007, major_sections=16, minor_sections=8
    )
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    handle.apply_translation((r + h * 0.2, 0, h / 2))
    mat = _mat(rng, kinds=("plain", "stripes", "speckle"), scale=(0.02, 0.05), specular=(0.2, 0.6))
    return Shape(
        "cup", [Part(_merge(body, handle, _cyl(r * 0.85, 0.006, sections=24)), mat, smooth=False)], r + 0.03
    )


def bottle(rng) -> Shape:
    r, h = rng.uniform(0.03, 0.05), rng.uniform(0.15, 0.3)
    m = trimesh.creation.capsule(height=h - 2 * r, radius=r, count=(16, 16))
    m.apply_translation((0, 0, h / 2))
    mat = _mat(rng, kinds=("plain", "stripes", "noise"), scale=(0.02, 0.06), specular=(0.4, 0.9))
    return Shape("bottle", [Part(m, mat, smooth=True)], r)


def ball(rng) -> Shape:
    r = rng.uniform(0.05, 0.18)
    m = trimesh.creation.icosphere(subdivisions=3, radius=r)
    m.apply_translation((0, 0, r))
    return Shape(
        "ball", [Part(m, _mat(rng, kinds=("stripes", "checker", "noise"), scale=(0.03, 0.1)), True)], r
    )


def cutlery(rng) -> Shape:
    # Thin and small on purpose: PASLCD's hardest changes are knives and forks on tables.
    L, w = rng.uniform(0.15, 0.22), rng.uniform(0.015, 0.025)
    m = _merge(_box(L, w, 0.006), _box(L * 0.3, w * 1.8, 0.006, x=L * 0.45))
    mat = _mat(rng, kinds=("plain", "speckle"), scale=(0.01, 0.03), specular=(0.5, 0.9))
    return Shape("cutlery", [Part(m, mat)], L * 0.65)


def bin_(rng) -> Shape:
    r, h = rng.uniform(0.12, 0.22), rng.uniform(0.3, 0.6)
    mat = _mat(rng, kinds=("stripes", "noise", "checker"), scale=(0.04, 0.12))
    return Shape("bin", [Part(_cyl(r, h, taper=1.15), mat)], r * 1.15)


def cone(rng) -> Shape:
    r, h = rng.uniform(0.1, 0.18), rng.uniform(0.3, 0.55)
    m = trimesh.creation.cone(radius=r, height=h, sections=32)
    m.apply_translation((0, 0, 0.03))
    mat = _mat(rng, kinds=("stripes",), scale=(0.05, 0.1), hue=rng.choice([0.03, 0.08, 0.6]))
    return Shape("cone", [Part(_merge(m, _box(2.4 * r, 2.4 * r, 0.03)), mat)], 1.2 * r * 1.42)


def ring(rng) -> Shape:
    R = rng.uniform(0.08, 0.2)
    m = trimesh.creation.torus(
        major_radius=R, minor_radius=R * rng.uniform(0.15, 0.3), major_sections=32, minor_sections=12
    )
    m.apply_translation((0, 0, -m.vertices[:, 2].min()))
    return Shape("ring", [Part(m, _mat(rng, kinds=("stripes", "noise"), scale=(0.02, 0.08)), True)], R * 1.3)


def pot(rng) -> Shape:
    r, h = rng.uniform(0.1, 0.25), rng.uniform(0.15, 0.4)
    body = Part(_cyl(r, h, taper=1.3), _mat(rng, kinds=("noise", "stripes", "speckle"), scale=(0.03, 0.1)))
    bush = _blob(rng, r * rng.uniform(1.0, 1.6), roughness=0.5)
    bush.apply_translation((0, 0, h * 0.8))
    plant = Part(
        bush, _mat(rng, kinds=("grass", "noise"), scale=(0.03, 0.08), hue=rng.uniform(0.2, 0.38)), True
    )
    return Shape("pot", [body, plant], r * 1.6)


def rock(rng) -> Shape:
    r = rng.uniform(0.08, 0.4)
    m = _blob(rng, r, roughness=0.6)
    mat = _mat(rng, kinds=("marble", "speckle", "noise"), scale=(0.05, 0.2), hue=rng.uniform(0.05, 0.15))
    return Shape("rock", [Part(m, mat, True)], r * 1.2)


def lamp(rng) -> Shape:
    h = rng.uniform(0.3, 1.4)
    shade = trimesh.creation.cone(radius=h * 0.2, height=h * 0.2, sections=24)
    shade.apply_translation((0, 0, h * 0.85))
    m = _merge(_cyl(0.1, 0.02), _cyl(0.015, h * 0.9, sections=12), shade)
    return Shape(
        "lamp",
        [Part(m, _mat(rng, kinds=("plain", "speckle"), scale=(0.02, 0.06), specular=(0.3, 0.8)))],
        max(0.12, h * 0.2),
    )


def t_block(rng) -> Shape:
    # The Meeting_room "T block" of PASLCD: an extruded T profile.
    a, b, h = rng.uniform(0.15, 0.3), rng.uniform(0.04, 0.07), rng.uniform(0.04, 0.08)
    m = _merge(_box(a, b, h, y=a / 2 - b / 2), _box(b, a - b, h, y=-b / 2))
    return Shape("t_block", [Part(m, _mat(rng, kinds=("plain", "noise"), scale=(0.02, 0.05)))], a * 0.75)


def decal(rng, spill: bool | None = None) -> Shape:
    """A sticker (thin box) or a spill (a few flat overlapping discs): surface change, 3 mm thick."""
    spill = bool(rng.random() < 0.5) if spill is None else spill
    th = 0.003
    kinds: tuple[str, ...]
    if spill:
        r = rng.uniform(0.05, 0.25)
        blobs = [
            # the star-arg is exactly (x, y); mypy cannot see its length
            _cyl(r * rng.uniform(0.4, 0.8), th, *(rng.normal(0, r * 0.35, 2)), sections=24)  # type: ignore[misc]
            for _ in range(4)
        ]
        m, kinds, size = _merge(*blobs), ("plain", "noise"), r * 1.5
    else:
        e = rng.uniform(0.06, 0.35, 2)
        m, kinds, size = _box(e[0], e[1], th), ("stripes", "checker", "speckle"), np.hypot(*e) / 2
    return Shape("spill" if spill else "sticker", [Part(m, _mat(rng, kinds=kinds, scale=(0.01, 0.05)))], size)


# --------------------------------------------------------------------------- backdrop
def tree(rng) -> Shape:
    h = rng.uniform(2.0, 4.0)
    trunk = Part(
        _cyl(h * 0.04, h * 0.6, sections=16), _mat(rng, kinds=("wood",), scale=(0.05, 0.1), hue=0.08)
    )
    crown = _blob(rng, h * 0.3, roughness=0.5)
    crown.apply_translation((0, 0, h * 0.5))
    return Shape(
        "tree", [trunk, Part(crown, _mat(rng, kinds=("grass",), scale=(0.1, 0.3), hue=0.3), True)], h * 0.3
    )


def fence(rng, length: float) -> Shape:
    h = rng.uniform(0.8, 1.4)
    n = max(2, int(length / 0.15))
    slats = [_box(0.1, 0.03, h, x) for x in np.linspace(-length / 2, length / 2, n)]
    rails = [_box(length, 0.03, 0.08, y=0.03, z=z) for z in (0.2, h - 0.3)]
    return Shape(
        "fence",
        [Part(_merge(*slats, *rails), _mat(rng, kinds=("wood", "noise"), scale=(0.05, 0.2)))],
        length / 2,
    )


#: Builders of movable items, by name (the generator draws clutter and changes from these).
ITEMS: dict[str, Callable[[np.random.Generator], Shape]] = {
    "box": box_item,
    "book": book,
    "cup": cup,
    "bottle": bottle,
    "ball": ball,
    "cutlery": cutlery,
    "bin": bin_,
    "cone": cone,
    "ring": ring,
    "pot": pot,
    "rock": rock,
    "lamp": lamp,
    "t_block": t_block,
    "crate": crate,
    "chair": chair,
}
#: Builders of furniture that stays put and carries items.
FURNITURE: dict[str, Callable[[np.random.Generator], Shape]] = {
    "table": table,
    "bench": bench,
    "shelf": shelf,
    "sofa": sofa,
    "crate": crate,
}
