"""Model files: safetensors tensors + JSON metadata (MODEL.md §7), numpy only.

The metadata lives in the safetensors header under the key "giga_tof":

    {"format_version": 1,
     "architecture": "glrun" | "giga-tof" | "giga-tof-paper" | "giga-tof-st",
     "input": {"scale": 0.002, "companding": "sqrt"},
     "constants": {"glr_iterations": 5, "mu_anchor": 0.1, "window": 7, "stages": 2,
                   "inner_iterations": 3, "lambda_max": 10.0},
     "ablation": null | [names...], "provenance": {...}}

Tensor names are the canonical names of the preamble (conv weights [out, in, 3, 3]).
The torch reference (`giga_tof_train`) and the OpenCL engine both read files through
`load_model`, so a file that loads here has every tensor either side needs.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import ModelFileError
from giga_tof_cl.io import atomic_write
from giga_tof_cl.layers import ARCHITECTURES, TEMPORAL_ARCHITECTURES, model_convs

FORMAT_VERSION = 1
METADATA_KEY = "giga_tof"
COMPANDINGS = ("none", "sqrt")
# Table 2 switches of the reference side (giga_tof_train.models documents each one), and
# giga-tof-st's switches of its temporal term (the only ones it takes).
GIGA_ABLATIONS = ("no-glr", "no-fusion", "feature-fusion", "no-attention")
TEMPORAL_ABLATIONS = ("no-temporal", "no-motion", "temporal-input")
ABLATIONS = GIGA_ABLATIONS + TEMPORAL_ABLATIONS
DEFAULT_CONSTANTS = {
    "glr_iterations": 5,     # glrun / giga-tof GLR iterations (MODEL.md §3)
    "mu_anchor": 0.1,        # weight of x0 in the GLR fidelity step (MODEL.md §3)
    "window": 7,             # attention window side at H/8 (MODEL.md §4.2)
    "stages": 2,             # giga-tof-paper R (MODEL.md §5)
    "inner_iterations": 3,   # giga-tof-paper P
    "lambda_max": 10.0,      # giga-tof-paper: Lambda0 = lambda_max sigmoid(.), Lambda <= lambda_max
}
# giga-tof-st's region motion (MODEL.md §8 (2)), fixed for every model file: the frames are
# matched at H/pool over offsets -radius..radius in regions of region x region H/pool pixels,
# with a softmax temperature beta relative to each region's best cost.
REGION_MOTION = {"pool": 2, "radius": 10, "region": 32, "beta": 0.02}
# The range each constant may take in a model file: beyond the release values enough to
# tune, bounded so a tampered file cannot make a frame run for hours (iteration counts at
# most ten times the release's) or divide by nothing (weights above 0). `window` must be
# odd too (a centred window).
CONSTANT_RANGES = {
    "glr_iterations": (int, 1, 50),
    "mu_anchor": (float, 1e-6, 1e6),       # beside mu in (0, 1): outside this, float32
    "window": (int, 1, 31),                # (7 digits) loses one of the two terms
    "stages": (int, 1, 20),
    "inner_iterations": (int, 1, 30),
    "lambda_max": (float, 1e-6, 1e6),
}
# Network-space values the engine takes. The GIGA forms' attention takes dot products of
# 64 features that grow with the input: the shipped models' pass float32's 3.4e38 at
# |x| ~ 1e19 and the whole output turns NaN (1e18 still finite). 1e12 leaves a factor of
# 1e3 for a model whose features grow faster, and is still 1e12 times the unit range
# network space is meant to have.
MAX_NETWORK_IQ = 1e12
# The input scale maps sensor counts into network space. At most MAX_NETWORK_IQ over the
# largest count the engine passes (engine.MAX_SENSOR_IQ, 2^24, uncompanded), so every
# admissible frame stays in range. At least 1e-9: the device computes in float32 with
# denormals flushed to zero, and with sqrt companding a scale of 1e-15 already turns the
# depth stage's amplitudes NaN (1e-12 still finite, measured on the shipped models).
MIN_INPUT_SCALE = 1e-9
MAX_INPUT_SCALE = MAX_NETWORK_IQ / 2**24
# The values a tensor may take beyond being finite. giga-tof-st's gate width sigma =
# exp(log_sigma) enters its GLR as 2 sigma^2 in float32: from |log_sigma| ~ 44 that
# overflows (the gate's exponent is then 0 / inf, NaN) or flushes to 0 (x / 0, NaN: a
# tampered file at -80 gave NaN from its second frame). 20 is ~16 e-folds beyond the
# shipped model's (-3.8) either way.
TENSOR_RANGES = {"temporal.log_sigma": (-20.0, 20.0)}
# The GLRUN and GIGA-ToF releases consume FLAT/Kinect counts this way (DATA.md).
RELEASE_INPUT = {"scale": 1.0 / 500.0, "companding": "sqrt"}
DEFAULT_MODEL = "giga-tof-st-dvtof"
MODELS_DIR = Path(__file__).parent / "models"

def default_metadata(architecture: str, *, input_space: dict | None = None,
                     constants: dict | None = None, ablation=None,
                     provenance: dict | None = None) -> dict:
    """A complete metadata dict with the release defaults, overridden by the arguments."""
    meta = {
        "format_version": FORMAT_VERSION,
        "architecture": architecture,
        "input": dict(RELEASE_INPUT if input_space is None else input_space),
        "constants": {**DEFAULT_CONSTANTS, **(constants or {})},
        "ablation": normalize_ablation(ablation),
        "provenance": dict(provenance or {}),
    }
    check_metadata(meta)
    return meta


def normalize_ablation(ablation) -> list[str] | None:
    """None / "" / a name / "a+b" / a list of names -> sorted list of names, or None."""
    if ablation is None or ablation == "" or ablation == []:
        return None
    if not isinstance(ablation, (str, list, tuple)):
        raise ModelFileError(f"ablation must be a name or a list of names, got {ablation!r}")
    names = ablation.split("+") if isinstance(ablation, str) else list(ablation)
    for name in names:
        if not isinstance(name, str):
            raise ModelFileError(f"ablation names must be strings, got {name!r}")
        if name not in ABLATIONS:
            raise ModelFileError(f"unknown ablation {name!r} (known: {', '.join(ABLATIONS)})")
    chosen = set(names)
    if "no-glr" in chosen and len(chosen) > 1:
        raise ModelFileError("ablation 'no-glr' does not combine with others")
    if "no-fusion" in chosen and chosen & {"feature-fusion", "no-attention"}:
        raise ModelFileError("ablation 'no-fusion' does not combine with fusion ablations")
    if "no-temporal" in chosen and len(chosen) > 1:
        raise ModelFileError("ablation 'no-temporal' does not combine with others")
    return sorted(chosen)


def check_ablation(architecture: str, ablation) -> list[str] | None:
    """normalize_ablation, and ModelFileError unless `architecture` takes those switches:
    glrun none, giga-tof-st only TEMPORAL_ABLATIONS, the other GIGA forms only GIGA_ABLATIONS."""
    names = normalize_ablation(ablation)
    if not names:
        return names
    allowed = {"glrun": (), **{a: TEMPORAL_ABLATIONS for a in TEMPORAL_ARCHITECTURES}}.get(
        architecture, GIGA_ABLATIONS)
    wrong = [n for n in names if n not in allowed]
    if wrong:
        raise ModelFileError(f"{architecture} has no ablation {wrong[0]!r} "
                             f"(its ablations: {', '.join(allowed) or 'none'})")
    return names


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_constant(name: str, value) -> None:
    """Raise ModelFileError unless `value` is of the type and in the range CONSTANT_RANGES
    gives `name`."""
    kind, low, high = CONSTANT_RANGES[name]
    if kind is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ModelFileError(f"constant {name} must be an integer in [{low}, {high}], "
                                 f"got {value!r}")
    elif not _is_number(value) or not np.isfinite(value):
        raise ModelFileError(f"constant {name} must be a finite number in [{low:g}, {high:g}], "
                             f"got {value!r}")
    if not low <= value <= high:
        raise ModelFileError(f"constant {name} = {value!r} is outside [{low:g}, {high:g}]")


def check_metadata(meta: dict) -> None:
    """Raise ModelFileError naming the first problem in a metadata dict: every value is
    checked for its type, finiteness and range."""
    if not isinstance(meta, dict):
        raise ModelFileError("model metadata is not a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION or not isinstance(version, int) or isinstance(version, bool):
        raise ModelFileError(f"unsupported model format_version {version!r} "
                             f"(this version reads {FORMAT_VERSION})")
    arch = meta.get("architecture")
    if not isinstance(arch, str) or arch not in ARCHITECTURES:
        raise ModelFileError(f"unknown architecture {arch!r} (known: {', '.join(ARCHITECTURES)})")
    inp = meta.get("input")
    if not isinstance(inp, dict):
        raise ModelFileError("model metadata has no 'input' object (scale, companding)")
    scale = inp.get("scale")
    if not _is_number(scale) or not MIN_INPUT_SCALE <= scale <= MAX_INPUT_SCALE:
        raise ModelFileError(f"input scale must be a number in [{MIN_INPUT_SCALE:g}, "
                             f"{MAX_INPUT_SCALE:g}], got {scale!r}")
    companding = inp.get("companding")
    if not isinstance(companding, str) or companding not in COMPANDINGS:
        raise ModelFileError(f"input companding must be one of {COMPANDINGS}, "
                             f"got {companding!r}")
    consts = meta.get("constants")
    if not isinstance(consts, dict):
        raise ModelFileError("model metadata has no 'constants' object")
    for name in DEFAULT_CONSTANTS:
        if name not in consts:
            raise ModelFileError(f"model metadata lacks constant {name!r}")
        check_constant(name, consts[name])
    if consts["window"] % 2 != 1:
        raise ModelFileError(f"constant window must be odd, got {consts['window']}")
    check_ablation(arch, meta.get("ablation"))
    if meta.get("confidence") is not None:
        from giga_tof_cl.depth import Calibration  # raises ModelFileError naming the problem

        Calibration.from_metadata(meta["confidence"])
    if not isinstance(meta.get("provenance", {}), dict):
        raise ModelFileError(f"model provenance must be a JSON object, "
                             f"got {type(meta['provenance']).__name__}")


def check_tensor_values(tensors: dict) -> None:
    """Raise ModelFileError naming the first tensor that is not float32, not finite or
    outside its TENSOR_RANGES."""
    for name, arr in tensors.items():
        if arr.dtype != np.float32:
            raise ModelFileError(f"tensor {name!r} has dtype {arr.dtype}, expected float32")
        if not np.all(np.isfinite(arr)):
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise ModelFileError(f"tensor {name!r} has {bad} non-finite values (NaN/Inf)")
        low, high = TENSOR_RANGES.get(name, (-np.inf, np.inf))
        if arr.size and not (low <= arr.min() and arr.max() <= high):
            worst = float(arr.flat[np.argmax(np.abs(arr))])
            raise ModelFileError(f"tensor {name!r} has values outside [{low:g}, {high:g}] "
                                 f"(e.g. {worst:g})")


def expected_shapes(architecture: str, metadata: dict | None = None) -> dict[str, tuple]:
    """Canonical tensor name -> shape for an architecture (in network order)."""
    if architecture not in ARCHITECTURES:
        raise ModelFileError(f"unknown architecture {architecture!r} "
                             f"(known: {', '.join(ARCHITECTURES)})")
    consts = {**DEFAULT_CONSTANTS, **((metadata or {}).get("constants") or {})}
    shapes = {}
    for conv in model_convs(architecture):
        shapes[f"{conv.name}.weight"] = (conv.cout, conv.cin, 3, 3)
        shapes[f"{conv.name}.bias"] = (conv.cout,)
    if architecture != "glrun":
        window_positions = consts["window"] ** 2
        shapes.update({
            "attn.q.weight": (64, 64), "attn.q.bias": (64,),
            "attn.k.weight": (64, 64), "attn.k.bias": (64,),
            "attn.conf.weight": (1, window_positions), "attn.conf.bias": (1,),
        })
    if architecture == "giga-tof-paper":
        shapes["glr.lam"] = (consts["stages"] - 1, 2)
    if architecture in TEMPORAL_ARCHITECTURES:
        shapes["temporal.log_sigma"] = (2,)     # per component, MODEL.md §8
    return shapes


def check_tensors(architecture: str, tensors: dict, metadata: dict | None = None) -> None:
    """Raise ModelFileError naming the first missing, wrong-shape or extra tensor."""
    expected = expected_shapes(architecture, metadata)
    for name, shape in expected.items():
        if name not in tensors:
            raise ModelFileError(f"{architecture} model lacks tensor {name!r} (shape {list(shape)})")
        found = tuple(np.shape(tensors[name]))
        if found != shape:
            raise ModelFileError(f"tensor {name!r}: expected shape {list(shape)}, found {list(found)}")
    for name in tensors:
        if name not in expected:
            raise ModelFileError(f"{architecture} model has unexpected tensor {name!r}")


def save_model(path, tensors: dict, metadata: dict) -> Path:
    """Write tensors (float32) + metadata atomically (temp file + rename). Returns the path."""
    from safetensors.numpy import save_file

    check_metadata(metadata)
    arrays = {}
    for name, value in tensors.items():
        arr = np.asarray(value)
        if not np.issubdtype(arr.dtype, np.floating):
            raise ModelFileError(f"tensor {name!r} has dtype {arr.dtype}, expected float")
        arrays[name] = np.ascontiguousarray(arr, dtype=np.float32)
    check_tensors(metadata["architecture"], arrays, metadata)
    check_tensor_values(arrays)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        save_file(arrays, str(tmp), metadata={METADATA_KEY: json.dumps(metadata, sort_keys=True)})
    return path


def _pickle_checkpoint(path: Path) -> bool:
    """True for a PyTorch pickle checkpoint (torch.save: a zip archive holding data.pkl,
    or a bare pickle stream), judged by its first bytes and zip listing only."""
    import zipfile

    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
        if head[:2] in (b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05"):
            return True
        if head == b"PK\x03\x04":
            with zipfile.ZipFile(path) as z:
                return any(n == "data.pkl" or n.endswith("/data.pkl") for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        pass
    return False


def load_model(path) -> tuple[dict[str, np.ndarray], dict]:
    """Read a model file -> (tensors name -> float32 array, metadata), validated: the
    metadata by check_metadata, every tensor by check_tensor_values and check_tensors."""
    from safetensors import safe_open

    path = resolve_model(path)
    if _pickle_checkpoint(path):
        raise ModelFileError(f"{path} is a PyTorch pickle checkpoint, not a model file; "
                             f"convert it with `giga-tof import {path} -o MODEL.safetensors`")
    try:
        with safe_open(str(path), framework="np") as f:
            header = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118
    except Exception as e:  # noqa: BLE001  (safetensors raises its own types for corrupt files)
        raise ModelFileError(f"{path}: not a readable safetensors model file ({e})") from None
    if METADATA_KEY not in header:
        raise ModelFileError(f"{path}: no '{METADATA_KEY}' metadata in the safetensors header")
    try:
        metadata = json.loads(header[METADATA_KEY])
    except (json.JSONDecodeError, RecursionError) as e:
        raise ModelFileError(f"{path}: metadata is not valid JSON ({e})") from None
    try:
        check_metadata(metadata)
        check_tensor_values(tensors)
        check_tensors(metadata["architecture"], tensors, metadata)
    except ModelFileError as e:
        raise ModelFileError(f"{path}: {e}") from None
    return tensors, copy.deepcopy(metadata)


def shipped_models() -> list[str]:
    return sorted(p.stem for p in MODELS_DIR.glob("*.safetensors"))


def resolve_model(name_or_path) -> Path:
    """A path to an existing file, or the name of a shipped model (giga_tof_cl/models/)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = MODELS_DIR / f"{name_or_path}.safetensors"
    if shipped.is_file():
        return shipped
    names = ", ".join(shipped_models()) or "none"
    raise ModelFileError(f"model {str(name_or_path)!r} is neither a file nor a shipped model "
                         f"(shipped: {names})")
