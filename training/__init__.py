"""giga_tof_train: the PyTorch side (reference models, checkpoint import, training).

This module must not import torch at module level: the metrics and the synthetic
generator are torch-free and the engine's CLI imports them. Torch-using code lives in
submodules (`models`, `graph`, `checkpoint_import`) and is imported on first use.
"""
from __future__ import annotations


def load_model(path, device: str = "cpu"):
    """Read a model file of ours -> torch.nn.Module in eval() mode, float32, on `device`."""
    from giga_tof_train.models import build_model, from_tensors

    from giga_tof_cl.modelfile import load_model as read_model_file

    tensors, metadata = read_model_file(path)
    model = build_model(metadata["architecture"], metadata)
    from_tensors(model, tensors)
    model.metadata = metadata
    return model.float().to(device).eval()
