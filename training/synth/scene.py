"""Procedural indoor scenes for the DVToF-like generator (DATA.md, "Synthetic ... generator").

A scene is one static triangle soup in world coordinates (metres, z up, floor at z = 0):
a closed room (floor, four walls, ceiling) holding boxes, spheres, cylinders, slanted
planes, thin structures (rods, a chair) and one detailed mesh (a bumpy torus knot of
about 16k triangles). Every vertex carries a material: two albedos in [0.05, 1] and a
procedural pattern (uniform, checker, stripes, value noise) that the fragment shader
evaluates at the world position, so albedo varies at texel-free, exact resolution.

Objects stand on the floor and each has a bounding circle on the floor plane; the camera
path planner (camera.py) keeps the camera out of those circles.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ALBEDO_MIN, ALBEDO_MAX = 0.05, 1.0
# pattern ids, evaluated by render.py's fragment shader
UNIFORM, CHECKER, STRIPES, NOISE = 0, 1, 2, 3

SCENE_NAMES = ("room", "plane", "sphere")


@dataclass
class Mesh:
    """Indexed triangles; `material` is per vertex: (albedo_a, albedo_b, pattern, frequency)."""

    positions: np.ndarray  # (V, 3) float32, world metres
    normals: np.ndarray  # (V, 3) float32, unit
    material: np.ndarray  # (V, 4) float32
    indices: np.ndarray  # (T, 3) uint32


@dataclass
class Scene:
    name: str
    seed: int
    room_size: tuple  # (x, y, z) extent of the room interior, metres
    mesh: Mesh
    # floor-plane bounding circles (cx, cy, radius) the camera must stay out of
    obstacles: list = field(default_factory=list)
    # points the camera likes to look at (object centres)
    targets: list = field(default_factory=list)

    @property
    def triangle_count(self) -> int:
        return int(self.mesh.indices.shape[0])


# ---------------------------------------------------------------- primitive meshes

def _material(rng, n_vertices):
    a, b = rng.uniform(ALBEDO_MIN, ALBEDO_MAX, size=2)
    pattern = rng.choice([UNIFORM, CHECKER, STRIPES, NOISE], p=[0.2, 0.25, 0.2, 0.35])
    freq = rng.uniform(1.5, 8.0)  # pattern periods per metre
    return np.tile(np.float32([a, b, pattern, freq]), (n_vertices, 1))


def grid_mesh(points, wrap_u=False, wrap_v=False, normals=None):
    """Triangulate a (nu, nv, 3) grid of surface points; normals by central differences
    unless given (sign is irrelevant: the shader turns normals towards the camera)."""
    nu, nv, _ = points.shape
    if normals is None:
        du = np.roll(points, -1, 0) - np.roll(points, 1, 0) if wrap_u else np.gradient(points, axis=0)
        dv = np.roll(points, -1, 1) - np.roll(points, 1, 1) if wrap_v else np.gradient(points, axis=1)
        normals = np.cross(du, dv)
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    iu = np.arange(nu if wrap_u else nu - 1)
    iv = np.arange(nv if wrap_v else nv - 1)
    u0, v0 = np.meshgrid(iu, iv, indexing="ij")
    u1, v1 = (u0 + 1) % nu, (v0 + 1) % nv
    a, b, c, d = u0 * nv + v0, u1 * nv + v0, u1 * nv + v1, u0 * nv + v1
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([a, c, d], -1).reshape(-1, 3)])
    return points.reshape(-1, 3), normals.reshape(-1, 3), tris


def quad(corner, edge_u, edge_v):
    """A planar rectangle corner + s*edge_u + t*edge_v, s, t in [0, 1] (two triangles)."""
    corner, eu, ev = (np.asarray(x, np.float64) for x in (corner, edge_u, edge_v))
    p = np.stack([corner, corner + eu, corner + eu + ev, corner + ev])
    n = np.cross(eu, ev)
    n = np.tile(n / np.linalg.norm(n), (4, 1))
    return p, n, np.array([[0, 1, 2], [0, 2, 3]])


def box(center, size, yaw=0.0):
    """Axis-aligned box rotated by `yaw` about z: six quads with flat normals."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    h = np.asarray(size, np.float64) / 2
    ex, ey, ez = rot[:, 0] * h[0], rot[:, 1] * h[1], rot[:, 2] * h[2]
    c0 = np.asarray(center, np.float64)
    faces = [
        quad(c0 - ex - ey - ez, 2 * ey, 2 * ex), quad(c0 - ex - ey + ez, 2 * ex, 2 * ey),
        quad(c0 - ex - ey - ez, 2 * ex, 2 * ez), quad(c0 - ex + ey - ez, 2 * ez, 2 * ex),
        quad(c0 - ex - ey - ez, 2 * ez, 2 * ey), quad(c0 + ex - ey - ez, 2 * ey, 2 * ez),
    ]
    return _concat(faces)


def sphere(center, radius, n_lon=64, n_lat=32):
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lo, la = np.meshgrid(lon, lat, indexing="ij")
    n = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    return grid_mesh(np.asarray(center) + radius * n, wrap_u=True, normals=n)


def cylinder(base, radius, height, n_seg=48, axis=(0, 0, 1)):
    """Capped cylinder from `base` along unit `axis`."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
    ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (n_seg, 3)
    h = np.array([0.0, height])
    pts = np.asarray(base) + radius * ring[:, None, :] + h[None, :, None] * axis
    side = grid_mesh(pts, wrap_u=True, normals=np.repeat(ring[:, None, :], 2, 1))
    caps = []
    for t, sgn in ((0.0, -1.0), (height, 1.0)):
        centre = np.asarray(base) + t * axis
        p = np.vstack([centre, centre + radius * ring])
        k = np.arange(n_seg)
        tris = np.stack([np.zeros(n_seg, int), 1 + k, 1 + (k + 1) % n_seg], -1)
        caps.append((p, np.tile(sgn * axis, (n_seg + 1, 1)), tris))
    return _concat([side] + caps)


def torus_knot(center, scale, p=2, q=3, tube=0.28, n_u=512, n_v=16, bump=0.04, rng=None):
    """A (p, q) torus knot tube with sinusoidal bumps: the "detailed mesh object"
    (n_u * n_v * 2 triangles, 16,384 by default)."""
    rng = rng or np.random.default_rng(0)
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
    v = np.linspace(0, 2 * np.pi, n_v, endpoint=False)

    def curve(t):
        r = 2 + np.cos(q * t)
        return np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], -1)

    c = curve(u)
    tangent = curve(u + 1e-3) - curve(u - 1e-3)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    normal = np.cross(tangent, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    binormal = np.cross(tangent, normal)
    k1, k2 = rng.integers(3, 9, size=2)
    phase = rng.uniform(0, 2 * np.pi)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    radius = tube * (1 + bump / tube * np.sin(k1 * 7 * uu + phase) * np.cos(k2 * vv))
    offs = np.cos(vv)[..., None] * normal[:, None] + np.sin(vv)[..., None] * binormal[:, None]
    pts = c[:, None] + radius[..., None] * offs
    pts = np.asarray(center) + scale / 3.3 * pts  # the knot spans about +-3.3 units
    return grid_mesh(pts, wrap_u=True, wrap_v=True)


def _concat(parts):
    ps, ns, ts, off = [], [], [], 0
    for p, n, t in parts:
        ps.append(p)
        ns.append(n)
        ts.append(t + off)
        off += len(p)
    return np.vstack(ps), np.vstack(ns), np.vstack(ts)


class _Builder:
    def __init__(self, rng):
        self.rng = rng
        self.parts = []
        self.obstacles = []
        self.targets = []

    def add(self, geometry, obstacle=None, target=None, material=None):
        p, n, t = geometry
        m = material if material is not None else _material(self.rng, len(p))
        self.parts.append((p, n, t, m))
        if obstacle is not None:
            self.obstacles.append(tuple(float(x) for x in obstacle))
        if target is not None:
            self.targets.append(tuple(float(x) for x in target))

    def mesh(self):
        p, n, t = _concat([(p, n, t) for p, n, t, _ in self.parts])
        m = np.vstack([m for *_, m in self.parts])
        return Mesh(p.astype(np.float32), n.astype(np.float32), m.astype(np.float32),
                    t.astype(np.uint32))


# ---------------------------------------------------------------- scenes

def make_room(seed: int) -> Scene:
    """A random furnished room, deterministic per seed."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7E]))
    lx, ly, lz = rng.uniform(4.0, 7.0), rng.uniform(4.0, 7.0), rng.uniform(2.5, 3.2)
    b = _Builder(rng)
    # floor, ceiling, walls (subdivision is unnecessary: interpolation is exact on planes)
    b.add(quad([0, 0, 0], [lx, 0, 0], [0, ly, 0]))
    b.add(quad([0, 0, lz], [lx, 0, 0], [0, ly, 0]))
    b.add(quad([0, 0, 0], [lx, 0, 0], [0, 0, lz]))
    b.add(quad([0, ly, 0], [lx, 0, 0], [0, 0, lz]))
    b.add(quad([0, 0, 0], [0, ly, 0], [0, 0, lz]))
    b.add(quad([lx, 0, 0], [0, ly, 0], [0, 0, lz]))

    placed = []
    # the middle of the room stays free for the camera
    keep_out = (0.3 * lx, 0.3 * ly, 0.7 * lx, 0.7 * ly)

    def wall_slot(radius, margin=0.05):
        """A floor position for an object of bounding radius `radius`, clear of the walls
        of the middle of the room and of earlier objects (None when the room is full).
        Mostly in a band along a wall."""
        lo = radius + margin
        for _ in range(200):
            x, y = rng.uniform(lo, lx - lo), rng.uniform(lo, ly - lo)
            if rng.random() < 0.75:
                band = rng.uniform(lo, min(lo + 1.0, min(lx, ly) / 2))
                wall = rng.integers(4)
                if wall == 0:
                    x = band
                elif wall == 1:
                    x = lx - band
                elif wall == 2:
                    y = band
                else:
                    y = ly - band
            in_middle = (keep_out[0] - radius < x < keep_out[2] + radius
                         and keep_out[1] - radius < y < keep_out[3] + radius)
            if not in_middle and all(np.hypot(x - px, y - py) > radius + pr + margin
                                     for px, py, pr in placed):
                placed.append((x, y, radius))
                return x, y
        return None

    # the detailed mesh object on a pedestal box
    r = rng.uniform(0.35, 0.5)
    xy = wall_slot(r + 0.05)
    if xy:
        ped_h = rng.uniform(0.4, 0.8)
        b.add(box([xy[0], xy[1], ped_h / 2], [2 * r * 0.8, 2 * r * 0.8, ped_h], rng.uniform(0, np.pi)))
        centre = [xy[0], xy[1], ped_h + r * 0.6]
        b.add(torus_knot(centre, r, rng=rng), obstacle=(xy[0], xy[1], r + 0.05), target=centre)
    for _ in range(rng.integers(3, 6)):  # boxes (tables, cabinets, crates)
        sx, sy, sz = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.6)
        rr = 0.5 * np.hypot(sx, sy)
        xy = wall_slot(rr)
        if xy:
            b.add(box([xy[0], xy[1], sz / 2], [sx, sy, sz], rng.uniform(0, np.pi)),
                  obstacle=(xy[0], xy[1], rr), target=(xy[0], xy[1], sz / 2))
    for _ in range(rng.integers(2, 4)):  # spheres resting on the floor or on a stand
        rad = rng.uniform(0.15, 0.45)
        xy = wall_slot(rad)
        if xy:
            z = rad + (rng.uniform(0.2, 0.9) if rng.random() < 0.5 else 0.0)
            if z > rad:
                b.add(cylinder([xy[0], xy[1], 0], 0.03, z - rad * 0.9, n_seg=16))
            b.add(sphere([xy[0], xy[1], z], rad), obstacle=(xy[0], xy[1], rad),
                  target=(xy[0], xy[1], z))
    for _ in range(rng.integers(1, 3)):  # cylinders (columns, bins)
        rad, h = rng.uniform(0.1, 0.35), rng.uniform(0.4, lz)
        xy = wall_slot(rad)
        if xy:
            b.add(cylinder([xy[0], xy[1], 0], rad, h), obstacle=(xy[0], xy[1], rad),
                  target=(xy[0], xy[1], h / 2))
    for _ in range(rng.integers(1, 3)):  # slanted planes (boards leaning on something)
        w, h = rng.uniform(0.5, 1.2), rng.uniform(0.8, 1.8)
        tilt, yaw = rng.uniform(0.2, 0.7), rng.uniform(0, 2 * np.pi)
        xy = wall_slot(0.5 * max(w, h * np.sin(tilt)) + 0.1)
        if xy:
            dirw = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            lean = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
            dirh = np.sin(tilt) * lean + np.cos(tilt) * np.array([0, 0, 1.0])
            # bottom edge on the floor, board centred over (x, y)
            corner = np.array([xy[0], xy[1], 0.0]) - 0.5 * w * dirw - 0.5 * h * np.sin(tilt) * lean
            b.add(quad(corner, w * dirw, h * dirh), obstacle=(xy[0], xy[1], 0.5 * max(w, h) + 0.1),
                  target=(xy[0], xy[1], 0.5 * h * np.cos(tilt)))
    for _ in range(rng.integers(2, 5)):  # thin rods, vertical or leaning
        xy = wall_slot(0.1)
        if xy:
            rad = rng.uniform(0.008, 0.025)
            lean = rng.uniform(-0.25, 0.25, size=2)
            b.add(cylinder([xy[0], xy[1], 0], rad, lz * rng.uniform(0.5, 0.95), n_seg=12,
                           axis=(lean[0], lean[1], 1.0)), obstacle=(xy[0], xy[1], 0.1 + 0.25 * lz * np.hypot(*lean)))
    xy = wall_slot(0.45)
    if xy:  # a chair: four thin legs, a seat, a slatted backrest
        yaw = rng.uniform(0, 2 * np.pi)
        for part in _chair(np.array([xy[0], xy[1], 0.0]), yaw, rng):
            b.add(part, material=_material(rng, len(part[0])))
        b.obstacles.append((xy[0], xy[1], 0.45))
        b.targets.append((xy[0], xy[1], 0.5))
    return Scene("room", seed, (lx, ly, lz), b.mesh(), b.obstacles, b.targets)


def _chair(origin, yaw, rng):
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    seat_w, seat_h, leg = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48), 0.025

    def at(p):
        return origin + rot @ np.asarray(p, np.float64)

    parts = []
    for dx in (-1, 1):
        for dy in (-1, 1):
            parts.append(box(at([dx * (seat_w / 2 - leg), dy * (seat_w / 2 - leg), seat_h / 2]),
                             [leg, leg, seat_h], yaw))
    parts.append(box(at([0, 0, seat_h + 0.02]), [seat_w, seat_w, 0.04], yaw))
    for k in range(4):  # backrest slats (thin structures)
        x = -seat_w / 2 + leg + k * (seat_w - 2 * leg) / 3
        parts.append(box(at([x, seat_w / 2 - leg, seat_h + 0.25]), [0.02, 0.02, 0.45], yaw))
    parts.append(box(at([0, seat_w / 2 - leg, seat_h + 0.47]), [seat_w, 0.03, 0.06], yaw))
    return parts


def make_test_plane(point, normal, size=20.0, albedo=0.5) -> Scene:
    """One large uniform square plane through `point` with `normal` (analytic tests)."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corner = np.asarray(point) - size / 2 * (e1 + e2)
    p, nn, t = quad(corner, size * e1, size * e2)
    m = np.tile(np.float32([albedo, albedo, UNIFORM, 1.0]), (len(p), 1))
    mesh = Mesh(p.astype(np.float32), nn.astype(np.float32), m, t.astype(np.uint32))
    return Scene("plane", 0, (size, size, size), mesh)


def make_test_sphere(center, radius, albedo=0.5, n_lon=256, n_lat=128) -> Scene:
    """One finely tessellated uniform sphere (analytic tests): the chord error of the
    tessellation is radius * (1 - cos(pi / n_lon)), 0.04 mm for r = 0.5 m."""
    p, nn, t = sphere(center, radius, n_lon, n_lat)
    m = np.tile(np.float32([albedo, albedo, UNIFORM, 1.0]), (len(p), 1))
    mesh = Mesh(p.astype(np.float32), nn.astype(np.float32), m, t.astype(np.uint32))
    return Scene("sphere", 0, (2 * radius,) * 3, mesh)


def make_scene(name: str, seed: int) -> Scene:
    if name == "room":
        return make_room(seed)
    if name == "plane":  # a tilted wall 2 m in front of the origin, seen along +x
        return make_test_plane([2.0, 0.0, 1.2], [-1.0, 0.3, 0.2])
    if name == "sphere":
        return make_test_sphere([2.0, 0.0, 1.2], 0.5)
    from giga_tof_cl.errors import InputError
    raise InputError(f"unknown scene {name!r}; choose one of {', '.join(SCENE_NAMES)}")
