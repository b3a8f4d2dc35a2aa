"""`giga-tof validate` on small sizes: every row passes, the table and JSON are written,
and a failing row makes the command exit 1."""
import json

import pytest

from giga_tof_cl.cli import main
from giga_tof_train import validate as validation


def run_cli(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    return exit_info.value.code, capsys.readouterr().out


def test_validate_passes_on_small_sizes(tmp_path, capsys):
    code, out = run_cli(["validate", "--sizes", "1x1,30x17", "--json", str(tmp_path / "v.json")],
                        capsys)
    report = json.loads((tmp_path / "v.json").read_text())
    failed = [r for r in report["rows"] if not r["passed"]]
    assert code == 0 and not failed, failed
    checks = {r["check"] for r in report["rows"]}
    # every kernel family and every architecture is in the table
    for needle in ("conv3x3 d0.0", "avgpool2_blk", "upsample_blk x2", "upsample_pl x4",
                   "pad_edge_pl", "crop_pl", "stencil_softmax", "glr_iteration x5 + bias",
                   "fuse_release", "fuse_paper weights", "paper_glr (lambda + iterations)",
                   "giga attention + self-loop", "giga mapped_graph (release)",
                   "giga mapped_graph (paper)", "tof to_network"):
        assert needle in checks, needle
    for arch in ("glrun", "giga-tof", "giga-tof-paper"):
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


def test_a_failing_check_exits_1(monkeypatch, capsys, tmp_path):
    def fake(rt, models=(), sizes=(), seed=0):
        yield validation.Row("conv3x3 e0.0", "2x8x8", 1.0, 0.5, 1e-5, False)
        yield validation.Row("crop_pl", "2x8x8", 0.0, 0.0, 1e-5, True)

    monkeypatch.setattr(validation, "validate", fake)
    code, out = run_cli(["validate", "--json", str(tmp_path / "f.json")], capsys)
    assert code == 1
    assert "FAIL" in out and "1 FAILED" in out
    assert json.loads((tmp_path / "f.json").read_text())["failed"] == 1
