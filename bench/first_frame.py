"""Time to the first frame at a sequence of image sizes, each in a fresh process sharing one
kernel cache (ours and PoCL's): the first size fills the cache, a size seen before shows
the warm start, a new size what it still compiles.

    .venv/bin/python bench/first_frame.py 320x240 320x240 336x256 296x216 480x360

The caches live in a fresh temporary folder unless --cache DIR is given. Per size: seconds
from Engine(model) to the end of its first denoise (imports not counted), and the
programs built from source (the rest came from the cache)."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

CHILD = """
import sys, time
import numpy as np
from giga_tof_cl.engine import Engine
from giga_tof_cl.io import Frame
from giga_tof_cl import tof
w, h = (int(v) for v in sys.argv[1].split("x"))
freqs = tof.get_preset("dvtof").frequencies_hz
iq = np.random.default_rng(0).normal(300, 200, (len(freqs), 2, h, w)).astype(np.float32)
start = time.perf_counter()
engine = Engine(sys.argv[2])
engine.denoise(Frame(iq, freqs))
print(f"{time.perf_counter() - start:.2f} {engine.rt.cache_misses}")
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sizes", nargs="+", help="WxH, in order")
    ap.add_argument("--model", default="giga-tof-dvtof")
    ap.add_argument("--cache", default=None, help="cache folder (default: a fresh one)")
    args = ap.parse_args()
    cache = args.cache or tempfile.mkdtemp(prefix="first-frame-")
    env = {**os.environ, "GIGA_TOF_CACHE_DIR": os.path.join(cache, "giga-tof"),
           "POCL_CACHE_DIR": os.path.join(cache, "pocl")}
    print(f"caches in {cache}")
    for size in args.sizes:
        out = subprocess.run([sys.executable, "-c", CHILD, size, args.model], env=env,
                             capture_output=True, text=True, check=False)
        if out.returncode:
            sys.exit(f"{size}: {out.stderr.strip().splitlines()[-1]}")
        seconds, built = out.stdout.split()
        print(f"{size:>9}  first frame {float(seconds):6.2f} s  programs built {built}")


if __name__ == "__main__":
    main()
