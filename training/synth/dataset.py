"""Synthetic DVToF-like sequences and datasets: generation, writing and reading (torch-free).

A sequence folder holds `frame_00000.exr`, ... and `manifest.json`. Each EXR (PXR24) stores

    f{k}.I, f{k}.Q      half    noisy sensor I/Q per frequency (integer ADC counts summed by
                                eq. (3): exact in half up to 2048, 11 significant bits above)
    gt.depth            float32 radial distance in metres, 0 where not gt.valid, rounded to
                                16 significant bits (relative error <= 1.5e-5: 0.15 mm at
                                10 m): PXR24 stores it losslessly in 3 bytes
    gt.amplitude        half    clean signal amplitude A (0 where not valid)
    gt.flow.u, gt.flow.v half    backward flow to the previous frame, pixels (0 in frame 0);
                                rounding error <= 0.002 px below 8 px, 0.004 px below 16 px
    gt.occluded         half    1 where the flow has no counterpart in the previous frame
                                (all of frame 0)

Derived channels are not stored: the clean I/Q per frequency are exactly
`depth_amplitude_to_iq(gt.depth, gt.amplitude, f)` (that is how the generator makes them),
and the valid mask (geometry within 0.3-10 m) is exactly gt.depth > 0. `load_sequence`
(and `generate_frames`) add them as `gt.f{k}.I` / `gt.f{k}.Q` and `gt.valid` (`with_derived`).
That keeps a 320x240 frame under 1 MB (about 0.85 MB with the default noise) and the write
fast. (Generator version 2 files also store gt.valid; the readers take it from the file.)

manifest.json: generator version, preset, frequencies, phase steps, size, intrinsics, noise
and edge-noise parameters, seeds, scene, and per-frame file name and camera-to-world pose.

A dataset folder (synth-dataset) holds `train/`, `test/` and `test-edge/` (the test
sequences again with edge noise: same scenes, paths and read/shot noise) of sequence
folders, and `dataset.json`. Train and test scenes come from disjoint scene seeds.
"""
from __future__ import annotations

import collections
import contextlib
import ctypes
import functools
import json
import os
import secrets
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from giga_tof_cl import io, tof
from giga_tof_cl.errors import InputError, signals_as_exceptions

from . import camera
from . import scene as scenes
from .render import Renderer
from .tofsim import EdgeNoise, NoiseModel, simulate

# 2: float32 simulation, Box-Muller noise, PXR24 files; 3: gt.valid no longer stored
GENERATOR_VERSION = "3"
MANIFEST = "manifest.json"
DATASET_MANIFEST = "dataset.json"
MIN_SIZE, MAX_SIZE = 16, 4096
MAX_FRAMES = 100_000
HALF_CHANNELS = ("gt.amplitude", "gt.occluded", "gt.flow.u", "gt.flow.v")
DEPTH_SIGNIFICANT_BITS = 16
EXR_COMPRESSION = "pxr24"
EXR_ZIP_LEVEL = 1
SPLITS = ("train", "test", "test-edge")


@dataclass(frozen=True)
class SequenceSpec:
    """Everything that determines a synthetic sequence; same spec -> identical frames."""

    preset: str = "dvtof"
    width: int | None = None  # None: the preset's size
    height: int | None = None
    frames: int = 250
    seed: int = 0  # read/shot (and edge) noise; also the scene and path seeds unless given
    scene: str = "room"
    scene_seed: int | None = None
    path_seed: int | None = None
    edge_noise: bool = False
    noise: NoiseModel = field(default_factory=NoiseModel)
    edge: EdgeNoise = field(default_factory=EdgeNoise)
    # a giga_tof_cl.sensors.SensorProfile rendered instead of the preset: its frequencies,
    # phase steps, size (unless given), intrinsics (scaled to the size) and range
    sensor: object = None
    static: bool = False    # the camera holds the first pose: a static capture (make-gt)

    def resolved(self) -> SequenceSpec:
        p = self.sensor_preset()
        spec = replace(self, width=self.width or p.width, height=self.height or p.height,
                       scene_seed=self.seed if self.scene_seed is None else self.scene_seed,
                       path_seed=self.seed if self.path_seed is None else self.path_seed)
        check_size(spec.width, spec.height)
        check_frames(spec.frames)
        if spec.scene not in scenes.SCENE_NAMES:
            raise InputError(f"unknown scene {spec.scene!r}; choose one of {', '.join(scenes.SCENE_NAMES)}")
        return spec

    def sensor_preset(self) -> tof.SensorPreset:
        """Frequencies, phase steps and default size: the sensor's, else the preset's."""
        p = tof.get_preset(self.preset)
        if self.sensor is None:
            return p
        s = self.sensor
        return tof.SensorPreset(s.name, tuple(s.frequencies_hz), s.phase_steps,
                                s.width or p.width, s.height or p.height)

    def intrinsics(self) -> camera.Intrinsics:
        """The render's pinhole camera (of a resolved spec): the sensor's intrinsics scaled
        to the size (its distortion is not rendered), else the preset optics."""
        k = None if self.sensor is None else self.sensor.intrinsics
        if k is None:
            return camera.intrinsics_for(self.width, self.height)
        sx, sy = self.width / k.width, self.height / k.height
        # pixel centres at integers: scaling maps the image edge (-0.5) to itself
        return camera.Intrinsics(self.width, self.height, k.fx * sx, k.fy * sy,
                                 (k.cx + 0.5) * sx - 0.5, (k.cy + 0.5) * sy - 0.5)


def noise_for_sensor(profile, base: NoiseModel | None = None) -> NoiseModel:
    """The simulator's noise with a sensor profile's read noise, shot-noise gain and
    saturation (the signal and ambient levels stay `base`'s)."""
    n = profile.noise
    return replace(base or NoiseModel(), sigma_read=n.read_noise_counts,
                   kappa=n.shot_noise_gain, saturation=n.saturation_counts)


def check_size(width, height):
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or not MIN_SIZE <= v <= MAX_SIZE:
            raise InputError(f"image {name} must be an integer in [{MIN_SIZE}, {MAX_SIZE}], got {v}")


def check_frames(n):
    if not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_FRAMES:
        raise InputError(f"frame count must be an integer in [1, {MAX_FRAMES}], got {n}")


def parse_size(text: str):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"size must look like 320x240, got {text!r}") from None
    check_size(w, h)
    return w, h


def round_significand(a, bits: int):
    """float32 `a` rounded to `bits` significant bits (round half up on the magnitude): the
    dropped low mantissa bits are zero (PXR24 then stores the value losslessly)."""
    u = np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)
    drop = 24 - bits
    u = (u + np.uint32(1 << (drop - 1))) & np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)
    return u.view(np.float32)


def _seed_rng(*keys):
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in keys]))


def camera_path(spec: SequenceSpec, scene) -> np.ndarray:
    if spec.scene == "room":
        path = camera.random_path(scene, spec.frames, spec.path_seed)
    else:
        path = camera.pan_path(spec.frames, spec.path_seed)
    return np.repeat(path[:1], spec.frames, axis=0) if spec.static else path


def manifest_for(spec: SequenceSpec, intrinsics, poses, edge_noise: bool) -> dict:
    p = spec.sensor_preset()
    return {
        "generator": "giga_tof_train.synth", "generator_version": GENERATOR_VERSION,
        "preset": spec.preset, "sensor": None if spec.sensor is None else spec.sensor.record(),
        "frequencies_hz": list(p.frequencies_hz),
        "phase_steps": p.phase_steps, "width": spec.width, "height": spec.height,
        "intrinsics": intrinsics.as_dict(), "fps": camera.FPS,
        "noise": spec.noise.as_dict(), "edge_noise": spec.edge.as_dict() if edge_noise else None,
        "seed": spec.seed, "scene": spec.scene, "static": spec.static, "scene_seed": spec.scene_seed,
        "path_seed": spec.path_seed, "pose_convention": "camera-to-world 4x4, OpenCV camera axes",
        "frames": [{"file": frame_name(t), "pose": np.round(pose, 9).tolist()}
                   for t, pose in enumerate(poses)],
    }


def frame_name(t: int) -> str:
    return f"frame_{t:05d}.exr"


def plan_sequence(spec: SequenceSpec):
    """(scene, poses (T, 4, 4), intrinsics) of a resolved spec."""
    scene = scenes.make_scene(spec.scene, spec.scene_seed)
    return scene, camera_path(spec, scene), spec.intrinsics()


def generate(spec: SequenceSpec, variants=None, renderer: Renderer | None = None, plan=None,
             frames=None):
    """Yield (t, {edge_noise: Frame}) for every frame of the sequence, or for the indices in
    `frames` (random access: frame t is the same either way); `variants` lists the
    edge-noise settings to simulate from the same render (default: the spec's). The read/shot
    noise of frame t is the same in every variant. Frames as written to disk (without the
    derived gt.valid and gt.f{k} channels; see `with_derived`)."""
    spec = spec.resolved()
    variants = (spec.edge_noise,) if variants is None else tuple(variants)
    for t, geom, gt in _geometry(spec, renderer, plan, frames):
        yield t, simulate_frame(spec, t, geom, gt, variants)


def _geometry(spec: SequenceSpec, renderer, plan, frames):
    """Yield (t, GeometryFrame, ground-truth channels without gt.amplitude) of a resolved
    spec: the part of a frame that needs the renderer (one GL context, one thread)."""
    _keep_freed_memory()
    scene, poses, intrinsics = plan or plan_sequence(spec)
    own = renderer is None
    renderer = renderer or Renderer(intrinsics)
    if renderer.intrinsics != intrinsics:
        raise ValueError("renderer intrinsics differ from the sequence's")
    # a sensor's range bounds its ground truth: beyond it the camera sees a wrapped depth
    far = np.inf if spec.sensor is None else spec.sensor.max_range_m
    try:
        renderer.set_scene(scene)
        previous, previous_t = None, None
        for t in range(len(poses)) if frames is None else frames:
            if not 0 <= t < len(poses):
                raise InputError(f"frame {t} is not in a sequence of {len(poses)} frames")
            if t > 0 and previous_t != t - 1:
                previous = renderer.render(poses[t - 1])
            geom = renderer.render(poses[t], previous if t > 0 else None)
            # gt.depth > 0 exactly where valid (valid distances are >= 0.3 m): gt.valid is
            # derived from it when reading (with_derived)
            gt = {
                "gt.depth": round_significand(np.where(geom.valid & (geom.radial <= far),
                                                       geom.radial, 0), DEPTH_SIGNIFICANT_BITS),
                "gt.flow.u": geom.flow[0], "gt.flow.v": geom.flow[1],
                "gt.occluded": geom.occluded.astype(np.float32),
            }
            yield t, geom, gt
            previous, previous_t = geom, t
    finally:
        if own:
            renderer.close()


@functools.cache
def _keep_freed_memory():
    """Let glibc's malloc keep freed memory for reuse instead of handing it back to the
    system. A frame's arrays (300 KB each at 320x240) are above glibc's mmap threshold, so
    by default each is a fresh mapping whose pages fault in again when first written:
    2,400 page faults and ~4 ms of kernel time per simulated frame, about 45 % of the
    simulation's CPU time (measured). Process-wide; nothing happens where the C library
    has no mallopt (not glibc)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, TypeError, AttributeError):  # no handle on the C library, or not glibc
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mallopt(m_mmap_threshold, 32 << 20)  # glibc's largest: allocations below it reuse memory
    mallopt(m_trim_threshold, 256 << 20)  # keep up to 256 MB of freed memory


def simulate_frame(spec: SequenceSpec, t: int, geom, gt: dict, variants) -> dict:
    """{edge_noise: Frame} of frame t of a resolved spec from its render and ground truth.
    Depends on nothing but its arguments (the noise is seeded by (seed, t)), so frames can be
    simulated in any order or thread."""
    preset = spec.sensor_preset()
    out = {}
    for edge in variants:
        rng = _seed_rng(spec.seed, t, 0x70F)
        iq, amp = simulate(geom, preset.frequencies_hz, preset.thetas, spec.noise, rng,
                           spec.edge if edge else None, _seed_rng(spec.seed, t, 0xED6E))
        amp[~geom.valid] = 0
        out[edge] = io.Frame(iq, preset.frequencies_hz, {**gt, "gt.amplitude": amp})
    return out


def generate_frames(spec: SequenceSpec, renderer=None, frames=None):
    """On-the-fly generation for training: yields the Frames `load_sequence` returns for a
    written sequence of this spec (gt.valid and gt.f{k}.I/Q included; flow in float32 rather
    than the file's half), for all frames or the indices in `frames`."""
    spec = spec.resolved()
    for _, variants in generate(spec, renderer=renderer, frames=frames):
        yield with_derived(variants[spec.edge_noise])


def with_derived(frame: io.Frame) -> io.Frame:
    """Add the channels the files do not store: gt.valid (gt.depth > 0, unless the file has
    it) and gt.f{k}.I / gt.f{k}.Q (clean I/Q) computed from gt.depth and gt.amplitude."""
    ch = dict(frame.channels)
    if "gt.valid" not in ch:
        ch["gt.valid"] = (ch["gt.depth"] > 0).astype(np.float32)
    for k, f in enumerate(frame.frequencies_hz):
        ch[f"gt.f{k}.I"], ch[f"gt.f{k}.Q"] = tof.depth_amplitude_to_iq(ch["gt.depth"], ch["gt.amplitude"], f)
    return io.Frame(frame.iq, frame.frequencies_hz, ch)


def write_frame(path, frame: io.Frame):
    # deflate level 1: 0.2 % larger than OpenEXR's default 4, a quarter faster; set at every
    # write (a few microseconds) so that no other code's setting can change the files
    io.set_zip_compression_level(EXR_ZIP_LEVEL)
    half = tuple(f"f{k}.{c}" for k in range(frame.iq.shape[0]) for c in "IQ") + HALF_CHANNELS
    # PXR24: lossless here (half channels, and gt.depth already has 16 significant bits),
    # smaller and faster than ZIP on these frames
    io.write_frame(path, frame, half=half, compression=EXR_COMPRESSION)


#: threads that simulate and write frames while the calling thread renders the next ones
#: (numpy's ufuncs and the OpenEXR compressor release the GIL); frames in flight at most
PIPELINE_THREADS = 2
PIPELINE_DEPTH = 6


def _simulate_and_write(spec, t, geom, gt, folders):
    frames = simulate_frame(spec, t, geom, gt, tuple(folders))
    for edge, frame in frames.items():
        write_frame(folders[edge] / frame_name(t), frame)
    return len(frames)


# ---------------------------------------------------------------- folders

def check_output_folder(out, overwrite: bool):
    """Refuse an output that is a file, or a non-empty folder unless `overwrite`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(f"{out} exists and is not empty (use --overwrite to replace it)")


def _prepare_output(out: Path, overwrite: bool) -> Path:
    """check_output_folder, then a fresh temporary sibling folder to write into (renamed onto
    `out` by _commit_output, so nothing is ever half-written)."""
    out = Path(out)
    check_output_folder(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(3)}")
    tmp.mkdir()
    return tmp


def _commit_output(tmp: Path, out: Path):
    out = Path(out)
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}-{secrets.token_hex(3)}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


@contextlib.contextmanager
def _output_folder(out, overwrite):
    """The temporary folder to write into, renamed onto `out` at the end; removed on any
    exception, SIGTERM and SIGHUP included (they are raised like Ctrl-C in here)."""
    with signals_as_exceptions():
        tmp = _prepare_output(out, overwrite)
        try:
            yield tmp
            _commit_output(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def _write_json(path: Path, obj):
    with io.atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1))


def _write_sequences(folders: dict, spec: SequenceSpec, renderer, progress=None):
    """Write one rendered sequence into folders {edge_noise: Path} (variants of one render)."""
    spec = spec.resolved()
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    plan = plan_sequence(spec)
    # The renderer (and flow) run here, simulation and EXR writing in worker threads; every
    # frame depends only on its own render and seed, so the files do not depend on timing.
    with ThreadPoolExecutor(PIPELINE_THREADS, thread_name_prefix="synth") as pool:
        pending = collections.deque()
        try:
            for t, geom, gt in _geometry(spec, renderer, plan, None):
                pending.append(pool.submit(_simulate_and_write, spec, t, geom, gt, folders))
                while len(pending) > PIPELINE_DEPTH or (pending and pending[0].done()):
                    done = pending.popleft().result()
                    if progress is not None:
                        progress(done)
            while pending:
                done = pending.popleft().result()
                if progress is not None:
                    progress(done)
        finally:
            for fut in pending:  # after an error: stop what has not started
                fut.cancel()
    for edge, folder in folders.items():
        _write_json(folder / MANIFEST, manifest_for(spec, plan[2], plan[1], edge))


def write_sequence(out, spec: SequenceSpec, overwrite=False, progress=None, renderer=None):
    """Write one sequence folder (frames + manifest.json)."""
    spec = spec.resolved()
    own = renderer is None
    renderer = renderer or Renderer(spec.intrinsics())
    try:
        with _output_folder(out, overwrite) as tmp:
            _write_sequences({spec.edge_noise: tmp}, spec, renderer, progress)
    finally:
        if own:
            renderer.close()
    return Path(out)


def dataset_plan(scenes_n: int, paths: int, frames: int, seed: int = 0, test_scenes=None,
                 preset="dvtof", width=None, height=None, noise=None, sensor=None):
    """The sequences of a train/test dataset: [(split, name, spec)], train scenes and test
    scenes from disjoint scene seeds (test_scenes default: a quarter, at least one);
    `sensor`: a SensorProfile rendered instead of the preset (SequenceSpec.sensor)."""
    for name, v, lo in (("scene count", scenes_n, 2), ("path count", paths, 1)):
        if not isinstance(v, (int, np.integer)) or not lo <= v <= 1000:
            raise InputError(f"{name} must be an integer in [{lo}, 1000], got {v}")
    check_frames(frames)
    if test_scenes is None:
        test_scenes = max(1, round(scenes_n / 4))
    if not 1 <= test_scenes < scenes_n:
        raise InputError(f"test scenes must be in [1, {scenes_n - 1}] for {scenes_n} scenes, got {test_scenes}")
    state = np.random.SeedSequence([int(seed), 0xDA7A]).generate_state(scenes_n * (paths + 1) * 2)
    scene_seeds = [int(s) for s in state[:scenes_n]]
    if len(set(scene_seeds)) != scenes_n:
        raise InputError(f"seed {seed} gives colliding scene seeds; choose another")
    rest = state[scenes_n:]
    plan = []
    for i, ss in enumerate(scene_seeds):
        split = "train" if i < scenes_n - test_scenes else "test"
        for j in range(paths):
            k = 2 * (i * paths + j)
            spec = SequenceSpec(preset=preset, width=width, height=height, frames=frames,
                                seed=int(rest[k]), scene="room", scene_seed=ss,
                                path_seed=int(rest[k + 1]), noise=noise or NoiseModel(),
                                sensor=sensor)
            plan.append((split, f"scene{i:02d}_path{j:02d}", spec))
    return plan


def write_dataset(out, scenes_n: int, paths: int, frames: int, seed: int = 0, test_scenes=None,
                  preset="dvtof", width=None, height=None, overwrite=False, progress=None,
                  noise=None, jobs: int = 1, sensor=None):
    """Write train/, test/ and test-edge/ sequence folders plus dataset.json. `jobs` > 1 writes
    that many sequences at once in worker processes (each with its own GL context); the
    files do not depend on it."""
    plan = dataset_plan(scenes_n, paths, frames, seed, test_scenes, preset, width, height, noise,
                        sensor)
    if not isinstance(jobs, (int, np.integer)) or not 1 <= jobs <= 64:
        raise InputError(f"jobs must be an integer in [1, 64], got {jobs}")
    first = plan[0][2].resolved()
    with _output_folder(out, overwrite) as tmp:
        splits = {s: [] for s in SPLITS}
        scene_seeds = {"train": set(), "test": set()}
        work = []
        for split, name, spec in plan:
            folders = {False: tmp / split / name}
            splits[split].append(f"{split}/{name}")
            scene_seeds[split].add(spec.scene_seed)
            if split == "test":
                folders[True] = tmp / "test-edge" / name
                splits["test-edge"].append(f"test-edge/{name}")
            work.append((folders, spec))
        if jobs == 1:
            renderer = Renderer(first.intrinsics())
            try:
                for folders, spec in work:
                    _write_sequences(folders, spec, renderer, progress)
            finally:
                renderer.close()
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            ctx = multiprocessing.get_context("spawn")  # no GL state crosses a fork
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
                futures = [pool.submit(_write_sequences_in_worker, folders, spec) for folders, spec in work]
                for fut in as_completed(futures):
                    done = fut.result()
                    if progress is not None:
                        progress(done)
        _write_json(tmp / DATASET_MANIFEST, {
            "generator_version": GENERATOR_VERSION, "seed": seed, "scenes": scenes_n,
            "paths": paths, "frames": frames, "preset": preset,
            "sensor": None if sensor is None else sensor.name,
            "width": first.width, "height": first.height, "splits": splits,
            "scene_seeds": {k: sorted(v) for k, v in scene_seeds.items()},
        })
    return Path(out)


_WORKER_RENDERERS = {}


def _write_sequences_in_worker(folders, spec):
    """Process-pool entry: one renderer per worker process and size, reused."""
    spec = spec.resolved()
    key = spec.intrinsics()
    if key not in _WORKER_RENDERERS:
        _WORKER_RENDERERS[key] = Renderer(key)
    _write_sequences(folders, spec, _WORKER_RENDERERS[key])
    return spec.frames * len(folders)


def dataset_frame_count(scenes_n, paths, frames, test_scenes=None):
    """Frames written by write_dataset (test frames twice: with and without edge noise)."""
    test_scenes = max(1, round(scenes_n / 4)) if test_scenes is None else test_scenes
    return (scenes_n + test_scenes) * paths * frames


# ---------------------------------------------------------------- reading

def read_manifest(directory) -> dict:
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise InputError(f"{directory}: not a synthetic sequence (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError
        reason = (e.strerror or str(e)).lower() if isinstance(e, OSError) else str(e)
        raise InputError(f"{path}: unreadable manifest ({reason})") from None
    frames = manifest.get("frames") if isinstance(manifest, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{path}: manifest has no 'frames' list")
    for i, entry in enumerate(frames):
        name = entry.get("file") if isinstance(entry, dict) else None
        # a bare file name: a manifest must not point outside its own folder
        if not isinstance(name, str) or name in ("", ".", "..") or Path(name).name != name \
                or "\0" in name:
            raise InputError(f"{path}: frame {i}: 'file' must be a file name inside the "
                             f"sequence folder, got {name!r}")
    return manifest


def load_sequence(directory, frames=None, frequencies_hz=None):
    """(list of Frame, manifest) of a sequence folder, gt.valid and gt.f{k}.I/Q added
    (`with_derived`); `frames`: optional indices to load (default all); `frequencies_hz`:
    a sensor's, checked against the frames' own (io.read_frame)."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    entries = manifest["frames"]
    indices = range(len(entries)) if frames is None else frames
    out = []
    for t in indices:
        if not 0 <= t < len(entries):
            raise InputError(f"{directory}: frame {t} is not in a sequence of {len(entries)} frames")
        path = directory / entries[t]["file"]
        frame = io.read_frame(path, frequencies_hz)
        if "gt.depth" in frame.channels and "gt.amplitude" in frame.channels:
            frame = with_derived(frame)
        out.append(frame)
    return out, manifest


def find_sequences(root) -> list:
    """Sequence folders (containing manifest.json) at or below `root`, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder")
    if (root / MANIFEST).is_file():
        return [root]
    found = sorted(p.parent for p in root.rglob(MANIFEST) if not any(
        part.startswith(".") for part in p.relative_to(root).parts))
    if not found:
        raise InputError(f"{root}: no synthetic sequences (no {MANIFEST} below it)")
    return found
