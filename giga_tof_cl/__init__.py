"""giga-tof-cl: GIGA-ToF Time-of-Flight depth denoising on OpenCL (torch-free runtime)."""
from giga_tof_cl.errors import DeviceError, GigaTofError, InputError, ModelFileError

__version__ = "0.1.0"
__all__ = ["DeviceError", "Engine", "GigaTofError", "InputError", "ModelFileError"]


def __getattr__(name):
    # Engine pulls in pyopencl; import it on first use so `import giga_tof_cl` stays light.
    if name == "Engine":
        from giga_tof_cl.engine import Engine
        return Engine
    raise AttributeError(name)
