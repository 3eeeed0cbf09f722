"""Procedural textures whose every region looks different.

A pose regressor can only learn where a camera is if no two views look alike. These textures
therefore never repeat: each surface gets its own random fields at several scales (a few
metres down to a few centimetres) plus large random shapes (discs, bars, frames, windows)
that give it unique, edge-rich landmarks. Nothing is tiled. Textures are float32 RGB in
[0, 1], shape ``(rows, cols, 3)``, row 0 at the top (or the start of the surface's v axis).
"""

from __future__ import annotations

import numpy as np


def hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """RGB (..., 3) in [0, 1] from hue (turns), saturation and value, each (...)."""
    h = np.mod(h, 1.0) * 6.0
    i = np.floor(h).astype(np.int64) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack(c, -1)
            for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))
        ]
    )
    return np.take_along_axis(table, i[None, ..., None], 0)[0]


def _interp(n_out: int, cells: int, wrap: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Knot indices (i0, i1) and smoothstep weight of i1 for n_out samples over ``cells``."""
    s = (np.arange(n_out) + 0.5) / n_out * cells
    i0 = np.minimum(np.floor(s).astype(np.int64), cells - 1)
    f = s - i0
    f = (f * f * (3 - 2 * f)).astype(np.float32)  # continuous slope: no creases at knots
    i1 = (i0 + 1) % cells if wrap else i0 + 1
    return i0, i1, f


def value_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cells: tuple[int, int],
    channels: int = 1,
    wrap_cols: bool = False,
) -> np.ndarray:
    """Smooth random field (rows, cols, channels) in [0, 1] with ``cells`` random knots per axis.

    ``wrap_cols`` makes the field periodic along columns (for panoramas such as the sky).
    """
    rows, cols = shape
    gr, gc = max(1, int(cells[0])), max(1, int(cells[1]))
    knots = rng.random((channels, gr + 1, gc if wrap_cols else gc + 1), dtype=np.float32)
    r0, r1, fr = _interp(rows, gr, False)
    c0, c1, fc = _interp(cols, gc, wrap_cols)
    fr = fr[None, :, None]
    along = knots[:, r0] * (1 - fr) + knots[:, r1] * fr  # (channels, rows, knots_c)
    out = along[:, :, c0] * (1 - fc) + along[:, :, c1] * fc  # contiguous gathers: fast
    return np.moveaxis(out, 0, -1)


def multiscale(
    rng: np.random.Generator,
    shape: tuple[int, int],
    density: float,
    scales_m: tuple[float, ...],
    amplitudes: tuple[float, ...],
    channels: int = 1,
) -> np.ndarray:
    """Sum of value-noise octaves, centred on 0; ``scales_m`` are feature sizes in metres.

    Octaves finer than two texels cannot be seen at this density and are left out.
    """
    out = np.zeros((*shape, channels), np.float32)
    for scale, amp in zip(scales_m, amplitudes, strict=True):
        if scale * density < 2.0:
            continue
        cells = (
            max(1, round(shape[0] / (scale * density))),
            max(1, round(shape[1] / (scale * density))),
        )
        out += amp * (value_noise(rng, shape, cells, channels) - 0.5)
    return out


def _upsample(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an RGB float image in [0, 1] (rows, cols, 3) to ``shape``.

    Through 8-bit PIL: several times faster than numpy and the field is smooth anyway.
    """
    from PIL import Image

    small = Image.fromarray(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8))
    big = small.resize((shape[1], shape[0]), Image.Resampling.BILINEAR)
    return np.asarray(big, np.float32) * np.float32(1 / 255)


def _paint(tex: np.ndarray, mask: np.ndarray, r0: int, c0: int, colour: np.ndarray) -> None:
    """Alpha-blend ``colour`` into ``tex`` where ``mask`` (a window at r0, c0) is > 0."""
    h, w = mask.shape
    view = tex[r0 : r0 + h, c0 : c0 + w]
    m = mask[: view.shape[0], : view.shape[1], None]
    view *= 1 - m
    view += m * colour


def _soft(d: np.ndarray) -> np.ndarray:
    """Coverage from a signed distance in texels (negative inside): one-texel antialiased edge."""
    return np.clip(0.5 - d, 0.0, 1.0)


def add_shapes(
    rng: np.random.Generator,
    tex: np.ndarray,
    density: float,
    count: int,
    size_m: tuple[float, float],
    colours: np.ndarray,
) -> None:
    """Paint ``count`` random discs, rings, rectangles, frames and bars onto ``tex`` in place."""
    rows, cols = tex.shape[:2]
    for _ in range(count):
        kind = rng.integers(5)
        colour = colours[rng.integers(len(colours))] * rng.uniform(0.7, 1.15)
        colour = np.clip(colour + rng.normal(0, 0.06, 3), 0, 1).astype(np.float32)
        sh = rng.uniform(*size_m) * density
        sw = sh * rng.uniform(0.5, 2.0)
        cr, cc = rng.uniform(0, rows), rng.uniform(0, cols)
        r0, r1 = int(max(0, cr - sh / 2 - 2)), int(min(rows, cr + sh / 2 + 2))
        c0, c1 = int(max(0, cc - sw / 2 - 2)), int(min(cols, cc + sw / 2 + 2))
        if r1 <= r0 or c1 <= c0:
            continue
        y = (np.arange(r0, r1, dtype=np.float32) + 0.5 - cr)[:, None]
        x = (np.arange(c0, c1, dtype=np.float32) + 0.5 - cc)[None, :]
        if kind == 0:  # ellipse
            rad = np.sqrt((y / (sh / 2)) ** 2 + (x / (sw / 2)) ** 2)
            d = (rad - 1) * min(sh, sw) / 2
        elif kind == 1:  # ring
            rad = np.sqrt(y**2 + x**2)
            d = np.abs(rad - sh * 0.38) - sh * rng.uniform(0.05, 0.14)
        elif kind == 2:  # rectangle
            d = np.maximum(np.abs(y) - sh / 2, np.abs(x) - sw / 2)
        elif kind == 3:  # frame (rectangle outline)
            box = np.maximum(np.abs(y) - sh / 2, np.abs(x) - sw / 2)
            d = np.abs(box + sh * 0.08) - sh * 0.06
        else:  # slanted bar
            ang = rng.uniform(0, np.pi)
            along = x * np.cos(ang) + y * np.sin(ang)
            across = -x * np.sin(ang) + y * np.cos(ang)
            d = np.maximum(np.abs(across) - sh * 0.12, np.abs(along) - max(sh, sw) / 2)
        _paint(tex, _soft(d), r0, c0, colour)


def surface(
    rng: np.random.Generator,
    size_m: tuple[float, float],
    density: float,
    palette: np.ndarray,
    accents: np.ndarray,
    shapes_per_m2: float,
    shape_size_m: tuple[float, float],
    contrast: float = 1.0,
) -> np.ndarray:
    """A unique texture for a ``(height_m, width_m)`` surface, ``density`` texels per metre.

    Layers, coarse to fine: a colour field mixing the ``palette`` region by region (a few
    regions per surface), colour and luminance noise at decimetres and centimetres, then
    random shapes (``shapes_per_m2``, sizes in ``shape_size_m``) in ``accents`` colours.
    """
    shape = (max(2, round(size_m[0] * density)), max(2, round(size_m[1] * density)))
    # Everything coarser than 0.3 m is computed on a grid of at most 10 texels per metre and
    # upsampled: it carries the surface's unique large-scale look at a fraction of the cost.
    cd = min(density, 10.0)
    coarse = (max(2, round(size_m[0] * cd)), max(2, round(size_m[1] * cd)))
    k = len(palette)
    region = 1.0  # metres per knot of the colour field
    cells = tuple(int(np.clip(round(m / region), 1, 8)) for m in size_m)
    w = np.exp(6.0 * value_noise(rng, coarse, cells, k))
    w /= w.sum(-1, keepdims=True)
    field = w @ palette.astype(np.float32)
    field += contrast * multiscale(rng, coarse, cd, (1.0, 0.3), (0.2, 0.1), 3)
    tex = _upsample(field, shape) if coarse != shape else field
    # Grain at about a decimetre and a few centimetres, never finer than the texels resolve.
    fine = (max(0.12, 4.0 / density), max(0.04, 2.0 / density))
    tex *= 1 + contrast * multiscale(rng, shape, density, fine, (0.25, 0.12), 1)
    # At most one shape per 2000 texels: more would only be noise at this density.
    cap = 1 + shape[0] * shape[1] // 2000
    count = min(cap, int(rng.poisson(shapes_per_m2 * size_m[0] * size_m[1])) + 1)
    add_shapes(rng, tex, density, count, shape_size_m, accents)
    return np.clip(tex, 0.0, 1.0)


def _rect(
    tex: np.ndarray,
    top: float,
    left: float,
    h: float,
    w: float,
    density: float,
    colour: np.ndarray,
    shade_top: float = 1.0,
) -> None:
    """Fill a rectangle given in metres (from the texture's top-left) with a vertical gradient."""
    r0, r1 = max(0, round(top * density)), min(tex.shape[0], round((top + h) * density))
    c0, c1 = max(0, round(left * density)), min(tex.shape[1], round((left + w) * density))
    if r1 > r0 and c1 > c0:
        ramp = shade_top + (1.0 - shade_top) * np.arange(r1 - r0, dtype=np.float32) / (r1 - r0)
        tex[r0:r1, c0:c1] = np.minimum(colour * ramp[:, None, None], 1.0)


def facade(
    rng: np.random.Generator,
    size_m: tuple[float, float],
    density: float,
    palette: np.ndarray,
    accents: np.ndarray,
) -> np.ndarray:
    """A building face: weathered wall, irregular windows per storey, shopfronts and signs.

    Window columns, sizes and glass colours are drawn per face and jittered per window, so no
    two stretches of a facade are identical.
    """
    height, width = size_m
    tex = surface(rng, size_m, density, palette, accents, 0.004, (2.0, 6.0), contrast=0.6)
    ground, storey = rng.uniform(3.5, 5.0), rng.uniform(2.9, 4.0)
    win_w, win_h = rng.uniform(0.7, 1.6), rng.uniform(1.1, 2.0)
    frame = np.clip(palette[0] * rng.uniform(0.4, 1.4), 0, 1)
    glass_hue = rng.uniform(0.5, 0.7)

    x = rng.uniform(0.3, 2.0)  # shopfronts, doors and their signs along the ground floor
    while x < width - 1.0:
        w = min(rng.uniform(1.2, 5.0), width - x - 0.3)
        colour = accents[rng.integers(len(accents))]
        door_h = rng.uniform(2.2, min(3.2, ground - 0.4))
        _rect(tex, height - door_h, x, door_h, w, density, colour * rng.uniform(0.3, 0.7), 0.7)
        _rect(tex, height - door_h - 0.6, x, 0.5, w, density, colour, 1.0)
        x += w + rng.uniform(0.5, 3.5)

    columns = []
    x = rng.uniform(0.6, 2.0)
    while x < width - win_w - 0.4:
        columns.append(x)
        x += win_w + rng.uniform(0.5, 2.2)
    top = height - ground - storey  # top of the first upper storey, metres from the roofline
    n_storeys = max(0, int(np.floor((top + storey - 0.5 - win_h) / storey)) + 1)
    lit = rng.random((n_storeys, len(columns))) < 0.25
    glass = hsv_to_rgb(
        glass_hue + rng.uniform(-0.08, 0.08, lit.shape),
        rng.uniform(0.1, 0.5, lit.shape),
        np.where(lit, rng.uniform(0.6, 0.95, lit.shape), rng.uniform(0.1, 0.4, lit.shape)),
    ).astype(np.float32)
    bricked = rng.random(lit.shape) < 0.12  # a bricked-up window now and then
    jitter = rng.uniform(0.9, 1.1, lit.shape)
    for i in range(n_storeys):
        sill = top - i * storey + storey - 0.9
        for j, cx in enumerate(columns):
            wh = win_h * jitter[i, j]
            if bricked[i, j] or sill - wh < 0.3:
                continue
            _rect(tex, sill - wh - 0.1, cx - 0.1, wh + 0.2, win_w + 0.2, density, frame)
            _rect(tex, sill - wh, cx, wh, win_w, density, glass[i, j], 1.35)
    return tex


SKY_ROWS, SKY_COLS = 192, 1024
SKY_ELEVATION_DEG = (-20.0, 75.0)  # rows run from the top (75 deg) down to -20 deg


def sky(rng: np.random.Generator, palette: np.ndarray, accents: np.ndarray) -> np.ndarray:
    """A panorama (SKY_ROWS, SKY_COLS, 3): columns cover azimuth 0..360 deg (periodic), rows
    elevation SKY_ELEVATION_DEG top to bottom. Hills, a sun and clouds make every heading
    look different."""
    top, bottom = SKY_ELEVATION_DEG
    el = np.linspace(top, bottom, SKY_ROWS, dtype=np.float32)[:, None, None]
    shape = (SKY_ROWS, SKY_COLS)
    mix = np.clip(el / 60.0, 0, 1)
    tex = (1 - mix) * np.clip(palette[0] * 1.25, 0, 1) + mix * palette[1] * 0.8
    tex = np.broadcast_to(tex, (*shape, 3)).copy()
    cloud = (
        value_noise(rng, shape, (4, 24), 1, True) * 0.6
        + value_noise(rng, shape, (10, 64), 1, True) * 0.4
    )
    cover = np.clip((cloud - rng.uniform(0.5, 0.62)) * 5, 0, 1) * (el > 2)
    tex = tex * (1 - cover) + cover * np.float32(0.93)
    az = (np.arange(SKY_COLS) + 0.5) / SKY_COLS * 360.0
    sun_az, sun_el = rng.uniform(0, 360), rng.uniform(15, 50)
    d_az = (az[None, :] - sun_az + 180) % 360 - 180
    dist = np.sqrt((d_az * np.cos(np.deg2rad(sun_el))) ** 2 + (el[..., 0] - sun_el) ** 2)
    glow = np.clip(1.2 - dist / 4.0, 0, 1)[..., None]
    tex = tex * (1 - glow) + glow * np.array([1.0, 0.97, 0.85], np.float32)
    # Two ranges of hills; the nearer one darker, both hazy towards the horizon.
    for far, colour in ((1, accents[0]), (0, accents[1])):
        profile = (
            value_noise(rng, (1, SKY_COLS), (1, 10), 1, True)[0, :, 0] * 6
            + value_noise(rng, (1, SKY_COLS), (1, 40), 1, True)[0, :, 0] * 2
            + (3 if far else 0.5)
        )
        ground = el[..., 0] < profile[None, :]
        c = colour * (0.5 if far else 0.35) + tex[..., :] * (0.45 if far else 0.2)
        tex = np.where(ground[..., None], c, tex)
    return np.clip(tex, 0, 1).astype(np.float32)


def paint(
    kind: str,
    rng: np.random.Generator,
    size_m: tuple[float, float],
    density: float,
    palette: np.ndarray,
    accents: np.ndarray,
) -> np.ndarray:
    """The texture for a surface of one material ``kind`` (see scenes.Material)."""
    if kind == "sky":
        return sky(rng, palette, accents)
    if kind == "facade":
        return facade(rng, size_m, density, palette, accents)
    shapes, sizes, contrast = {
        "wall": (1.5, (0.1, 1.0), 1.0),
        "floor": (1.0, (0.2, 1.2), 0.8),
        "ceiling": (0.25, (0.2, 1.0), 0.6),
        "object": (2.0, (0.06, 0.4), 1.0),
        "ground": (0.06, (0.5, 6.0), 0.8),
    }[kind]
    return surface(rng, size_m, density, palette, accents, shapes, sizes, contrast)
