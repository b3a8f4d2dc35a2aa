"""Per-kernel device times from OpenCL profiling events, with analytic FLOP/byte rates.

Usage: `with Profiler(rt) as prof: ...launches...; queue.finish()`, then `prof.frame_done()`
after each frame; `prof.summary()` aggregates per kernel name."""
from __future__ import annotations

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


class Profiler:
    def __init__(self, rt):
        self.rt = rt
        self.records: list[tuple[str, int, int, tuple | None, int]] = []  # name, start, end, work, frame
        self.frame_wall_s: list[float] = []
        self._frame_start = None
        self._pending: list = []

    def __enter__(self):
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
        self._frame_start = time.perf_counter()

    def _collect(self) -> None:
        frame = len(self.frame_wall_s) - 1
        for name, event, work in self._pending:
            event.wait()
            self.records.append((name, event.profile.start, event.profile.end, work, frame))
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
        rows = []
        for name, items in by_name.items():
            ns = sum(t for t, _ in items)
            flops = [w[0] for _, w in items if w]
            nbytes = [w[1] for _, w in items if w]
            known = len(flops) == len(items) and ns > 0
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
        return {"frames": len(self.frame_wall_s), "frame_ms": wall_ms, "device_ms": device_ms,
                "host_overhead_ms": wall_ms - device_ms,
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
        ax.set_xlabel("device ms per frame")
        ax.set_title(f"{self.device_ms_per_frame():.2f} ms device time per frame")
        fig.tight_layout()
        with atomic_write(path) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        plt.close(fig)
