"""Runs the engine's checks on every OpenCL implementation opencl/install.sh put in .opencl/:
`giga-tof validate`, the `opencl_portable` pytest subset and a short `giga-tof profile`,
each in its own process with the ICD loader pointed at that implementation's folder only
(OCL_ICD_VENDORS=.opencl/vendors/NAME; pyopencl's own loader adds the pip PoCL to every
list, so the implementation's device is the one that list has and vendors/none lacks).
Prints one summary line per implementation and exits 1 if any check failed.

Usage: .venv/bin/python opencl/check.py [NAME ...]   (default: every folder in .opencl/vendors;
       `pip-pocl` is the bundled PoCL alone)
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENDORS = ROOT / ".opencl" / "vendors"
BIN = Path(sys.executable).parent
SIZES = "1x1,30x17"
# Oclgrind simulates every work-item: its runs take minutes at these sizes already.
PROFILE_SIZE = {"oclgrind": "8x8"}
TIMEOUT_S = {"oclgrind": 1800}
# What Oclgrind prints when one of its checks fires (its messages begin with these).
OCLGRIND_FINDINGS = re.compile(r"^(Invalid (read|write)|.*data race|Uninitiali[sz]ed|"
                               r"Work-group divergence|.*barrier)", re.IGNORECASE | re.MULTILINE)


@dataclass
class Result:
    name: str
    device: str = ""
    default: str = ""
    steps: dict = field(default_factory=dict)    # step -> (ok, summary, seconds)
    problems: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and all(ok for ok, _, _ in self.steps.values())


def implementation_env(name: str) -> dict:
    env = dict(os.environ, OCL_ICD_VENDORS=str(VENDORS / name),
               PYTHONPYCACHEPREFIX=os.path.join(tempfile.gettempdir(), "giga-tof-cl-pycache"))
    env.pop("GIGA_TOF_DEVICE", None)
    env_file = VENDORS / name / "env"
    if env_file.is_file():
        for line in env_file.read_text().splitlines():
            if "=" in line:
                key, value = line.split("=", 1)
                env[key] = value
    return env


def run(cmd, env, timeout):
    start = time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True,
                           timeout=timeout, check=False)
        return p.returncode, p.stdout, p.stderr, time.perf_counter() - start
    except subprocess.TimeoutExpired as e:
        return None, e.stdout or "", e.stderr or "", time.perf_counter() - start


def devices(env) -> tuple[list[dict], str | None]:
    """(the devices `giga-tof devices --json` lists, None) or, where none of them compiles
    kernels (it lists them, then fails), (the list, its error line)."""
    code, out, err, _ = run([BIN / "giga-tof", "devices", "--json"], env, 300)
    problem = (err.strip().splitlines() or ["giga-tof devices failed"])[-1] if code else None
    try:
        return json.loads(out), problem
    except json.JSONDecodeError:
        raise RuntimeError(problem or "giga-tof devices printed no list") from None


def key(d: dict) -> tuple:
    return d["platform"], d["device"], d["driver_version"]


def last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


def check(name: str, baseline: set) -> Result:
    result = Result(name)
    env = implementation_env("none" if name == "pip-pocl" else name)
    try:
        listed, problem = devices(env)
    except RuntimeError as e:
        result.problems.append(f"no device list: {e}")
        return result
    mine = [d for d in listed if (key(d) in baseline) == (name == "pip-pocl")]
    if not mine:
        result.problems.append("the implementation offers no device")
        return result
    if problem is not None:     # e.g. the pip PoCL on a CPU its LLVM does not know
        result.device = mine[0]["device"]
        result.problems.append(problem)
        return result
    device = mine[0]
    result.device = device["device"]
    result.default = next((d["device"] for d in listed if d["default"]), "")
    # the tests' runtime and everything that takes the default device (Engine(), profile)
    env["GIGA_TOF_TEST_DEVICE"] = env["GIGA_TOF_DEVICE"] = device["index"]
    timeout = TIMEOUT_S.get(name, 900)
    tmp = Path(tempfile.mkdtemp(prefix=f"giga-tof-opencl-{name}-"))
    findings = []

    report = tmp / "validate.json"
    code, out, err, secs = run([BIN / "giga-tof", "validate", "--device", device["index"],
                                "--sizes", SIZES, "--json", report], env, timeout)
    findings += OCLGRIND_FINDINGS.findall(err)
    if report.is_file():
        rows = json.loads(report.read_text())["rows"]
        failed = [r["check"] for r in rows if not r["passed"]]
        summary = f"{len(rows) - len(failed)}/{len(rows)}" + (
            f" (failed: {', '.join(failed[:3])}{', ...' if len(failed) > 3 else ''})"
            if failed else "")
    else:
        summary = "timed out" if code is None else f"exit {code}: {last_line(err)}"
    result.steps["validate"] = (code == 0, summary, secs)

    code, out, err, secs = run([BIN / "python", "-m", "pytest", "-q", "-m", "opencl_portable",
                                "-p", "no:cacheprovider"], env, timeout)
    findings += OCLGRIND_FINDINGS.findall(err)
    tail = last_line(out)
    summary = re.sub(r"^=+ | =+$|, \d+ deselected| in [\d.]+s.*$", "", tail) or \
        ("timed out" if code is None else f"exit {code}")
    result.steps["pytest"] = (code == 0, summary, secs)

    report = tmp / "profile.json"
    code, out, err, secs = run([BIN / "giga-tof", "profile", "--device", device["index"],
                                "--model", "glrun-dvtof",
                                "--size", PROFILE_SIZE.get(name, "40x24"), "--frames", "3",
                                "--json", report], env, timeout)
    findings += OCLGRIND_FINDINGS.findall(err)
    if code == 0 and report.is_file():
        p = json.loads(report.read_text())
        device_ms = "-" if p["device_ms"] is None else f"{p['device_ms']:.3g}"
        summary = f"{p['timing']} timing, {p['frame_ms']:.3g} ms/frame, {device_ms} ms in kernels"
    else:
        summary = "timed out" if code is None else f"exit {code}: {last_line(err)}"
    result.steps["profile"] = (code == 0, summary, secs)

    if findings:
        result.problems.append(f"{len(findings)} Oclgrind findings, e.g. {findings[0][0]!r}")
    return result


def main(names: list[str]) -> int:
    if not VENDORS.is_dir():
        print(f"no {VENDORS.relative_to(ROOT)}: run opencl/install.sh first (make test-opencl does)")
        return 1
    installed = sorted(p.name for p in VENDORS.iterdir() if p.is_dir() and p.name != "none")
    names = names or ["pip-pocl", *installed]
    unknown = [n for n in names if n != "pip-pocl" and n not in installed]
    if unknown:
        print(f"not installed in .opencl/vendors: {', '.join(unknown)} "
              f"(installed: {', '.join(installed) or 'none'})")
        return 1
    baseline = {key(d) for d in devices(implementation_env("none"))[0]}
    results = []
    for name in names:
        print(f"== {name}", flush=True)
        r = check(name, baseline)
        for step, (ok, summary, secs) in r.steps.items():
            print(f"   {step:9s} {'ok  ' if ok else 'FAIL'} {secs:7.1f} s  {summary}", flush=True)
        for problem in r.problems:
            print(f"   FAIL {problem}", flush=True)
        results.append(r)
    print(f"\n{'implementation':15s} {'result':6s} {'validate':>16s} {'pytest':>22s} "
          f"{'profile':>9s}  device (default with it installed)")
    for r in results:
        cells = []
        for step, width in (("validate", 16), ("pytest", 22), ("profile", 9)):
            ok, summary, secs = r.steps.get(step, (False, "-", 0.0))
            text = (summary.split(" (")[0] if step == "validate" else
                    summary if step == "pytest" else "ok" if ok else "FAIL")
            cells.append(f"{text} {secs:.0f}s".rjust(width) if step in r.steps else "-".rjust(width))
        print(f"{r.name:15s} {'pass' if r.ok else 'FAIL':6s} {' '.join(cells)}  "
              f"{r.device or '-'} ({r.default or '-'})")
    failed = [r.name for r in results if not r.ok]
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
