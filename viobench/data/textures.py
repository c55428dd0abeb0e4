"""Procedural grayscale textures for the synthetic street world (road, facades, bark, leaves, sky).

Every texture is a uint8 image generated from a seeded ``numpy.random.Generator``; nothing here uses
global random state, so the same generator state gives byte-identical textures. Textures that tile
are generated periodic (value noise built from a periodic random grid), so they wrap without seams.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Texture:
    """One material: ``image`` row 0 is the lowest texel row (height ``v0_m`` above the reference).

    ``ppm`` texels per metre; ``wrap_x``/``wrap_y`` say whether the image tiles in that direction.
    """

    name: str
    image: np.ndarray  # uint8 (rows, cols)
    ppm: float
    wrap_x: bool
    wrap_y: bool
    v0_m: float = 0.0  # metres (texture v) of texel row 0


def periodic_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Smooth value noise in [-1, 1] of ``shape`` (rows, cols), periodic in both axes, ``cells`` lattice cells."""
    cy, cx = max(1, int(cells[0])), max(1, int(cells[1]))
    g = rng.standard_normal((cy, cx)).astype(np.float32)
    # tile 3x3, upsample, crop the centre: the result is periodic with the image size
    big = np.tile(g, (3, 3))
    h, w = shape
    up = cv2.resize(big, (3 * w, 3 * h), interpolation=cv2.INTER_CUBIC)
    out = up[h:2 * h, w:2 * w]
    s = float(np.abs(out).max()) or 1.0
    return out / s


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], base_cells: tuple[int, int],
                  octaves: int = 5, gain: float = 0.55) -> np.ndarray:
    """Sum of periodic noise octaves (each doubling the lattice), roughly in [-1, 1]."""
    out = np.zeros(shape, np.float32)
    amp, tot = 1.0, 0.0
    for o in range(octaves):
        c = (base_cells[0] * 2 ** o, base_cells[1] * 2 ** o)
        c = (min(c[0], shape[0]), min(c[1], shape[1]))
        out += amp * periodic_noise(rng, shape, c)
        tot += amp
        amp *= gain
    return out / tot


def _to_u8(a: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def road_texture(rng: np.random.Generator, half_width: float, ppm: float = 40.0,
                 d_max: float = 16.0, period: float = 9.0) -> Texture:
    """Road cross-section texture: columns = lateral offset d in [-d_max, d_max] m, rows = arc length mod period.

    Asphalt with grain, dashed centre line, solid edge lines, curb, paved sidewalk, grass verge.
    """
    W = int(round(2 * d_max * ppm))
    H = int(round(period * ppm))
    d = (np.arange(W, dtype=np.float32) + 0.5) / ppm - d_max
    a = (np.arange(H, dtype=np.float32) + 0.5) / ppm
    D = np.broadcast_to(d[None, :], (H, W))
    A = np.broadcast_to(a[:, None], (H, W))
    ad = np.abs(D)
    grain = fractal_noise(rng, (H, W), (int(period * 2), int(2 * d_max * 2)), octaves=6, gain=0.6)
    fine = rng.standard_normal((H, W)).astype(np.float32)
    patches = fractal_noise(rng, (H, W), (2, 6), octaves=3)
    # asphalt
    img = 82 + 16 * grain + 9 * fine + 10 * patches
    # a few dark cracks/tar lines
    crack = np.abs(fractal_noise(rng, (H, W), (3, 8), octaves=5, gain=0.7)) < 0.008
    img = np.where(crack & (ad < half_width - 0.5), img - 22, img)
    # tyre tracks: slightly darker bands
    for off in (-half_width / 2, half_width / 2):
        for tt in (-0.8, 0.8):
            img -= 6 * np.exp(-((D - off - tt) / 0.35) ** 2)
    # markings (with worn edges)
    wear = 0.75 + 0.25 * fractal_noise(rng, (H, W), (6, 20), octaves=3)
    dash = (np.abs(D) < 0.07) & ((A % 4.5) < 2.25)
    edge = np.abs(ad - (half_width - 0.3)) < 0.08
    img = np.where(dash | edge, 95 + 130 * wear + 6 * fine, img)
    # curb, sidewalk slabs, verge
    curb = (ad >= half_width) & (ad < half_width + 0.18)
    side = (ad >= half_width + 0.18) & (ad < half_width + 2.8)
    slab = 0.30
    sx = ((ad - half_width) % slab) < 0.012
    sy = (A % slab) < 0.012
    side_img = 150 + 10 * grain + 8 * fine + 14 * fractal_noise(rng, (H, W), (int(period / slab), int(2 * d_max / slab)), 1)
    side_img = np.where(sx | sy, side_img - 45, side_img)
    img = np.where(curb, 175 + 10 * fine + 8 * grain, img)
    img = np.where(side, side_img, img)
    verge = ad >= half_width + 2.8
    clumps = np.tanh(2.5 * fractal_noise(rng, (H, W), (int(period * 3), int(6 * d_max)), octaves=4, gain=0.6))
    grass = 88 + 22 * fractal_noise(rng, (H, W), (int(period / 2), int(d_max)), octaves=6, gain=0.7) \
        + 22 * clumps + 16 * fine
    img = np.where(verge, grass, img)
    return Texture("road", _to_u8(img), ppm, wrap_x=False, wrap_y=True)


def facade_texture(rng: np.random.Generator, ppm: float = 48.0, height_m: float = 22.0) -> Texture:
    """A building facade, tiling horizontally: ``n_bays`` window bays, ground floor with a door, floors above.

    Row 0 is 0.5 m below ground (texture v origin ``v0_m = -0.5``).
    """
    bay = float(rng.uniform(2.8, 4.2))
    n_bays = int(rng.integers(2, 4))
    floor_h = float(rng.uniform(2.8, 3.4))
    ground_h = float(rng.uniform(3.2, 4.2))
    width_m = bay * n_bays
    W = int(round(width_m * ppm))
    H = int(round((height_m + 0.5) * ppm))
    width_m = W / ppm  # exact tile width
    bay = width_m / n_bays
    x = (np.arange(W, dtype=np.float32) + 0.5) / ppm
    y = (np.arange(H, dtype=np.float32) + 0.5) / ppm - 0.5  # metres above ground
    X = np.broadcast_to(x[None, :], (H, W))
    Y = np.broadcast_to(y[:, None], (H, W))
    fine = rng.standard_normal((H, W)).astype(np.float32)
    base = float(rng.uniform(110, 200))
    kind = int(rng.integers(0, 3))  # 0 plaster, 1 brick, 2 panels
    n1 = fractal_noise(rng, (H, W), (int(height_m), int(width_m)), octaves=6, gain=0.6)
    if kind == 1:
        bh, bw = 0.075, 0.25
        row = np.floor(Y / bh)
        off = (row % 2) * bw / 2
        mort = ((Y % bh) < 0.012) | (((X + off) % bw) < 0.012)
        brick_var = periodic_noise(rng, (H, W), (int(height_m / bh), int(width_m / bw)))
        img = base - 25 + 14 * brick_var + 10 * n1 + 7 * fine
        img = np.where(mort, base + 25 + 5 * fine, img)
    elif kind == 2:
        ph = float(rng.uniform(0.8, 1.5))
        pw = float(bay / int(rng.integers(2, 4)))
        seam = ((Y % ph) < 0.025) | ((X % pw) < 0.025)
        img = base + 12 * n1 + 6 * fine
        img = np.where(seam, base - 40, img)
    else:
        img = base + 18 * n1 + 9 * fine + 8 * fractal_noise(rng, (H, W), (int(height_m * 4), int(width_m * 4)), 2)
    # dirt towards the ground
    img -= 25 * np.exp(-np.maximum(Y, 0) / 1.5)
    # plinth
    img = np.where(Y < 0.4, base * 0.6 + 10 * n1 + 8 * fine, img)
    # windows of the upper floors
    win_w = bay * float(rng.uniform(0.35, 0.55))
    win_h = floor_h * float(rng.uniform(0.40, 0.55))
    sill = floor_h * float(rng.uniform(0.25, 0.35))
    bx = (X % bay) - (bay - win_w) / 2
    fy = (Y - ground_h) % floor_h - sill
    upper = Y > ground_h
    inwin = upper & (bx > 0) & (bx < win_w) & (fy > 0) & (fy < win_h)
    frame = upper & (bx > -0.08) & (bx < win_w + 0.08) & (fy > -0.08) & (fy < win_h + 0.08) & ~inwin
    glass_var = periodic_noise(rng, (H, W), (int(height_m / floor_h) * 2, n_bays * 2))
    glass = 45 + 40 * glass_var + 30 * (fy / win_h) + 5 * fine
    # mullions / cross bars
    bar = inwin & ((np.abs(bx - win_w / 2) < 0.03) | (np.abs(fy - win_h * 0.62) < 0.03))
    sill_band = upper & (bx > -0.12) & (bx < win_w + 0.12) & (fy > -0.16) & (fy < -0.06)
    img = np.where(frame, 225 + 5 * fine, img)
    img = np.where(sill_band, base + 40, img)
    img = np.where(inwin, glass, img)
    img = np.where(bar, 200 + 5 * fine, img)
    # floor cornice lines
    corn = upper & (np.abs(((Y - ground_h) % floor_h)) < 0.06)
    img = np.where(corn, base - 30 + 5 * fine, img)
    # ground floor: shop windows, one door in the middle bay
    door_bay = n_bays // 2
    gx = X % bay
    bay_i = np.floor(X / bay)
    door = (bay_i == door_bay) & (np.abs(gx - bay / 2) < 0.55) & (Y > 0) & (Y < 2.2)
    door_frame = (bay_i == door_bay) & (np.abs(gx - bay / 2) < 0.65) & (Y > 0) & (Y < 2.3) & ~door
    shop = (bay_i != door_bay) & (gx > 0.35) & (gx < bay - 0.35) & (Y > 0.7) & (Y < ground_h - 0.8)
    door_img = 60 + 12 * n1 + 6 * fine + 25 * ((np.abs(gx - bay / 2) > 0.42) | (np.abs(Y - 1.1) < 0.04))
    img = np.where(door_frame, 210 + 5 * fine, img)
    img = np.where(door, door_img, img)
    img = np.where(shop, 55 + 35 * glass_var + 18 * (Y / ground_h) + 5 * fine, img)
    sign = (Y > ground_h - 0.65) & (Y < ground_h - 0.2) & (gx > 0.2) & (gx < bay - 0.2)
    img = np.where(sign, 230 - 90 * (((X * 3.1) % 1.0) < 0.35) + 4 * fine, img)
    return Texture("facade", _to_u8(img), ppm, wrap_x=True, wrap_y=False, v0_m=-0.5)


def bark_texture(rng: np.random.Generator, ppm: float = 64.0, width_m: float = 1.0, height_m: float = 8.0,
                 metal: bool = False) -> Texture:
    """Tree bark (vertical furrows) or a painted metal pole; wraps around the circumference (width)."""
    W = int(round(width_m * ppm))
    H = int(round((height_m + 0.5) * ppm))
    fine = rng.standard_normal((H, W)).astype(np.float32)
    if metal:
        x = np.arange(W, dtype=np.float32) / W
        shade = 40 * np.cos(2 * np.pi * x)[None, :]
        y = (np.arange(H, dtype=np.float32) / ppm - 0.5)[:, None]
        img = 120 + shade + 6 * fine + 20 * fractal_noise(rng, (H, W), (int(height_m), 2), 3)
        img = img - 40 * ((y % 2.5) < 0.05)
    else:
        furrow = fractal_noise(rng, (H, W), (int(height_m * 2), int(width_m * 10)), octaves=5, gain=0.6)
        img = 80 + 45 * furrow + 10 * fine
    return Texture("metal" if metal else "bark", _to_u8(img), ppm, wrap_x=True, wrap_y=False, v0_m=-0.5)


def leaves_texture(rng: np.random.Generator, ppm: float = 24.0, width_m: float = 16.0, height_m: float = 8.0) -> Texture:
    """Foliage: blobby clusters of light and dark leaves, wraps around the canopy."""
    W = int(round(width_m * ppm))
    H = int(round(height_m * ppm))
    n = fractal_noise(rng, (H, W), (int(height_m * 2), int(width_m * 2)), octaves=6, gain=0.75)
    blobs = periodic_noise(rng, (H, W), (int(height_m * 6), int(width_m * 6)))
    fine = rng.standard_normal((H, W)).astype(np.float32)
    img = 95 + 55 * n + 30 * np.tanh(3 * blobs) + 12 * fine
    return Texture("leaves", _to_u8(img), ppm, wrap_x=True, wrap_y=False)


def sky_texture(rng: np.random.Generator, ppd: float = 4.0, el_min: float = -20.0, el_max: float = 60.0) -> Texture:
    """Sky panorama: columns = azimuth (360 deg, wraps), rows = elevation from ``el_min`` up (degrees).

    ``ppm`` here means texels per radian (the renderer treats the sky like any other material).
    """
    W = int(round(360 * ppd))
    H = int(round((el_max - el_min) * ppd))
    el = (np.arange(H, dtype=np.float32) + 0.5) / ppd + el_min
    grad = 215 - 55 * np.clip(el / 45.0, 0, 1) ** 0.8
    grad = np.where(el < 0, 215 + 5 * el / 20.0, grad)[:, None]
    clouds = fractal_noise(rng, (H, W), (8, 48), octaves=5, gain=0.55)
    c = np.clip((clouds + 0.05) * 2.2, 0, 1) ** 1.5 * (el[:, None] > -2)
    img = grad * (1 - 0.35 * c) + 250 * 0.35 * c
    ppr = ppd * 180.0 / np.pi
    return Texture("sky", _to_u8(img), ppr, wrap_x=True, wrap_y=False, v0_m=np.deg2rad(el_min))
