"""Import public checkpoints into our model files (MODEL.md §3 and §4 layouts).

- GLRUN public layout (architecture `glrun`): `down.{0..3}.seq.{0,2}.conv.*` (e0..e3),
  `up.0.*` (d0), `up.1.*` (guide g), `mu_dec0_1.*` (mu head); 279,200 parameters.
- GIGA-ToF release layout (architecture `giga-tof`): the GLRUN keys plus
  `pre_graph.seq.{0,2}.conv.*` (reference graph R), `GIGA.q.*`, `GIGA.k.*`,
  `GIGA.attn_conf.*`; 300,890 parameters.

The file is a `torch.save` dict {'model_state_dict', 'optimizer_state_dict', 'epoch',
'loss'} (a bare state dict is accepted too). It is read with
`torch.load(weights_only=True, map_location='cpu')` only: no arbitrary pickles, and the
public tensors were saved from CUDA. Subnormal floats are flushed to zero (they change
nothing in the result but slow CPU inference many times over).
"""
from __future__ import annotations

import hashlib
import pickle
import re
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import InputError, ModelFileError
from giga_tof_cl.modelfile import RELEASE_INPUT, default_metadata, expected_shapes, save_model

# public prefix -> canonical prefix; the two convs of each block are 'seq.0' and 'seq.2'
# (seq.1 is the activation).
_GLRUN_BLOCKS = {
    "down.0": "e0", "down.1": "e1", "down.2": "e2", "down.3": "e3",
    "up.0": "d0", "up.1": "guide", "mu_dec0_1": "mu",
}
_RELEASE_BLOCKS = {**_GLRUN_BLOCKS, "pre_graph": "ref_graph"}
_RELEASE_LINEAR = {"GIGA.q": "attn.q", "GIGA.k": "attn.k", "GIGA.attn_conf": "attn.conf"}

def _public_names(blocks, linears=None) -> dict[str, str]:
    names = {}
    for public, ours in blocks.items():
        for i, seq in enumerate((0, 2)):
            for kind in ("weight", "bias"):
                names[f"{public}.seq.{seq}.conv.{kind}"] = f"{ours}.{i}.{kind}"
    for public, ours in (linears or {}).items():
        for kind in ("weight", "bias"):
            names[f"{public}.{kind}"] = f"{ours}.{kind}"
    return names


# layout name -> (architecture, public key -> canonical name)
LAYOUTS = {
    "glrun-public": ("glrun", _public_names(_GLRUN_BLOCKS)),
    "giga-tof-release": ("giga-tof", _public_names(_RELEASE_BLOCKS, _RELEASE_LINEAR)),
}


def read_checkpoint(path) -> dict:
    """torch.load(weights_only=True, map_location='cpu') with one-line errors."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # weights_only refuses any pickled class that is not a tensor/container; torch names it
        refused = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if refused:
            raise ModelFileError(f"{path}: refusing a pickled object that is not a tensor "
                                 f"({refused.group(1)}); only tensors and plain containers are "
                                 f"loaded (weights_only)") from None
        raise ModelFileError(f"{path}: not a readable torch checkpoint ({_first_line(e)})") from None
    except Exception as e:  # noqa: BLE001  (any other failure of torch.load: one line)
        raise ModelFileError(f"{path}: not a readable torch checkpoint "
                             f"({type(e).__name__}: {_first_line(e)})") from None


def _first_line(error) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    detail = [line for line in lines if "Unsupported" in line]
    return (detail or lines or [""])[0]


def state_dict_of(checkpoint) -> dict:
    """The model state dict inside a checkpoint dict (or the checkpoint itself)."""
    if not isinstance(checkpoint, dict):
        raise ModelFileError(f"checkpoint is a {type(checkpoint).__name__}, expected a dict")
    state = checkpoint.get("model_state_dict", checkpoint)
    if not isinstance(state, dict):
        raise ModelFileError("checkpoint 'model_state_dict' is not a dict of tensors")
    # nn.DataParallel saves 'module.'-prefixed names
    if state and all(isinstance(k, str) and k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def recognise_layout(state: dict) -> str:
    """'giga-tof-release' if any GIGA-only key is present, else 'glrun-public'."""
    if any(isinstance(k, str) and k.startswith(("pre_graph.", "GIGA."))
           for k in state):
        return "giga-tof-release"
    return "glrun-public"


def convert_state_dict(state: dict) -> tuple[str, str, dict[str, np.ndarray], int]:
    """Public state dict -> (layout, architecture, canonical float32 tensors, #subnormals flushed).

    Checks every key and shape; an error names the first offending key.
    """
    import torch

    layout = recognise_layout(state)
    architecture, names = LAYOUTS[layout]
    shapes = expected_shapes(architecture)
    for public, ours in names.items():
        if public not in state:
            raise ModelFileError(f"{layout} checkpoint lacks key {public!r} "
                                 f"(expected shape {list(shapes[ours])})")
    for key in state:
        if key not in names:
            raise ModelFileError(f"{layout} checkpoint has unexpected key {key!r}")
    tensors, flushed = {}, 0
    for public, ours in names.items():
        value = state[public]
        if not isinstance(value, torch.Tensor):
            raise ModelFileError(f"checkpoint key {public!r} holds a {type(value).__name__}, "
                                 f"not a tensor")
        if tuple(value.shape) != shapes[ours]:
            raise ModelFileError(f"checkpoint key {public!r}: expected shape {list(shapes[ours])}, "
                                 f"found {list(value.shape)}")
        if not value.is_floating_point():
            raise ModelFileError(f"checkpoint key {public!r} has dtype {value.dtype}, expected float")
        arr = value.detach().to("cpu", torch.float32).numpy().copy()
        if not np.all(np.isfinite(arr)):
            raise ModelFileError(f"checkpoint key {public!r} has non-finite values")
        subnormal = (arr != 0) & (np.abs(arr) < np.finfo(np.float32).tiny)
        flushed += int(subnormal.sum())
        arr[subnormal] = 0.0
        tensors[ours] = arr
    return layout, architecture, tensors, flushed


def _scalar(value):
    """epoch / loss entries as JSON numbers when they are scalars, else None."""
    try:
        import torch

        if isinstance(value, torch.Tensor) and value.numel() == 1:
            return value.item()
    except ImportError:
        pass
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    return None


def import_checkpoint(ckpt_path, out_path) -> dict:
    """Read a public checkpoint, convert, write our model file. Returns its metadata."""
    ckpt_path = Path(ckpt_path)
    checkpoint = read_checkpoint(ckpt_path)
    state = state_dict_of(checkpoint)
    layout, architecture, tensors, flushed = convert_state_dict(state)
    digest = hashlib.sha256(ckpt_path.read_bytes()).hexdigest()
    provenance = {
        "source": "import",
        "checkpoint": ckpt_path.name,
        "checkpoint_sha256": digest,
        "layout": layout,
        "epoch": _scalar(checkpoint.get("epoch")) if isinstance(checkpoint, dict) else None,
        "loss": _scalar(checkpoint.get("loss")) if isinstance(checkpoint, dict) else None,
        "subnormals_flushed": flushed,
        "parameters": int(sum(a.size for a in tensors.values())),
        "command": f"giga-tof import {ckpt_path.name} -o {Path(out_path).name}",
    }
    metadata = default_metadata(architecture, input_space=RELEASE_INPUT, provenance=provenance)
    save_model(out_path, tensors, metadata)
    return metadata
