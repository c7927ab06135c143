"""Exact rendering of quad scenes: RGB, z-depth, per-pixel 3D points, surface ids.

For every quad the renderer intersects the pixel rays of its projected bounding box with the
quad's plane. In camera coordinates a pixel ray is r = K⁻¹(x, y, 1)ᵀ, so for a plane n·X = h the
hit depth is z = h / (n·r) and the quad coordinates are s = z·(u·r)/|u|² − (u·o)/|u|² (same for
t) — n·r, u·r, v·r are affine in (x, y), so each is one broadcast outer sum. The nearest positive
hit inside 0 ≤ s, t ≤ 1 wins (z-buffer); its depth, 3D point and (s, t) are exact up to float
rounding. Colours come from the quad's texture at (s, t) by bilinear lookup (cv2.remap) in a mip
level chosen per pixel from the texel footprint (trilinear between two levels), times a constant
Lambertian shade per quad. Pixels that hit nothing get the sky gradient (or black) and depth 0.

Pixel-centre convention: pixel (0, 0) is the ray K⁻¹(0, 0, 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import cv2
import numpy as np

from .scene import Camera, Scene

NEAR = 0.05


@dataclass
class View:
    """One rendered view. ``depth`` 0 and ``xyz`` NaN and ``quad`` -1 where no surface."""

    camera: Camera
    rgb: Optional[np.ndarray]  # H×W×3 uint8 (clean render, before photometric changes)
    depth: np.ndarray  # H×W float32, camera-frame z (m)
    xyz: Optional[np.ndarray]  # H×W×3 float32 world points
    quad: np.ndarray  # H×W int32 quad index
    st: Optional[np.ndarray]  # H×W×2 float32 quad coordinates
    # (generators drop rgb/xyz/st of views they keep only for visibility tests)

    @property
    def valid(self) -> np.ndarray:
        return self.quad >= 0


def _clip_near(P: np.ndarray, near: float) -> np.ndarray:
    """Clip a convex polygon (M×3, camera frame) to z ≥ near (Sutherland–Hodgman, one plane)."""
    out = []
    m = len(P)
    for i in range(m):
        a, b = P[i], P[(i + 1) % m]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def render(scene: Scene, cam: Camera, with_rgb: bool = True, near: float = NEAR) -> View:
    """Render ``scene`` from ``cam`` at (cam.width, cam.height)."""
    W, H = cam.width, cam.height
    Ki = np.linalg.inv(cam.K)
    zbuf = np.full((H, W), np.inf, np.float32)
    qid = np.full((H, W), -1, np.int32)
    S = np.zeros((H, W), np.float32)
    T = np.zeros((H, W), np.float32)
    xs = np.arange(W, dtype=np.float64)
    ys = np.arange(H, dtype=np.float64)
    R, t = cam.R, cam.t
    A = scene.arrays()
    # all quads in camera coordinates at once
    O = A["O"] @ R.T + t
    U = A["U"] @ R.T
    V = A["V"] @ R.T
    N = A["N"] @ R.T
    h_all = (N * O).sum(1)
    corners = np.stack([O, O + U, O + U + V, O + V], 1)  # Q×4×3
    cz = corners[..., 2]
    front = cz >= near
    all_front = front.all(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        pc = corners @ cam.K.T
        pc = pc[..., :2] / pc[..., 2:]
    lo = np.where(all_front[:, None], pc.min(1), 0)
    hi = np.where(all_front[:, None], pc.max(1), 0)
    CN = N @ Ki
    CU = (U @ Ki) / A["UU"][:, None]
    CV = (V @ Ki) / A["VV"][:, None]
    su0 = (U * O).sum(1) / A["UU"]
    tv0 = (V * O).sum(1) / A["VV"]
    for qi in np.nonzero(front.any(1) & (np.abs(h_all) > 1e-9))[0]:
        if all_front[qi]:
            (px0, py0), (px1, py1) = lo[qi], hi[qi]
        else:  # crosses the near plane: clip, then project
            poly = _clip_near(corners[qi], near)
            if len(poly) < 3:
                continue
            pix = poly @ cam.K.T
            pix = pix[:, :2] / pix[:, 2:]
            (px0, py0), (px1, py1) = pix.min(0), pix.max(0)
        x0, y0 = max(0, int(math.floor(px0))), max(0, int(math.floor(py0)))
        x1, y1 = min(W - 1, int(math.ceil(px1))), min(H - 1, int(math.ceil(py1)))
        if x0 > x1 or y0 > y1:
            continue
        # affine coefficients in pixel coordinates: (a·K⁻¹)·(x, y, 1)
        cn, cu, cv_ = CN[qi], CU[qi], CV[qi]
        xx, yy = xs[x0:x1 + 1], ys[y0:y1 + 1]
        denom = (cn[0] * xx)[None] + (cn[1] * yy + cn[2])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = h_all[qi] / denom
        s = z * ((cu[0] * xx)[None] + (cu[1] * yy + cu[2])[:, None]) - su0[qi]
        tt = z * ((cv_[0] * xx)[None] + (cv_[1] * yy + cv_[2])[:, None]) - tv0[qi]
        zb = zbuf[y0:y1 + 1, x0:x1 + 1]
        m = (z > near) & (s >= 0) & (s <= 1) & (tt >= 0) & (tt <= 1) & (z < zb)
        if not m.any():
            continue
        zb[m] = z[m]
        qid[y0:y1 + 1, x0:x1 + 1][m] = qi
        S[y0:y1 + 1, x0:x1 + 1][m] = s[m]
        T[y0:y1 + 1, x0:x1 + 1][m] = tt[m]
    valid = qid >= 0
    depth = np.where(valid, zbuf, 0).astype(np.float32)
    # exact 3D points: X = Rᵀ(z·K⁻¹p − t)
    rays = np.stack(np.meshgrid(xs, ys), -1) @ Ki[:, :2].T + Ki[:, 2]
    Xc = rays * depth[..., None].astype(np.float64)
    xyz = ((Xc - t) @ R).astype(np.float32)
    xyz[~valid] = np.nan
    st = np.stack([S, T], -1)
    rgb = shade_pixels(scene, cam, qid, S, T, depth) if with_rgb else np.zeros((H, W, 3), np.uint8)
    return View(cam, rgb, depth, xyz, qid, st)


def shade_pixels(scene: Scene, cam: Camera, qid, S, T, depth) -> np.ndarray:
    """Texture lookup (trilinear mip-mapping) × per-quad shade; sky/black where no surface."""
    H, W = qid.shape
    out = np.zeros((H, W, 3), np.float32)
    if scene.sky is not None:
        top, hor = (np.asarray(c, np.float32) for c in scene.sky)
        # sky colour by the elevation of the pixel ray (world z of the ray direction)
        ys = np.array([0, H - 1], np.float64)
        xs = np.array([(W - 1) / 2, (W - 1) / 2])
        rays = np.stack([xs, ys, np.ones(2)], 1) @ np.linalg.inv(cam.K).T @ cam.R
        el = rays[:, 2] / np.linalg.norm(rays, axis=1)
        e = np.clip(np.linspace(el[0], el[1], H), 0, 1)[:, None, None]
        out[:] = hor + (top - hor) * np.sqrt(e)
    f = math.sqrt(cam.K[0, 0] * cam.K[1, 1])
    Ki = np.linalg.inv(cam.K)
    nq = len(scene.quads)
    # pixels sorted by quad, so that every quad's pixels are one contiguous slice
    flat = qid.ravel()
    order = np.argsort(flat, kind="stable")
    first = int(np.searchsorted(flat[order], 0))
    order = order[first:]
    if len(order) == 0:
        return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)
    qs = flat[order]
    bounds = np.searchsorted(qs, np.arange(nq + 1))
    ys, xs = np.divmod(order, W)
    xs, ys = xs.astype(np.float32), ys.astype(np.float32)
    s, t, z = S.ravel()[order], T.ravel()[order], depth.ravel()[order]
    # texel footprint per pixel: ρ·z/(f·sqrt(cosθ·|r|)), r = K⁻¹p, n·r = cosθ·|r| (n unit), plus an
    # anisotropy bias 0.25·log2(1/cosθ)
    A = scene.arrays()
    CN = ((A["N"] @ cam.R.T) @ Ki).astype(np.float32)
    rho = A["rho"].astype(np.float32)
    cn = CN[qs]
    ndr = np.abs(cn[:, 0] * xs + cn[:, 1] * ys + cn[:, 2])
    rnorm = np.sqrt((Ki[0, 0] * xs + Ki[0, 1] * ys + Ki[0, 2]) ** 2 + (Ki[1, 1] * ys + Ki[1, 2]) ** 2 + 1)
    cos = np.clip(ndr / rnorm, 1e-3, 1)
    lod = np.log2(np.maximum(rho[qs] * z / f / np.sqrt(cos * rnorm), 1e-6)) + 0.25 * np.log2(1 / cos)
    col = np.zeros((len(order), 3), np.float32)
    for qi, q in enumerate(scene.quads):
        a, b = int(bounds[qi]), int(bounds[qi + 1])
        if a == b:
            continue
        tex = scene.textures[q.texture]
        tw, th = tex.size
        top = len(tex.mips) - 1
        lq = np.clip(lod[a:b], 0, top)
        l0 = np.floor(lq).astype(np.int32)
        fr = (lq - l0).astype(np.float32)
        u_t = s[a:b] * np.float32(q.repeat[0] * tw)  # texel coordinates (corner convention)
        v_t = t[a:b] * np.float32(q.repeat[1] * th)
        border = cv2.BORDER_WRAP if tex.tileable else cv2.BORDER_REFLECT
        cq = col[a:b]
        for L in range(int(l0.min()), min(int(l0.max()) + 1, top) + 1):
            w = np.where(l0 == L, 1 - fr, 0) + np.where(l0 == L - 1, fr, 0)
            if L == top:
                w = w + np.where(l0 == L, fr, 0)
            sel = np.nonzero(w > 0)[0]
            if len(sel) == 0:
                continue
            sc = np.float32(2.0 ** -L)
            smp = _sample(tex.mips[L], u_t[sel] * sc - 0.5, v_t[sel] * sc - 0.5, border)
            cq[sel] += w[sel, None] * smp
        cq *= np.float32(q.shade / 255.0)
    out.reshape(-1, 3)[order] = col
    return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int, width: int = 1024) -> np.ndarray:
    """Bilinear samples of ``img`` at N points (cv2.remap needs maps under 32767 per side)."""
    n = len(x)
    rows = -(-n // width)
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(img, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * width, -1)[:n]


# ---------------------------------------------------------------------------------------------
# photometric changes between views
def photometric_rgb(img: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
                    night: Optional[bool] = None) -> np.ndarray:
    """Exposure, gamma, white balance, contrast, smooth illumination, day/night-like darkening,
    blur, noise on a uint8 RGB image; returns uint8 RGB. ``strength`` 0 is the identity."""
    if strength <= 0:
        return img.copy()
    x = img.astype(np.float32) / 255.0
    h, w = x.shape[:2]
    x = x ** math.exp(rng.uniform(-0.4, 0.4) * strength)  # gamma
    x = x * math.exp(rng.uniform(-0.5, 0.5) * strength)  # exposure
    wb = np.exp(rng.uniform(-0.15, 0.15, 3) * strength).astype(np.float32)  # white balance
    x = x * wb
    mean = x.mean()
    x = (x - mean) * math.exp(rng.uniform(-0.3, 0.3) * strength) + mean  # contrast
    if rng.random() < 0.5 * strength:  # smooth illumination field (lamp / shadow gradient)
        g = rng.normal(0, 1, (3, 4)).astype(np.float32)
        field = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        x = x * np.exp(0.25 * strength * field)[..., None]
    is_night = (rng.random() < 0.2 * strength) if night is None else night
    if is_night:  # night-like: dark, warm or blue cast, noisy
        x = x * rng.uniform(0.12, 0.35)
        cast = np.array([1.2, 1.0, 0.7] if rng.random() < 0.5 else [0.7, 0.85, 1.2], np.float32)
        x = x * cast
    if rng.random() < 0.3 * strength:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.5))
    sigma = rng.uniform(0.002, 0.02) * strength + (0.02 if is_night else 0.0)
    x = x + rng.normal(0, sigma, x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


def overlap(view0: View, view1: View, step: int = 4) -> Tuple[float, float]:
    """Share of view-0 surface pixels (on a ``step`` grid) that view 1 sees (inside its image and
    not occluded), and the reverse share."""
    return covisible_share(view0, view1, step), covisible_share(view1, view0, step)


def visibility(view: View, X: np.ndarray, quad_ids: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Which world points X (N×3, lying on quads ``quad_ids``) ``view`` sees, and where (N×2).

    Visible = projects inside the image in front of the camera, and the nearest pixel shows the
    same surface (same quad, depth within 5 %) or one at the same depth (within 0.5 %, e.g.
    across a seam between quads).
    """
    cam = view.camera
    p, z = cam.project(np.asarray(X, np.float64))
    xi, yi = np.round(p[:, 0]), np.round(p[:, 1])
    inside = (z > 0) & (xi >= 0) & (yi >= 0) & (xi <= cam.width - 1) & (yi <= cam.height - 1)
    xi, yi = np.where(inside, xi, 0).astype(np.int64), np.where(inside, yi, 0).astype(np.int64)
    zb, qb = view.depth[yi, xi], view.quad[yi, xi]
    dz = np.abs(zb - z)
    vis = inside & (qb >= 0) & (((qb == quad_ids) & (dz <= 0.05 * z)) | (dz <= 0.005 * z))
    return vis, p


def covisible(a: View, b: View, step: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """For view-``a`` pixels on a ``step`` grid: (seen by b: bool h×w, pixel in b: h×w×2, NaN
    where a has no surface). See :func:`visibility`."""
    xyz = a.xyz[::step, ::step]
    shp = xyz.shape[:2]
    xyz = xyz.reshape(-1, 3).astype(np.float64)
    qa = a.quad[::step, ::step].ravel()
    ok = qa >= 0
    uv = np.full((len(qa), 2), np.nan)
    vis = np.zeros(len(qa), bool)
    if ok.any():
        vis[ok], uv[ok] = visibility(b, xyz[ok], qa[ok])
    return vis.reshape(shp), uv.reshape(shp + (2,))


def covisible_share(a: View, b: View, step: int = 4) -> float:
    n = int((a.quad[::step, ::step] >= 0).sum())
    if n == 0:
        return 0.0
    return float(covisible(a, b, step)[0].sum() / n)
