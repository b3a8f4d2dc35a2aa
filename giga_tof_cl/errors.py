"""User-facing errors: the CLI prints them as one line and exits 1."""


class GigaTofError(Exception):
    """A problem the user can act on (bad input, missing device, bad model file)."""


class InputError(GigaTofError, ValueError):
    """Wrong shape, dtype, value range, or a corrupt/truncated file."""


class DeviceError(GigaTofError, RuntimeError):
    """No OpenCL platform, no matching device, a kernel build failure, too little memory."""


class ModelFileError(GigaTofError, ValueError):
    """A model file that is missing tensors, has wrong shapes, or the wrong architecture/version."""
