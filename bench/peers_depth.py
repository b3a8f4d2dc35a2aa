"""What OpenVINO's bf16 costs in depth terms: the shipped models on held-out sequences run
by OpenVINO in its default precision (bf16 on this CPU) and in f32, both through the torch
reference's sensor-space pipeline (giga_tof_train.torch_engine: streams, to_network, the
network, the host depth stage), beside the engine (fp32, its device depth stage), scored by
training/evaluation.py.

    .venv/bin/python bench/peers_depth.py [--data data/dvtof-test/test] [--frames 10]
        [--models glrun-dvtof,giga-tof-dvtof,giga-tof-paper-dvtof] [--threads 2] [--out F]

Prints per model each method's MAE, RMSE, AbsRel, delta1 and TEPE and the MAE change
against OpenVINO f32 (the same pipeline, only the precision differs); writes
bench/results/peers_depth.json. Needs the bench extra (bench/peers.py).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
from peers import _backend, export_onnx

RESULTS = Path(__file__).parent / "results"
METRICS = ("MAE", "RMSE", "AbsRel", "delta1", "TEPE")


class OpenVINOModule:
    """An exported model compiled by OpenVINO (peers.py's openvino peers), called like the
    torch module: (x (1, 2, H, W), x_ref or None) -> (1, 2, H, W) tensor."""

    def __init__(self, onnx_path, architecture: str, threads: int, precision: str | None):
        peer = {None: "openvino", "f32": "openvino-f32"}[precision]
        self.call, self.precision = _backend(peer, "", str(onnx_path), threads, "pair")
        self.architecture = architecture

    def eval(self):
        return self

    def __call__(self, x, x_ref=None):
        import torch

        feed = [x.numpy()]
        if self.architecture != "glrun":
            feed.append((x if x_ref is None else x_ref).numpy())
        return torch.from_numpy(self.call(feed)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/dvtof-test/test")
    ap.add_argument("--frames", type=int, default=10, help="frames per sequence")
    ap.add_argument("--models", default="glrun-dvtof,giga-tof-dvtof,giga-tof-paper-dvtof")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "peers_depth.json"))
    args = ap.parse_args()
    from giga_tof_train import evaluation
    from giga_tof_train.torch_engine import TorchEngine

    from giga_tof_cl.engine import Engine
    from giga_tof_cl.modelfile import load_model, resolve_model

    sequences = list(evaluation.read_sequences(args.data, args.frames))
    _, _, h, w = np.shape(next(iter(sequences[0].frames)).iq)
    result = {"data": args.data, "frames_per_sequence": args.frames, "size": f"{w}x{h}",
              "load_average_start": os.getloadavg(), "models": []}
    with tempfile.TemporaryDirectory() as tmp:
        for model in args.models.split(","):
            onnx_path = Path(tmp) / f"{model}.onnx"
            error = export_onnx(model, onnx_path, h, w)
            if error:
                raise SystemExit(f"error: {model}: ONNX export failed: {error}")
            _, metadata = load_model(resolve_model(model))
            methods = [evaluation.engine_method("engine fp32", Engine(model), model)]
            for name, precision in (("openvino default", None), ("openvino f32", "f32")):
                module = OpenVINOModule(onnx_path, metadata["architecture"], args.threads,
                                        precision)
                engine = TorchEngine(module=module, metadata=metadata)
                methods.append(evaluation.engine_method(f"{name} ({module.precision})",
                                                        engine, model))
            try:
                rows = evaluation.evaluate(sequences, methods).rows
            finally:
                for m in methods:
                    m.close()
            f32_mae = rows[-1]["MAE"]
            print(f"{model} ({args.frames} frames x {len(sequences)} sequences, {w}x{h})")
            for row in rows:
                row["MAE_change_vs_openvino_f32"] = row["MAE"] - f32_mae
                print(f"  {row['method']:26s} " + "  ".join(f"{k} {row[k]:.5f}" for k in METRICS)
                      + f"  MAE - f32's {row['MAE_change_vs_openvino_f32']:+.2e}", flush=True)
            result["models"].append({"model": model, "rows": [
                {k: row[k] for k in ("method", "frames", *METRICS, "MAE_change_vs_openvino_f32")}
                for row in rows]})
    result["load_average_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
