"""Model files: safetensors tensors + JSON metadata (MODEL.md §7), numpy only.

The metadata lives in the safetensors header under the key "giga_tof":

    {"format_version": 1, "architecture": "glrun" | "giga-tof" | "giga-tof-paper",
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
from giga_tof_cl.layers import ARCHITECTURES, model_convs

FORMAT_VERSION = 1
METADATA_KEY = "giga_tof"
COMPANDINGS = ("none", "sqrt")
# Table 2 switches of the reference side (giga_tof_train.models documents each one).
ABLATIONS = ("no-glr", "no-fusion", "feature-fusion", "no-attention")
DEFAULT_CONSTANTS = {
    "glr_iterations": 5,     # glrun / giga-tof GLR iterations (MODEL.md §3)
    "mu_anchor": 0.1,        # weight of x0 in the GLR fidelity step (MODEL.md §3)
    "window": 7,             # attention window side at H/8 (MODEL.md §4.2)
    "stages": 2,             # giga-tof-paper R (MODEL.md §5)
    "inner_iterations": 3,   # giga-tof-paper P
    "lambda_max": 10.0,      # giga-tof-paper: Lambda0 = lambda_max sigmoid(.), Lambda <= lambda_max
}
# The GLRUN and GIGA-ToF releases consume FLAT/Kinect counts this way (DATA.md).
RELEASE_INPUT = {"scale": 1.0 / 500.0, "companding": "sqrt"}
DEFAULT_MODEL = "giga-tof-dvtof"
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
    names = ablation.split("+") if isinstance(ablation, str) else list(ablation)
    for name in names:
        if name not in ABLATIONS:
            raise ModelFileError(f"unknown ablation {name!r} (known: {', '.join(ABLATIONS)})")
    chosen = set(names)
    if "no-glr" in chosen and len(chosen) > 1:
        raise ModelFileError("ablation 'no-glr' does not combine with others")
    if "no-fusion" in chosen and chosen & {"feature-fusion", "no-attention"}:
        raise ModelFileError("ablation 'no-fusion' does not combine with fusion ablations")
    return sorted(chosen)


def check_metadata(meta: dict) -> None:
    """Raise ModelFileError naming the first problem in a metadata dict."""
    if not isinstance(meta, dict):
        raise ModelFileError("model metadata is not a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(f"unsupported model format_version {version!r} "
                             f"(this version reads {FORMAT_VERSION})")
    arch = meta.get("architecture")
    if arch not in ARCHITECTURES:
        raise ModelFileError(f"unknown architecture {arch!r} (known: {', '.join(ARCHITECTURES)})")
    inp = meta.get("input")
    if not isinstance(inp, dict):
        raise ModelFileError("model metadata has no 'input' object (scale, companding)")
    scale = inp.get("scale")
    if not isinstance(scale, (int, float)) or not scale > 0:
        raise ModelFileError(f"input scale must be a positive number, got {scale!r}")
    if inp.get("companding") not in COMPANDINGS:
        raise ModelFileError(f"input companding must be one of {COMPANDINGS}, "
                             f"got {inp.get('companding')!r}")
    consts = meta.get("constants")
    if not isinstance(consts, dict):
        raise ModelFileError("model metadata has no 'constants' object")
    for name in DEFAULT_CONSTANTS:
        if name not in consts:
            raise ModelFileError(f"model metadata lacks constant {name!r}")
    for name in ("glr_iterations", "window", "stages", "inner_iterations"):
        value = consts[name]
        if not isinstance(value, int) or value < 1:
            raise ModelFileError(f"constant {name} must be a positive integer, got {value!r}")
    if consts["window"] % 2 != 1:
        raise ModelFileError(f"constant window must be odd, got {consts['window']}")
    normalize_ablation(meta.get("ablation"))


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
    for name, arr in arrays.items():
        if not np.all(np.isfinite(arr)):
            raise ModelFileError(f"tensor {name!r} has non-finite values")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        save_file(arrays, str(tmp), metadata={METADATA_KEY: json.dumps(metadata, sort_keys=True)})
    return path


def load_model(path) -> tuple[dict[str, np.ndarray], dict]:
    """Read a model file -> (tensors name -> float32 array, metadata), validated."""
    from safetensors import safe_open

    path = resolve_model(path)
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
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}: metadata is not valid JSON ({e})") from None
    try:
        check_metadata(metadata)
        for name, arr in tensors.items():
            if arr.dtype != np.float32:
                raise ModelFileError(f"tensor {name!r} has dtype {arr.dtype}, expected float32")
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
