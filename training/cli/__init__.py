"""The torch-side and data commands of `giga-tof` (train, validate, import, synth,
synth-dataset, eval, demo). giga_tof_cl.cli lists them in its lazy command group and
imports a module here only when its command runs (or --help describes it), so the engine's
own CLI imports no training code; no module here imports torch, moderngl or matplotlib at
import time."""
