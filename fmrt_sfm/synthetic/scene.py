"""Scenes of textured planar rectangles, pinhole cameras, and viewpoint sampling.

Conventions
-----------
- World frame: metres, z up.
- Cameras: OpenCV/COLMAP axes (x right, y down, z forward); ``R, t`` map world to camera
  (cam_from_world, x_cam = R·x_world + t); depth is the camera-frame z of the surface point.
- Pixels: hloc's pixel-centre convention — the top-left pixel's centre is (0, 0), so K maps
  camera rays to integer pixel indices directly. COLMAP files add 0.5 (see writers.py).
- A :class:`Quad` is the rectangle ``origin + s·u + t·v`` for s, t ∈ [0, 1] with u ⊥ v; texture
  column ∝ s and row ∝ t (texture row 0 along t = 0), tiled ``repeat`` times per axis.

Builders: :func:`room_scene` (floor, 4 walls, ceiling, posters, furniture boxes),
:func:`street_scene` (road and sidewalks, façades of varied heights and set-backs, kiosks, cars,
poles, sky background), :func:`object_scene` (boxes in a room, to be seen from around; the
rendered training source's ``object`` kind), :func:`plane_scene` (one textured plane, for
homography sequences).
Everything is deterministic given the numpy Generator passed in.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .textures import Texture, TextureFactory, flat_texture


# ---------------------------------------------------------------------------------------------
# cameras
def intrinsics(width: int, height: int, hfov_deg: float = 60.0, f: Optional[float] = None) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre ((W-1)/2, (H-1)/2)."""
    if f is None:
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def look_at(center, target, up=(0.0, 0.0, 1.0), roll_deg: float = 0.0) -> np.ndarray:
    """Rotation cam_from_world of a camera at ``center`` looking at ``target`` (y axis ~ -up)."""
    c, p = np.asarray(center, np.float64), np.asarray(target, np.float64)
    z = p - c
    z /= np.linalg.norm(z)
    upv = np.asarray(up, np.float64)
    if abs(np.dot(z, upv)) > 0.999:
        upv = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, upv)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    if roll_deg:
        a = math.radians(roll_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        R = Rz @ R
    return R


def yaw_pitch_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """cam_from_frame for a camera looking along yaw (about +z, from +x) and pitch (positive up)."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    return look_at(np.zeros(3), fwd)


@dataclass
class Camera:
    K: np.ndarray
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray  # cam_from_world translation
    width: int
    height: int
    name: str = ""

    def __post_init__(self):
        self.K = np.asarray(self.K, np.float64)
        self.R = np.asarray(self.R, np.float64)
        self.t = np.asarray(self.t, np.float64).reshape(3)

    @classmethod
    def from_center(cls, K, R, center, width, height, name=""):
        return cls(K, R, -np.asarray(R) @ np.asarray(center, np.float64), width, height, name)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def T(self) -> np.ndarray:
        """4×4 world→camera (cam_from_world)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def project(self, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """World points N×3 → (pixels N×2, camera depth N)."""
        Xc = np.asarray(X, np.float64) @ self.R.T + self.t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (Xc @ self.K.T)[:, :2] / z[:, None]
        return uv, z

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels N×2 with camera depths N → world points N×3."""
        uv = np.asarray(uv, np.float64)
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(self.K).T
        Xc = rays * np.asarray(depth, np.float64)[:, None]
        return (Xc - self.t) @ self.R

    def resized(self, width: int, height: int) -> "Camera":
        """Same pose, image resized to (width, height) under the pixel-centre convention."""
        sx, sy = width / self.width, height / self.height
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        return replace(self, K=S @ self.K, width=width, height=height)


def relative_pose(cam0: Camera, cam1: Camera) -> np.ndarray:
    """T_0to1 (4×4): maps camera-0 points to camera-1 points, = T1·T0⁻¹."""
    return cam1.T @ np.linalg.inv(cam0.T)


# ---------------------------------------------------------------------------------------------
# geometry
@dataclass
class Quad:
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: int
    repeat: Tuple[float, float] = (1.0, 1.0)
    shade: float = 1.0
    name: str = ""

    def __post_init__(self):
        self.origin = np.asarray(self.origin, np.float64)
        self.u = np.asarray(self.u, np.float64)
        self.v = np.asarray(self.v, np.float64)
        lu, lv = np.linalg.norm(self.u), np.linalg.norm(self.v)
        if lu <= 0 or lv <= 0 or abs(np.dot(self.u, self.v)) > 1e-9 * lu * lv:
            raise ValueError(f"quad {self.name!r}: u and v must be non-zero and orthogonal")

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def center(self) -> np.ndarray:
        return self.origin + 0.5 * (self.u + self.v)

    @property
    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u, self.v
        return np.stack([o, o + u, o + u + v, o + v])

    @property
    def area(self) -> float:
        return float(np.linalg.norm(self.u) * np.linalg.norm(self.v))

    def point(self, s, t) -> np.ndarray:
        s, t = np.asarray(s, np.float64), np.asarray(t, np.float64)
        return self.origin + s[..., None] * self.u + t[..., None] * self.v


@dataclass
class Focus:
    """An interesting surface point for cameras to look at; ``normal`` points into free space."""

    point: np.ndarray
    normal: np.ndarray
    size: float = 1.0  # rough extent (m) of the surface around it, sets viewing distances
    max_angle: float = 70.0  # largest angle (deg) between the viewing direction and the normal


@dataclass
class Scene:
    quads: List[Quad]
    textures: List[Texture]
    kind: str
    free_lo: np.ndarray  # camera centres must lie in this axis-aligned box...
    free_hi: np.ndarray
    obstacles: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # ...outside these
    focus: List[Focus] = field(default_factory=list)
    sky: Optional[Tuple[Sequence[float], Sequence[float]]] = None  # (top RGB, horizon RGB) or None: black
    name: str = ""

    def add(self, quad: Quad) -> Quad:
        self.quads.append(quad)
        return quad

    def add_texture(self, tex: Texture) -> int:
        self.textures.append(tex)
        return len(self.textures) - 1

    def is_free(self, c: np.ndarray, margin: float = 0.25) -> bool:
        c = np.asarray(c)
        if np.any(c < self.free_lo) or np.any(c > self.free_hi):
            return False
        for lo, hi in self.obstacles:
            if np.all(c > lo - margin) and np.all(c < hi + margin):
                return False
        return True

    def arrays(self) -> Dict[str, np.ndarray]:
        """Per-quad arrays (cached; rebuilt when quads are added): O, U, V (Q×3 origin and edge
        vectors), N (unit normals), UU, VV (squared edge lengths), rho (texels per metre)."""
        key = (id(self.quads), len(self.quads), id(self.textures), len(self.textures))
        cache = self.__dict__.get("_arrays")
        if cache is None or cache[0] != key:
            O = np.stack([q.origin for q in self.quads])
            U = np.stack([q.u for q in self.quads])
            V = np.stack([q.v for q in self.quads])
            N = np.cross(U, V)
            N /= np.linalg.norm(N, axis=1, keepdims=True)
            UU, VV = (U * U).sum(1), (V * V).sum(1)
            tw = np.array([self.textures[q.texture].size[0] * q.repeat[0] for q in self.quads], np.float64)
            th = np.array([self.textures[q.texture].size[1] * q.repeat[1] for q in self.quads], np.float64)
            rho = np.sqrt(tw / np.sqrt(UU) * th / np.sqrt(VV))
            cache = (key, {"O": O, "U": U, "V": V, "N": N, "UU": UU, "VV": VV, "rho": rho})
            self.__dict__["_arrays"] = cache
        return cache[1]

    def raycast(self, origin: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Nearest hit of rays origin + λ·dir (dirs M×3) → (λ M, quad index M; inf/-1 when none)."""
        origin = np.asarray(origin, np.float64)
        dirs = np.atleast_2d(np.asarray(dirs, np.float64))
        a = self.arrays()
        O, U, V, N = a["O"], a["U"], a["V"], a["N"]
        denom = dirs @ N.T  # M×Q
        num = ((O - origin) * N).sum(1)  # Q
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = num[None] / denom
            # P − O = (origin − O) + λ·dir, projected on U and V
            s = ((origin - O) * U).sum(1)[None] + lam * (dirs @ U.T)
            t = ((origin - O) * V).sum(1)[None] + lam * (dirs @ V.T)
        s /= a["UU"][None]
        t /= a["VV"][None]
        ok = (lam > 1e-6) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1) & np.isfinite(lam)
        lam = np.where(ok, lam, np.inf)
        idx = np.argmin(lam, 1)
        best = lam[np.arange(len(dirs)), idx]
        return best, np.where(np.isfinite(best), idx, -1)

    def textureless(self, rng: np.random.Generator) -> "Scene":
        """Same geometry, every surface one flat colour and shade (for deliberately unmatchable views)."""
        c = rng.uniform(0.4, 0.8)
        tex = [flat_texture((c, c * rng.uniform(0.9, 1.05), c * rng.uniform(0.9, 1.05)))]
        quads = [replace(q, texture=0, repeat=(1.0, 1.0), shade=1.0) for q in self.quads]
        return replace(self, quads=quads, textures=tex, name=self.name + "_textureless")

    # -- viewpoints ------------------------------------------------------------------------
    def view_from(self, focus: Focus, direction: np.ndarray, distance: float, K, width, height,
                  roll_deg: float = 0.0, jitter: Optional[np.ndarray] = None, name: str = "",
                  margin: float = 0.25) -> Optional[Camera]:
        """Camera at focus.point + distance·direction looking at the focus (plus ``jitter``),
        or None when that centre is not in free space or the focus is hidden from it."""
        d = np.asarray(direction, np.float64)
        d = d / np.linalg.norm(d)
        c = focus.point + distance * d
        if not self.is_free(c, margin):
            return None
        lam, _ = self.raycast(c, -d)
        if lam[0] < distance * (1 - 1e-3) - 1e-3:  # something in between
            return None
        target = focus.point + (np.zeros(3) if jitter is None else jitter)
        R = look_at(c, target, roll_deg=roll_deg)
        return Camera.from_center(K, R, c, width, height, name)

    def sample_view(self, rng: np.random.Generator, K, width, height, focus: Optional[Focus] = None,
                    max_angle: Optional[float] = None, around: Optional[np.ndarray] = None,
                    angle_range: Tuple[float, float] = (0.0, 60.0), dist_scale=(0.7, 1.5), roll_deg: float = 8.0,
                    name: str = "", tries: int = 60, distance: Optional[Tuple[float, float]] = None,
                    jitter: float = 0.08) -> Optional[Camera]:
        """A random camera looking at ``focus`` (or a random focus).

        Without ``around`` the viewing direction lies within ``max_angle`` of the surface normal;
        with ``around`` (a unit direction from the focus to another camera) it lies at an angle
        drawn from ``angle_range`` (deg) from it — how baselines from small to wide are made.
        The distance to the focus is ``distance`` (m, a range) or, by default, the distance at
        which the focus surface spans the image times ``dist_scale``; the look-at point is
        jittered by ``jitter``·size and the roll by ±``roll_deg``.
        """
        f = float(np.sqrt(K[0, 0] * K[1, 1]))
        hfov = 2 * math.atan(0.5 * min(width, height) / f)
        for _ in range(tries):
            fo = focus if focus is not None else self.focus[int(rng.integers(len(self.focus)))]
            lim = min(fo.max_angle, max_angle if max_angle is not None else fo.max_angle)
            if around is None:
                d = _random_direction_in_cone(rng, fo.normal, math.radians(lim))
            else:
                ang = math.radians(rng.uniform(*angle_range))
                d = _rotate_away(rng, np.asarray(around, np.float64), ang)
                if np.dot(d, fo.normal) < math.cos(math.radians(lim)):
                    continue
            # distance such that the focus surface spans about the image
            if distance is not None:
                dist = rng.uniform(*distance)
            else:
                dist = fo.size / (2 * math.tan(hfov / 2)) * rng.uniform(*dist_scale)
            jit = rng.normal(0, jitter * fo.size, 3)
            cam = self.view_from(fo, d, dist, K, width, height, roll_deg=rng.uniform(-roll_deg, roll_deg),
                                 jitter=jit, name=name)
            if cam is not None:
                return cam
        return None


def _random_direction_in_cone(rng, axis, max_angle):
    axis = axis / np.linalg.norm(axis)
    cos_t = rng.uniform(math.cos(max_angle), 1.0)
    return _rotate_away(rng, axis, math.acos(cos_t))


def _rotate_away(rng, axis, angle):
    """A unit vector at ``angle`` from ``axis`` in a random azimuth."""
    axis = axis / np.linalg.norm(axis)
    tmp = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, tmp)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    phi = rng.uniform(0, 2 * math.pi)
    return math.cos(angle) * axis + math.sin(angle) * (math.cos(phi) * e1 + math.sin(phi) * e2)


# ---------------------------------------------------------------------------------------------
# builders
def _oriented(o, u, v, facing):
    """(o, u) mirrored if needed so the texture reads unmirrored from the ``facing`` side
    (u to the viewer's right, v down ⇔ u×v points away from the viewer)."""
    o, u, v = np.asarray(o, np.float64), np.asarray(u, np.float64), np.asarray(v, np.float64)
    if np.dot(np.cross(u, v), facing) > 0:
        return o + u, -u
    return o, u


def _shade(rng, n, light):
    return float(np.clip((0.55 + 0.45 * abs(np.dot(n, light))) * rng.uniform(0.9, 1.1), 0.3, 1.2))


def _add_box(scene: Scene, rng, tf: TextureFactory, center_xy, size, yaw, z0=0.0, name="box", top=True,
             photo_share: float = 0.6, kinds=("noise", "wood", "blobs", "tiles"), light=None,
             focus_max_angle: float = 65.0):
    """An upright box (4 sides + top) standing on z = z0; sides face outwards."""
    sx, sy, sz = size
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    base = np.array([center_xy[0], center_xy[1], z0])
    down = np.array([0, 0, -sz])
    faces = [(base - ex * sx / 2 - ey * sy / 2, ex * sx, -ey),  # -y side: seen from outside
             (base + ex * sx / 2 - ey * sy / 2, ey * sy, ex),
             (base + ex * sx / 2 + ey * sy / 2, -ex * sx, ey),
             (base - ex * sx / 2 + ey * sy / 2, -ey * sy, -ex)]
    light = light if light is not None else np.array([0.3, 0.5, 0.8])
    for k, (corner, u, out) in enumerate(faces):
        o, u = _oriented(corner + np.array([0, 0, sz]), u, down, out)
        w = np.linalg.norm(u)
        tex = tf.draw(rng, kinds, photo=rng.random() < photo_share, aspect=w / sz)
        ti = scene.add_texture(tex)
        rep = (1.0, 1.0) if not tex.tileable else (max(1.0, round(w / 1.0)), max(1.0, round(sz / 1.0)))
        q = scene.add(Quad(o, u, down, ti, rep, _shade(rng, out, light), f"{name}_side{k}"))
        if w > 0.3 and sz > 0.3:
            scene.focus.append(Focus(q.center, out, size=max(w, sz) * 1.2, max_angle=focus_max_angle))
    if top:
        tex = tf.draw(rng, kinds, photo=rng.random() < 0.3, aspect=sx / sy)
        ti = scene.add_texture(tex)
        o = base - ex * sx / 2 - ey * sy / 2 + np.array([0, 0, sz])
        scene.add(Quad(o, ex * sx, ey * sy, ti, (1.0, 1.0), _shade(rng, np.array([0, 0, 1.0]), light), f"{name}_top"))
    lo = np.min([base - ex * sx / 2 - ey * sy / 2, base + ex * sx / 2 - ey * sy / 2,
                 base + ex * sx / 2 + ey * sy / 2, base - ex * sx / 2 + ey * sy / 2], 0)
    hi = np.max([base - ex * sx / 2 - ey * sy / 2, base + ex * sx / 2 - ey * sy / 2,
                 base + ex * sx / 2 + ey * sy / 2, base - ex * sx / 2 + ey * sy / 2], 0)
    lo[2], hi[2] = z0, z0 + sz
    scene.obstacles.append((lo, hi))


def room_scene(rng: np.random.Generator, textures: TextureFactory, n_boxes: Optional[int] = None,
               size: Optional[Tuple[float, float, float]] = None, name: str = "room") -> Scene:
    """A closed room: floor, ceiling, four walls with posters, furniture boxes."""
    Lx, Ly, Hz = size if size is not None else (rng.uniform(6, 10), rng.uniform(5, 8), rng.uniform(2.6, 3.3))
    scene = Scene([], [], "room", free_lo=np.array([0.3, 0.3, 0.6]), free_hi=np.array([Lx - 0.3, Ly - 0.3, Hz - 0.3]),
                  name=name)
    light = rng.normal(size=3)
    light /= np.linalg.norm(light)
    # floor (texture rows along +y), ceiling
    ti = scene.add_texture(textures.draw(rng, ("tiles", "wood", "noise"), photo=False))
    scene.add(Quad([0, 0, 0], [Lx, 0, 0], [0, Ly, 0], ti, (round(Lx / 1.5), round(Ly / 1.5)),
                   _shade(rng, np.array([0, 0, 1.0]), light), "floor"))
    ti = scene.add_texture(textures.draw(rng, ("noise", "tiles", "blobs"), photo=False))
    scene.add(Quad([0, 0, Hz], [Lx, 0, 0], [0, Ly, 0], ti, (round(Lx / 2), round(Ly / 2)), 0.8, "ceiling"))
    # walls: origin = top-left seen from inside, u to the right, v down; inward normal
    walls = [((0, 0, Hz), (Lx, 0, 0), (0, 1, 0)),
             ((Lx, 0, Hz), (0, Ly, 0), (-1, 0, 0)),
             ((Lx, Ly, Hz), (-Lx, 0, 0), (0, -1, 0)),
             ((0, Ly, Hz), (0, -Ly, 0), (1, 0, 0))]
    for k, (o, u, inward) in enumerate(walls):
        inward = np.array(inward, float)
        o, u = _oriented(o, u, (0, 0, -Hz), inward)
        w = np.linalg.norm(u)
        ti = scene.add_texture(textures.draw(rng, ("noise", "bricks", "blobs", "tiles"), photo=False))
        scene.add(Quad(o, u, [0, 0, -Hz], ti, (max(1.0, round(w / 1.5)), max(1.0, round(Hz / 1.5))),
                       _shade(rng, inward, light), f"wall{k}"))
        scene.focus.append(Focus(o + u / 2 + np.array([0, 0, -Hz / 2]), inward, size=min(w, 4.0), max_angle=60))
        # posters / paintings: photo rectangles 1 cm in front of the wall
        n_post = int(rng.integers(2, 5))
        seg = w / n_post
        ud = u / w
        for j in range(n_post):
            if rng.random() < 0.25:
                continue
            pw = rng.uniform(0.5, min(2.0, seg - 0.3)) if seg > 0.8 else seg * 0.6
            ph = float(np.clip(pw * rng.uniform(0.6, 1.4), 0.4, Hz - 0.8))
            x0 = j * seg + rng.uniform(0.1, max(0.11, seg - pw - 0.1))
            z0 = rng.uniform(0.4, max(0.45, Hz - ph - 0.2))
            po = o + ud * x0 + np.array([0, 0, -(Hz - z0 - ph)]) + inward * 0.01
            ti = scene.add_texture(textures.draw(rng, ("blobs", "noise", "windows"), photo=True, aspect=pw / ph))
            q = scene.add(Quad(po, ud * pw, [0, 0, -ph], ti, (1.0, 1.0), _shade(rng, inward, light), f"wall{k}_poster{j}"))
            scene.focus.append(Focus(q.center, inward, size=max(pw, ph) * 1.6, max_angle=60))
    # furniture boxes
    n = int(rng.integers(3, 7)) if n_boxes is None else n_boxes
    placed: List[Tuple[float, float, float]] = []
    for b in range(n):
        for _ in range(30):
            sx, sy = rng.uniform(0.4, 1.8), rng.uniform(0.4, 1.2)
            sz = rng.uniform(0.4, min(2.0, Hz - 0.4))
            r = 0.5 * math.hypot(sx, sy)
            cx, cy = rng.uniform(r + 0.1, Lx - r - 0.1), rng.uniform(r + 0.1, Ly - r - 0.1)
            if all(math.hypot(cx - px, cy - py) > r + pr + 0.3 for px, py, pr in placed):
                placed.append((cx, cy, r))
                yaw = rng.uniform(0, math.pi) if rng.random() < 0.5 else 0.0
                _add_box(scene, rng, textures, (cx, cy), (sx, sy, sz), yaw, name=f"box{b}", light=light)
                break
    return scene


def street_scene(rng: np.random.Generator, textures: TextureFactory, length: Optional[float] = None,
                 name: str = "street") -> Scene:
    """A street along +x: road, sidewalks, façades of varied heights/set-backs, objects, sky."""
    L = length if length is not None else rng.uniform(40, 70)
    road = rng.uniform(7, 12)
    walk = rng.uniform(2, 4)
    half = road / 2 + walk
    scene = Scene([], [], "street", free_lo=np.array([2.0, -half + 0.4, 1.2]), free_hi=np.array([L - 2, half - 0.4, 3.5]),
                  sky=((0.35, 0.55, 0.9), (0.85, 0.9, 0.95)), name=name)
    light = np.array([0.4, -0.3, 0.85])
    light /= np.linalg.norm(light)
    ti = scene.add_texture(textures.draw(rng, ("asphalt",), photo=False))
    ext = 30.0
    scene.add(Quad([-ext, -road / 2, 0], [L + 2 * ext, 0, 0], [0, road, 0], ti,
                   (round((L + 2 * ext) / 4), round(road / 4) or 1), _shade(rng, np.array([0, 0, 1.0]), light), "road"))
    for side, sgn in (("left", 1), ("right", -1)):
        ti = scene.add_texture(textures.draw(rng, ("tiles", "bricks"), photo=False))
        y0 = road / 2 if sgn > 0 else -half
        scene.add(Quad([-ext, y0, 0], [L + 2 * ext, 0, 0], [0, walk, 0], ti,
                       (round((L + 2 * ext) / 2), max(1, round(walk / 2))), _shade(rng, np.array([0, 0, 1.0]), light),
                       f"sidewalk_{side}"))
        # façades: facing the street (normal -sgn·y); origin = top-left seen from the street
        x = -ext
        b = 0
        while x < L + ext:
            w = rng.uniform(6, 15)
            hgt = rng.uniform(6, 25)
            setback = rng.choice([0.0, 0.0, rng.uniform(0.5, 3.0)])
            yf = sgn * (half + setback)
            inward = np.array([0, -sgn, 0.0])
            o, u = _oriented([x, yf, hgt], [w, 0, 0], [0, 0, -hgt], inward)
            photo = rng.random() < 0.6
            tex = textures.draw(rng, ("windows", "bricks"), photo=photo, aspect=w / hgt)
            ti = scene.add_texture(tex)
            rep = (1.0, 1.0) if not tex.tileable else (max(1.0, round(w / 4)), max(1.0, round(hgt / 4)))
            q = scene.add(Quad(o, u, [0, 0, -hgt], ti, rep, _shade(rng, inward, light), f"facade_{side}{b}"))
            if -2 < x + w / 2 < L + 2:
                scene.focus.append(Focus(o + u / 2 + np.array([0, 0, -hgt + min(hgt / 2, 4.0)]), inward,
                                         size=min(w, 10.0), max_angle=65))
            if setback > 0:  # side walls closing the gap to the sidewalk edge
                for xe, nx in ((x, 1.0), (x + w, -1.0)):
                    tis = scene.add_texture(textures.draw(rng, ("bricks", "noise"), photo=False))
                    v = np.array([0, 0, -hgt])
                    oo, uu = _oriented([xe, sgn * half, hgt], [0, sgn * setback, 0], v, (nx, 0, 0))
                    scene.add(Quad(oo, uu, v, tis, (1.0, max(1.0, round(hgt / 4))), _shade(rng, np.array([nx, 0, 0]), light),
                                   f"facade_{side}{b}_side"))
            x += w
            b += 1
    # objects: kiosks, cars, bins, poles
    n_obj = int(rng.integers(4, 9))
    for k in range(n_obj):
        kind = rng.choice(["car", "kiosk", "pole", "bin"])
        xo = rng.uniform(4, L - 4)
        if kind == "car":
            size = (rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.3, 1.6))
            yo = rng.choice([-1, 1]) * (road / 2 - 1.4)
        elif kind == "kiosk":
            size = (rng.uniform(1.5, 3), rng.uniform(1.5, 2.5), rng.uniform(2.2, 3.0))
            yo = rng.choice([-1, 1]) * (road / 2 + walk / 2)
        elif kind == "pole":
            size = (0.2, 0.2, rng.uniform(3, 5))
            yo = rng.choice([-1, 1]) * (road / 2 + 0.4)
        else:
            size = (0.6, 0.6, 1.0)
            yo = rng.choice([-1, 1]) * (road / 2 + 0.6)
        _add_box(scene, rng, textures, (xo, yo), size, rng.uniform(-0.1, 0.1), name=f"{kind}{k}", light=light,
                 kinds=("noise", "blobs", "tiles"), photo_share=0.5)
    return scene


def plane_scene(rng: np.random.Generator, textures: TextureFactory, size: float = 4.0, aspect: float = 4 / 3,
                name: str = "plane", photo: Optional[bool] = None, texture_px: Optional[int] = None) -> Scene:
    """One textured rectangle on z = 0 (seen from z > 0), free space above it; a photo crop of
    ``texture_px`` texels on the longer side (most of one photo) unless ``photo`` is False."""
    w, h = size * aspect, size
    tex = textures.draw(rng, ("blobs", "bricks", "tiles", "windows"), photo=photo if photo is not None else True,
                        aspect=aspect, px=texture_px, min_frac=0.7)
    scene = Scene([], [], "plane", free_lo=np.array([-5 * w, -5 * h, 0.05]), free_hi=np.array([5 * w, 5 * h, 10 * size]),
                  name=name)
    ti = scene.add_texture(tex)
    # origin top-left seen from above with the camera's y axis pointing to -y world: u = +x, v = -y
    scene.add(Quad([-w / 2, h / 2, 0], [w, 0, 0], [0, -h, 0], ti, (1.0, 1.0), 1.0, "plane"))
    scene.focus.append(Focus(np.zeros(3), np.array([0, 0, 1.0]), size=min(w, h), max_angle=60))
    return scene


def object_scene(rng: np.random.Generator, textures: TextureFactory, n_objects: Optional[int] = None,
                 name: str = "object") -> Scene:
    """Two to five boxes clustered in the middle of a room (its walls the background), to be seen
    from around: the cameras look only at the boxes' sides, from up to 80° off a side's normal.
    The rendered source turns its object pairs by up to its ``object_angle`` (80°) — the wide
    viewpoint changes around one object (turntables, object captures) that rooms and streets,
    where a camera faces a wall, lack. A box stands on the floor or on the free top of a larger
    one, inside that top's inscribed circle, so boxes neither intersect nor overhang."""
    scene = room_scene(rng, textures, n_boxes=0, name=name)
    scene.kind = "object"
    scene.focus.clear()  # the walls are background only
    cx, cy = 0.5 * (scene.free_lo[0] + scene.free_hi[0]), 0.5 * (scene.free_lo[1] + scene.free_hi[1])
    light = rng.normal(size=3)
    light[2] = abs(light[2]) + 0.5
    light /= np.linalg.norm(light)
    n = int(rng.integers(2, 6)) if n_objects is None else max(1, n_objects)
    floor: List[Tuple[float, float, float]] = []  # (x, y, half-diagonal) of the boxes on the floor
    tops: List[Tuple[float, float, float, float]] = []  # free tops: (x, y, inscribed radius, height)
    for b in range(n):
        # sides > 0.3 m: every side is a focus (_add_box)
        sx, sy, sz = rng.uniform(0.32, 0.9), rng.uniform(0.32, 0.9), rng.uniform(0.32, 0.9)
        r = 0.5 * math.hypot(sx, sy)
        fits = [k for k, t in enumerate(tops) if t[2] >= r]
        if fits and rng.random() < 0.3:  # on a free top that holds this box at any yaw
            x, y, _, z0 = tops.pop(fits[int(rng.integers(len(fits)))])
        else:
            for _ in range(50):
                a, d = rng.uniform(0, 2 * math.pi), rng.uniform(0, 0.9 + 0.1 * len(floor))
                x, y, z0 = cx + d * math.cos(a), cy + d * math.sin(a), 0.0
                if all(math.hypot(x - px, y - py) > r + pr + 0.05 for px, py, pr in floor):
                    break
            else:
                continue
            floor.append((x, y, r))
        tops.append((x, y, 0.5 * min(sx, sy), z0 + sz))
        _add_box(scene, rng, textures, (x, y), (sx, sy, sz), rng.uniform(0, math.pi), z0=z0, name=f"object{b}",
                 light=light, kinds=("blobs", "tiles", "noise", "wood", "bricks"), photo_share=0.5,
                 focus_max_angle=80.0)
    return scene


SCENES = {"room": room_scene, "street": street_scene, "object": object_scene}


def build_scene(kind: str, rng: np.random.Generator, textures: TextureFactory, **kw) -> Scene:
    if kind not in SCENES:
        raise KeyError(f"unknown scene kind {kind!r}; available: {sorted(SCENES)}")
    return SCENES[kind](rng, textures, **kw)
