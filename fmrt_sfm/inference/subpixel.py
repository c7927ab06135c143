"""Photometric sub-pixel refinement of FMRT's refined points, after the FMB (not in the paper).

FMRT's fine stage (§III-E, eq. 12) reads the offset as the expectation of a softmax over a 5×5
window of the 1/2 map, i.e. over taps 2 px apart. That read-out pulls points towards the window
centre and towards the taps: on a photo shifted by 3 px the shipped weights' points lie 0.5 px
short of the truth, and their median error is 0.4–1.0 px on mild homographies
(docs/design.md, "Sub-pixel refinement"). This step refines each image-1 point against image 0's
pixels, the way a KLT tracker does, but with the patch pre-warped by the match field's local
affine map, so rotation, scale and perspective between the views do not bias it:

1. per match, the affine A of its ``knn`` nearest matches (in image 0) about it:
   k1_j − k1_i ≈ A (k0_j − k0_i), by least squares with two Cauchy reweightings (outlier matches
   among the neighbours lose their weight);
2. the (2r+1)² patch of image 0 around k0_i is compared with image 1 sampled at k1_i + A·u + t;
   both are normalised to zero mean and unit norm (gain and offset changes cancel) and t is found
   by Gauss–Newton on the difference (``iters`` steps, each clamped to 1 px);
3. a point moves only if both patches lie inside their images' valid regions, the fit converged (last step < ``tol`` px), moved less than ``max_move``
   px, its normalised cross-correlation is at least ``min_ncc``, its patch determined both
   directions at every step (no flat or edge-only patch: det(JᵀJ) > 10⁻⁴ trace²), and its
   neighbourhood gave a well-conditioned A; every other point keeps the network's position.

Image 0's points (the coarse cells' centres) never move, so the per-image keypoint grid that makes
multi-view tracks is untouched. Everything runs in float32 on the images the matcher already has
at network resolution.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F


STEPS = (None, "photometric")  # values of the matchers' ``subpixel`` conf key


def check_step(value) -> None:
    """One clear error for a ``subpixel`` conf value that names no step."""
    if value not in STEPS:
        raise ValueError(f"fmrt conf subpixel must be None or 'photometric', got {value!r}")


def _inv_sym2(m00: torch.Tensor, m01: torch.Tensor, m11: torch.Tensor):
    """Entries (i00, i01, i11) of the inverses of symmetric 2×2 matrices [[m00, m01], [m01, m11]],
    and which are well conditioned (det > 10⁻⁴ trace², finite); the others get 0 entries."""
    det = m00 * m11 - m01 * m01
    ok = (det > 1e-4 * (m00 + m11) ** 2) & torch.isfinite(det)
    inv_det = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
    return (m11 * inv_det, -m01 * inv_det, m00 * inv_det), ok


def local_affine(k0: torch.Tensor, k1: torch.Tensor, knn: int = 12, reweight: int = 2,
                 chunk: int = 2048) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per match (K×2 points in each image), the 2×2 affine map of the match field about it from its
    ``knn`` nearest matches in image 0. Returns (A: K×2×2, ok: K bool — neighbours spread in two
    directions, enough of them inlying, and a determinant within [0.1, 10]; the identity where not ok)."""
    n = k0.shape[0]
    eye = torch.eye(2, dtype=k0.dtype, device=k0.device)
    if n < 4:
        return eye.expand(n, 2, 2).clone(), torch.zeros(n, dtype=torch.bool, device=k0.device)
    k = min(knn, n - 1)
    idx = torch.cat([torch.cdist(k0[s:s + chunk], k0).topk(k + 1, largest=False).indices[:, 1:]
                     for s in range(0, n, chunk)])
    return _fit_affine(k0[idx] - k0[:, None], k1[idx] - k1[:, None], reweight)


def affine_at(q: torch.Tensor, ref0: torch.Tensor, ref1: torch.Tensor, knn: int = 12, reweight: int = 2,
              chunk: int = 2048) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The affine map of the match field ``ref0 → ref1`` (R×2 each) about each of the Q×2 query points
    of image 0, from the query's ``knn`` nearest matches; the query need not be a match.

    Fitted as n1 − c1 ≈ A (n0 − c0) with c0, c1 the neighbours' weighted centroids, recomputed at
    each Cauchy reweighting so that an outlying neighbour loses its pull on the centroid too.
    Returns (A: Q×2×2, ok: Q bool as :func:`local_affine`, p1: Q×2 the field's position of each
    query in image 1, c1 + A (q − c0))."""
    nq = q.shape[0]
    eye = torch.eye(2, dtype=q.dtype, device=q.device)
    if ref0.shape[0] < 4 or nq == 0:
        return (eye.expand(nq, 2, 2).clone(), torch.zeros(nq, dtype=torch.bool, device=q.device), q.clone())
    k = min(knn, ref0.shape[0])
    idx = torch.cat([torch.cdist(q[s:s + chunk], ref0).topk(k, largest=False).indices
                     for s in range(0, nq, chunk)])
    n0, n1 = ref0[idx], ref1[idx]  # Q×k×2
    a, ok, (c0, c1) = _fit_affine(n0, n1, reweight, (n0 - q[:, None]).norm(dim=-1), centre=True)
    p1 = c1 + torch.einsum("nij,nj->ni", a, q - c0)
    return a, ok, torch.where(ok[:, None], p1, q)


def _fit_affine(d0: torch.Tensor, d1: torch.Tensor, reweight: int, dist: Optional[torch.Tensor] = None,
                centre: bool = False):
    """A (K×2×2) with d1 ≈ A d0 for K×k×2 neighbour offsets, Cauchy-reweighted, and which are ok.
    ``dist`` (K×k): each neighbour's distance from the point the map is for (default |d0|): the
    residual a neighbour may have grows with it. With ``centre``, d0 / d1 are positions, centred
    on their weighted centroids at every reweighting; the centroids (c0, c1: K×2) are returned too."""
    k = d0.shape[1]
    eye = torch.eye(2, dtype=d0.dtype, device=d0.device)
    scale = (d0.norm(dim=-1) if dist is None else dist).clamp(min=1.0)
    n0, n1 = d0, d1
    w = torch.ones_like(scale)
    c0 = c1 = None
    for _ in range(reweight + 1):
        if centre:
            ws = w.sum(1, keepdim=True).clamp(min=1e-9)
            c0, c1 = (w[..., None] * n0).sum(1) / ws, (w[..., None] * n1).sum(1) / ws
            d0, d1 = n0 - c0[:, None], n1 - c1[:, None]
        m = torch.einsum("nk,nki,nkj->nij", w, d0, d0)
        b = torch.einsum("nk,nki,nkj->nij", w, d1, d0)
        # neighbours on one line (det ≪ trace²) determine no affine map
        (i00, i01, i11), spread = _inv_sym2(m[:, 0, 0], m[:, 0, 1], m[:, 1, 1])
        inv_m = torch.stack([torch.stack([i00, i01], -1), torch.stack([i01, i11], -1)], -2)
        a = torch.where(spread[:, None, None], b @ inv_m, eye)
        r = (d1 - torch.einsum("nij,nkj->nki", a, d0)).norm(dim=-1)
        w = 1.0 / (1.0 + (r / (0.1 * scale + 1.0)) ** 2)  # Cauchy weights, scale grows with distance
    det = torch.linalg.det(a)
    ok = spread & (det > 0.1) & (det < 10.0) & (w.sum(1) > 0.5 * k) & torch.isfinite(a).all(-1).all(-1)
    a = torch.where(ok[:, None, None], a, eye)
    return (a, ok, (c0, c1)) if centre else (a, ok)


def gradient(image: torch.Tensor) -> torch.Tensor:
    """1×2×H×W Sobel gradient (d/dx, d/dy) of an H×W / 1×H×W / 1×1×H×W gray image, as
    :func:`refine_photometric` uses it."""
    import kornia  # lazily: only the inference path needs it, never the training one

    im = image.detach().float().reshape(1, 1, *image.shape[-2:])
    return kornia.filters.spatial_gradient(im, mode="sobel", normalized=True)[:, 0]


def _sample(img: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a 1×C×H×W image at ...×2 pixel positions (pixel (0, 0) has centre 0);
    returns C×... (C = 1: ...)."""
    h, w = img.shape[-2:]
    g = torch.stack([(pts[..., 0] + 0.5) * (2.0 / w) - 1.0, (pts[..., 1] + 0.5) * (2.0 / h) - 1.0], -1)
    out = F.grid_sample(img, g.reshape(1, 1, -1, 2), mode="bilinear", align_corners=False, padding_mode="zeros")
    return out.reshape(img.shape[1], *pts.shape[:-1]).squeeze(0)


def _normalised(p: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    c = p - p.mean(-1, keepdim=True)
    s = c.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    return c / s, s


@torch.no_grad()
def refine_photometric(image0: torch.Tensor, image1: torch.Tensor, kpts0: torch.Tensor, kpts1: torch.Tensor,
                       radius: int = 5, iters: int = 8, max_move: float = 2.0, min_ncc: float = 0.5,
                       tol: float = 0.05, knn: int = 12, valid0: Optional[Tuple[float, float]] = None,
                       valid1: Optional[Tuple[float, float]] = None,
                       affine: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                       gradient1: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Refine ``kpts1`` (K×2, pixels of ``image1``) against ``image0``'s patches at ``kpts0``.

    Images: H×W, 1×H×W or 1×1×H×W gray tensors (any value range; each patch is normalised).
    ``valid0`` / ``valid1``: (W, H) of each image's valid region from the top-left corner (the
    rest is padding; default the whole image): a point whose patch leaves it does not move.
    ``affine``: (K×2×2 maps, K bool ok) from :func:`local_affine` on a larger match set than the
    K points given (default: fitted on the K matches themselves). ``gradient1``: :func:`gradient`
    of ``image1``, for callers that refine many point sets against one image.
    Returns (refined K×2 points of image 1, K bool: which ones moved)."""
    with torch.autocast(device_type=kpts1.device.type, enabled=False):  # float32 inside a caller's autocast too
        return _refine(image0, image1, kpts0, kpts1, radius, iters, max_move, min_ncc, tol, knn, valid0, valid1,
                       affine, gradient1)


def _inside(p: torch.Tensor, valid: Tuple[float, float]) -> torch.Tensor:
    """K×P×2 sample positions → K bool: every sample within [0, W−1] × [0, H−1]."""
    w, h = valid
    return ((p[..., 0] >= 0) & (p[..., 0] <= w - 1) & (p[..., 1] >= 0) & (p[..., 1] <= h - 1)).all(-1)


def _refine(image0, image1, kpts0, kpts1, radius, iters, max_move, min_ncc, tol, knn, valid0, valid1, affine=None,
            gradient1=None):
    k0 = kpts0.detach().float().reshape(-1, 2)
    k1 = kpts1.detach().float().reshape(-1, 2)
    n = k0.shape[0]
    if radius < 1 or iters < 1:
        raise ValueError(f"refine_photometric: radius and iters must be ≥ 1, got {radius}, {iters}")
    if n == 0:
        return k1.clone(), torch.zeros(0, dtype=torch.bool, device=k1.device)
    im0 = image0.detach().float().reshape(1, 1, *image0.shape[-2:]).to(k0.device)
    im1 = image1.detach().float().reshape(1, 1, *image1.shape[-2:]).to(k0.device)
    grad1 = gradient(im1) if gradient1 is None else gradient1.float().to(k0.device)
    stack1 = torch.cat([im1, grad1], 1)  # image and gradients sampled in one pass
    a, ok = local_affine(k0, k1, knn) if affine is None else (affine[0].float().to(k0.device), affine[1].to(k0.device))
    r = torch.arange(-radius, radius + 1, dtype=k0.dtype, device=k0.device)
    u = torch.stack(torch.meshgrid(r, r, indexing="xy"), -1).reshape(-1, 2)  # P×2 patch offsets (x, y)
    t0, _ = _normalised(_sample(im0, k0[:, None] + u))  # K×P template
    au = torch.einsum("nij,pj->npi", a, u)  # the template's offsets mapped into image 1
    t = torch.zeros_like(k1)
    step = torch.full((n,), float("inf"), device=k1.device)
    solvable = torch.ones(n, dtype=torch.bool, device=k1.device)
    for _ in range(iters):
        v = _sample(stack1, k1[:, None] + au + t[:, None])  # 3×K×P
        i1, s = _normalised(v[0])
        g = v[1:]
        jac = (g - g.mean(-1, keepdim=True)).permute(1, 2, 0) / s[..., None]  # K×P×2 (norm's own derivative left out)
        h = torch.einsum("npi,npj->nij", jac, jac)
        b = torch.einsum("npi,np->ni", jac, i1 - t0)
        # 2×2 normal equations in closed form; a flat or edge-only patch (one direction undetermined,
        # det ≪ trace²) gets no step and does not move
        (i00, i01, i11), ok_now = _inv_sym2(h[:, 0, 0], h[:, 0, 1], h[:, 1, 1])
        solvable &= ok_now & (s[:, 0] > 1e-3)
        dt = -torch.stack([i00 * b[:, 0] + i01 * b[:, 1], i01 * b[:, 0] + i11 * b[:, 1]], -1)
        dt = torch.nan_to_num(dt).clamp(-1.0, 1.0)  # no step where the system is ill-conditioned (zero inverse)
        t = t + dt
        step = dt.norm(dim=-1)
    p1 = k1[:, None] + au + t[:, None]
    i1, _ = _normalised(_sample(im1, p1))
    ncc = (i1 * t0).sum(-1)
    # patches that reach beyond an image (or into its padding) compare against made-up zeros
    inside = _inside(k0[:, None] + u, valid0 or (im0.shape[-1], im0.shape[-2])) & \
        _inside(torch.nan_to_num(p1, nan=-1.0), valid1 or (im1.shape[-1], im1.shape[-2]))
    moved = inside & ok & solvable & (step < tol) & (t.norm(dim=-1) < max_move) & (ncc >= min_ncc)
    return torch.where(moved[:, None], k1 + t, k1), moved
