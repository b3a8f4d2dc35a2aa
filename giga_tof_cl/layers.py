"""The 3x3 convs of the four architectures (docs/MODEL.md §2, §4.1, §8), in one table.

`CONVS` lists every conv a model file holds weights for, in network order; the model-file
shape check (`giga_tof_cl.modelfile.expected_shapes`), the engine's build
(`giga_tof_cl.network`), `giga-tof validate` and bench/conv_gflops.py all read it, through
`model_convs` (what a file of an architecture holds) and `engine_convs` (what the engine
launches for it: the same convs with the guide and mu heads merged into one pair).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

ARCHITECTURES = ("glrun", "giga-tof", "giga-tof-paper", "giga-tof-st")
GIGA_ARCHITECTURES = ("giga-tof", "giga-tof-paper", "giga-tof-st")
WITH_MU = ("glrun", "giga-tof", "giga-tof-st")   # giga-tof-paper has no mu head (docs/MODEL.md §5)
TEMPORAL_ARCHITECTURES = ("giga-tof-st",)        # the temporal GLR term (docs/MODEL.md §8)


@dataclass(frozen=True)
class Conv:
    """One 3x3 conv, stride 1, zero padding 1, + bias (+ LeakyReLU)."""
    name: str             # tensor prefix in a model file: <name>.weight, <name>.bias
    cin_a: int            # channels of its input (the upsampled one when it reads a cat)
    cin_b: int            # channels of the skip concatenated after it; 0: no skip
    cout: int
    level: int            # runs at (H >> level) x (W >> level) of the padded input size
    lrelu: bool
    pool: bool = False    # the encoder's 2x2 average pool follows it (fused into the conv)
    store_full: bool = True   # False: only its pool is read (e0: no skip reads it)
    architectures: tuple = ARCHITECTURES

    @property
    def cin(self) -> int:
        return self.cin_a + self.cin_b


CONVS = (
    Conv("e0.0", 2, 0, 16, 0, True), Conv("e0.1", 16, 0, 16, 0, True, pool=True, store_full=False),
    Conv("e1.0", 16, 0, 32, 1, True), Conv("e1.1", 32, 0, 32, 1, True, pool=True),
    Conv("e2.0", 32, 0, 64, 2, True), Conv("e2.1", 64, 0, 64, 2, True, pool=True),
    Conv("e3.0", 64, 0, 64, 3, True), Conv("e3.1", 64, 0, 64, 3, True),
    Conv("d0.0", 64, 64, 64, 2, True), Conv("d0.1", 64, 0, 64, 2, True),
    # guide g and mu head mh both read s1 = cat(up2(d0), e1)
    Conv("guide.0", 64, 32, 20, 1, True), Conv("guide.1", 20, 0, 20, 1, False),
    Conv("mu.0", 64, 32, 2, 1, True, architectures=WITH_MU),
    Conv("mu.1", 2, 0, 2, 1, False, architectures=WITH_MU),
    # the reference graph R of e3(t-1) (docs/MODEL.md §4.1)
    Conv("ref_graph.0", 64, 0, 18, 3, True, architectures=GIGA_ARCHITECTURES),
    Conv("ref_graph.1", 18, 0, 18, 3, False, architectures=GIGA_ARCHITECTURES),
    # the temporal head tg, which reads s1 like mu (docs/MODEL.md §8)
    Conv("temporal.0", 64, 32, 2, 1, True, architectures=TEMPORAL_ARCHITECTURES),
    Conv("temporal.1", 2, 0, 2, 1, False, architectures=TEMPORAL_ARCHITECTURES),
)


def model_convs(architecture: str) -> list[Conv]:
    """The convs a model file of `architecture` holds, in network order."""
    return [c for c in CONVS if architecture in c.architectures]


# The convs that read s1 (docs/MODEL.md §2, §8), in the channel order of the engine's merged
# heads: the guide g, then mh, then tg.
HEAD_PARTS = ("guide", "mu", "temporal")


def head_parts(architecture: str) -> tuple[str, ...]:
    """The heads of HEAD_PARTS that `architecture` has, in that order."""
    names = {c.name.split(".")[0] for c in model_convs(architecture)}
    return tuple(p for p in HEAD_PARTS if p in names)


def engine_convs(architecture: str) -> list[Conv]:
    """The convs the engine launches for `architecture`, in network order: the model's,
    with guide.i, mu.i and temporal.i (same input) run as one conv heads.i whose output
    channels are the guide's, then mu's, then temporal's (giga_tof_cl.network.decoder_heads
    builds its weights)."""
    convs = model_convs(architecture)
    by_name = {c.name: c for c in convs}
    parts = head_parts(architecture)
    out = []
    for c in convs:
        part, index = c.name.split(".")[0], c.name.split(".")[-1]
        if part in HEAD_PARTS[1:]:
            continue
        if part == "guide":
            cout = sum(by_name[f"{p}.{index}"].cout for p in parts)
            # heads.1 reads heads.0's output: all of its channels
            cin_a = c.cin_a if index == "0" else cout
            runs = tuple(a for a in ARCHITECTURES if head_parts(a) == parts)
            c = replace(c, name=f"heads.{index}", cin_a=cin_a, cout=cout, architectures=runs)
        out.append(c)
    return out
