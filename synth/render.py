"""Exact, vectorised ray casting of a synthetic world through a pinhole camera.

Every pixel's ray is intersected with every rectangle that faces the camera (one numpy
outer product per axis), the nearest hit is kept and its texture sampled bilinearly, so the
image is an exact function of the pose. Rays that hit nothing show the sky.

Camera model (:class:`Camera`): square pixels, focal length ``585/640 * width`` (7Scenes'
Kinect ratio, about 57 deg horizontal field of view), principal point at the image centre.
Pixel ``(col, row)`` is centred on image coordinates ``(col, row)`` (OpenCV's convention),
so its ray is ``K^-1 @ (col, row, 1)`` in camera axes x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from msapr.synth.scenes import Scene
from msapr.synth.textures import SKY_COLS, SKY_ELEVATION_DEG, SKY_ROWS, paint

FOCAL_RATIO = 585.0 / 640.0
# Pixels are traced in tiles; each tile only tests the quads inside its own frustum, so a
# ray meets a handful of candidates instead of every face of the world.
TILE = 32


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels (OpenCV convention: pixel centres at integer coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def for_size(cls, width: int, height: int) -> Camera:
        f = FOCAL_RATIO * width
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @cached_property
    def rays(self) -> np.ndarray:
        """(H*W, 3) camera-frame ray directions (z = 1), row-major over pixels."""
        col, row = np.meshgrid(np.arange(self.width), np.arange(self.height))
        x = (col.ravel() - self.cx) / self.fx
        y = (row.ravel() - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], -1)


class Renderer:
    """Renders one scene; paints its textures once (on construction) into one atlas.

    >>> img = Renderer(scene, Camera.for_size(160, 120)).render(c2w)   # (120, 160, 3) uint8
    """

    def __init__(self, scene: Scene, camera: Camera):
        self.scene, self.camera = scene, camera
        quads = scene.quads
        # Faces sharing a material (one cabinet's sides) share its colours, but each face is
        # painted from its own seed, so that opposite faces of a box never look the same.
        textures = [
            paint(
                q.material.kind,
                np.random.default_rng([q.material.seed, i]),
                q.size_m,
                q.material.density,
                q.material.palette,
                q.material.accents,
            )
            for i, q in enumerate(quads)
        ]
        rows = np.array([t.shape[0] for t in textures])
        cols = np.array([t.shape[1] for t in textures])
        offset = np.concatenate([[0], np.cumsum(rows * cols)[:-1]])
        # Each face's shade is baked into its texels: one multiply less per pixel.
        self._atlas = np.concatenate(
            [t.reshape(-1, 3) * np.float32(q.shade) for t, q in zip(textures, quads, strict=True)]
        ).astype(np.float32)
        self._texel_index = np.stack([offset, cols, rows], -1).astype(np.int64)  # (Q, 3)
        # Texture coordinates as affine functions of the hit point: col = X @ U - u0 etc.
        # (density and sign folded in, minus half a texel: texel centres are at +0.5).
        tab = np.zeros((len(quads), 8), np.float64)
        for i, q in enumerate(quads):
            d = q.material.density
            tab[i, q.u_axis] = q.u_sign * d
            tab[i, 3] = q.u0 * d + 0.5
            tab[i, 4 + q.v_axis] = q.v_sign * d
            tab[i, 7] = q.v0 * d + 0.5
        self._texmap = tab.astype(np.float32)

        # Geometry, one row per quad: normal axis, in-plane axes b < e, plane, facing, bounds.
        self._axis = np.array([q.axis for q in quads], np.int64)
        other = np.array([[a for a in range(3) if a != q.axis] for q in quads], np.int64)
        self._b, self._e = other[:, 0], other[:, 1]
        self._coord = np.array([q.coord for q in quads], np.float64)
        self._facing = np.array([q.facing for q in quads], np.float64)
        lo = np.array([q.lo for q in quads], np.float64)
        hi = np.array([q.hi for q in quads], np.float64)
        n = np.arange(len(quads))
        # A hair of slack so rays along shared edges of adjacent faces never slip through.
        self._lo_b, self._hi_b = lo[n, self._b] - 1e-4, hi[n, self._b] + 1e-4
        self._lo_e, self._hi_e = lo[n, self._e] - 1e-4, hi[n, self._e] + 1e-4
        corners = np.repeat(lo[:, None, :], 4, axis=1)
        for k, (use_b, use_e) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
            corners[n, k, self._b] = (hi if use_b else lo)[n, self._b]
            corners[n, k, self._e] = (hi if use_e else lo)[n, self._e]
        self._corners = corners  # (Q, 4, 3)
        self._tiles = self._make_tiles()

        self._sky = None
        if scene.sky is not None:
            m = scene.sky
            self._sky = paint(
                "sky", np.random.default_rng(m.seed), (0, 0), 0, m.palette, m.accents
            ).reshape(-1, 3)
            up = np.asarray(scene.up, np.float64)
            e0, e1 = (np.eye(3)[a] for a in scene.walkable.horizontal)
            self._sky_axes = np.stack([e0, e1, up]).astype(np.float32)

    def _make_tiles(self) -> list[tuple[slice, np.ndarray]]:
        """Tiles as (slice of the tile-ordered rays, inward normals (4, 3) of the tile's side
        planes in camera axes); sets ``_order``, the pixel index of each tile-ordered ray."""
        cam = self.camera
        tiles, order, start = [], [], 0
        for r0 in range(0, cam.height, TILE):
            for c0 in range(0, cam.width, TILE):
                r1, c1 = min(r0 + TILE, cam.height), min(c0 + TILE, cam.width)
                rr, cc = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij")
                order.append((rr * cam.width + cc).ravel())
                # Bounds one pixel beyond the outer pixel centres: conservative.
                xl, xr = (c0 - 1 - cam.cx) / cam.fx, (c1 - cam.cx) / cam.fx
                yt, yb = (r0 - 1 - cam.cy) / cam.fy, (r1 - cam.cy) / cam.fy
                normals = np.array([[1, 0, -xl], [-1, 0, xr], [0, 1, -yt], [0, -1, yb]], float)
                tiles.append((slice(start, start + len(order[-1])), normals))
                start += len(order[-1])
        self._order = np.concatenate(order)
        self._unorder = np.argsort(self._order)
        self._tile_rays = cam.rays[self._order]
        return tiles

    # ------------------------------------------------------------------ geometry

    def _candidates(self, origin: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Quads facing the camera and in front of it, with their corners in camera axes."""
        front = self._facing * (origin[self._axis] - self._coord) > 0  # back faces are unseen
        idx = np.nonzero(front)[0]
        cam = (self._corners[idx] - origin) @ rot  # (K, 4, 3) = R^T (X - o)
        keep = (cam[..., 2] > 0).any(axis=1)
        return idx[keep], cam[keep]

    def trace(
        self, origin: np.ndarray, dirs: np.ndarray, quads: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit of rays ``origin + t * dirs`` (dirs (N, 3), world frame, any length).

        Only ``quads`` (indices; default all) are tested, back faces never count. Returns ``t``
        (N,) (inf where nothing is hit) and the hit quad's index (N,), -1 where none.
        """
        o = np.asarray(origin, np.float64)
        idx = np.arange(len(self._axis)) if quads is None else np.asarray(quads, np.int64)
        idx = idx[self._facing[idx] * (o[self._axis[idx]] - self._coord[idx]) > 0]
        n = len(dirs)
        if len(idx) == 0:
            return np.full(n, np.inf, np.float32), np.full(n, -1, np.int64)
        d = np.asarray(dirs, np.float32)
        a, b, e = self._axis[idx], self._b[idx], self._e[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self._coord[idx] - o[a]).astype(np.float32) / d[:, a]  # (N, K)
            pb = d[:, b] * t
            ok = (pb >= (self._lo_b[idx] - o[b]).astype(np.float32)) & (t > 0)
            ok &= pb <= (self._hi_b[idx] - o[b]).astype(np.float32)
            pe = d[:, e] * t
            ok &= pe >= (self._lo_e[idx] - o[e]).astype(np.float32)
            ok &= pe <= (self._hi_e[idx] - o[e]).astype(np.float32)
        t = np.where(ok, t, np.float32(np.inf))
        j = np.argmin(t, axis=1)
        best = t[np.arange(n), j]
        return best, np.where(np.isfinite(best), idx[j], -1)

    # ------------------------------------------------------------------ appearance

    def surface_colour(self, quad: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Shaded colour (N, 3) in [0, 1] of world ``points`` (N, 3) lying on quads ``quad`` (N,).

        This is the texture a point shows: bilinear in the quad's texture, times its shade.
        """
        quad = np.asarray(quad, np.int64)
        p = np.asarray(points, np.float32)
        # np.take on rows is several times faster than fancy indexing for these gathers.
        m = np.take(self._texmap, quad, axis=0)  # (N, 8)
        offset, cols, rows = np.take(self._texel_index, quad, axis=0).T
        cu = np.einsum("ij,ij->i", p, m[:, 0:3]) - m[:, 3]
        cv = np.einsum("ij,ij->i", p, m[:, 4:7]) - m[:, 7]
        cu = np.clip(cu, 0, cols - 1)
        cv = np.clip(cv, 0, rows - 1)
        c0, r0 = cu.astype(np.int64), cv.astype(np.int64)  # non-negative: truncation is floor
        fu, fv = (cu - c0)[:, None], (cv - r0)[:, None]
        i00 = offset + r0 * cols + c0
        i01 = i00 + (np.minimum(c0 + 1, cols - 1) - c0)
        down = (np.minimum(r0 + 1, rows - 1) - r0) * cols
        a = self._atlas
        t00, t01 = np.take(a, i00, axis=0), np.take(a, i01, axis=0)
        t10, t11 = np.take(a, i00 + down, axis=0), np.take(a, i01 + down, axis=0)
        top = t00 + (t01 - t00) * fu
        bot = t10 + (t11 - t10) * fu
        return top + (bot - top) * fv

    def sky_colour(self, dirs: np.ndarray) -> np.ndarray:
        """Colour (N, 3) of the sky (or black indoors) in world directions ``dirs`` (N, 3)."""
        if self._sky is None:
            return np.zeros((len(dirs), 3), np.float32)
        local = np.asarray(dirs, np.float32) @ self._sky_axes.T
        az = np.arctan2(local[:, 1], local[:, 0])
        el = np.degrees(np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1])))
        col = (np.floor(az / (2 * np.pi) * SKY_COLS).astype(np.int64)) % SKY_COLS
        top, bottom = SKY_ELEVATION_DEG
        row = np.clip(((top - el) / (top - bottom) * SKY_ROWS).astype(np.int64), 0, SKY_ROWS - 1)
        return self._sky[row * SKY_COLS + col]

    # ------------------------------------------------------------------ images

    def render(self, c2w: np.ndarray) -> np.ndarray:
        """The image (H, W, 3) uint8 seen from the 4x4 camera-to-world pose ``c2w``."""
        c2w = np.asarray(c2w, np.float64)
        rot, origin = c2w[:3, :3], c2w[:3, 3]
        dirs = (self._tile_rays @ rot.T).astype(np.float32)  # tile order
        t = np.empty(len(dirs), np.float32)
        q = np.empty(len(dirs), np.int64)
        cand, corners = self._candidates(origin, rot)
        for span, normals in self._tiles:
            # A quad is outside the tile's frustum if all its corners lie beyond one side plane.
            inside = ~((corners @ normals.T) < 0).all(axis=1).any(axis=1)
            t[span], q[span] = self.trace(origin, dirs[span], cand[inside])
        hit = q >= 0
        if hit.all():
            out = self.surface_colour(q, origin.astype(np.float32) + t[:, None] * dirs)
        else:
            out = np.empty((len(dirs), 3), np.float32)
            out[hit] = self.surface_colour(
                q[hit], origin.astype(np.float32) + t[hit, None] * dirs[hit]
            )
            out[~hit] = self.sky_colour(dirs[~hit])
        img = np.take(np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8), self._unorder, axis=0)
        return img.reshape(self.camera.height, self.camera.width, 3)
