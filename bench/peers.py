"""The engine against its peers on the shipped models: the torch reference, and onnxruntime
and OpenVINO running the torch reference exported to ONNX. Each runs in a process of its
own with the same thread count, and they are sampled round robin (one frame of each in
turn, a short sleep before each), on the same network-space 320x240 frames, one
per-frequency network call a sample.

    .venv/bin/python bench/peers.py [--models glrun-dvtof,giga-tof-dvtof,giga-tof-paper-dvtof,
        giga-tof-st-dvtof] [--size 320x240] [--reps 15] [--threads 2] [--peers engine,torch,onnxruntime,openvino,
        openvino-f32] [--giga stream|pair] [--device D] [--out F]

Peers: `engine` (OpenCL, fp32), `torch` (fp32), `onnxruntime` (CPU provider, fp32), `openvino` (CPU, its
default inference precision on this CPU: bf16 where the CPU has AMX or AVX-512 BF16) and
`openvino-f32` (INFERENCE_PRECISION_HINT f32). Each peer's precision is read back from the
library where it has one and recorded. The GIGA forms stream as the engine does (`--giga
stream`, the default: each peer keeps the reference frame's contribution, k and W_c,
between calls, `stream_step`, and giga-tof-st its previous output and input frame), or the
peers take (frame, previous frame) and rerun the encoder on both, as the torch module's
forward does (`--giga pair`; not for giga-tof-st, whose pair form would need the previous
output too: the default models are then the others). OpenVINO refuses giga-tof-st's export
below 64 padded rows or columns (the region motion pools 32x32 cells of the H/2 frame, and
OpenVINO takes no pooling window larger than its input); 64x48 fails, 128x64 runs.

Prints per model the median ms per frame of each peer, its ratio to the engine's median
and its output error against torch (max|y - y_torch| / max|y_torch|, on the last timed
frame), and writes bench/results/peers.json. onnxruntime, onnx and openvino come with the
`bench` extra (`pip install -e .[bench]`).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"
DEFAULT_MODELS = ("glrun-dvtof", "giga-tof-dvtof", "giga-tof-paper-dvtof", "giga-tof-st-dvtof")
DEFAULT_PEERS = "engine,torch,onnxruntime,openvino,openvino-f32"
KNOWN_PEERS = ("engine", "torch", "onnxruntime", "openvino", "openvino-f32")
ONNX_PEERS = ("onnxruntime", "openvino", "openvino-f32")
OPSET = 18
SLEEP_S = 0.02      # lets the last sample's worker threads go idle (torch's OpenMP spin)


# ----------------------------------------------------------------------------- workers
def stream_step(module):
    """The torch GIGA module as one frame of a stream, as the engine runs it (docs/MODEL.md
    §6): (x, k_ref, wc_ref) -> (y, k, wc), the reference's contribution k = Lk e3 and W_c =
    softmax(R(e3)) handed over from the previous frame instead of rerunning the encoder on
    it; giga-tof-st (§8) also takes the previous output, the previous input frame (its
    motion's reference) and a restart gain, (x, k_ref, wc_ref, ref_out, x_ref, gain) -> (y,
    k, wc): gain 0 (a restart) makes tau 0, giga-tof's output exactly. The same steps as the module's forward, from the torch reference's functions."""
    import torch
    from giga_tof_train import models
    from giga_tof_train.graph import sparse_mapped_graph

    class StreamStep(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.m = module

        def forward(self, x, k_ref, wc_ref, ref_out=None, x_ref=None, gain=None):
            m = self.m
            x, (h, w) = models.pad_input(x)
            e1, e2, e3 = m.encode(x)
            k = models.linear_per_pixel(m.attn.k, e3)
            wc = models.stack_components(m.ref_graph(e3)).softmax(dim=2)
            logits = models.attention_logits(models.linear_per_pixel(m.attn.q, e3), k_ref,
                                             m.window)
            conf = models.up8(torch.sigmoid(models.linear_per_pixel(m.attn.conf, logits)))
            attention = logits.softmax(dim=1)
            mapped = sparse_mapped_graph(attention, wc_ref, m.graph_form)
            mapped = models.up8(mapped.flatten(1, 2)).unflatten(1, (2, 9))
            s1 = m.decoder_features(e1, e2, e3)
            G, mu = m.heads(s1)
            taps, bias = models.split_guide(G)
            aux = {"taps": taps, "bias": bias, "mu": mu, "mapped": mapped, "conf": conf,
                   "attention": attention, "s1": s1}
            if ref_out is None:
                return m.graph_glr(x, aux)[..., :h, :w], k, wc
            aux["ref_out"], aux["x_ref"] = models.pad_input(ref_out)[0], models.pad_input(x_ref)[0]
            tau, warped = m.temporal_inputs(x, aux)
            # GigaToFST.graph_glr with tau scaled by the gain (graph_glr takes no gain)
            y = models.glr_temporal(x, models.fuse_release(taps, conf, mapped), mu, bias,
                                    warped - bias, tau * gain, torch.exp(m.temporal.log_sigma),
                                    m.constants["glr_iterations"], m.constants["mu_anchor"])
            return y[..., :h, :w], k, wc

    return StreamStep().eval()


def stream_state(architecture: str, h: int, w: int) -> list[np.ndarray]:
    """Zero stream state at h x w: (k, W_c), and for giga-tof-st the previous output, the
    previous input frame and a gain of 0 (a restart). Only a call's output reads them; its own k and W_c do not, so a
    call on zero state gives the state a stream's first frame is its own reference with."""
    from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES
    from giga_tof_cl.padding import padded_size

    h8, w8 = padded_size(h) // 8, padded_size(w) // 8
    state = [np.zeros((1, 64, h8, w8), np.float32), np.zeros((1, 2, 9, h8, w8), np.float32)]
    if architecture in TEMPORAL_ARCHITECTURES:
        state += [np.zeros((1, 2, h, w), np.float32), np.zeros((1, 2, h, w), np.float32),
                  np.zeros(1, np.float32)]
    return state


def _backend(peer: str, model: str, onnx_path: str | None, threads: int, giga: str):
    """(call(list of (1, ...) arrays) -> list of arrays, precision string) of a peer other
    than the engine, built in the worker process (the thread settings are made before the
    library loads)."""
    if peer == "torch":
        import torch
        from giga_tof_train import load_model

        from giga_tof_cl.modelfile import resolve_model

        torch.set_num_threads(threads)
        module = load_model(resolve_model(model))
        if giga == "stream" and module.architecture != "glrun":
            module = stream_step(module)

        def call_torch(inputs):
            with torch.inference_mode():
                outs = module(*[torch.from_numpy(a) for a in inputs])
            return [o.numpy() for o in (outs if isinstance(outs, tuple) else (outs,))]
        return call_torch, "fp32"
    if peer == "onnxruntime":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        session = ort.InferenceSession(onnx_path, options, providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        return (lambda inputs: session.run(None, dict(zip(names, inputs)))), "fp32"
    import openvino as ov

    config = {"INFERENCE_NUM_THREADS": threads}
    if peer == "openvino-f32":
        config["INFERENCE_PRECISION_HINT"] = "f32"
    compiled = ov.Core().compile_model(onnx_path, "CPU", config)
    request = compiled.create_infer_request()

    def call_ov(inputs):
        outs = request.infer(dict(enumerate(inputs)))
        return [outs[i].copy() for i in range(len(compiled.outputs))]
    return call_ov, openvino_precision(compiled)


def _runner(peer: str, model: str, onnx_path: str | None, threads: int, device, giga: str):
    """(run(x, x_ref) -> (2, H, W) array, precision string) for one peer. GIGA forms: with
    giga "pair" the peers take (frame, reference frame); with "stream" they keep the
    reference's contribution between calls (stream_step), as the engine does."""
    if peer == "engine":
        os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", str(threads))
        from giga_tof_cl import Engine

        engine = Engine(model, device=device)
        return (lambda x, ref: engine.denoise_iq(x)), "fp32"
    architecture = architecture_of(model)
    call, precision = _backend(peer, model, onnx_path, threads, giga)
    state: list = []

    def run(x, ref):
        if architecture == "glrun":
            return call([x[None]])[0][0]
        if giga == "pair":
            return call([x[None], ref[None]])[0][0]
        if not state:      # a stream's first frame is its own reference (MODEL.md §6)
            state.extend(stream_state(architecture, *x.shape[1:]))
            state[:2] = call([x[None], *state])[1:]
        y, *state[:2] = call([x[None], *state])
        if len(state) > 2:     # giga-tof-st: the next frame's previous output and frame
            state[2:] = [y, x[None], np.ones(1, np.float32)]
        return y[0]
    return run, precision


def default_models(giga: str) -> list[str]:
    """DEFAULT_MODELS, less the temporal ones with giga "pair" (they have no pair form)."""
    from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES

    return [m for m in DEFAULT_MODELS
            if giga == "stream" or architecture_of(m) not in TEMPORAL_ARCHITECTURES]


def architecture_of(model: str) -> str:
    from giga_tof_cl.modelfile import load_model, resolve_model

    return load_model(resolve_model(model))[1]["architecture"]


def openvino_precision(compiled) -> str:
    """The inference precision an OpenVINO compiled model runs in: bf16, fp32, ..."""
    name = str(compiled.get_property("INFERENCE_PRECISION_HINT")).split("'")[-2]
    return {"bfloat16": "bf16", "f32": "fp32", "float32": "fp32", "f16": "fp16",
            "float16": "fp16"}.get(name, name)


def _worker(conn, peer, model, onnx_path, threads, device, frames, giga):
    """One peer in its own process: build, then answer ("frame", i) with the seconds one
    frame took (frame i, reference frame i - 1, itself for i = 0) and ("output",) with the
    last frame's output, until ("stop",)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        run, precision = _runner(peer, model, onnx_path, threads, device, giga)
    except Exception as e:  # noqa: BLE001  (any library's failure: the parent records it)
        conn.send(("error", f"{type(e).__name__}: {str(e).strip().splitlines()[0]}"))
        return
    conn.send(("ready", precision))
    out = None
    while True:
        try:
            msg = conn.recv()
        except EOFError:       # the parent is gone
            return
        if msg[0] == "frame":
            i = msg[1]
            t0 = time.perf_counter()
            out = run(frames[i], frames[max(i - 1, 0)])
            conn.send(time.perf_counter() - t0)
        elif msg[0] == "output":
            conn.send(np.asarray(out, np.float32))
        else:
            return


# ----------------------------------------------------------------------------- parent
def export_onnx(model: str, path: Path, h: int, w: int, giga: str = "pair") -> str | None:
    """The shipped model through the torch reference to ONNX at (h, w) (GIGA forms with
    giga "stream": its stream_step); None, or the exporter's error as a string."""
    import warnings

    import torch
    from giga_tof_train import load_model

    from giga_tof_cl.modelfile import resolve_model

    module = load_model(resolve_model(model))
    x = torch.zeros(1, 2, h, w)
    glrun = module.architecture == "glrun"
    one_hot = torch.nn.functional.one_hot

    def one_hot_exportable(index, n=-1):
        # The mapped graph's self-loop is one_hot of a 0-d index; its ONNX OneHot node is
        # refused by onnxruntime (indices of rank 0): the same values through a 1-d index.
        if index.dim() == 0:
            return one_hot(index.reshape(1), n).reshape(-1)
        return one_hot(index, n)
    try:
        with warnings.catch_warnings():       # the tracer's notes on Python control flow
            warnings.simplefilter("ignore")
            torch.nn.functional.one_hot = one_hot_exportable
            if glrun:
                args, inputs, outputs = (x,), ["x"], ["y"]
            elif giga == "stream":
                state = stream_state(module.architecture, h, w)
                module = stream_step(module)
                args = (x, *(torch.from_numpy(a) for a in state))
                inputs = ["x", "k_ref", "wc_ref", "ref_out", "x_ref", "gain"][:len(args)]
                outputs = ["y", "k", "wc"]
            else:
                args, inputs, outputs = (x, x), ["x", "x_ref"], ["y"]
            torch.onnx.export(module, args, str(path), input_names=inputs,
                              output_names=outputs, opset_version=OPSET, dynamo=False)
    except Exception as e:  # noqa: BLE001  (the exporter raises many types: recorded)
        return f"{type(e).__name__}: {str(e).strip().splitlines()[0]}"
    finally:
        torch.nn.functional.one_hot = one_hot
    return None


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def bench_model(model, peers, h, w, reps, threads, device, folder, giga):
    from engine_vs_torch import stream

    frames = stream(h, w, reps + 3)
    onnx_path, export_error = folder / f"{model}.onnx", None
    if any(p in ONNX_PEERS for p in peers):
        export_error = export_onnx(model, onnx_path, h, w, giga)
    ctx = mp.get_context("spawn")
    workers, rows = {}, {}
    for peer in peers:
        if peer in ONNX_PEERS and export_error:
            rows[peer] = {"error": f"ONNX export failed: {export_error}"}
            continue
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(child, peer, model, str(onnx_path), threads,
                                                 device, frames, giga), daemon=True)
        proc.start()
        status, value = parent.recv()
        if status == "error":
            rows[peer] = {"error": value}
            proc.join()
            continue
        workers[peer] = (proc, parent)
        rows[peer] = {"precision": value, "times": []}
    try:
        for i in range(reps + 3):           # frames 0-2 warm every peer up
            for peer, (_, conn) in workers.items():
                time.sleep(SLEEP_S)
                conn.send(("frame", i))
                elapsed = conn.recv()
                if i >= 3:
                    rows[peer]["times"].append(elapsed)
        outputs = {}
        for peer, (_, conn) in workers.items():
            conn.send(("output",))
            outputs[peer] = conn.recv()
    finally:
        for proc, conn in workers.values():
            conn.send(("stop",))
            proc.join(timeout=30)
    ref = outputs.get("torch")
    base = statistics.median(rows["engine"]["times"]) if "engine" in workers else None
    for peer, row in rows.items():
        times = row.pop("times", None)
        if not times:
            continue
        row["ms"] = 1e3 * statistics.median(times)
        row["min_ms"] = 1e3 * min(times)
        row["ratio_to_engine"] = row["ms"] / (1e3 * base) if base else None
        if ref is not None:
            row["rel_err_vs_torch"] = float(np.abs(outputs[peer] - ref).max()
                                            / max(float(np.abs(ref).max()), 1e-12))
    return {"model": model, "size": f"{w}x{h}", "reps": reps, "giga": giga, "peers": rows,
            "onnx_export": export_error or f"torch.onnx.export (TorchScript), opset {OPSET}"}


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("torch", "onnxruntime", "openvino", "onnx", "pyopencl", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def cpu_flags() -> dict:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])
    name = next((line.split(":", 1)[1].strip() for line in text.splitlines()
                 if line.startswith("model name")), platform.processor())
    return {"cpu": name, "amx_bf16": "amx_bf16" in flags, "avx512_bf16": "avx512_bf16" in flags,
            "avx512f": "avx512f" in flags}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=None,
                    help=f"[{','.join(DEFAULT_MODELS)}; with --giga pair the non-temporal ones]")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--peers", default=DEFAULT_PEERS, help=f"of {', '.join(KNOWN_PEERS)}")
    ap.add_argument("--device", default=None, help="the engine's OpenCL device")
    ap.add_argument("--giga", choices=("stream", "pair"), default="stream",
                    help="GIGA forms' peers: keep the reference's contribution between frames "
                         "as the engine does (stream), or take (frame, reference frame) and "
                         "rerun the encoder on both, as the torch module's forward (pair)")
    ap.add_argument("--out", default=str(RESULTS / "peers.json"))
    args = ap.parse_args()
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    unknown = [p for p in peers if p not in KNOWN_PEERS]
    if unknown:
        sys.exit(f"error: unknown peer(s) {', '.join(unknown)} (known: {', '.join(KNOWN_PEERS)})")
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        sys.exit(f"error: --size {args.size!r} is not WxH")
    if args.reps < 1 or args.threads < 1:
        sys.exit("error: --reps and --threads must be at least 1")
    models = ([m.strip() for m in args.models.split(",")] if args.models
              else default_models(args.giga))
    if args.giga == "pair":
        from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES

        temporal = [m for m in models if architecture_of(m) in TEMPORAL_ARCHITECTURES]
        if temporal:
            sys.exit(f"error: --giga pair has no previous output for {', '.join(temporal)} "
                     "(its pair form is a restart): use --giga stream")
    result = {"threads": args.threads, "machine": cpu_flags(), "versions": versions(),
              "load_average_start": load_average(), "models": []}
    with tempfile.TemporaryDirectory() as tmp:
        for model in models:
            r = bench_model(model, peers, h, w, args.reps, args.threads, args.device,
                            Path(tmp), args.giga)
            result["models"].append(r)
            print(f"{r['model']} {r['size']} (load {load_average()})", flush=True)
            for peer, row in r["peers"].items():
                if "error" in row:
                    print(f"  {peer:13s} not run: {row['error']}", flush=True)
                    continue
                ratio = f"{row['ratio_to_engine']:5.2f}x engine" if row["ratio_to_engine"] else ""
                err = f"  err vs torch {row['rel_err_vs_torch']:.1e}" \
                    if "rel_err_vs_torch" in row else ""
                print(f"  {peer:13s} {row['precision']:5s} {row['ms']:8.2f} ms "
                      f"(min {row['min_ms']:7.2f})  {ratio}{err}", flush=True)
    result["load_average_end"] = load_average()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
