"""Scene layouts and changes of the synthetic benchmark (lighting: :mod:`splatkit.synth.lighting`).

A scene is a list of placed :class:`SceneObject` s. Every object state has a ``uid``; a change
produces a new state (new uid) or drops one, so the ground truth is simply "the uid seen at this
pixel differs between the pre-change and the post-change scene". Lighting is no part of the
identity, so it can never count as change.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from itertools import count

import numpy as np
import trimesh

from . import shapes
from .shapes import Part, Shape
from .textures import Sky, random_material, recolored

#: PASLCD's change mix (fractions of all changes), see the paper's Sec. 4.
CHANGE_MIX = {
    "add": 0.24,
    "remove": 0.27,
    "move": 0.18,
    "decal_add": 0.095,
    "decal_remove": 0.095,
    "recolor": 0.12,
}
#: The bar a change falls into in the paper's type figure, and its category.
CHANGE_GROUP = {
    "add": ("add", "structural"),
    "remove": ("remove", "structural"),
    "move": ("move", "structural"),
    "decal_add": ("add", "surface"),
    "decal_remove": ("remove", "surface"),
    "recolor": ("move", "surface"),
}


@dataclass
class SceneObject:
    """A placed object state.

    Attributes
    ----------
    name : str
        Stable name across states (``"cup_3"``).
    kind : str
        Builder name.
    uid : int
        Identity of this state (geometry + pose + material); > 0.
    parts : list[Part]
        Local-frame meshes and materials.
    transform : (4, 4) float64
        World-from-local matrix.
    """

    name: str
    kind: str
    uid: int
    parts: list[Part]
    transform: np.ndarray

    def world_meshes(self) -> list[trimesh.Trimesh]:
        return [p.mesh.copy().apply_transform(self.transform) for p in self.parts]

    def bounds(self) -> np.ndarray:
        """(2, 3) float64 world axis-aligned box ``[min, max]``."""
        b = np.stack([m.bounds for m in self.world_meshes()])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])


@dataclass
class Change:
    """One change between the pre- and the post-change scene.

    Attributes
    ----------
    type : str
        A key of :data:`CHANGE_MIX`.
    name : str
        Object name.
    pre_uid, post_uid : int or None
        The object state before / after (None where absent).
    pre_box, post_box : (2, 3) float64 or None
        World boxes before / after.
    """

    type: str
    name: str
    pre_uid: int | None
    post_uid: int | None
    pre_box: np.ndarray | None = None
    post_box: np.ndarray | None = None

    def to_json(self) -> dict:
        group, category = CHANGE_GROUP[self.type]
        box = lambda b: None if b is None else np.round(b, 4).tolist()  # noqa: E731
        return {
            "type": self.type,
            "group": group,
            "category": category,
            "object": self.name,
            "pre_uid": self.pre_uid,
            "post_uid": self.post_uid,
            "box_pre": box(self.pre_box),
            "box_post": box(self.post_box),
        }


@dataclass
class Scene:
    """A pre/post scene pair and how to photograph it.

    Attributes
    ----------
    name, environment, capture : str
        Scene name, ``"indoor"``/``"outdoor"``, ``"front"``/``"360"``.
    pre, post : list[SceneObject]
    changes : list[Change]
    sky : Sky
    target : (3,) float
        Centre of the content, where cameras look.
    distance, height : (2,) float
        Camera distance from ``target`` and camera height ranges (metres).
    """

    name: str
    environment: str
    capture: str
    pre: list[SceneObject]
    post: list[SceneObject]
    changes: list[Change]
    sky: Sky
    target: np.ndarray
    distance: tuple[float, float]
    height: tuple[float, float]
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))


# --------------------------------------------------------------------------- templates
TEMPLATES = {
    "Cantina": (
        "indoor",
        "front",
        {"table": 3, "bench": 2},
        ("cup", "cutlery", "bottle", "box", "book", "bin"),
    ),
    "Lounge": (
        "indoor",
        "360",
        {"sofa": 2, "table": 1, "crate": 1},
        ("ball", "book", "cup", "lamp", "ring", "box"),
    ),
    "Printing_area": ("indoor", "front", {"shelf": 2, "table": 2}, ("box", "book", "crate", "bin", "cup")),
    "Lunch_room": ("indoor", "360", {"table": 3}, ("cup", "cutlery", "bottle", "chair", "bin", "box")),
    "Meeting_room": (
        "indoor",
        "front",
        {"table": 2, "shelf": 1},
        ("t_block", "book", "cup", "chair", "bottle"),
    ),
    "Garden": ("outdoor", "front", {"bench": 1, "crate": 1}, ("pot", "rock", "ring", "ball", "bin", "cone")),
    "Pots": ("outdoor", "360", {"table": 1}, ("pot", "pot", "pot", "rock", "bin", "box")),
    "Zen": ("outdoor", "front", {"crate": 2}, ("rock", "rock", "lamp", "pot", "ring")),
    "Playground": ("outdoor", "360", {"bench": 2}, ("ball", "cone", "ring", "bin", "box", "chair")),
    "Porch": ("outdoor", "front", {"bench": 1, "table": 1}, ("pot", "chair", "cup", "bottle", "lamp", "box")),
    "Tiny": ("indoor", "front", {"table": 1}, ("box", "ball", "book")),
}
#: The ten scene names of PASLCD in its order (indoor first).
PASLCD_SCENES = tuple(k for k in TEMPLATES if k != "Tiny")


class _Layout:
    """Placement bookkeeping: supports (floor region, furniture tops) and the circles taken on each."""

    def __init__(self, rng: np.random.Generator, region: np.ndarray) -> None:
        self.rng = rng
        self.supports = [
            ("floor", 0.0, region.mean(0), (region[1] - region[0]) / 2)
        ]  # (name, z, centre, half)
        self.taken: dict[str, list[tuple[float, float, float]]] = {"floor": []}

    def add_support(self, name, z, centre, half) -> None:
        self.supports.append((name, z, np.asarray(centre), np.asarray(half)))
        self.taken[name] = []

    def place(self, radius: float, *, floor_only=False, tops_only=False, tries=60):
        """A free (x, y, z) for a footprint of ``radius``, or None; marks it taken."""
        cands = [
            s
            for s in self.supports
            if (s[0] == "floor" or not floor_only) and (s[0] != "floor" or not tops_only)
        ]
        for _ in range(tries):
            name, z, c, half = cands[self.rng.integers(len(cands))]
            room = half - radius
            if np.any(room < 0):
                continue
            xy = c + self.rng.uniform(-room, room)
            if all(np.hypot(*(xy - (x, y))) > radius + r for x, y, r in self.taken[name]):
                self.taken[name].append((xy[0], xy[1], radius))
                return np.array([xy[0], xy[1], z])
        return None


def _pose(xyz, yaw) -> np.ndarray:
    m = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
    m[:3, 3] = xyz
    return m


def _static(rng, env: str, capture: str) -> tuple[list[Shape], list[np.ndarray]]:
    """Floor/ground, walls, backdrop: shapes with their world poses."""
    out = []
    if env == "indoor":
        # Large surfaces carry most SfM features: non-repetitive, high-contrast patterns only.
        floor = random_material(
            rng, ("noise", "wood", "speckle", "marble"), scale=(0.1, 0.25), specular=(0.05, 0.3), contrast=0.8
        )
        out.append((Shape("floor", [Part(shapes._box(14, 14, 0.1, z=-0.1), floor)], 7), np.eye(4)))
        wall = random_material(
            rng, ("noise", "speckle", "marble"), scale=(0.12, 0.3), specular=(0, 0.05), contrast=0.8
        )
        walls = (
            [(0, 2.8, 9, 0.1), (-3.4, -1, 0.1, 7.6), (3.4, -1, 0.1, 7.6)]
            if capture == "front"
            else [(0, 4.6, 9.3, 0.1), (0, -4.6, 9.3, 0.1), (4.6, 0, 0.1, 9.3), (-4.6, 0, 0.1, 9.3)]
        )
        mesh = shapes._merge(*[shapes._box(ex, ey, 2.7, x, y) for x, y, ex, ey in walls])
        out.append((Shape("walls", [Part(mesh, wall)], 1), np.eye(4)))
        for k in range(6):  # posters: texture on the walls where SIFT needs it
            x, y, ex, ey = walls[k % len(walls)]
            along = rng.uniform(-2.5, 2.5)
            px, py = (x + along, y - np.sign(y) * 0.06) if ex > ey else (x - np.sign(x) * 0.06, y + along)
            e = rng.uniform(0.4, 1.1, 2)
            box = shapes._box(
                e[0] if ex > ey else 0.02, 0.02 if ex > ey else e[0], e[1], px, py, rng.uniform(0.8, 1.6)
            )
            out.append(
                (Shape("poster", [Part(box, random_material(rng, scale=(0.04, 0.15)))], 0.5), np.eye(4))
            )
    else:
        ground = random_material(
            rng,
            ("grass", "gravel"),
            scale=(0.3, 0.8),
            specular=(0, 0.05),
            hue=rng.choice([rng.uniform(0.18, 0.35), rng.uniform(0.05, 0.12)]),
        )
        out.append((Shape("ground", [Part(shapes._box(60, 60, 0.1, z=-0.1), ground)], 30), np.eye(4)))
        if capture == "front":
            f = shapes.fence(rng, 7.0)
            out.append((f, _pose((0, 3.2, 0), 0)))
            spots = [(x, rng.uniform(4.5, 8)) for x in np.linspace(-6, 6, 6)]
        else:
            a = np.linspace(0, 2 * np.pi, 9)[:-1] + rng.uniform(0, 0.5)
            spots = [(r * np.cos(t), r * np.sin(t)) for t, r in zip(a, rng.uniform(7, 11, 8))]
        for x, y in spots:
            out.append((shapes.tree(rng), _pose((x, y, 0), rng.uniform(0, 2 * np.pi))))
    return [s for s, _ in out], [m for _, m in out]


def build_scene(
    name: str,
    rng: np.random.Generator,
    *,
    n_changes: int | None = None,
    change_types: list[str] | None = None,
    n_items: int | None = None,
) -> Scene:
    """Lay out scene ``name`` (a key of :data:`TEMPLATES`) and draw its changes.

    Parameters
    ----------
    name : str
    rng : numpy.random.Generator
    n_changes : int, optional
        Number of changes (default: uniform in 5..17, as in PASLCD).
    change_types : list of str, optional
        Exact change types to use instead of drawing them from :data:`CHANGE_MIX`.
    n_items : int, optional
        Clutter size (default 10..30 objects including furniture).
    """
    if name not in TEMPLATES:
        raise ValueError(f"unknown synthetic scene {name!r}; known: {', '.join(TEMPLATES)}")
    env, capture, furniture, items = TEMPLATES[name]
    uid = count(1)
    region = (
        np.array([[-2.0, -0.9], [2.0, 1.9]]) if capture == "front" else np.array([[-1.8, -1.8], [1.8, 1.8]])
    )
    if name == "Tiny":  # a compact set-up: few objects, all of them large in every view
        region = np.array([[-0.9, -0.5], [0.9, 0.9]])
    lay = _Layout(rng, region)
    objs: list[SceneObject] = []
    for i, (shape, pose) in enumerate(zip(*_static(rng, env, capture))):
        objs.append(SceneObject(f"{shape.kind}_{i}", shape.kind, next(uid), shape.parts, pose))
    n_static = len(objs)

    def put(shape: Shape, kind_name: str, **kw) -> SceneObject | None:
        xyz = lay.place(shape.radius, **kw)
        if xyz is None:
            return None
        yaw = rng.integers(4) * np.pi / 2 if shape.top is not None else rng.uniform(0, 2 * np.pi)
        return SceneObject(kind_name, shape.kind, next(uid), shape.parts, _pose(xyz, yaw))

    for kind, n in furniture.items():
        for _ in range(n):
            shape = shapes.FURNITURE[kind](rng)
            obj = put(shape, f"{kind}_{len(objs)}", floor_only=True)
            if obj is None:
                continue
            objs.append(obj)
            if shape.top is None:
                continue
            assert shape.top_half is not None  # builders set top and top_half together
            # Right-angle yaws keep the top an axis-aligned rectangle in world coordinates.
            half = (
                shape.top_half
                if abs(np.cos(np.arctan2(obj.transform[1, 0], obj.transform[0, 0]))) > 0.5
                else shape.top_half[::-1]
            )
            lay.add_support(obj.name, obj.transform[2, 3] + shape.top, obj.transform[:2, 3], half)
    n_furniture = len(objs)
    target_items = (int(rng.integers(10, 31)) if n_items is None else n_items) - (n_furniture - n_static)
    for _ in range(max(target_items, 2)):
        kind = str(rng.choice(items))
        obj = put(
            shapes.ITEMS[kind](rng), f"{kind}_{len(objs)}", floor_only=kind in ("chair", "bin", "crate")
        )
        if obj is not None:
            objs.append(obj)

    # ------------------------------------------------------------------- changes
    if change_types is None:
        n = int(rng.integers(5, 18)) if n_changes is None else n_changes
        keys = list(CHANGE_MIX)
        change_types = [
            str(c)
            for c in rng.choice(
                keys, size=n, p=np.array(list(CHANGE_MIX.values())) / sum(CHANGE_MIX.values())
            )
        ]
    pre, post = list(objs), list(objs)
    changes: list[Change] = []
    movable = [o for o in objs[n_furniture:]]
    rng.shuffle(movable)

    def apply(ctype: str) -> bool:
        """Make one change of type ``ctype``; False when it cannot be placed."""
        if ctype in ("remove", "move", "recolor"):
            if not movable:
                ctype = "add"
            else:
                old = movable.pop()
                i = post.index(old)
                if ctype == "remove":
                    del post[i]
                    changes.append(Change(ctype, old.name, old.uid, None, old.bounds()))
                    return True
                if ctype == "recolor":
                    parts = [replace(p, material=recolored(p.material, rng)) for p in old.parts]
                    new = replace(old, uid=next(uid), parts=parts)
                else:
                    radius = 0.5 * float(np.ptp(old.bounds()[:, :2], axis=0).max())
                    xyz = lay.place(radius, floor_only=old.bounds()[0, 2] < 0.05)
                    if xyz is None:
                        return False
                    new = replace(old, uid=next(uid), transform=_pose(xyz, rng.uniform(0, 2 * np.pi)))
                post[i] = new
                changes.append(Change(ctype, old.name, old.uid, new.uid, old.bounds(), new.bounds()))
                return True
        decal = ctype.startswith("decal")
        kind = str(rng.choice(items))
        shape = shapes.decal(rng) if decal else shapes.ITEMS[kind](rng)
        obj = put(
            shape, f"{shape.kind}_{len(pre) + len(post)}", floor_only=not decal and kind in ("chair", "bin")
        )
        if obj is None:
            return False
        if ctype == "decal_remove":
            pre.append(obj)
            changes.append(Change(ctype, obj.name, obj.uid, None, obj.bounds()))
        else:
            post.append(obj)
            changes.append(Change(ctype, obj.name, None, obj.uid, None, obj.bounds()))
        return True

    failed = sum(not apply(c) for c in change_types)
    for _ in range(20):  # replace changes that found no room by additions, to keep the drawn count
        if failed == 0:
            break
        failed -= apply("add")

    content = [o.bounds() for o in pre[n_static:] + post[n_static:]]
    lo = np.min([b[0] for b in content], 0) if content else np.zeros(3)
    hi = np.max([b[1] for b in content], 0) if content else np.ones(3)
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.35 if env == "indoor" else 0.25])
    sky = (
        Sky(seed=int(rng.integers(1 << 30)), clouds=float(rng.uniform(0.2, 0.7)))
        if env == "outdoor"
        else Sky(horizon=np.array([0.35, 0.33, 0.3]), zenith=np.array([0.5, 0.5, 0.48]), clouds=0.0)
    )
    dist = (1.8, 3.2) if capture == "front" else (2.4, 3.6)
    if env == "outdoor":  # outdoor clutter is bulkier: step back so changes cover a PASLCD-like area
        dist = (2.6, 4.0) if capture == "front" else (3.2, 4.6)
    if name == "Tiny":
        dist = (1.4, 2.2)
    return Scene(
        name,
        env,
        capture,
        pre,
        post,
        changes,
        sky,
        target,
        dist,
        (0.9, 1.7),
        np.stack(content) if content else np.zeros((0, 2, 3)),
    )
