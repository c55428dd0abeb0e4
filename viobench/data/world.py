"""A deterministic procedural street world built around a driven camera trajectory.

The world is 2.5D, in the frame of KITTI camera 0 at frame 0 (x right, y down, z forward; the
horizontal plane is x-z and larger y is lower):

* ground: a smooth heightfield raster (1 m cells) derived from the road heights along the path
  (camera y + 1.65 m), Gaussian-smoothed, plus a raster of (lateral offset d, arc length a) to the
  nearest path point, which the renderer turns into a textured road (asphalt, dashed centre line,
  solid edge lines, curb, sidewalk slabs, grass verge);
* vertical wall segments: the four walls of each building (box footprints with varied width,
  depth, setback and height 6-20 m, facade styles with windows, doors, shop fronts, brick/plaster);
* vertical circles: street-lamp poles and tree trunks (cylinders) and tree canopies (cylinders
  drawn with an ellipsoidal silhouette).

No footprint comes within ``clearance`` metres of any trajectory point (``cKDTree`` over the path
resampled every 0.5 m), so nothing stands on the driven path even where it loops and crosses.
Everything is a pure function of (poses, seed): the only randomness is
``np.random.default_rng([seed, k])`` streams.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from viobench.data import textures as tx

CAMERA_HEIGHT = 1.65  # metres, KITTI camera 0 above the road
ROAD_TEX_DMAX = 16.0  # lateral extent of the road cross-section texture (m)
ROAD_TEX_PERIOD = 9.0  # arc-length period of the road texture (m)
FOLD_START = 12.0  # |d| beyond this is folded (triangle wave) back into the grass verge band

# circle kinds
CYLINDER = 0
CANOPY = 1


@dataclass
class World:
    """Everything the renderer needs; arrays are float64 unless noted. See module docstring."""

    seed: int
    clearance: float
    road_half_width: float
    path_xz: np.ndarray  # (P, 2) path resampled every 0.5 m
    path_road_y: np.ndarray  # (P,) road surface y along the path
    # rasters: cell (i, j) has centre (x0 + j*res, z0 + i*res)
    x0: float
    z0: float
    res: float
    height: np.ndarray  # (R, C) float32 ground y
    grad: np.ndarray  # (R, C, 2) float32 d(height)/dx, d(height)/dz
    road_da: np.ndarray  # (R, C, 2) float32 (folded lateral offset d, arc length a)
    # wall segments
    seg_p0: np.ndarray  # (M, 2) x, z
    seg_p1: np.ndarray  # (M, 2)
    seg_normal: np.ndarray  # (M, 2) unit outward normal
    seg_base: np.ndarray  # (M, 2) ground y at p0, p1
    seg_height: np.ndarray  # (M,) wall height (m)
    seg_mat: np.ndarray  # (M,) int material index
    seg_texoff: np.ndarray  # (M,) texture u offset (m)
    # vertical circles
    circ_c: np.ndarray  # (Q, 2)
    circ_r: np.ndarray  # (Q,)
    circ_kind: np.ndarray  # (Q,) int CYLINDER / CANOPY
    circ_ytop: np.ndarray  # (Q,) top y (smaller y is higher)
    circ_ybot: np.ndarray  # (Q,) bottom y
    circ_mat: np.ndarray  # (Q,) int
    circ_phase: np.ndarray  # (Q, 3) outline noise phases (canopies)
    textures: list = field(default_factory=list)  # list[textures.Texture]
    n_buildings: int = 0
    n_trees: int = 0
    n_poles: int = 0

    def ground_y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Bilinear ground height at world (x, z)."""
        return bilinear(self.height, (np.asarray(x) - self.x0) / self.res, (np.asarray(z) - self.z0) / self.res)

    def segments_min_distance(self, points_xz: np.ndarray) -> float:
        """Smallest distance from any wall segment or circle footprint to any of ``points_xz`` (N, 2)."""
        best = np.inf
        P = np.asarray(points_xz, float)
        tree = cKDTree(P)
        if len(self.seg_p0):
            L = np.linalg.norm(self.seg_p1 - self.seg_p0, axis=1)
            n = np.maximum(2, np.ceil(L / 0.25).astype(int) + 1)
            t = np.concatenate([np.linspace(0, 1, k) for k in n])
            i = np.repeat(np.arange(len(L)), n)
            pts = self.seg_p0[i] + t[:, None] * (self.seg_p1[i] - self.seg_p0[i])
            best = min(best, float(tree.query(pts)[0].min()))
        if len(self.circ_c):
            d = tree.query(self.circ_c)[0] - self.circ_r
            best = min(best, float(d.min()))
        return best


def bilinear(img: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Bilinear sample of a 2-D raster at fractional (col, row), clamped at the border."""
    fx = np.clip(np.asarray(fx, float), 0, img.shape[1] - 1.000001)
    fy = np.clip(np.asarray(fy, float), 0, img.shape[0] - 1.000001)
    j = np.floor(fx).astype(int)
    i = np.floor(fy).astype(int)
    ax = fx - j
    ay = fy - i
    v00 = img[i, j]
    v01 = img[i, j + 1]
    v10 = img[i + 1, j]
    v11 = img[i + 1, j + 1]
    return (v00 * (1 - ax) + v01 * ax) * (1 - ay) + (v10 * (1 - ax) + v11 * ax) * ay


def _resample_path(poses: np.ndarray, step: float = 0.5):
    pos = np.asarray(poses, float)[:, :3, 3]
    xz = pos[:, [0, 2]]
    y = pos[:, 1] + CAMERA_HEIGHT
    seg = np.linalg.norm(np.diff(xz, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    xz, y = xz[keep], y[keep]
    if len(xz) < 2:  # stationary: extend along the camera heading
        fwd = np.asarray(poses, float)[0, :3, 2]
        h = np.array([fwd[0], fwd[2]])
        h = h / (np.linalg.norm(h) or 1.0)
        xz = np.stack([xz[0], xz[0] + 2.0 * h])
        y = np.array([y[0], y[0]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xz, axis=0), axis=1))]
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    q = np.linspace(0.0, s[-1], n)
    P = np.stack([np.interp(q, s, xz[:, 0]), np.interp(q, s, xz[:, 1])], axis=1)
    Y = np.interp(q, s, y)
    return P, Y, q


def _tangents(P: np.ndarray, smooth: int = 6) -> np.ndarray:
    n = len(P)
    lo = np.clip(np.arange(n) - smooth, 0, n - 1)
    hi = np.clip(np.arange(n) + smooth, 0, n - 1)
    t = P[hi] - P[lo]
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return t


def _tri(x: np.ndarray, half: float) -> np.ndarray:
    """Triangle wave 0..half..0 with period 2*half (continuous folding)."""
    return np.abs(((x + half) % (2 * half)) - half)


def build_world(poses: np.ndarray, seed: int, clearance: float = 3.5, margin: float = 160.0,
                res: float = 1.0) -> World:
    """Build the street world around ``poses`` (N, 4, 4) T_world_cam0; deterministic in (poses, seed)."""
    poses = np.asarray(poses, float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 1:
        raise ValueError(f"poses must have shape (N, 4, 4), got {poses.shape}")
    rng_layout = np.random.default_rng([seed, 1])
    P, Y, arcl = _resample_path(poses)
    T = _tangents(P)
    R = np.stack([T[:, 1], -T[:, 0]], axis=1)  # right of travel (x right when heading +z)
    tree = cKDTree(P)  # nearest path point for the road rasters
    # clearance checks use the resampled path and every camera position (polyline vertices)
    ctree = cKDTree(np.vstack([P, poses[:, :3, 3][:, [0, 2]]]))
    road_half = float(rng_layout.uniform(3.6, 4.4))

    # ---------------- rasters
    lo = P.min(0) - margin
    hi = P.max(0) + margin
    x0, z0 = float(np.floor(lo[0])), float(np.floor(lo[1]))
    C = int(np.ceil((hi[0] - x0) / res)) + 1
    Rr = int(np.ceil((hi[1] - z0) / res)) + 1
    gx = x0 + res * np.arange(C)
    gz = z0 + res * np.arange(Rr)
    GX, GZ = np.meshgrid(gx, gz)
    cells = np.stack([GX.ravel(), GZ.ravel()], axis=1)
    near_r = 60.0
    dist, idx = tree.query(cells, distance_upper_bound=near_r)
    far = ~np.isfinite(dist)
    idx_c = np.where(far, 0, idx)
    # height: nearest road height; far cells from a coarse exact query (cheap), then smoothing
    hgt = Y[idx_c].astype(np.float64)
    hgt = hgt.reshape(Rr, C)
    if far.any():  # far cells: nearest road height on an 8x coarser grid (cheap), upsampled
        st = 8
        cgz, cgx = np.meshgrid(gz[::st], gx[::st], indexing="ij")
        _, idf = tree.query(np.stack([cgx.ravel(), cgz.ravel()], axis=1))
        coarse = Y[idf].reshape(cgx.shape).astype(np.float32)
        up = cv2.resize(coarse, (coarse.shape[1] * st, coarse.shape[0] * st), interpolation=cv2.INTER_LINEAR)
        up = up[:Rr, :C] if up.shape[0] >= Rr and up.shape[1] >= C else \
            cv2.copyMakeBorder(up, 0, max(0, Rr - up.shape[0]), 0, max(0, C - up.shape[1]), cv2.BORDER_REPLICATE)[:Rr, :C]
        far2 = far.reshape(Rr, C)
        hgt[far2] = up[far2]
    hgt = hgt.astype(np.float32)
    sig = 8.0 / res
    hgt = cv2.GaussianBlur(hgt, (0, 0), sigmaX=sig, sigmaY=sig, borderType=cv2.BORDER_REPLICATE)
    gzr, gxr = np.gradient(hgt.astype(np.float64), res)
    grad = np.stack([gxr, gzr], axis=-1).astype(np.float32)
    # road coordinates
    v = cells - P[idx_c]
    d = np.einsum("ij,ij->i", v, R[idx_c])
    a = arcl[idx_c] + np.einsum("ij,ij->i", v, T[idx_c])
    ad = np.abs(d)
    d_f = np.where(ad > FOLD_START, np.sign(d) * (FOLD_START + _tri(ad - FOLD_START, ROAD_TEX_DMAX - FOLD_START)), d)
    # far cells: grass, textured by world position
    d_f = np.where(far, FOLD_START + _tri(np.abs(cells[:, 0]), ROAD_TEX_DMAX - FOLD_START), d_f)
    a = np.where(far, cells[:, 1], a)
    road_da = np.stack([d_f, a], axis=1).reshape(Rr, C, 2).astype(np.float32)

    def ground(xz):
        xz = np.atleast_2d(xz)
        return bilinear(hgt, (xz[:, 0] - x0) / res, (xz[:, 1] - z0) / res)

    # occupancy raster for footprints (0.5 m cells)
    occ_res = 0.5
    occ = np.zeros((int(np.ceil((hi[1] - z0) / occ_res)) + 2, int(np.ceil((hi[0] - x0) / occ_res)) + 2), np.uint8)

    def occ_poly(poly):
        return np.round((poly - [x0, z0]) / occ_res * 16).astype(np.int32)

    def occ_free(poly, grow=0.0):
        pts = (poly - [x0, z0]) / occ_res
        j0, i0 = np.floor(pts.min(0) - grow / occ_res - 1).astype(int)
        j1, i1 = np.ceil(pts.max(0) + grow / occ_res + 1).astype(int)
        if i0 < 0 or j0 < 0 or i1 >= occ.shape[0] or j1 >= occ.shape[1]:
            return False
        roi = occ[i0:i1 + 1, j0:j1 + 1]
        m = np.zeros_like(roi)
        cv2.fillConvexPoly(m, np.round((pts - [j0, i0]) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        if grow > 0:
            k = int(np.ceil(grow / occ_res)) * 2 + 1
            m = cv2.dilate(m, np.ones((k, k), np.uint8))
        return not np.any(roi & m)

    def occ_mark(poly):
        cv2.fillConvexPoly(occ, occ_poly(poly), 1, lineType=cv2.LINE_8, shift=4)

    def clear_of_path(poly_pts, extra=0.0):
        return ctree.query(np.atleast_2d(poly_pts))[0].min() >= clearance + extra

    def perimeter(corners, step=0.25):
        out = []
        for k in range(len(corners)):
            p, q = corners[k], corners[(k + 1) % len(corners)]
            n = max(2, int(np.ceil(np.linalg.norm(q - p) / step)) + 1)
            out.append(p + np.linspace(0, 1, n)[:, None] * (q - p))
        return np.concatenate(out)

    def at_arc(s):
        i = int(np.clip(np.searchsorted(arcl, s), 0, len(arcl) - 1))
        return P[i], T[i], R[i]

    textures_list = [
        tx.road_texture(np.random.default_rng([seed, 100]), road_half, ppm=40.0, d_max=ROAD_TEX_DMAX,
                        period=ROAD_TEX_PERIOD),
        tx.sky_texture(np.random.default_rng([seed, 101])),
        tx.bark_texture(np.random.default_rng([seed, 102])),
        tx.bark_texture(np.random.default_rng([seed, 103]), width_m=0.6, height_m=9.0, metal=True),
        tx.leaves_texture(np.random.default_rng([seed, 104])),
    ]
    MAT_BARK, MAT_METAL, MAT_LEAVES = 2, 3, 4
    n_styles = 8
    facade_mats = []
    for k in range(n_styles):
        facade_mats.append(len(textures_list))
        textures_list.append(tx.facade_texture(np.random.default_rng([seed, 200 + k])))

    segs = []  # (p0, p1, normal, base0, base1, height, mat, texoff)
    circs = []  # (cx, cz, r, kind, ytop, ybot, mat, ph0, ph1, ph2)
    L = float(arcl[-1])

    # ---------------- poles (first, so they keep their regular spacing)
    rng = np.random.default_rng([seed, 3])
    n_poles = 0
    spacing = float(rng.uniform(24, 34))
    for side in (-1.0, 1.0):
        s = float(rng.uniform(0, spacing))
        while s < L:
            p, t, r = at_arc(s)
            c = p + side * r * (road_half + 0.6)
            rad = 0.09
            circle = c + rad * np.stack([np.cos(np.linspace(0, 2 * np.pi, 8)), np.sin(np.linspace(0, 2 * np.pi, 8))], 1)
            if clear_of_path(c, extra=rad) and occ_free(circle, grow=0.3):
                g = float(ground(c)[0])
                h = float(rng.uniform(6.0, 8.5))
                circs.append((c[0], c[1], rad, CYLINDER, g - h, g + 0.3, MAT_METAL, 0, 0, 0))
                occ_mark(circle)
                n_poles += 1
            s += spacing * float(rng.uniform(0.9, 1.1))

    # ---------------- buildings
    rng = np.random.default_rng([seed, 2])
    n_build = 0
    for side in (-1.0, 1.0):
        s = float(rng.uniform(0, 6))
        while s < L:
            w = float(rng.uniform(8, 24))
            dp = float(rng.uniform(8, 16))
            e = float(rng.uniform(road_half + 4.5, road_half + 11.0))
            h = float(rng.uniform(6.0, 20.0))
            p, t, r = at_arc(s + w / 2)
            f = p + side * r * e
            b = f + side * r * dp
            corners = np.array([f - t * w / 2, f + t * w / 2, b + t * w / 2, b - t * w / 2])
            per = perimeter(corners)
            if clear_of_path(per, extra=1.6) and occ_free(corners, grow=0.4):
                occ_mark(corners)
                n_build += 1
                mat = facade_mats[int(rng.integers(0, n_styles))]
                cen = corners.mean(0)
                gb = ground(corners)
                for k in range(4):
                    p0, p1 = corners[k], corners[(k + 1) % 4]
                    ed = p1 - p0
                    nrm = np.array([ed[1], -ed[0]]) / np.linalg.norm(ed)
                    if np.dot(nrm, (p0 + p1) / 2 - cen) < 0:
                        nrm = -nrm
                    segs.append((p0, p1, nrm, gb[k], gb[(k + 1) % 4], h, mat, float(rng.uniform(0, 30))))
            gap = float(rng.uniform(0.5, 5.0)) if rng.random() > 0.15 else float(rng.uniform(15, 35))
            s += w + gap

    # ---------------- trees: verge trees near the road, park trees further out
    rng = np.random.default_rng([seed, 4])
    n_trees = 0

    def try_tree(c):
        nonlocal n_trees
        rc = float(rng.uniform(1.4, 3.0))
        circle = c + rc * np.stack([np.cos(np.linspace(0, 2 * np.pi, 16)), np.sin(np.linspace(0, 2 * np.pi, 16))], 1)
        if not (clear_of_path(c, extra=rc) and occ_free(circle, grow=0.2)):
            return
        g = float(ground(c)[0])
        c_bot = g - float(rng.uniform(2.4, 3.8))
        c_h = float(rng.uniform(2.5, 6.0))
        rt = float(rng.uniform(0.12, 0.25))
        circs.append((c[0], c[1], rt, CYLINDER, c_bot - 0.5 * c_h, g + 0.3, MAT_BARK, 0, 0, 0))
        circs.append((c[0], c[1], rc, CANOPY, c_bot - c_h, c_bot, MAT_LEAVES, *rng.uniform(0, 2 * np.pi, 3)))
        occ_mark(circle)
        n_trees += 1

    for side in (-1.0, 1.0):
        s = float(rng.uniform(0, 10))
        dense = True
        while s < L:
            if rng.random() < 0.08:
                dense = not dense
            if dense:
                p, t, r = at_arc(s)
                try_tree(p + side * r * float(rng.uniform(road_half + 4.0, road_half + 6.5)))
            s += float(rng.uniform(7, 14))
    n_far = int(L / 6)
    for _ in range(n_far):
        p, t, r = at_arc(float(rng.uniform(0, L)))
        side = 1.0 if rng.random() < 0.5 else -1.0
        try_tree(p + side * r * float(rng.uniform(road_half + 8, 70)) + t * float(rng.uniform(-5, 5)))

    def arr(lst, k, dtype=float, shape=()):
        if not lst:
            return np.zeros((0,) + shape, dtype)
        return np.array([x[k] for x in lst], dtype)

    if segs:
        seg_p0 = np.array([s_[0] for s_ in segs])
        seg_p1 = np.array([s_[1] for s_ in segs])
        seg_n = np.array([s_[2] for s_ in segs])
    else:
        seg_p0 = seg_p1 = seg_n = np.zeros((0, 2))
    return World(
        seed=int(seed), clearance=float(clearance), road_half_width=road_half,
        path_xz=P, path_road_y=Y, x0=x0, z0=z0, res=float(res),
        height=hgt, grad=grad, road_da=road_da,
        seg_p0=seg_p0, seg_p1=seg_p1, seg_normal=seg_n,
        seg_base=np.stack([arr(segs, 3), arr(segs, 4)], axis=1) if segs else np.zeros((0, 2)),
        seg_height=arr(segs, 5), seg_mat=arr(segs, 6, int), seg_texoff=arr(segs, 7),
        circ_c=np.stack([arr(circs, 0), arr(circs, 1)], axis=1) if circs else np.zeros((0, 2)),
        circ_r=arr(circs, 2), circ_kind=arr(circs, 3, int), circ_ytop=arr(circs, 4), circ_ybot=arr(circs, 5),
        circ_mat=arr(circs, 6, int),
        circ_phase=np.stack([arr(circs, 7), arr(circs, 8), arr(circs, 9)], axis=1) if circs else np.zeros((0, 3)),
        textures=textures_list, n_buildings=n_build, n_trees=n_trees, n_poles=n_poles,
    )
