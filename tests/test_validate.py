"""`giga-tof validate` on small sizes: every row passes, the table and JSON are written,
a failing row makes the command exit 1, and every kernel the engine launches (each
architecture, CPU and GPU GLR paths, Engine.denoise's ToF kernels) is checked."""
import json
import re

import numpy as np
from cli_runner import run_main
from giga_tof_train import validate as validation

from giga_tof_cl import ops, tof
from giga_tof_cl.depth import UNWRAP_METHODS
from giga_tof_cl.engine import Engine
from giga_tof_cl.io import Frame
from giga_tof_cl.modelfile import (
    ARCHITECTURES,
    resolve_model,
    shipped_models,
)


def test_validate_passes_on_small_sizes(tmp_path):
    code, out, _ = run_main("validate", "--sizes", "1x1,30x17", "--json", tmp_path / "v.json")
    report = json.loads((tmp_path / "v.json").read_text())
    failed = [r for r in report["rows"] if not r["passed"]]
    assert code == 0 and not failed, failed
    checks = {r["check"] for r in report["rows"]}
    # every kernel family and every architecture is in the table
    for needle in ("conv3x3 d0.0", "conv3x3 e1.1 + pool", "upsample_blk x2",
                   "pad_edge_pl", "crop_pl", "stencil_softmax",
                   "stencil_softmax (guide rows)", "resample_x_blk up2 (x step)", "resample_y up8",
                   "glr_iteration x5 + bias", "glr_fused (5 iterations + bias)",
                   "fuse_release", "fuse_release (rows)", "fuse_paper (rows) weights",
                   "paper_glr_fused + paper_lambda (3 + 3 iterations)",
                   "attention + self-loop (after pad_x)",
                   "mapped_graph giga-tof (after graph_tables)",
                   "mapped_graph giga-tof-paper (after graph_tables)", "to_network (sqrt)",
                   "phase_unwrap_iq depth (scene)", "temporal_inputs (rows) target",
                   "glr_fused (5 iterations + bias) (temporal)",
                   "region_costs + region_softmax (after motion_pool)"):
        assert needle in checks, needle
    for arch in ARCHITECTURES:
        assert any(c.startswith(f"end to end {arch} (random") for c in checks), arch
    assert any(c.endswith("frame 2") for c in checks)          # GIGA forms over a stream
    shapes = {r["shape"] for r in report["rows"]}
    assert "2x1x1" in shapes and "2x17x30" in shapes
    assert "checks passed" in out


def test_compare_flags_errors_and_non_finite():
    assert validation.compare("x", (1,), [1.0], [1.0], 1e-5).passed
    assert not validation.compare("x", (1,), [1.001], [1.0], 1e-5).passed
    assert not validation.compare("x", (1,), [float("nan")], [1.0], 1e-5).passed
    assert not validation.compare("x", (2,), [1.0], [1.0, 2.0], 1e-5).passed


def test_a_failing_check_exits_1(monkeypatch, tmp_path):
    def fake(rt, models=(), sizes=(), seed=0):
        yield validation.Row("conv3x3 e0.0", "2x8x8", 1.0, 0.5, 1e-5, False)
        yield validation.Row("crop_pl", "2x8x8", 0.0, 0.0, 1e-5, True)

    monkeypatch.setattr(validation, "validate", fake)
    code, out, _ = run_main("validate", "--json", tmp_path / "f.json")
    assert code == 1
    assert "FAIL" in out and "1 FAILED" in out
    assert json.loads((tmp_path / "f.json").read_text())["failed"] == 1


def engine_kernel_names(rt, path, glr_fused: bool, unwrap: str, monkeypatch) -> set:
    """Names of every kernel one Engine launches: two frames of a stream (the first is its
    own reference) and one sensor-space frame (Engine.denoise's ToF kernels). Buffer copies
    (ops.Copy) are traced too but are no kernels."""
    monkeypatch.setattr(ops, "glr_fused_pays", lambda rt: glr_fused)
    freqs = tof.PRESETS["dvtof"].frequencies_hz
    rng = np.random.default_rng(0)
    with Engine(path, device=rt, unwrap=unwrap) as engine:
        rt.trace = []
        try:
            for _ in range(2):
                engine.denoise_iq((0.5 * rng.standard_normal((2, 17, 30))).astype(np.float32))
            engine.reset()
            engine.denoise(Frame(iq=(100 * rng.standard_normal((3, 2, 17, 30))).astype(np.float32),
                                 frequencies_hz=freqs, channels={}))
            return {name for name, _, _ in rt.trace} - {ops.Copy.LABEL}
        finally:
            rt.trace = None


def names_a_kernel(check: str, kernel: str) -> bool:
    """A check row covers a kernel when it is named by it: the whole name, its first words
    or one of its words (e.g. 'attention + self-loop (after pad_x)')."""
    return (check == kernel or check.startswith(kernel + " ")
            or kernel in re.split(r"[\s(),+]+", check))


def test_every_kernel_the_engine_launches_is_checked(rt, models, monkeypatch):
    rt.trace = []
    try:
        rows = list(validation.kernel_rows(rt, sizes=((1, 1), (17, 30))))
        validated = {name for name, _, _ in rt.trace}
    finally:
        rt.trace = None
    failed = [r for r in rows if not r.passed]
    assert not failed, failed
    checks = [r.check for r in rows]
    launched = {}
    for arch in ARCHITECTURES:
        path = models[arch].path
        # the CPU and GPU GLR paths (ops.glr_fused_pays), each with one of the unwrapping
        # methods of Engine.denoise
        for glr_fused, unwrap in zip((True, False), UNWRAP_METHODS, strict=True):
            for name in engine_kernel_names(rt, path, glr_fused, unwrap, monkeypatch):
                launched.setdefault(name, set()).add(arch)
    assert {"glr_fused", "glr_iteration", "paper_glr_fused", "paper_glr_iteration",
            "resample_y", "phase_unwrap_iq"} <= set(launched)
    unchecked = {n: sorted(a) for n, a in launched.items()
                 if not any(names_a_kernel(c, n) for c in checks)}
    assert not unchecked, f"engine kernels without a validate check: {unchecked}"
    # ... and validate's checks really launch each of them
    not_run = {n: sorted(a) for n, a in launched.items() if n not in validated}
    assert not not_run, f"engine kernels validate's checks never launch: {not_run}"


def test_a_shipped_model_given_again_is_checked_once(rt):
    name = shipped_models()[0]
    rows = list(validation.validate(rt, models=[name, str(resolve_model(name))], sizes=[(1, 1)],
                         kernels=False))
    mine = [r for r in rows if f" {name} " in f" {r.check} "]
    assert mine and len(mine) == len({r.check + r.shape for r in mine}), [r.check for r in mine]


def test_bad_sizes_fail_before_anything_prints():
    code, out, _ = run_main("validate", "--sizes", "0x3")
    assert code == 1 and "device:" not in out
