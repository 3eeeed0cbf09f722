"""Synthetic worlds: axis-aligned textured rectangles that a pinhole camera can ray-cast.

Two kinds of world, each in its dataset's own axis convention:

* ``indoor`` (7Scenes layout): a room a few metres across. World **y points down** (as in
  7Scenes, where "up" is -y): the floor is the plane ``y = 0``, the ceiling ``y = -H``, the
  room spans ``x`` and ``z``. Cabinets, shelves and pillars stand along the walls, boxes
  hang from the ceiling and low tables stand on the walkable floor (below eye height), so
  nearby and distant surfaces move differently (parallax).
* ``outdoor`` (Cambridge layout): a plaza tens of metres across. World **z points up**: the
  ground is ``z = 0``; building blocks with window-studded facades ring the plaza, with
  streets between them, kiosks and posts in front, towers further away and a panoramic sky.

A world is plain data (:class:`Scene`): rectangles (:class:`Quad`) each with a
:class:`Material` that says how to paint its texture (see :mod:`.textures`; painting is done
lazily by the renderer), the floor area cameras may walk (:class:`Walkable`) and an optional
sky. Geometry depends only on ``(seed, kind, index)``, never on image size or frame count.

A world can also be built around given cameras (:class:`Fit`, what ``msapr synth
--trajectory`` does): the room or plaza is then at least large enough to hold them with the
usual clearances, and nothing is placed within reach of any of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from msapr.synth.textures import hsv_to_rgb

WorldKind = Literal["indoor", "outdoor"]
WORLD_CODE = {"indoor": 7, "outdoor": 11}  # mixed into seeds so the two kinds never coincide


@dataclass(frozen=True, eq=False)
class Material:
    """How to paint one surface: ``kind`` picks the painter, ``seed`` makes it unique.

    ``palette`` (k, 3) holds the surface's own colours, ``accents`` (m, 3) those of the shapes
    painted on it, both RGB in [0, 1]; ``density`` is texels per metre.
    """

    kind: Literal["wall", "floor", "ceiling", "object", "facade", "ground", "sky"]
    palette: np.ndarray
    accents: np.ndarray
    seed: int
    density: float


@dataclass(frozen=True, eq=False)
class Quad:
    """A rectangle in the plane ``X[axis] == coord``, textured on one side.

    ``lo``/``hi`` (3,) bound it (``lo[axis] == hi[axis] == coord``). It is visible from points
    with ``facing * (X[axis] - coord) > 0``. Texture column ``c`` and row ``r`` (in texels) of
    a point ``X`` on it are ``(u_sign * X[u_axis] - u0) * density`` and
    ``(v_sign * X[v_axis] - v0) * density``; for walls the rows run downwards, so textures
    appear upright and unmirrored from the visible side. ``shade`` scales its brightness.
    """

    axis: int
    coord: float
    facing: int
    lo: np.ndarray
    hi: np.ndarray
    u_axis: int
    u_sign: int
    v_axis: int
    v_sign: int
    material: Material
    shade: float

    @property
    def u0(self) -> float:
        return float(min(self.u_sign * self.lo[self.u_axis], self.u_sign * self.hi[self.u_axis]))

    @property
    def v0(self) -> float:
        return float(min(self.v_sign * self.lo[self.v_axis], self.v_sign * self.hi[self.v_axis]))

    @property
    def size_m(self) -> tuple[float, float]:
        """(height along v, width along u) in metres."""
        return (
            float(self.hi[self.v_axis] - self.lo[self.v_axis]),
            float(self.hi[self.u_axis] - self.lo[self.u_axis]),
        )


@dataclass(frozen=True)
class Walkable:
    """Where cameras may be: a floor rectangle over the ``horizontal`` axes and an eye height.

    A camera centre is ``floor point - eye * up`` with ``eye`` in ``eye_height`` (metres above
    the floor, which is the plane through the origin perpendicular to ``up``).
    """

    horizontal: tuple[int, int]
    lo: tuple[float, float]
    hi: tuple[float, float]
    eye_height: tuple[float, float]


@dataclass(frozen=True, eq=False)
class Scene:
    """One world. ``up`` (3,) is the world's up direction (indoor ``(0, -1, 0)``, outdoor
    ``(0, 0, 1)``); rays that hit no quad show ``sky`` (a panorama over azimuth and elevation)
    or black if there is none."""

    kind: WorldKind
    index: int
    up: np.ndarray
    quads: tuple[Quad, ...]
    walkable: Walkable
    sky: Material | None


@dataclass(frozen=True, eq=False)
class Fit:
    """Camera centres ``cameras`` (N, 3) a world is built around, in that world's own axes:
    the floor is the plane through the origin (indoor ``y = 0``, y down; outdoor ``z = 0``,
    z up) and the cameras' floor footprint is centred on the origin."""

    cameras: np.ndarray


# With a Fit: how far the walkable area reaches beyond the outermost cameras, and how close
# any box may come to a camera centre (indoor, outdoor; metres).
FIT_PAD = {"indoor": 0.25, "outdoor": 2.0}
FIT_CLEARANCE = {"indoor": 0.4, "outdoor": 2.0}
FIT_HEADROOM = 0.8  # indoor: the ceiling at least this far above the highest camera


def _near(lo, hi, cameras: np.ndarray | None, clearance: float) -> bool:
    """Whether any camera centre lies within ``clearance`` of the box [lo, hi]."""
    if cameras is None or not len(cameras):
        return False
    gap = np.maximum(np.maximum(np.asarray(lo) - cameras, cameras - np.asarray(hi)), 0.0)
    return bool((np.linalg.norm(gap, axis=1) < clearance).any())


def _along(geo: np.random.Generator, lo: float, hi: float) -> float:
    """Where an object's near edge goes in ``[lo, hi]``; a walkable area narrower than the
    object (compact cameras) gives ``lo``, with the same draw, and the cameras' clearance
    then decides whether it stands there."""
    return geo.uniform(lo, max(lo, hi))


def scene_rng(seed: int, kind: WorldKind, index: int, stream: int) -> np.random.Generator:
    """The generator for one purpose (``stream``) of one scene: independent of everything else."""
    return np.random.default_rng(np.random.SeedSequence([seed, WORLD_CODE[kind], index, stream]))


GEOMETRY, TEXTURES = 0, 1


def build_scene(kind: WorldKind, seed: int, index: int, *, fit: Fit | None = None,
                look_alike: bool = False) -> Scene:
    """The ``index``-th world of ``kind`` for ``seed`` (cheap: textures are painted later).

    ``fit``: build it around these cameras (see :class:`Fit`). ``look_alike``: every scene of
    the seed takes its colours from one hue (scenes that differ in layout and texture detail
    only, like the courtyards of one campus) instead of hues kept apart.
    """
    geo = scene_rng(seed, kind, index, GEOMETRY)
    tex = scene_rng(seed, kind, index, TEXTURES)
    # Golden-ratio hue steps keep scenes of one dataset apart in colour; the seed shifts all.
    step = 0 if look_alike else index
    hue = (step * 0.618034 + np.random.default_rng([seed, WORLD_CODE[kind]]).random()) % 1.0
    cameras = None if fit is None else np.asarray(fit.cameras, np.float64).reshape(-1, 3)
    if kind == "indoor":
        return _indoor(geo, tex, index, hue, cameras)
    return _outdoor(geo, tex, index, hue, cameras)


# ----------------------------------------------------------------------------- building blocks


class _Builder:
    """Collects quads; ``down`` is the world's down axis and sign (for upright wall textures)."""

    def __init__(self, tex: np.random.Generator, down_axis: int, down_sign: int):
        self.tex = tex
        self.down = np.zeros(3)
        self.down[down_axis] = down_sign
        self.down_axis = down_axis
        self.quads: list[Quad] = []

    def material(self, kind, palette, accents, density) -> Material:
        return Material(
            kind,
            np.asarray(palette, np.float32),
            np.asarray(accents, np.float32),
            int(self.tex.integers(2**62)),
            float(density),
        )

    def face(self, lo, hi, axis: int, side: int, inward: bool, material: Material, shade: float):
        """The ``side`` (-1 min, +1 max) face of box [lo, hi] normal to ``axis``; ``inward``
        faces are seen from inside the box (room walls), the others from outside."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        coord = hi[axis] if side > 0 else lo[axis]
        facing = -side if inward else side
        n = np.zeros(3)
        n[axis] = facing
        if axis == self.down_axis:  # floor, ceiling, ground: first other axis runs along u
            u = np.zeros(3)
            u[min(a for a in range(3) if a != axis)] = 1.0
        else:  # a wall: u to the right of a viewer facing it, rows downwards
            u = np.cross(n, self.down)
        v = np.cross(u, n)
        qlo, qhi = lo.copy(), hi.copy()
        qlo[axis] = qhi[axis] = coord
        ua, va = int(np.argmax(np.abs(u))), int(np.argmax(np.abs(v)))
        self.quads.append(
            Quad(
                axis,
                float(coord),
                int(facing),
                qlo,
                qhi,
                ua,
                int(np.sign(u[ua])),
                va,
                int(np.sign(v[va])),
                material,
                float(shade),
            )
        )

    def box(self, lo, hi, materials, shades, skip=()):
        """The outside faces of box [lo, hi]; ``skip`` lists (axis, side) faces nobody can see."""
        for axis in range(3):
            for side in (-1, 1):
                if (axis, side) not in skip:
                    self.face(lo, hi, axis, side, False, materials(axis, side), shades[axis, side])


def _palette(rng, hue: float, spread: float, n: int, sat, val) -> np.ndarray:
    h = hue + rng.uniform(-spread, spread, n)
    return hsv_to_rgb(h, rng.uniform(*sat, n), rng.uniform(*val, n))


def _accents(rng, n: int, sat=(0.5, 0.95), val=(0.25, 0.95)) -> np.ndarray:
    """Colours of landmarks: any hue, so they stand out from the surface they sit on."""
    return hsv_to_rgb(rng.random(n), rng.uniform(*sat, n), rng.uniform(*val, n))


def _shades(rng, up_axis: int, up_sign: int) -> dict:
    """Brightness per face orientation from one light direction per scene (a sense of 3D)."""
    light = rng.normal(size=3)
    light[up_axis] = up_sign * abs(light[up_axis]) * 2 + up_sign  # mostly from above
    light /= np.linalg.norm(light)
    return {(a, s): float(0.72 + 0.28 * s * light[a]) for a in range(3) for s in (-1, 1)}


def _seen(quads: list[Quad], walk: Walkable, up_axis: int) -> tuple[Quad, ...]:
    """The quads whose visible side reaches the walkable volume (others can never be seen,
    such as the outer walls of the buildings around a plaza)."""
    lo, hi = np.zeros(3), np.zeros(3)
    lo[list(walk.horizontal)], hi[list(walk.horizontal)] = walk.lo, walk.hi
    lo[up_axis], hi[up_axis] = -np.inf, np.inf
    return tuple(
        q
        for q in quads
        if (q.facing > 0 and hi[q.axis] > q.coord) or (q.facing < 0 and lo[q.axis] < q.coord)
    )


def _overlaps(a_lo, a_hi, boxes, gap: float) -> bool:
    return any(np.all(a_lo < b_hi + gap) and np.all(b_lo - gap < a_hi) for b_lo, b_hi in boxes)


# ----------------------------------------------------------------------------- indoor


INDOOR_DENSITY = 64.0  # texels per metre: a texel is about one pixel at 2 m for 160x120 images


def _indoor(geo: np.random.Generator, tex: np.random.Generator, index: int, hue: float,
            cameras: np.ndarray | None = None) -> Scene:
    w, d, h = geo.uniform(5.0, 8.0), geo.uniform(4.5, 7.0), geo.uniform(2.6, 3.2)
    margin = 1.1  # keep cameras this far from walls; furniture stands in this band
    eye = (1.45, 1.75)
    if cameras is None:
        walk_lo = np.array([-w / 2 + margin, -d / 2 + margin])
        walk_hi = np.array([w / 2 - margin, d / 2 - margin])
    else:  # the cameras' footprint (centred on the origin), the room around it
        half = np.abs(cameras[:, [0, 2]]).max(axis=0) + FIT_PAD["indoor"]
        walk_lo, walk_hi = -half, half
        w, d = max(w, 2 * (half[0] + margin)), max(d, 2 * (half[1] + margin))
        height = -cameras[:, 1]
        h = max(h, float(height.max()) + FIT_HEADROOM)
        eye = (float(height.min()), float(height.max()))
    clearance = FIT_CLEARANCE["indoor"]
    room_lo, room_hi = np.array([-w / 2, -h, -d / 2]), np.array([w / 2, 0.0, d / 2])
    b = _Builder(tex, down_axis=1, down_sign=1)
    # The light comes from the ceiling: the indoor up is -y.
    shades = _shades(geo, up_axis=1, up_sign=-1)

    def surf(kind, spread=0.3, sat=(0.2, 0.8), val=(0.3, 0.95)):
        return b.material(
            kind,
            _palette(tex, hue + tex.uniform(-0.2, 0.2), spread, 4, sat, val),
            _accents(tex, 6),
            INDOOR_DENSITY,
        )

    for axis in (0, 2):
        for side in (-1, 1):
            b.face(room_lo, room_hi, axis, side, True, surf("wall"), shades[axis, -side])
    b.face(room_lo, room_hi, 1, 1, True, surf("floor", val=(0.2, 0.7)), shades[1, -1])
    b.face(
        room_lo,
        room_hi,
        1,
        -1,
        True,
        surf("ceiling", sat=(0.05, 0.3), val=(0.7, 0.95)),
        shades[1, 1],
    )

    placed: list[tuple[np.ndarray, np.ndarray]] = []
    n_standing = int(geo.integers(4, 8))
    tries = 0
    while len(placed) < n_standing and tries < 200:
        tries += 1
        pillar = geo.random() < 0.3
        if pillar:
            size = np.array([geo.uniform(0.25, 0.5), 0.0, 0.0])
            size[2] = size[0]
            height = h
        else:
            size = np.array([geo.uniform(0.5, 1.8), 0.0, geo.uniform(0.3, 0.7)])
            if geo.random() < 0.5:
                size = size[[2, 1, 0]]
            height = geo.uniform(0.5, 2.1)
        # Anywhere in the band between the walls and the walkable area.
        lo = np.array(
            [geo.uniform(-w / 2, w / 2 - size[0]), -height, geo.uniform(-d / 2, d / 2 - size[2])]
        )
        hi = lo + np.array([size[0], height, size[2]])
        # Stay clear of the walkable area by 0.3 m, so no camera is inside or against it.
        clear_lo = walk_lo - 0.3
        clear_hi = walk_hi + 0.3
        in_band = not (np.all(hi[[0, 2]] > clear_lo) and np.all(lo[[0, 2]] < clear_hi))
        if not in_band or _overlaps(lo, hi, placed, 0.15) or _near(lo, hi, cameras, clearance):
            continue
        # Snap to a wall when close: nothing can see the gap, and it saves a face.
        for axis, half in ((0, w / 2), (2, d / 2)):
            if lo[axis] < -half + 0.25:
                hi[axis] -= lo[axis] + half
                lo[axis] = -half
            if hi[axis] > half - 0.25:
                lo[axis] += half - hi[axis]
                hi[axis] = half
        placed.append((lo, hi))
        m = surf("object", spread=0.5, sat=(0.3, 0.85), val=(0.3, 0.85))
        skip = {(1, 1)} | ({(1, -1)} if pillar else set())
        skip |= {
            (a, s)
            for a, s in ((0, -1), (0, 1), (2, -1), (2, 1))
            if (lo if s < 0 else hi)[a] == (room_lo if s < 0 else room_hi)[a]
        }
        b.box(lo, hi, lambda a, s, m=m: m, shades, skip)

    # Lamps and ducts hanging over the walkable area, above head height.
    for _ in range(int(geo.integers(1, 4))):
        drop = geo.uniform(0.15, min(0.45, h - 2.3))
        size = geo.uniform(0.3, 0.9, 2)
        cx = _along(geo, walk_lo[0], walk_hi[0] - size[0])
        cz = _along(geo, walk_lo[1], walk_hi[1] - size[1])
        lo, hi = np.array([cx, -h, cz]), np.array([cx + size[0], -h + drop, cz + size[1]])
        if _overlaps(lo, hi, placed, 0.1) or _near(lo, hi, cameras, clearance):
            continue
        placed.append((lo, hi))
        m = surf("object", spread=0.5, sat=(0.4, 0.9), val=(0.5, 0.95))
        b.box(lo, hi, lambda a, s, m=m: m, shades, {(1, -1)})

    # Low tables and crates on the walkable floor, at least 0.6 m below the lowest eye: the
    # camera passes over them, and their parallax against the walls says where it is.
    for _ in range(int(geo.integers(2, 5))):
        size = geo.uniform(0.4, 1.2, 2)
        height = geo.uniform(0.25, 0.85)
        cx = _along(geo, walk_lo[0], walk_hi[0] - size[0])
        cz = _along(geo, walk_lo[1], walk_hi[1] - size[1])
        lo, hi = np.array([cx, -height, cz]), np.array([cx + size[0], 0.0, cz + size[1]])
        if _overlaps(lo, hi, placed, 0.3) or _near(lo, hi, cameras, clearance):
            continue
        placed.append((lo, hi))
        m = surf("object", spread=0.5, sat=(0.4, 0.9), val=(0.3, 0.9))
        b.box(lo, hi, lambda a, s, m=m: m, shades, {(1, 1)})

    walk = Walkable(
        (0, 2), (float(walk_lo[0]), float(walk_lo[1])), (float(walk_hi[0]), float(walk_hi[1])), eye
    )
    return Scene("indoor", index, np.array([0.0, -1.0, 0.0]), _seen(b.quads, walk, 1), walk, None)


# ----------------------------------------------------------------------------- outdoor


# Texels per metre outdoors: a 160x120 image's pixel spans about 10 cm on a facade 15 m away.
FACADE_DENSITY = 8.0
OBJECT_DENSITY = 16.0  # kiosks and posts, seen from a few metres
PLAZA_DENSITY = 6.0  # the ground, seen at grazing angles
TOWER_DENSITY = 3.0  # far towers, 80 m away or more
FAR_DENSITY = 1.5  # ground outside the plaza


def _outdoor(geo: np.random.Generator, tex: np.random.Generator, index: int, hue: float,
             cameras: np.ndarray | None = None) -> Scene:
    lx, ly = geo.uniform(24.0, 40.0), geo.uniform(20.0, 32.0)
    gap = geo.uniform(5.0, 9.0)  # from the walkable edge to the building line
    eye = (1.5, 1.8)
    if cameras is not None:  # a plaza at least as large as the cameras' footprint
        reach = np.abs(cameras[:, :2]).max(axis=0) + FIT_PAD["outdoor"]
        lx, ly = max(lx, 2 * float(reach[0])), max(ly, 2 * float(reach[1]))
        eye = (float(cameras[:, 2].min()), float(cameras[:, 2].max()))
    clearance = FIT_CLEARANCE["outdoor"]
    b = _Builder(tex, down_axis=2, down_sign=-1)
    shades = _shades(geo, up_axis=2, up_sign=1)
    placed: list[tuple[np.ndarray, np.ndarray]] = []

    def building(lo, hi, density=FACADE_DENSITY):
        wall = _palette(tex, hue + tex.uniform(-0.25, 0.25), 0.08, 3, (0.1, 0.55), (0.45, 0.9))
        # One material per face, so no two facades are alike even on one block.
        mats = {
            k: b.material("facade", wall, _accents(tex, 6), density)
            for k in ((0, -1), (0, 1), (1, -1), (1, 1))
        }
        b.box(lo, hi, lambda a, s: mats[a, s], shades, {(2, -1), (2, 1)})
        placed.append((lo, hi))

    def free(lo, hi, gap: float) -> bool:
        return not _overlaps(lo, hi, placed, gap) and not _near(lo, hi, cameras, clearance)

    # A ring of blocks along the four sides, separated by streets.
    ex, ey = lx / 2 + gap, ly / 2 + gap
    for axis, half_along, front in ((0, ex, ey), (1, ey, ex)):
        for side in (-1, 1):
            pos = -half_along - geo.uniform(8, 14)
            while pos < half_along + 4:
                width = geo.uniform(8.0, 18.0)
                depth = geo.uniform(8.0, 15.0)
                height = geo.uniform(8.0, 26.0)
                lo = np.zeros(3)
                hi = np.zeros(3)
                other = 1 - axis
                lo[axis], hi[axis] = pos, pos + width
                near = front + geo.uniform(-1.0, 2.0)
                lo[other], hi[other] = (near, near + depth) if side > 0 else (-near - depth, -near)
                hi[2] = height
                if free(lo, hi, 0.5):
                    building(lo, hi)
                pos += width + geo.uniform(0.0, 7.0)

    # Kiosks, monuments and posts between the walkable area and the buildings.
    for _ in range(int(geo.integers(5, 10))):
        post = geo.random() < 0.4
        size = (
            np.array([0.25, 0.25, geo.uniform(3.0, 6.0)])
            if post
            else np.array([geo.uniform(1.0, 4.0), geo.uniform(1.0, 4.0), geo.uniform(1.0, 4.0)])
        )
        half = size[:2].max() / 2
        if gap - 1.0 - half <= 0.8 + half:
            continue
        ring = geo.uniform(0.8 + half, gap - 1.0 - half)
        t = geo.uniform(-1, 1)
        side = geo.choice([-1, 1])
        centre = (
            np.array([t * ex, side * (ly / 2 + ring)])
            if geo.random() < 0.5
            else np.array([side * (lx / 2 + ring), t * ey])
        )
        lo = np.array([*(centre - size[:2] / 2), 0.0])
        hi = lo + size
        if not free(lo, hi, 0.5):
            continue
        placed.append((lo, hi))
        m = b.material(
            "object", _accents(tex, 3, (0.2, 0.8), (0.3, 0.9)), _accents(tex, 5), OBJECT_DENSITY
        )
        b.box(lo, hi, lambda a, s, m=m: m, shades, {(2, -1)})

    # Far towers: skyline landmarks seen through the streets and over roofs (beyond the ring
    # of blocks also around a large fitted plaza).
    beyond = 0.0 if cameras is None else max(0.0, max(ex, ey) + 40.0 - 80.0)
    for _ in range(int(geo.integers(3, 6))):
        ang, dist = geo.uniform(0, 2 * np.pi), geo.uniform(80.0, 130.0) + beyond
        c = dist * np.array([np.cos(ang), np.sin(ang)])
        size = np.array([*geo.uniform(8.0, 20.0, 2), geo.uniform(35.0, 70.0)])
        lo, hi = np.array([*(c - size[:2] / 2), 0.0]), np.array([*(c + size[:2] / 2), size[2]])
        if free(lo, hi, 1.0):
            building(lo, hi, TOWER_DENSITY)

    # Ground: a detailed plaza surrounded by four coarse strips out to 120 m (beyond, less
    # than a degree below the horizon, the sky's hills take over).
    inner = ex + 20.0, ey + 20.0
    far = 120.0 + beyond
    plaza = b.material(
        "ground",
        _palette(tex, hue + 0.5, 0.35, 5, (0.15, 0.6), (0.25, 0.75)),
        _accents(tex, 6, (0.3, 0.8), (0.2, 0.8)),
        PLAZA_DENSITY,
    )
    b.face([-inner[0], -inner[1], -1], [inner[0], inner[1], 0], 2, 1, False, plaza, shades[2, 1])
    for lo, hi in (
        ([-far, inner[1]], [far, far]),
        ([-far, -far], [far, -inner[1]]),
        ([-far, -inner[1]], [-inner[0], inner[1]]),
        ([inner[0], -inner[1]], [far, inner[1]]),
    ):
        m = b.material(
            "ground",
            _palette(tex, hue + 0.3, 0.15, 4, (0.2, 0.6), (0.25, 0.6)),
            _accents(tex, 4, (0.2, 0.6), (0.2, 0.6)),
            FAR_DENSITY,
        )
        b.face([*lo, -1], [*hi, 0], 2, 1, False, m, shades[2, 1])

    sky = b.material(
        "sky",
        _palette(tex, 0.58 + tex.uniform(-0.08, 0.08), 0.03, 3, (0.3, 0.7), (0.6, 1.0)),
        _accents(tex, 5, (0.2, 0.5), (0.3, 0.6)),
        0.0,
    )
    if cameras is None:
        walk = Walkable((0, 1), (-lx / 2, -ly / 2), (lx / 2, ly / 2), eye)
    else:
        walk = Walkable((0, 1), (-float(reach[0]), -float(reach[1])),
                        (float(reach[0]), float(reach[1])), eye)
    return Scene("outdoor", index, np.array([0.0, 0.0, 1.0]), _seen(b.quads, walk, 2), walk, sky)
