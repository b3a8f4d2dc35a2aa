"""`giga-tof profile` end to end and giga_tof_cl.profiler: every launch of a frame is
recorded with its analytic (FLOP, byte) counts, so every kernel row has GFLOP/s and GB/s;
--json, --trace (Chrome trace events) and --plot (PNG) are written."""
import json

import pytest

from giga_tof_cl.cli import main
from giga_tof_cl.profiler import Profiler


@pytest.fixture(scope="module")
def model_path(models):
    return models["giga-tof"].path


def test_profile_json_trace_plot(tmp_path, model_path, capsys):
    report, trace, plot = tmp_path / "p.json", tmp_path / "p.trace.json", tmp_path / "p.png"
    with pytest.raises(SystemExit) as e:
        main(["profile", "--model", str(model_path), "--size", "40x24", "--frames", "2",
              "--json", str(report), "--trace", str(trace), "--plot", str(plot)])
    assert e.value.code in (0, None)
    assert "ms/frame wall" in capsys.readouterr().out
    r = json.loads(report.read_text())
    assert r["frames"] == 2 and r["architecture"] == "giga-tof" and r["device_memory_mb"] > 0
    assert 0 < r["device_ms"] <= r["frame_ms"]
    kernels = {k["kernel"]: k for k in r["kernels"]}
    for name in ("conv3x3 heads.0", "conv3x3 e0.1 + pool", "fuse_release", "attention"):
        assert name in kernels, name
    for k in r["kernels"]:
        assert k["gflops"] is not None and k["gbytes_s"] is not None, k["kernel"]
        assert k["gflops_median"] is not None and k["median_us"] > 0, k["kernel"]
        assert k["launches"] % 2 == 0, k["kernel"]       # the same chain each frame
    assert abs(sum(k["share"] for k in r["kernels"]) - 1) < 1e-6
    events = json.loads(trace.read_text())["traceEvents"]
    assert len(events) == sum(k["launches"] for k in r["kernels"])
    assert {ev["args"]["frame"] for ev in events} == {0, 1}
    assert all(ev["ph"] == "X" and ev["dur"] >= 0 for ev in events)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_summary_median_is_robust_to_a_disturbed_launch():
    prof = Profiler(rt=None)
    # three launches of one kernel, 2000 FLOP and 400 bytes each: 1 us, 1 us and a
    # disturbed 10 us
    prof.records = [("k", 0, 1000, (2000, 400), 0), ("k", 0, 1000, (2000, 400), 0),
                    ("k", 0, 10000, (2000, 400), 0)]
    prof.frame_wall_s = [20e-6]
    (k,) = prof.summary()
    assert k.launches == 3 and k.mean_us == pytest.approx(4.0) and k.median_us == 1.0
    assert k.gflops == pytest.approx(6000 / 12000)        # FLOP per ns = GFLOP/s
    assert k.gflops_median == pytest.approx(2.0)
