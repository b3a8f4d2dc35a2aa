"""Per-kernel device times from OpenCL profiling events, with analytic FLOP/byte rates.

Usage: `with Profiler(rt) as prof: ...launches...; queue.finish()`, then `prof.frame_done()`
after each frame; `prof.summary()` aggregates per kernel name.

Event timestamps are checked before they are believed (timestamp_problem): some drivers
return zeros or counters (rusticl on llvmpipe: 0, 1, 2, 3 ns for launches of a 5 s frame).
Where the first frame's are unusable, that frame is dropped and the later ones are timed on
the host instead (each launch waited for), with one note (Profiler.note); a rate above
what the device can do (device_flops_bound) is never reported."""
from __future__ import annotations

import itertools
import json
import statistics
import time
from collections import defaultdict
from dataclasses import asdict, dataclass

from giga_tof_cl.errors import GigaTofError
from giga_tof_cl.io import atomic_write


def require_matplotlib() -> None:
    """One clear error where a plot is asked for and matplotlib is not installed (it is
    not among the engine's dependencies)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise GigaTofError("plotting needs matplotlib, which is not installed: "
                           "pip install matplotlib") from None


@dataclass
class KernelStats:
    kernel: str
    launches: int
    total_ms: float
    mean_us: float
    median_us: float
    share: float
    gflops: float | None           # total FLOP / total time
    gflops_median: float | None    # median over launches of FLOP / time (robust to a
                                   # shared machine's disturbed launches)
    gbytes_s: float | None


# The most FLOP one compute unit does in a cycle, generously: a GPU multiprocessor does
# 128-256 fp32 FLOP a cycle, an AVX-512 core with two FMA units 64. A rate above
# compute units x clock x this is a timing artefact, not a measurement.
MAX_FLOP_PER_CYCLE_PER_UNIT = 1024
# A frame's summed kernel times below this share of its wall time are not device times.
MIN_DEVICE_SHARE = 0.01


def device_flops_bound(device) -> float | None:
    """FLOP/s no launch on `device` can exceed (None where the device reports no clock)."""
    try:
        units, mhz = int(device.max_compute_units), int(device.max_clock_frequency)
    except Exception:  # noqa: BLE001 - pyopencl's Error from a driver that does not answer
        return None
    return units * mhz * 1e6 * MAX_FLOP_PER_CYCLE_PER_UNIT if units > 0 and mhz > 0 else None


def timestamp_problem(records, frame_wall_s, flops_bound=None) -> str | None:
    """Why the event times of `records` (name, start, end, work, frame; in launch order on
    one in-order queue) cannot be device times, or None: an end before its start, all
    durations zero, starts that go backwards, a frame's summed kernel time below
    MIN_DEVICE_SHARE of its wall time, or a launch faster than flops_bound."""
    if not records:
        return None
    durations = [end - start for _, start, end, _, _ in records]
    if any(d < 0 for d in durations):
        return "a launch ends before it starts"
    if not any(durations):
        return "every launch took 0 ns"
    if any(b[1] < a[1] for a, b in itertools.pairwise(records) if a[4] == b[4]):
        return "launch start times go backwards"
    per_frame: dict[int, int] = defaultdict(int)
    for (_, _, _, _, frame), d in zip(records, durations):
        per_frame[frame] += d
    for frame, ns in per_frame.items():
        if 0 <= frame < len(frame_wall_s) and ns < MIN_DEVICE_SHARE * frame_wall_s[frame] * 1e9:
            return (f"{ns / 1e6:.3g} ms of kernel time in a {1e3 * frame_wall_s[frame]:.3g} ms "
                    f"frame")
    if flops_bound:
        for (name, _, _, work, _), d in zip(records, durations):
            if work and work[0] and (d <= 0 or work[0] / (d * 1e-9) > flops_bound):
                rate = "infinite" if d <= 0 else f"{work[0] / d:.3g}"
                return (f"{name} at {rate} GFLOP/s, above the device's "
                        f"{flops_bound / 1e9:.3g}")
    return None


def event_times(event) -> tuple[int, int]:
    """(start, end) in ns of a finished launch, as its driver reports them."""
    return event.profile.start, event.profile.end


class _HostTimedTrace(list):
    """The launch trace of host timing: each launch is waited for as it is enqueued and
    recorded with the host time since the previous one (or the frame start), so it
    includes its launch and wake-up cost and any copies enqueued before it."""

    def __init__(self, profiler):
        super().__init__()
        self.profiler = profiler
        self.mark = time.perf_counter_ns()

    def append(self, item) -> None:
        name, event, work = item
        event.wait()
        now = time.perf_counter_ns()
        prof = self.profiler
        prof.records.append((name, self.mark, now, work, len(prof.frame_wall_s)))
        self.mark = now


class Profiler:
    """timing: "auto" (event timestamps, checked on the first frame; host timing where
    they are unusable), "events" or "host"."""

    def __init__(self, rt, timing: str = "auto"):
        if timing not in ("auto", "events", "host"):
            raise ValueError(f"timing must be auto, events or host, got {timing!r}")
        self.rt = rt
        self.records: list[tuple[str, int, int, tuple | None, int]] = []  # name, start, end, work, frame
        self.frame_wall_s: list[float] = []
        self._frame_start = None
        self._pending: list = []
        self.timing = timing
        self.note: str | None = None
        self.dropped_frames = 0

    @property
    def flops_bound(self) -> float | None:
        return None if self.rt is None else device_flops_bound(self.rt.device)

    def __enter__(self):
        self._pending = _HostTimedTrace(self) if self.timing == "host" else []
        self.rt.trace = self._pending
        self._frame_start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.rt.trace = None
        self._collect()

    def frame_done(self) -> None:
        """Call after a frame's results are on the host (the queue is idle)."""
        now = time.perf_counter()
        self.frame_wall_s.append(now - self._frame_start)
        self._collect()
        if self.timing == "auto":
            self._check_first_frame()
        if isinstance(self._pending, _HostTimedTrace):
            self._pending.mark = time.perf_counter_ns()
        self._frame_start = time.perf_counter()

    def _check_first_frame(self) -> None:
        problem = timestamp_problem(self.records, self.frame_wall_s, self.flops_bound)
        if problem is None:
            self.timing = "events"
            return
        device = self.rt.device.name.strip()
        self.note = (f"event timestamps on {device} are unusable ({problem}): kernel times "
                     f"are host-timed instead, each launch waited for (so they include "
                     f"launch and wake-up costs)")
        self.records.clear()
        self.frame_wall_s.clear()
        self.dropped_frames += 1
        self.timing = "host"
        self._pending = self.rt.trace = _HostTimedTrace(self)

    def _collect(self) -> None:
        frame = len(self.frame_wall_s) - 1
        if isinstance(self._pending, _HostTimedTrace):
            return              # recorded as they ran
        for name, event, work in self._pending:
            event.wait()
            self.records.append((name, *event_times(event), work, frame))
        self._pending.clear()

    @property
    def frames(self) -> int:
        return max(len(self.frame_wall_s), 1)

    def device_ms_per_frame(self) -> float:
        return sum(e - s for _, s, e, _, _ in self.records) / 1e6 / self.frames

    def summary(self) -> list[KernelStats]:
        by_name: dict[str, list] = defaultdict(list)
        for name, start, end, work, _ in self.records:
            by_name[name].append((end - start, work))
        total_ns = sum(e - s for _, s, e, _, _ in self.records) or 1
        bound = self.flops_bound
        rows = []
        for name, items in by_name.items():
            ns = sum(t for t, _ in items)
            flops = [w[0] for _, w in items if w]
            nbytes = [w[1] for _, w in items if w]
            known = len(flops) == len(items) and ns > 0
            # a rate the device cannot reach is an artefact of its timer, not a figure
            if known and bound and any(w[0] / max(t, 1) * 1e9 > bound for t, w in items if w):
                known = False
            rows.append(KernelStats(
                kernel=name, launches=len(items), total_ms=ns / 1e6 / self.frames,
                mean_us=ns / 1e3 / len(items),
                median_us=statistics.median(t for t, _ in items) / 1e3, share=ns / total_ns,
                gflops=sum(flops) / ns if known else None,
                gflops_median=statistics.median(w[0] / max(t, 1) for t, w in items)
                if known else None,
                gbytes_s=sum(nbytes) / ns if known else None))
        return sorted(rows, key=lambda r: -r.total_ms)

    def report(self) -> dict:
        wall_ms = 1e3 * sum(self.frame_wall_s) / self.frames
        device_ms = self.device_ms_per_frame()
        problem = None
        if self.timing != "host":
            problem = timestamp_problem(self.records, self.frame_wall_s, self.flops_bound)
        if problem:       # went bad after the first frame: no figure is better than a wrong one
            self.note = f"event timestamps became unusable ({problem}): no kernel times"
            return {"frames": len(self.frame_wall_s), "frame_ms": wall_ms, "device_ms": None,
                    "host_overhead_ms": None, "timing": "none", "note": self.note,
                    "kernels": []}
        return {"frames": len(self.frame_wall_s), "frame_ms": wall_ms, "device_ms": device_ms,
                "host_overhead_ms": wall_ms - device_ms,
                "timing": "host" if self.timing == "host" else "events", "note": self.note,
                "kernels": [asdict(r) for r in self.summary()]}

    def write_chrome_trace(self, path) -> None:
        """Chrome trace-event JSON (opens in Perfetto / chrome://tracing)."""
        if not self.records:
            return
        t0 = min(s for _, s, _, _, _ in self.records)
        events = [{"name": name, "ph": "X", "pid": 0, "tid": 0, "ts": (s - t0) / 1e3,
                   "dur": (e - s) / 1e3, "args": {"frame": frame}}
                  for name, s, e, _, frame in self.records]
        with atomic_write(path) as tmp, open(tmp, "w") as f:
            json.dump({"traceEvents": events, "displayTimeUnit": "ms"}, f)

    def plot(self, path) -> None:
        require_matplotlib()
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.summary()
        fig, ax = plt.subplots(figsize=(8, 0.3 * len(rows) + 1.5))
        ax.barh([r.kernel for r in rows][::-1], [r.total_ms for r in rows][::-1])
        what = "host-timed kernel" if self.timing == "host" else "device"
        ax.set_xlabel(f"{what} ms per frame")
        ax.set_title(f"{self.device_ms_per_frame():.3g} ms {what} time per frame")
        fig.tight_layout()
        with atomic_write(path) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        plt.close(fig)
