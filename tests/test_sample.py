"""`giga-tof sample OUT` then `giga-tof denoise` on it, with the engine alone: a process
in which torch, matplotlib, moderngl and the training package cannot be imported."""
import subprocess
import sys

from giga_tof_cl.cli.sample import sample_files

ENGINE_ONLY = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'matplotlib', 'moderngl', 'giga_tof_train'):
            raise ImportError(f'{name} is not part of the engine install')
sys.meta_path.insert(0, Block())
from giga_tof_cl.cli import main
main(sys.argv[1:])
"""


def giga_tof(*args):
    return subprocess.run([sys.executable, "-c", ENGINE_ONLY, *map(str, args)],
                          capture_output=True, text=True, timeout=600, check=False)


def test_sample_is_small_and_holds_its_sensor():
    files = sample_files()
    assert sum(len(p.read_bytes()) for p in files) < 2 * 2 ** 20
    assert "sensor.toml" in [p.name for p in files] and len(files) >= 4


def test_sample_then_denoise_with_the_engine_alone(tmp_path):
    import numpy as np
    from PIL import Image

    out = tmp_path / "scans"
    done = giga_tof("sample", out)
    assert done.returncode == 0, done.stderr
    den = tmp_path / "den"
    done = giga_tof("-q", "denoise", out, "-o", den, "--sensor", out / "sensor.toml",
                    "--write", "exr,png16,ply,preview")
    assert done.returncode == 0, done.stderr
    names = sorted(p.name for p in den.iterdir() if not p.name.startswith("."))
    assert "frame_00000.ply" in names and "frame_00003.preview.png" in names
    from giga_tof_cl import io

    gt = io.read_frame(out / "frame_00003.npz").channels["gt.depth"]
    mm = np.asarray(Image.open(den / "frame_00003.depth.png")).astype(float)
    radial, _ = io.read_exr(den / "frame_00003.exr")
    keep = (mm > 0) & (gt > 0)
    assert keep.mean() > 0.5
    # planar z <= radial distance, and the denoised depth is near the truth
    assert np.all(mm[keep] <= radial["depth"][keep] * 1000 + 1)
    assert np.median(np.abs(radial["depth"][keep] - gt[keep])) < 0.05
    again = giga_tof("sample", out)
    assert again.returncode == 1 and again.stderr.count("\n") == 1
