"""`giga-tof profile` end to end and giga_tof_cl.profiler: every launch of a frame is
recorded with its analytic (FLOP, byte) counts, so every kernel row has GFLOP/s and GB/s;
--json, --trace (Chrome trace events) and --plot (PNG) are written. Event timestamps a
driver gets wrong (fake traces: zeros, counters, times going backwards, rates no device
reaches) are named and replaced by host timing with one note, never printed as figures."""
import json
import time

import pytest
from cli_runner import run_main

from giga_tof_cl import profiler
from giga_tof_cl.cli import main
from giga_tof_cl.profiler import Profiler
from giga_tof_cl.runtime import get_runtime


@pytest.fixture(scope="module")
def model_path(models):
    return models["giga-tof"].path


@pytest.mark.opencl_portable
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


# ---------------------------------------------------------------- unusable timestamps

def _counter_records(n, frame=0, work=(10**9, 10**6)):
    """rusticl on llvmpipe: launch i "runs" from i to i + 1 ns."""
    return [(f"k{i % 3}", i, i + 1, work, frame) for i in range(n)]


@pytest.mark.parametrize("records, wall, bound, why", [
    (_counter_records(30), [5.0], None, "of kernel time in a 5e+03 ms frame"),
    ([("k", 5, 5, None, 0)] * 4, [1e-3], None, "every launch took 0 ns"),
    ([("k", 10, 5, None, 0)], [1e-3], None, "ends before it starts"),
    ([("a", 100, 200_000, None, 0), ("b", 50, 300_000, None, 0)], [1e-3], None,
     "go backwards"),
    ([("conv", 0, 1000, (10**9, 0), 0)], [2e-6], 1e13, "above the device's"),   # 1e15 FLOP/s
])
def test_unusable_timestamps_are_named(records, wall, bound, why):
    assert why in profiler.timestamp_problem(records, wall, bound)


def test_plausible_timestamps_pass():
    records = [("k", 1000 * i, 1000 * i + 900, (10**6, 10**3), 0) for i in range(10)]
    assert profiler.timestamp_problem(records, [20e-6], 1e13) is None


class _FakeEvent:
    def __init__(self, start, end):
        self.profile = type("P", (), {"start": start, "end": end})()

    def wait(self):
        pass


class _FakeRuntime:
    device = type("D", (), {"name": "llvmpipe ", "max_compute_units": 2,
                            "max_clock_frequency": 2000})()
    trace = None


def test_profiler_falls_back_to_host_timing_with_one_note():
    rt = _FakeRuntime()
    with Profiler(rt) as prof:
        for frame in range(3):
            for i in range(4):     # what the driver says: counters, not times
                rt.trace.append((f"k{i}", _FakeEvent(i, i + 1), (10**6, 10**3)))
            time.sleep(2e-3)       # the frame takes its time on the host
            prof.frame_done()
    report = prof.report()
    assert report["timing"] == "host" and "unusable" in report["note"]
    assert report["frames"] == 2 and prof.dropped_frames == 1   # the frame that told
    assert 0 < report["device_ms"] <= report["frame_ms"]
    assert {k["kernel"] for k in report["kernels"]} == {"k0", "k1", "k2", "k3"}
    bound_gflops = profiler.device_flops_bound(rt.device) / 1e9
    assert all(k["gflops"] is None or k["gflops"] <= bound_gflops for k in report["kernels"])


def test_rates_above_the_device_bound_are_not_reported():
    prof = Profiler(_FakeRuntime())
    # 2 compute units at 2 GHz: at most 4.1e12 FLOP/s; 1e9 FLOP in 1 us claims 1e15
    prof.records = [("k", 0, 1000, (10**9, 10**6), 0), ("k", 2000, 1_000_000, (10**6, 10), 0)]
    prof.frame_wall_s = [2e-3]
    (k,) = prof.summary()
    assert k.gflops is None and k.gflops_median is None and k.gbytes_s is None


def test_profile_cli_with_counter_timestamps_prints_no_impossible_figure(tmp_path, model_path,
                                                                      monkeypatch):
    ticks = iter(range(10**9))

    def counter(event):
        t = next(ticks)
        return t, t + 1

    monkeypatch.setattr(profiler, "event_times", counter)
    code, out, err = run_main("profile", "--model", model_path, "--size", "40x24",
                              "--frames", "2", "--json", tmp_path / "p.json")
    assert code == 0, err
    notes = [line for line in err.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "unusable" in notes[0] and "host-timed" in notes[0]
    assert "0.00 ms" not in out and "host-timed" in out
    r = json.loads((tmp_path / "p.json").read_text())
    assert r["timing"] == "host" and r["frames"] == 2 and 0 < r["device_ms"] <= r["frame_ms"]
    bound = profiler.device_flops_bound(get_runtime(None).device)
    if bound is not None:           # a device that reports no clock (Intel's CPU runtime) has none
        assert all(k["gflops"] is None or k["gflops"] <= bound / 1e9 for k in r["kernels"])
