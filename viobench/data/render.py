"""A fast numpy/OpenCV column renderer for the procedural street world of ``viobench.data.world``.

How a frame is made (all pose-independent work is done once in ``Renderer.__init__``):

1. The camera rotation is split into yaw and the rest. The scene is rendered into a *level* virtual
   camera (same centre, same intrinsics, yaw only, no pitch/roll) on a canvas just large enough to
   cover the real image; in a level pinhole camera every pixel column is a vertical plane, so the
   2.5D world (vertical walls and cylinders on a heightfield) can be ray cast once per column.
   The canvas is then warped into the real camera with the exact rotation homography
   ``K R_level_real K^-1`` (one bilinear ``cv2.warpPerspective``).
2. Walls and cylinders within ``max_range`` are projected to column intervals, expanded to
   (column, primitive) hits, ray-intersected exactly per column, depth sorted, culled against
   nearer walls that already cover the column down to the ground, and the ``layers`` nearest
   survivors per column are kept, each with its row span and its texture mapping (texture
   coordinates are affine in the row within a column).
3. The ground (a smooth heightfield) is intersected on a 4x coarser grid (local plane plus Newton
   steps on the heightfield) and its inverse depth, which is linear in the image for a plane, is
   upsampled; per pixel the road raster gives (lateral offset, arc length) -> road texture.
4. Layers are composited far to near over ground and sky; one ``cv2.remap`` fetches every pixel
   from a texture atlas holding every material's mip pyramid (the mip level is chosen per
   column-hit from its footprint, per row for the ground); distance haze is blended in.

The output is a pure function of (world, K, size, pose): no randomness, no threading-dependent
reductions, so rendering the same pose twice gives byte-identical images.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from viobench.data.world import CANOPY, ROAD_TEX_DMAX, ROAD_TEX_PERIOD, World, bilinear

# The version of the pixels this renderer (with world and textures) makes; cached sequences carry it.
# Change it whenever any rendered frame changes: tests/test_render_golden.py pins frames' checksums,
# so a changed frame under an unchanged version fails there. (The first value is the source hash the
# first release used as its fingerprint, so caches rendered by it stay valid.)
RENDER_VERSION = "3199fbd125a62f5b"

_PAD = 4  # texels of wrap/replicate padding around each atlas tile
_ATLAS_W = 8192


class _Atlas:
    """All textures and their mip levels packed in one uint8 image, with per-(material, level) lookups."""

    def __init__(self, textures, max_levels: int = 9):
        items = []
        nmat = len(textures)
        self.width_m = np.zeros(nmat)
        self.v0_m = np.zeros(nmat)
        self.ppm0 = np.zeros(nmat)
        self.nlev = np.zeros(nmat, int)
        for m, t in enumerate(textures):
            img = t.image
            h0, w0 = img.shape
            self.width_m[m] = w0 / t.ppm
            self.v0_m[m] = t.v0_m
            self.ppm0[m] = t.ppm
            lev = [img]
            while len(lev) < max_levels and min(lev[-1].shape) >= 16:
                h, w = lev[-1].shape
                lev.append(cv2.resize(lev[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
            self.nlev[m] = len(lev)
            for l, im in enumerate(lev):
                bx = cv2.BORDER_WRAP if t.wrap_x else cv2.BORDER_REPLICATE
                by = cv2.BORDER_WRAP if t.wrap_y else cv2.BORDER_REPLICATE
                im = cv2.copyMakeBorder(im, 0, 0, _PAD, _PAD, bx)
                im = cv2.copyMakeBorder(im, _PAD, _PAD, 0, 0, by)
                items.append((m, l, im, im.shape[1] - 2 * _PAD, im.shape[0] - 2 * _PAD, w0, h0))
        L = int(self.nlev.max())
        self.ox = np.zeros((nmat, L))
        self.oy = np.zeros((nmat, L))
        self.ppmx = np.ones((nmat, L))
        self.ppmy = np.ones((nmat, L))
        # shelf packing, tallest first (stable order: deterministic)
        order = sorted(range(len(items)), key=lambda i: (-items[i][2].shape[0], i))
        x = y = shelf_h = 0
        places = {}
        for i in order:
            im = items[i][2]
            h, w = im.shape
            if x + w > _ATLAS_W:
                x, y, shelf_h = 0, y + shelf_h, 0
            places[i] = (x, y)
            x += w
            shelf_h = max(shelf_h, h)
        H = y + shelf_h
        self.image = np.zeros((H, _ATLAS_W), np.uint8)
        for i, (m, l, im, wl, hl, w0, h0) in enumerate(items):
            px, py = places[i]
            self.image[py:py + im.shape[0], px:px + im.shape[1]] = im
            # texel centre convention of cv2.remap: texel k is at coordinate k
            self.ox[m, l] = px + _PAD - 0.5
            self.oy[m, l] = py + _PAD - 0.5
            self.ppmx[m, l] = wl / (w0 / textures[m].ppm)
            self.ppmy[m, l] = hl / (h0 / textures[m].ppm)
        for m in range(nmat):  # unused levels repeat the last one
            n = self.nlev[m]
            for arr in (self.ox, self.oy, self.ppmx, self.ppmy):
                arr[m, n:] = arr[m, n - 1]



def _expand_spans(lo: np.ndarray, cnt: np.ndarray, tot: int) -> tuple[np.ndarray, np.ndarray]:
    """Primitive i covers columns lo[i] .. lo[i]+cnt[i]-1: (primitive index, column) of every covered column."""
    rep = np.repeat(np.arange(len(lo)), cnt)
    start = np.cumsum(cnt) - cnt
    return rep, lo[rep] + (np.arange(tot) - start[rep])

class Renderer:
    """Render grayscale frames of ``world`` for a pinhole camera ``K`` (3x3) of ``width`` x ``height``."""

    def __init__(self, world: World, K: np.ndarray, width: int, height: int, *, max_range: float = 130.0,
                 layers: int = 4, haze_m: float = 450.0, lod_bias: float = 0.0):
        self.world = world
        self.K = np.asarray(K, float).reshape(3, 3)
        self.width, self.height = int(width), int(height)
        self.fx, self.fy = float(self.K[0, 0]), float(self.K[1, 1])
        self.cx, self.cy = float(self.K[0, 2]), float(self.K[1, 2])
        self.Kinv = np.linalg.inv(self.K)
        self.max_range = float(max_range)
        self.layers = int(layers)
        self.haze_inv = 1.0 / float(haze_m)
        self.haze_level = 200.0
        self.lod_bias = float(lod_bias)
        self.near = 0.25
        self.atlas = _Atlas(world.textures)
        # material ids (see world.build_world)
        self.MAT_ROAD, self.MAT_SKY = 0, 1
        w = world
        self.seg_mid = (w.seg_p0 + w.seg_p1) / 2
        self.seg_len = np.linalg.norm(w.seg_p1 - w.seg_p0, axis=1)
        self.seg_dir = (w.seg_p1 - w.seg_p0) / np.maximum(self.seg_len, 1e-9)[:, None]
        self.road_da = np.ascontiguousarray(w.road_da, np.float32)
        self.hfield = np.ascontiguousarray(w.height, np.float32)
        # road texture per level lookups
        a = self.atlas
        self._road_l = (a.ox[0], a.oy[0], a.ppmx[0], a.ppmy[0], int(a.nlev[0]))

    # ------------------------------------------------------------------ helpers
    def _canvas_bounds(self, R_L_real: np.ndarray):
        Hm = self.K @ R_L_real @ self.Kinv
        W, H = self.width, self.height
        c = np.array([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [-0.5, H - 0.5, 1], [W - 0.5, H - 0.5, 1]]).T
        p = Hm @ c
        if np.any(p[2] <= 1e-6):
            raise ValueError("camera rotation too far from level for the column renderer (|pitch|/|roll| too large)")
        p = p[:2] / p[2]
        u0 = int(math.floor(p[0].min())) - 2
        u1 = int(math.ceil(p[0].max())) + 3
        v0 = int(math.floor(p[1].min())) - 2
        v1 = int(math.ceil(p[1].max())) + 3
        return Hm, u0, u1, v0, v1

    def _hits(self, Cx, Cy, Cz, c, s, u0, u1, v0, v1):
        """All (column, primitive) hits: arrays col, z, top, bot, mat, u_m (texture u), ref_y, cos_inc, occluder."""
        w = self.world
        fx, cx = self.fx, self.cx
        near = self.near
        Rc = self.max_range
        out = []
        # ---- walls
        if len(w.seg_p0):
            dm = self.seg_mid - (Cx, Cz)
            cand = np.einsum("ij,ij->i", dm, dm) < (Rc + self.seg_len / 2) ** 2
            nrm = w.seg_normal
            p0 = w.seg_p0 - (Cx, Cz)
            cand &= -(nrm[:, 0] * p0[:, 0] + nrm[:, 1] * p0[:, 1]) > 1e-6  # facing the camera
            idx = np.nonzero(cand)[0]
            if len(idx):
                A = w.seg_p0[idx] - (Cx, Cz)
                B = w.seg_p1[idx] - (Cx, Cz)
                xa = A[:, 0] * c - A[:, 1] * s
                za = A[:, 0] * s + A[:, 1] * c
                xb = B[:, 0] * c - B[:, 1] * s
                zb = B[:, 0] * s + B[:, 1] * c
                keep = (za > near) | (zb > near)
                idx, xa, za, xb, zb = idx[keep], xa[keep], za[keep], xb[keep], zb[keep]
                # clip to the near plane
                ta = np.where(za < near, (near - za) / np.where(zb - za == 0, 1, zb - za), 0.0)
                tb = np.where(zb < near, (near - zb) / np.where(za - zb == 0, 1, za - zb), 0.0)
                xa2, za2 = xa + ta * (xb - xa), za + ta * (zb - za)
                xb2, zb2 = xb + tb * (xa - xb), zb + tb * (za - zb)
                ua = cx + fx * xa2 / za2
                ub = cx + fx * xb2 / zb2
                lo = np.maximum(np.ceil(np.minimum(ua, ub)), u0).astype(np.int64)
                hi = np.minimum(np.floor(np.maximum(ua, ub)), u1 - 1).astype(np.int64)
                cnt = np.maximum(hi - lo + 1, 0)
                tot = int(cnt.sum())
                if tot:
                    rep, col = _expand_spans(lo, cnt, tot)
                    xn = (col - cx) / fx
                    g = idx[rep]
                    nx = nrm[g, 0] * c - nrm[g, 1] * s
                    nz = nrm[g, 0] * s + nrm[g, 1] * c
                    xa_, za_ = xa[rep], za[rep]
                    den = nx * xn + nz
                    z = (nx * xa_ + nz * za_) / np.where(den > -1e-9, -1e-9, den)
                    ex = self.seg_dir[g, 0] * c - self.seg_dir[g, 1] * s
                    ez = self.seg_dir[g, 0] * s + self.seg_dir[g, 1] * c
                    sm = np.clip((z * xn - xa_) * ex + (z - za_) * ez, 0.0, self.seg_len[g])
                    fr = sm / np.maximum(self.seg_len[g], 1e-9)
                    base = w.seg_base[g, 0] + (w.seg_base[g, 1] - w.seg_base[g, 0]) * fr
                    top_y = base - w.seg_height[g]
                    bot_y = base + 0.3
                    cos_inc = np.abs(den) / np.sqrt(1 + xn * xn)
                    ok = z > near * 0.5
                    out.append((col[ok], z[ok], top_y[ok], bot_y[ok], w.seg_mat[g][ok],
                                (sm + w.seg_texoff[g])[ok], base[ok], cos_inc[ok], np.ones(int(ok.sum()), bool)))
        # ---- circles
        if len(w.circ_c):
            D = w.circ_c - (Cx, Cz)
            dist2 = np.einsum("ij,ij->i", D, D)
            cand = dist2 < (Rc + w.circ_r) ** 2
            idx = np.nonzero(cand)[0]
            if len(idx):
                xc = D[idx, 0] * c - D[idx, 1] * s
                zc = D[idx, 0] * s + D[idx, 1] * c
                r = w.circ_r[idx]
                dist = np.sqrt(dist2[idx])
                alpha = np.arctan2(xc, zc)
                beta = np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0, 1))
                lim = math.pi / 2 - 1e-3
                a0 = np.clip(alpha - beta, -lim, lim)
                a1 = np.clip(alpha + beta, -lim, lim)
                vis = (alpha - beta < lim) & (alpha + beta > -lim) & (dist > r + 0.05)
                lo = np.maximum(np.ceil(cx + fx * np.tan(a0)), u0).astype(np.int64)
                hi = np.minimum(np.floor(cx + fx * np.tan(a1)), u1 - 1).astype(np.int64)
                cnt = np.where(vis, np.maximum(hi - lo + 1, 0), 0)
                tot = int(cnt.sum())
                if tot:
                    rep, col = _expand_spans(lo, cnt, tot)
                    xn = (col - cx) / fx
                    g = idx[rep]
                    xc_, zc_, r_ = xc[rep], zc[rep], r[rep]
                    qa = 1 + xn * xn
                    qb = -2 * (xn * xc_ + zc_)
                    qc = xc_ * xc_ + zc_ * zc_ - r_ * r_
                    disc = qb * qb - 4 * qa * qc
                    ok = disc >= 0
                    z = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa)
                    ok &= z > near
                    perp = np.abs(xn * zc_ - xc_) / np.sqrt(qa)
                    q = np.clip(perp / r_, 0, 1)
                    cos_inc = np.sqrt(1 - q * q)
                    # hit point relative to the centre, back in world axes -> angle around the axis
                    hx, hz = z * xn - xc_, z - zc_
                    wx = hx * c + hz * s
                    wz = -hx * s + hz * c
                    th = np.arctan2(wz, wx)
                    ytop, ybot = w.circ_ytop[g], w.circ_ybot[g]
                    kind = w.circ_kind[g]
                    can = kind == CANOPY
                    ph = w.circ_phase[g]
                    noise = 1 + 0.10 * np.sin(3 * th + ph[:, 0]) + 0.07 * np.sin(5 * th + ph[:, 1]) \
                        + 0.05 * np.sin(11 * th + ph[:, 2])
                    yc = (ytop + ybot) / 2
                    ext = (ybot - ytop) / 2 * np.sqrt(np.maximum(1 - q * q, 0)) * noise
                    top_y = np.where(can, yc - ext, ytop)
                    bot_y = np.where(can, yc + ext, ybot)
                    ref = np.where(can, ybot, ybot - 0.3)
                    mat = w.circ_mat[g]
                    um = (th / (2 * np.pi) + 0.5) * self.atlas.width_m[mat]
                    ok &= bot_y > top_y
                    out.append((col[ok], z[ok], top_y[ok], bot_y[ok], mat[ok], um[ok], ref[ok],
                                np.maximum(cos_inc[ok], 0.05), ~can[ok]))
        if not out:
            return None
        return [np.concatenate([o[k] for o in out]) for k in range(9)]

    # ------------------------------------------------------------------ main entry
    def render(self, T_world_cam: np.ndarray, return_depth: bool = False):
        """Grayscale uint8 (height, width) image; with ``return_depth`` also float32 camera z (inf = sky)."""
        T = np.asarray(T_world_cam, float)
        Rw = T[:3, :3]
        Cx, Cy, Cz = (float(v) for v in T[:3, 3])
        zax = Rw[:, 2]
        psi = math.atan2(zax[0], zax[2])
        c, s = math.cos(psi), math.sin(psi)
        R_wL = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        R_L_real = R_wL.T @ Rw
        Hm, u0, u1, v0, v1 = self._canvas_bounds(R_L_real)
        Wc, Hc = u1 - u0, v1 - v0
        fx, fy, cx, cy = self.fx, self.fy, self.cx, self.cy
        w = self.world
        a = self.atlas
        f32 = np.float32

        ucol = np.arange(u0, u1, dtype=np.float64)
        xn = (ucol - cx) / fx
        vrow = np.arange(v0, v1, dtype=np.float64)
        yn = (vrow - cy) / fy

        # ---------------- ground: local plane + Newton on the heightfield, on a 4x coarser grid
        gxz = (Cx - w.x0) / w.res, (Cz - w.z0) / w.res
        H0 = float(bilinear(w.height, gxz[0], gxz[1]))
        gx = float(bilinear(w.grad[..., 0], gxz[0], gxz[1]))
        gz = float(bilinear(w.grad[..., 1], gxz[0], gxz[1]))
        h0 = max(H0 - Cy, 0.2)
        ga = gx * c - gz * s
        gb = gx * s + gz * c
        DX = xn * c + s  # world x per unit depth, per column
        DZ = -xn * s + c
        nxc, nyc = (Wc + 3) // 4, (Hc + 3) // 4
        uc = u0 + 4 * np.arange(nxc) + 1.5
        vc = v0 + 4 * np.arange(nyc) + 1.5
        xnc = (uc - cx) / fx
        ync = ((vc - cy) / fy)[:, None]
        Gc = (ga * xnc + gb)[None, :]
        den = ync - Gc
        w0 = den / h0
        zfar = 2000.0
        valid = w0 > 1.0 / zfar
        z = 1.0 / np.maximum(w0, 1.0 / zfar)
        DXc = (xnc * c + s)[None, :]
        DZc = (-xnc * s + c)[None, :]
        dd = np.maximum(den, 1e-3)
        for _ in range(3):
            hx = ((Cx - w.x0) / w.res + z * (DXc / w.res)).astype(f32)
            hz = ((Cz - w.z0) / w.res + z * (DZc / w.res)).astype(f32)
            Hg = cv2.remap(self.hfield, hx, hz, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            z = np.clip(z + (Hg - Cy - z * ync) / dd, 0.3, zfar)
        wc = np.where(valid, 1.0 / z, 0.0).astype(f32)
        wfine = cv2.resize(wc, (4 * nxc, 4 * nyc), interpolation=cv2.INTER_LINEAR)[:Hc, :Wc]
        wmin = f32(1.0 / zfar)
        rows_with_ground = np.nonzero(wc.max(axis=1) > wmin)[0]
        gr0 = max(0, 4 * int(rows_with_ground[0]) - 4) if len(rows_with_ground) else Hc

        # ---------------- column hits
        K = self.layers
        SKY, GND = K, K + 1
        AX = np.zeros((K + 2, Wc), f32)
        OY = np.zeros((K + 2, Wc), f32)
        DY = np.zeros((K + 2, Wc), f32)
        TT = np.ones((K + 2, Wc), f32)
        ZZ = np.full((K + 2, Wc), np.inf, f32)
        TOP = np.full((K, Wc), 1e9)
        BOT = np.full((K, Wc), -1e9)
        # sky row
        sq = np.sqrt(1 + xn * xn)
        az = np.mod(psi + np.arctan(xn), 2 * np.pi)
        ms = self.MAT_SKY
        ppr = a.ppmx[ms, 0]
        AX[SKY] = a.ox[ms, 0] + az * ppr
        OY[SKY] = a.oy[ms, 0] + a.ppmy[ms, 0] * (-a.v0_m[ms] + cy / (fy * sq))
        DY[SKY] = -a.ppmy[ms, 0] / (fy * sq)
        hits = self._hits(Cx, Cy, Cz, c, s, u0, u1, v0, v1)
        if hits is not None:
            col, zh, top_y, bot_y, mat, um, ref, cosi, occl = hits
            vt = np.clip(cy + fy * (top_y - Cy) / zh, -1e6, 1e6)
            vb = np.clip(cy + fy * (bot_y - Cy) / zh, -1e6, 1e6)
            onscreen = (vb >= v0) & (vt <= v1)
            sel = np.nonzero(onscreen)[0]
            col, zh, vt, vb, mat, um, ref, cosi, occl = (x[sel] for x in (col, zh, vt, vb, mat, um, ref, cosi, occl))
            order = np.argsort((col - u0) * 1e5 + np.minimum(zh, 9e4), kind="stable")
            col, zh, vt, vb, mat, um, ref, cosi, occl = (x[order] for x in (col, zh, vt, vb, mat, um, ref, cosi, occl))
            n = len(col)
            if n:
                # cull hits hidden behind nearer occluders (which cover their column down to the ground)
                BIG = 1e7
                occ_top = np.where(occl, vt, 1e6) - (col - u0) * BIG
                cm = np.minimum.accumulate(occ_top) + (col - u0) * BIG
                first = np.r_[True, col[1:] != col[:-1]]
                excl = np.r_[1e6, cm[:-1]]
                excl[first] = 1e6
                vis = vt < excl
                sel = np.nonzero(vis)[0]
                col, zh, vt, vb, mat, um, ref, cosi = (x[sel] for x in (col, zh, vt, vb, mat, um, ref, cosi))
                n = len(col)
            if n:
                first = np.r_[True, col[1:] != col[:-1]]
                start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
                rank = np.arange(n) - start
                sel = np.nonzero(rank < K)[0]
                col, zh, vt, vb, mat, um, ref, cosi, rank = (x[sel] for x in (col, zh, vt, vb, mat, um, ref, cosi, rank))
                ci = col - u0
                # mip level from the footprint
                fp = np.maximum(zh / (fx * cosi), zh / fy)
                lod = np.log2(np.maximum(fp * a.ppm0[mat], 1e-6)) + self.lod_bias
                lvl = np.clip(np.floor(lod + 0.5), 0, a.nlev[mat] - 1).astype(np.int64)
                ppx = a.ppmx[mat, lvl]
                ppy = a.ppmy[mat, lvl]
                AX[rank, ci] = a.ox[mat, lvl] + np.mod(um, a.width_m[mat]) * ppx
                OY[rank, ci] = a.oy[mat, lvl] + ppy * (ref - Cy + zh * cy / fy - a.v0_m[mat])
                DY[rank, ci] = -ppy * zh / fy
                TT[rank, ci] = 1.0 / (1.0 + zh * self.haze_inv)
                ZZ[rank, ci] = zh
                TOP[rank, ci] = vt
                BOT[rank, ci] = vb

        # ---------------- label map: sky, ground, then layers far to near
        label = np.full((Hc, Wc), SKY, np.int32)
        gsl = slice(gr0, Hc)
        wb = wfine[gsl]
        gmask = wb > wmin
        np.putmask(label[gsl], gmask, GND)
        Vcol = vrow[:, None]
        for k in range(K - 1, -1, -1):
            tk, bk = TOP[k], BOT[k]
            have = tk < 1e8
            if not have.any():
                continue
            r0 = int(max(0, math.floor(tk[have].min()) - v0))
            r1 = int(min(Hc, math.ceil(bk[have].max()) - v0 + 1))
            if r1 <= r0:
                continue
            Vk = Vcol[r0:r1]
            m = (Vk >= tk[None, :]) & (Vk <= bk[None, :])
            np.putmask(label[r0:r1], m, k)
        idx = label * Wc + np.arange(Wc, dtype=np.int32)[None, :]
        MX = np.take(AX, idx)
        MY = np.take(OY, idx)
        MY += np.take(DY, idx) * vrow.astype(f32)[:, None]
        TP = np.take(TT, idx)

        # ---------------- ground texture coordinates (rows that can show ground)
        if gr0 < Hc:
            gm = label[gsl] == GND
            zb = 1.0 / np.maximum(wb, wmin)
            X = zb * f32(1.0 / w.res) * DX.astype(f32)[None, :] + f32((Cx - w.x0) / w.res)
            Z = zb * f32(1.0 / w.res) * DZ.astype(f32)[None, :] + f32((Cz - w.z0) / w.res)
            da = cv2.remap(self.road_da, X, Z, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            # per-row mip level from the flat-ground footprint
            ynb = yn[gr0:]
            denr = ynb - gb
            zr = np.where(denr > 1e-4, h0 / np.maximum(denr, 1e-4), zfar)
            fp_long = zr * zr / (fy * h0)
            fp_lat = zr / fx
            ox, oy, ppx, ppy, nl = self._road_l
            lod = np.log2(np.maximum(np.sqrt(fp_long * fp_lat) * ppx[0], 1e-6)) + self.lod_bias + 0.5
            lv = np.clip(np.floor(lod + 0.5), 0, nl - 1).astype(int)
            rx = ppx[lv].astype(f32)[:, None]
            ry = ppy[lv].astype(f32)[:, None]
            gmx = (da[..., 0] + f32(ROAD_TEX_DMAX)) * rx + (ox[lv].astype(f32))[:, None]
            gmy = np.mod(da[..., 1], f32(ROAD_TEX_PERIOD)) * ry + (oy[lv].astype(f32))[:, None]
            np.copyto(MX[gsl], gmx, where=gm)
            np.copyto(MY[gsl], gmy, where=gm)
            tg = wb / (wb + f32(self.haze_inv))
            np.copyto(TP[gsl], tg, where=gm)

        tex = cv2.remap(a.image, MX, MY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        hz = f32(self.haze_level)
        canvas = (tex.astype(f32) - hz) * TP + hz
        canvas = np.clip(canvas + 0.5, 0, 255).astype(np.uint8)

        S = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ Hm
        img = cv2.warpPerspective(canvas, S, (self.width, self.height),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        if not return_depth:
            return img
        ZP = np.take(ZZ, idx)
        if gr0 < Hc:
            np.copyto(ZP[gsl], (1.0 / np.maximum(wb, wmin)).astype(f32), where=gm)
        r = R_L_real[:, 2]  # z_real = r . P_L
        fac = (r[0] * xn[None, :] + r[1] * yn[:, None] + r[2]).astype(f32)
        ZP = ZP * fac
        depth = cv2.warpPerspective(ZP, S, (self.width, self.height),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        return img, depth
