"""Camera intrinsics per preset and smooth random handheld-like camera paths.

Conventions (used by render.py, tofsim.py and the manifest):
- camera axes as in OpenCV: x right, y down, z forward;
- a pose is the 4x4 camera-to-world matrix [R | t] (columns of R = camera axes in world);
- pixel (u, v) (column, row, integers) has its centre at the continuous image point
  (u, v), and a camera point (x, y, z) projects to (fx x / z + cx, fy y / z + cy).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Kinect v2 depth camera: 70.6 deg horizontal field of view with square pixels. The DVToF
# preset renders the same optics at its own size.
KINECT_V2_HFOV_DEG = 70.6
FPS = 30.0


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def as_dict(self):
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    def rays(self):
        """(H, W, 3) unit ray directions through the pixel centres, camera frame."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, float)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def intrinsics_for(width: int, height: int, hfov_deg: float = KINECT_V2_HFOV_DEG) -> Intrinsics:
    f = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return Intrinsics(width, height, float(f), float(f), (width - 1) / 2, (height - 1) / 2)


def look_at(position, target, roll=0.0, up=(0.0, 0.0, 1.0)):
    """Camera-to-world pose at `position` looking at `target`, world z up, rolled by `roll`."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def catmull_rom(points, t):
    """Uniform Catmull-Rom spline through `points` (K, D) evaluated at
    parameters t in [0, K-3] (the curve runs from points[1] to points[K-2]); C1 smooth."""
    points = np.asarray(points, float)
    i = np.clip(np.floor(t).astype(int), 0, len(points) - 4)
    s = (t - i)[:, None]
    p0, p1, p2, p3 = (points[i + k] for k in range(4))
    return 0.5 * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s ** 2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * s ** 3)


def random_path(scene, n_frames: int, seed: int, speed=(0.25, 0.6), frames_per_knot=40):
    """(n_frames, 4, 4) camera-to-world poses of a smooth random walk through the free part
    of the room: a Catmull-Rom spline through random positions (0.25-0.6 m/s at 30 fps)
    and random look-at targets (mostly objects), plus small handheld shake. The camera
    stays 0.4 m clear of walls, floor, ceiling and object bounding circles."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA3E4A]))
    lx, ly, lz = scene.room_size
    margin = 0.4
    n_knots = int(np.ceil(max(n_frames - 1, 1) / frames_per_knot)) + 3

    def free(p):
        inside = margin <= p[0] <= lx - margin and margin <= p[1] <= ly - margin
        return inside and all(np.hypot(p[0] - ox, p[1] - oy) > r + margin
                              for ox, oy, r in scene.obstacles)

    def random_target(p):
        for _ in range(50):
            if scene.targets and rng.random() < 0.7:
                q = np.asarray(scene.targets[rng.integers(len(scene.targets))], float)
                q = q + rng.normal(0, 0.15, 3)
            else:
                q = rng.uniform([0.2, 0.2, 0.2], [lx - 0.2, ly - 0.2, lz - 0.3])
            if np.linalg.norm(q - p) > 1.0:
                return q
        return p + np.array([1.0, 0, 0])

    for _attempt in range(200):
        knots = []
        for _ in range(200):
            p = rng.uniform([margin, margin, 1.0], [lx - margin, ly - margin, min(1.8, lz - margin)])
            if free(p):
                knots.append(p)
                break
        if not knots:
            continue
        while len(knots) < n_knots:
            for _ in range(100):
                step = rng.uniform(*speed) * frames_per_knot / FPS
                d = rng.normal(size=3) * [1, 1, 0.3]
                p = knots[-1] + step * d / np.linalg.norm(d)
                if free(p) and 1.0 <= p[2] <= min(1.8, lz - margin):
                    knots.append(p)
                    break
            else:
                break
        if len(knots) < n_knots:
            continue
        targets = [random_target(p) for p in knots]
        t = np.arange(n_frames) / frames_per_knot
        pos = catmull_rom(knots, t)
        tgt = catmull_rom(targets, t)
        if not all(free(p) for p in pos):  # the spline may bulge between knots
            continue
        if np.min(np.linalg.norm(tgt - pos, axis=1)) < 0.5:
            continue
        break
    else:
        from giga_tof_cl.errors import InputError
        raise InputError(f"could not plan a camera path in scene seed {scene.seed}")
    # handheld shake: a few smooth sinusoids per axis, millimetres and a fraction of a degree
    time = np.arange(n_frames) / FPS
    freqs = rng.uniform(0.5, 3.0, size=(3, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 3))
    shake = (np.sin(2 * np.pi * freqs[None] * time[:, None, None] + phases[None])).sum(-1)
    pos = pos + 0.002 * shake
    roll = np.radians(1.5) * np.sin(2 * np.pi * rng.uniform(0.1, 0.4) * time + rng.uniform(0, 6.3))
    return np.stack([look_at(p, q, r) for p, q, r in zip(pos, tgt, roll)])


def pan_path(n_frames: int, seed: int, target=(2.0, 0.0, 1.2)):
    """A slow sideways dolly with a slight pan around a fixed target, for the analytic test
    scenes (a plane, a sphere) that have no room to plan in."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9A4]))
    t = np.arange(n_frames) / FPS
    speed = rng.uniform(0.1, 0.3)
    target = np.asarray(target, float)
    poses = []
    for k, s in enumerate(t):
        position = np.array([0.0, speed * s, 1.2 + 0.05 * np.sin(s)])
        poses.append(look_at(position, target + [0, 0.2 * np.sin(0.5 * s), 0]))
    return np.stack(poses)
