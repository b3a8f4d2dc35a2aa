"""Output formats of `giga-tof denoise --write` beside the result EXR (giga_tof_cl.io):

- `png16`: 16-bit greyscale PNG of depth in millimetres (0 = invalid; the Kinect, ROS and
  Open3D convention), planar z where the sensor's intrinsics are known, radial otherwise;
  PNG text chunks say which (`depth_convention`), the scale (`depth_scale` = 1000 per m)
  and the provenance;
- `ply`: binary PLY point cloud of the valid pixels (x, y, z in metres, camera frame:
  x right, y down, z forward), with per-point `confidence`, `amplitude` and the pixel
  (`u`, `v`); provenance in comment lines. Needs intrinsics;
- `preview`: an 8-bit RGB PNG of depth in the turbo colormap (the demo's), black where
  invalid, depth range in its text chunks.

Every writer goes through io.atomic_write: a failure leaves nothing. Pillow writes PNG,
plyfile writes PLY.
"""
from __future__ import annotations

import contextlib
import functools
import json
from importlib import resources
from pathlib import Path

import numpy as np

from giga_tof_cl import io
from giga_tof_cl.errors import InputError

FORMATS = ("exr", "png16", "ply", "preview")
#: file name suffix per format (a frame's outputs share its stem)
SUFFIXES = {"exr": ".exr", "png16": ".depth.png", "ply": ".ply", "preview": ".preview.png"}
#: the order a frame's outputs are written in: the EXR (the output the run record
#: trusts) last, so a recorded frame has all of its outputs
WRITE_ORDER = ("png16", "ply", "preview", "exr")
MM_PER_M = 1000.0
PNG16_MAX_M = 65.535


def parse_formats(text: str) -> tuple:
    names = tuple(dict.fromkeys(t.strip().lower() for t in str(text).split(",") if t.strip()))
    unknown = [n for n in names if n not in FORMATS]
    if unknown or not names:
        raise InputError(f"--write {text}: unknown output format(s) {', '.join(unknown) or '-'} "
                         f"(known: {', '.join(FORMATS)})")
    return tuple(n for n in WRITE_ORDER if n in names)


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("giga-tof-cl")
    except PackageNotFoundError:
        return "unknown"


def provenance(sensor, **fields) -> dict:
    """What made an output: `fields`, then its sensor's name (None: the frames' own
    frequencies) and this package's version."""
    return {**fields, "sensor": "the frames' own frequencies" if sensor is None else sensor.name,
            "package": f"giga-tof-cl {package_version()}"}


# --- geometry -------------------------------------------------------------------------------

def check_intrinsics(intrinsics, h: int, w: int, what: str):
    """The intrinsics, when they are for an h x w image; an InputError otherwise."""
    if intrinsics is None:
        raise InputError(f"{what} needs the sensor's intrinsics: pass --sensor with a profile "
                         f"that has [intrinsics] (docs/FORMATS.md)")
    if (intrinsics.width, intrinsics.height) != (w, h):
        raise InputError(f"{what}: the sensor's intrinsics are for {intrinsics.width}x"
                         f"{intrinsics.height} images, the frame is {w}x{h}")
    return intrinsics


def ray_directions(intrinsics) -> np.ndarray:
    """(H, W, 3) unit rays through the pixel centres, undistorting with OpenCV's model
    (k1, k2, p1, p2[, k3]) by fixed-point iteration (as cv2.undistortPoints)."""
    k = intrinsics
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    xd, yd = (u - k.cx) / k.fx, (v - k.cy) / k.fy
    x, y = xd.copy(), yd.copy()
    if k.distortion:
        k1, k2, p1, p2, k3 = (tuple(k.distortion) + (0.0,))[:5]
        for _ in range(20):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
    d = np.stack([x, y, np.ones_like(x)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def planar_depth(radial, intrinsics) -> np.ndarray:
    """Radial distance along each pixel's ray -> its z (the ray's z component times r)."""
    return (np.asarray(radial, np.float64) * ray_directions(intrinsics)[..., 2]).astype(np.float32)


def points(radial, intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame points of radial depths."""
    return (np.asarray(radial, np.float64)[..., None] * ray_directions(intrinsics)).astype(
        np.float32)


# --- writers --------------------------------------------------------------------------------

def _png_info(fields: dict):
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    for key, value in fields.items():
        info.add_text(key, value if isinstance(value, str) else json.dumps(value, sort_keys=True))
    return info


def write_png16(path, depth, valid, convention: str, provenance: dict) -> None:
    """depth (H, W) metres -> uint16 millimetres (0 where not valid; depths beyond 65.535 m
    are clipped to it)."""
    from PIL import Image

    mm = np.where(np.asarray(valid, bool), np.clip(np.asarray(depth, np.float64), 0.0,
                                                    PNG16_MAX_M) * MM_PER_M, 0.0)
    image = Image.fromarray(np.rint(mm).astype(np.uint16))
    info = _png_info({"depth_convention": convention, "depth_unit": "mm",
                      "depth_scale": "1000", "invalid_value": "0", "provenance": provenance})
    with io.atomic_write(path) as tmp:
        image.save(tmp, format="PNG", pnginfo=info)


def write_ply(path, xyz, valid, confidence, amplitude, provenance: dict) -> None:
    """Binary little-endian PLY of the valid pixels: x, y, z (float32, m), confidence,
    amplitude (float32), u, v (uint16 pixel column and row)."""
    from plyfile import PlyData, PlyElement

    valid = np.asarray(valid, bool)
    v, u = np.nonzero(valid)
    vertex = np.empty(u.size, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                      ("confidence", "<f4"), ("amplitude", "<f4"),
                                      ("u", "<u2"), ("v", "<u2")])
    for axis, name in enumerate("xyz"):
        vertex[name] = xyz[..., axis][valid]
    vertex["confidence"] = np.asarray(confidence)[valid]
    vertex["amplitude"] = np.asarray(amplitude)[valid]
    vertex["u"], vertex["v"] = u, v
    comments = [f"giga-tof {key} {json.dumps(value, sort_keys=True)}"
                for key, value in provenance.items()]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                  comments=comments)
    with io.atomic_write(path) as tmp:
        ply.write(str(tmp))


# The demo's colormap (training.figures COLORMAP, turbo: Mikhailov, Google 2019, Apache-2.0)
# as the 256-entry uint8 table matplotlib makes of it, shipped as package data: the engine
# does not need matplotlib.
@functools.lru_cache(maxsize=1)
def _turbo_lut() -> np.ndarray:
    with resources.files("giga_tof_cl").joinpath("turbo_lut.npy").open("rb") as fh:
        return np.load(fh, allow_pickle=False)


def turbo(x) -> np.ndarray:
    """x in [0, 1] -> (..., 3) uint8 RGB in the turbo colormap (training.figures.colorize's
    table lookup)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return _turbo_lut()[(x * 255).astype(np.uint8)]


def colorize(values, lo: float, hi: float, mask) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 turbo over [lo, hi], black where `mask` is False."""
    v = np.asarray(values, np.float64)
    good = np.asarray(mask, bool) & np.isfinite(v)
    rgb = turbo((np.where(good, v, lo) - lo) / max(hi - lo, 1e-12))
    rgb[~good] = 0
    return rgb


def write_preview(path, depth, valid, depth_range, provenance: dict) -> None:
    from PIL import Image

    lo, hi = depth_range
    info = _png_info({"depth_range_m": f"{lo:.3f},{hi:.3f}", "colormap": "turbo",
                      "provenance": provenance})
    image = Image.fromarray(colorize(depth, lo, hi, valid))
    with io.atomic_write(path) as tmp:
        image.save(tmp, format="PNG", pnginfo=info)


def preview_range(depth, valid) -> tuple:
    """The depth range a preview shows: the 1st to 99th percentile of the valid depths."""
    d = np.asarray(depth)[np.asarray(valid, bool)]
    if d.size == 0:
        return (0.0, 1.0)
    lo, hi = (float(x) for x in np.percentile(d, [1, 99]))
    return (lo, hi if hi > lo else lo + 1.0)


def _planar(sensor) -> bool:
    """Whether png16 holds planar z: a sensor with intrinsics and the planar convention."""
    return sensor is not None and sensor.intrinsics is not None and \
        sensor.depth_convention == "planar"


def write_outputs(paths: dict, result: dict, frame, sensor, provenance: dict,
                  exr_attrs: dict, depth_range=None) -> None:
    """A sensor-space frame's outputs, {format: path}, in WRITE_ORDER. sensor: a
    sensors.SensorProfile or None (no intrinsics: radial png16, no ply). Where one fails
    (a full disk), the ones this call wrote are removed: no frame is left with part of
    its outputs."""
    depth, valid = result["depth"], result["valid"]
    intrinsics = sensor.intrinsics if sensor is not None else None
    h, w = depth.shape
    written = []
    try:
        for fmt in WRITE_ORDER:
            if fmt not in paths:
                continue
            path = paths[fmt]
            if fmt == "png16":
                planar = _planar(sensor)
                if planar:
                    check_intrinsics(intrinsics, h, w, "--write png16 (planar depth)")
                z = planar_depth(depth, intrinsics) if planar else depth
                write_png16(path, z, valid, "planar" if planar else "radial", provenance)
            elif fmt == "ply":
                k = check_intrinsics(intrinsics, h, w, "--write ply")
                write_ply(path, points(depth, k), valid, result["confidence"],
                          result["amplitude"], provenance)
            elif fmt == "preview":
                write_preview(path, depth, valid, depth_range or preview_range(depth, valid),
                              provenance)
            else:
                io.write_result_exr(path, result, frame.frequencies_hz, attrs=exr_attrs)
            written.append(path)
    except BaseException:
        for path in written:
            with contextlib.suppress(OSError):
                Path(path).unlink()
        raise


def check_writable(formats, sensor, h: int, w: int) -> None:
    """The errors write_outputs would give on the first frame, before anything is written."""
    intrinsics = sensor.intrinsics if sensor is not None else None
    if "ply" in formats:
        check_intrinsics(intrinsics, h, w, "--write ply")
    if "png16" in formats and _planar(sensor):
        check_intrinsics(intrinsics, h, w, "--write png16 (planar depth)")
