"""The four architectures (docs/MODEL.md §2-§5, §8) as kernel sequences over preallocated buffers.

A `Network` is built once per (runtime, model, input size): it uploads the weights,
allocates every buffer and creates every kernel object with its arguments set. A frame
is then: upload the input, enqueue the chain, download the output once (no host round
trip inside a frame, no per-frame allocation). On CPU devices the input and output
buffers are host memory (ops.HostArray): the upload and the download are the host's own
copies, with no command (`denoise_frames`). The input's padding also checks its values
(NaN, Inf, beyond MAX_NETWORK_IQ) into a flag, read after the frame: a refused frame has
run, and is undone (`stream_state`, `restore_stream_state`).

GIGA forms keep per-stream reference state (docs/MODEL.md §6): what the reference frame
contributes — k = Lk e3(t-1) and W_c = softmax(R(e3(t-1))) — depends on frame t-1 alone,
and the step that ran frame t-1 computed exactly these from its own e3. So each frame
computes k and W_c of its *own* e3 into the network's spare reference set, the attention
and mapped graph read the stream's set, and then the two sets swap (no copy). e3(t-1)
itself is not kept: k and W_c are all that is read from it. The first frame of a stream
reads its own k and W_c (its own reference). The cached result is bitwise the
recomputed one: the same kernels run on the same inputs (`run_pair` recomputes, tests
compare).

giga-tof-st (docs/MODEL.md §8) also hands over, in the same reference sets, the frame's
delivered output padded to the network size (at sizes without padding the GLR writes it
there itself, and it is what is downloaded; else the cropped output is padded into it) and
its input's H/2 mean (motion_pool), and a later frame matches its own input's mean against
its stream's (region_motion) and warps its stream's output by that motion
(temporal_inputs) into its GLR. The first frame of a stream has no temporal term: it runs
giga-tof's GLR.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl import giga_ops, ops
from giga_tof_cl.errors import InputError, ModelFileError
from giga_tof_cl.layers import GIGA_ARCHITECTURES, TEMPORAL_ARCHITECTURES, engine_convs, head_parts
from giga_tof_cl.modelfile import DEFAULT_CONSTANTS, MAX_NETWORK_IQ, check_tensors
from giga_tof_cl.padding import padded_size

F32 = 4
# the GLR's bias planes follow mu's two in the one buffer of their y step (_build)
BIAS_FIRST = 2


def conv_label(conv) -> str:
    """The profiler's and validate's name of a table conv's launch."""
    return f"conv3x3 {conv.name}" + (" + pool" if conv.pool else "")


def decoder_heads(t: dict, architecture: str) -> dict:
    """The guide head g, the mu head mh and (giga-tof-st) the temporal head tg read the same
    s1 (docs/MODEL.md §2, §8), so they run as one conv pair (layers.engine_convs):
    heads.0 = [guide.0; mu.0; temporal.0] (96 -> 20 + 2 + 2; the guide's 20 channels fill two
    16-channel blocks anyway, the others ride in the padding), heads.1 block-diagonal
    (guide.1 on channels 0-19, mu.1 on 20-21, temporal.1 on 22-23). The zero cross terms
    add exact zeros, so the values equal the separate convs'. giga-tof-paper: the guide
    alone."""
    parts = head_parts(architecture)
    w0 = np.concatenate([t[f"{p}.0.weight"] for p in parts])
    b0 = np.concatenate([t[f"{p}.0.bias"] for p in parts])
    sizes = [t[f"{p}.1.weight"].shape[0] for p in parts]
    w1 = np.zeros((sum(sizes), sum(sizes), 3, 3), np.float32)
    start = 0
    for p, n in zip(parts, sizes):
        w1[start:start + n, start:start + n] = t[f"{p}.1.weight"]
        start += n
    b1 = np.concatenate([t[f"{p}.1.bias"] for p in parts])
    return {"heads.0": (w0, b0), "heads.1": (w1, b1)}


class Network:
    """One architecture at one input size. `run(iq, stream)` denoises one frequency."""

    def __init__(self, rt, architecture: str, tensors: dict, metadata: dict, h: int, w: int):
        check_tensors(architecture, tensors, metadata)
        if metadata.get("ablation"):
            raise ModelFileError(f"the engine does not run ablated models "
                                 f"(ablation {metadata['ablation']}); use --backend torch")
        self.rt, self.architecture = rt, architecture
        self.constants = {**DEFAULT_CONSTANTS, **(metadata.get("constants") or {})}
        if architecture != "glrun" and self.constants["window"] ** 2 != giga_ops.WINDOW:
            raise ModelFileError(f"the engine's attention window has {giga_ops.WINDOW} "
                                 f"positions, the model's window is {self.constants['window']}")
        self.h, self.w = h, w
        self.H, self.W = padded_size(h), padded_size(w)
        self.giga = architecture in GIGA_ARCHITECTURES
        self.temporal = architecture in TEMPORAL_ARCHITECTURES
        self._owned: list = []
        self._streams: dict = {}
        self._bound = ops.BoundChains(rt)
        try:
            self._build(tensors)
            rt.check_memory(f"the {architecture} network for a {w}x{h} frame")
        except BaseException:      # e.g. DeviceError for too little memory: free what we got
            self.release()
            raise

    def _build(self, t):
        rt, architecture = self.rt, self.architecture
        h, w, H, W = self.h, self.w, self.H, self.W
        sizes = [(H >> s, W >> s) for s in range(4)]       # full, H/2, H/4, H/8

        # -- weights (uploaded once, in the conv kernel's layout) ---------------------
        self.convs = {c.name: c for c in engine_convs(architecture)}
        head_weights = decoder_heads(t, architecture)
        self.weights = {}
        for name, conv in self.convs.items():
            weight, bias = head_weights.get(name) or (t[f"{name}.weight"], t[f"{name}.bias"])
            # the encoder's pool is fused into its conv, which wants an even tile then;
            # the size picks the kernel (direct or Winograd: ops.ConvWeights)
            cw = ops.ConvWeights(rt, weight, bias, sizes[conv.level][1], even=conv.pool,
                                 height=sizes[conv.level][0])
            self.weights[name] = self._track(cw, "weight", "bias")
        # 20 guide channels (+ 2 mu logits, + 2 temporal logits: decoder_heads)
        heads = self.convs["heads.1"].cout

        # -- activations ---------------------------------------------------------------
        blk, pl = self._blk, self._pl
        unpadded = (H, W) == (h, w)
        # network-space (2, h, w) upload and cropped result: host memory itself on CPU
        # devices (ops.HostArray), and the value check's flag that the padding sets.
        # giga-tof-st without padding has no output buffer: each frame's GLR writes its
        # result straight into the output slot of its reference set (_tails).
        self.input_host = self._host((2, h, w))
        self.output_host = None if self.temporal and unpadded else self._host((2, h, w))
        self.input = self.input_host.buffer
        self.output = None if self.output_host is None else self.output_host.buffer
        self._result = self.output_host      # where the last enqueued frame's result lands
        self.bad = self._host((1,), np.int32)
        # At sizes that need no padding (multiples of 8) there is no pad or crop kernel:
        # the padded input (the GLR's anchor x0) is the input buffer, and the GLR writes
        # the output buffer.
        x0 = self.input if unpadded else pl(2, H, W)
        (h1, w1), (h2, w2), (h3, w3) = sizes[1], sizes[2], sizes[3]
        # The padded input xb: its 2 channels in one 2-lane block (ops.INPUT_LANES) for
        # the direct kernel, else (a tuned Winograd e0.0) a 16-lane one.
        lanes = ops.input_lanes(self.weights["e0.0"])
        e0a, xb = blk(16, H, W), self._blk(2, H, W, lanes)
        # e0 (full resolution) is never written: e0.1 writes only its pool p0 (nothing
        # else reads e0), so e0.1's full-resolution output argument is a stand-in, e0a.
        e0 = e0a
        p0, e1a, e1 = blk(16, h1, w1), blk(32, h1, w1), blk(32, h1, w1)
        p1, e2a, e2 = blk(32, h2, w2), blk(64, h2, w2), blk(64, h2, w2)
        p2, e3a, e3 = blk(64, h3, w3), blk(64, h3, w3), blk(64, h3, w3)
        u3, d0a, d0 = blk(64, h2, w2), blk(64, h2, w2), blk(64, h2, w2)
        u0 = blk(64, h1, w1)
        ha, hb = blk(heads, h1, w1), blk(heads, h1, w1)
        # The guide G = up2(heads) is never written at full resolution: its x step runs
        # here (straight from BLK) into g_rows, and each reader does the y step
        # (ops.resample_y, or G_ROWS inside the glr.cl kernels: g_up below). Only the
        # GLR bias (channels 9, 19) and mu are made as full-resolution planes.
        g_rows = pl(heads, h1, W)
        up2_x, up2_y = self._table(ops.up_matrix(w1, 2)), self._table(ops.up_matrix(h1, 2))
        g_up = (up2_y, h1)
        glr_out = self.output if unpadded else pl(2, H, W)
        crop = [] if unpadded else [ops.crop_pl(rt, glr_out, self.output, 2, H, W, h, w)]

        conv = self._conv
        # pooling fused into e0.1 / e1.1 / e2.1 (layers.Conv.pool); e0 itself is read by
        # nothing else, so e0.1 writes only its pool p0
        encoder = [
            ops.pad_edge_pl_to_blk(rt, self.input, xb, 2, h, w, H, W, lanes=lanes,
                                   check=(self.bad.buffer, MAX_NETWORK_IQ)),
            *([] if unpadded else [ops.pad_edge_pl(rt, self.input, x0, 2, h, w, H, W)]),
            conv("e0.0", xb, None, e0a, a_lanes=lanes), conv("e0.1", e0a, None, e0, pooled=p0),
            conv("e1.0", p0, None, e1a), conv("e1.1", e1a, None, e1, pooled=p1),
            conv("e2.0", p1, None, e2a), conv("e2.1", e2a, None, e2, pooled=p2),
            conv("e3.0", p2, None, e3a), conv("e3.1", e3a, None, e3),
        ]
        decoder = [
            ops.upsample_blk(rt, e3, u3, 64, h3, w3, h2, w2),
            conv("d0.0", u3, e2, d0a), conv("d0.1", d0a, None, d0),
            ops.upsample_blk(rt, d0, u0, 64, h2, w2, h1, w1),
            conv("heads.0", u0, e1, ha), conv("heads.1", ha, None, hb),
            ops.resample_x(rt, hb, g_rows, up2_x, heads, h1, w1, src_blk=True),
        ]
        mu = bias = None
        if heads > 20:
            # mu = sigmoid(up2(mh)), mh at G[20:22], then the GLR's bias (guide channels 9
            # and 19) in one launch: planes 0-1 mu, 2-3 the bias (BIAS_FIRST)
            mu = bias = pl(4, H, W)
            decoder.append(ops.resample_y(rt, g_rows, mu, up2_y, 2, h1, W, first=20,
                                          sigmoid=True, then=(2, 9, 10)))

        if self.temporal:
            # giga-tof-st's motion (docs/MODEL.md §8 (2)): every frame's H/2 mean (its
            # motion_pool, into a reference set: _reference_set), kept by its stream for the
            # next frame's region matching
            self.region_costs = self._scratch(giga_ops.region_costs_nbytes(H, W))
            self.regions = giga_ops.region_grid(H, W)
            self.region_motion = pl(2, *self.regions)
            self.x0 = x0
        self.encoder = encoder
        self.fusion_inputs = []      # attention + mapped graph at H/8, up8 to full size
        if self.giga:
            self._build_giga(t, e3, h3, w3)
            stencil_in = (self.conf_rows, self.mapped_rows)
        self.decoder = decoder

        # -- graph fusion and GLR at full resolution -----------------------------------
        c = self.constants
        self.glr_temporal = None         # giga-tof-st: the GLR with the temporal term
        if architecture == "giga-tof-paper":
            weights, degree, lambda0 = pl(18, H, W), pl(2, H, W), pl(2, H, W)
            glr = [ops.fuse_paper(rt, g_rows, *stencil_in, weights, degree, lambda0, H, W,
                                  c["lambda_max"], rows=self.up8_rows, g_rows=g_up)]
            scratch = [pl(2, H, W) for _ in range(3)]
            band_scratch = None
            if ops.glr_fused_pays(rt):
                band_scratch = rt.alloc(ops.paper_glr_fused_scratch_nbytes(
                    H, W, c["inner_iterations"]))
                self._owned.append(band_scratch)
            glr += ops.paper_glr(rt, x0, weights, degree, lambda0, t["glr.lam"], glr_out, H, W,
                                 c["inner_iterations"], c["lambda_max"], scratch, band_scratch)
        else:
            stencil = pl(18, H, W)
            if self.giga:
                glr = [ops.fuse_release(rt, g_rows, *stencil_in, stencil, H, W,
                                        rows=self.up8_rows, g_rows=g_up)]
            else:
                glr = [ops.stencil_softmax(rt, g_rows, stencil, 10, H, W, g_rows=g_up)]
            n = c["glr_iterations"]
            scratch = None
            if ops.glr_fused_pays(rt):
                scratch = rt.alloc(ops.glr_fused_scratch_nbytes(H, W, n))
                self._owned.append(scratch)
            else:
                ping = [pl(2, H, W), pl(2, H, W)]

            def iterations(temporal=None, glr_out=glr_out):
                """The GLR's launches (the temporal term of §8 with `temporal`) into glr_out."""
                if scratch is not None:
                    return [ops.glr_fused(rt, x0, mu, stencil, bias, glr_out, scratch, H, W,
                                          c["mu_anchor"], n, bias_group=1,
                                          bias_offset=BIAS_FIRST,
                                          temporal=temporal)]
                seq, src = [], x0
                for i in range(n):
                    last = i == n - 1
                    dst = glr_out if last else ping[i % 2]
                    seq.append(ops.glr_iteration(rt, src, x0, mu, stencil, bias, dst, H, W,
                                                 c["mu_anchor"], last, bias_group=1,
                                                 bias_offset=BIAS_FIRST, temporal=temporal))
                    src = dst
                return seq
            if self.temporal:
                # the target (the warped previous output - bias) and tau: temporal_inputs,
                # per stream
                temporal = ops.Temporal(pl(2, H, W), pl(2, H, W),
                                        ops.Temporal.two_s2_of(t["temporal.log_sigma"]))
                self.temporal_term = temporal
                # tg: the last two heads
                self.temporal_rows = (g_rows, g_up, heads - 2, bias)
                # the fusion, then (_tails) the GLR into a reference set's output slot
                self._glr_head, self._iterations = glr, iterations
                if glr_out is not None:
                    self.glr_temporal = [*glr, *iterations(temporal), *crop]
            glr = glr + (iterations() if glr_out is not None else [])
        glr = glr + crop
        self.glr = glr
        self._single = encoder + decoder + glr

    # -- construction helpers ------------------------------------------------------------
    def _track(self, obj, *attrs):
        for a in attrs:
            self._owned.append(getattr(obj, a))
        return obj

    def _blk(self, channels, h, w, lanes=16):
        buf = ops.alloc_blk(self.rt, channels, h, w, lanes)
        self._owned.append(buf)
        return buf

    def _pl(self, channels, h, w):
        buf = ops.alloc_pl(self.rt, channels, h, w)
        self._owned.append(buf)
        return buf

    def _host(self, shape, dtype=np.float32) -> ops.HostArray:
        host = ops.HostArray(self.rt, shape, dtype)
        self._owned.append(host.buffer)
        return host

    def _table(self, matrix):
        table = ops.ResampleTable(self.rt, matrix)
        return self._track(table, "index", "weight")

    def _upload(self, array):
        buf = self.rt.upload(np.ascontiguousarray(array, np.float32))
        self._owned.append(buf)
        return buf

    def _conv(self, name, a, b, out, pooled=None, a_lanes=16):
        """The launch of table conv `name` (giga_tof_cl.layers) from a (and the skip b)
        into out (and its pool into `pooled` for the convs the pool follows); a in blocks
        of a_lanes channels."""
        conv = self.convs[name]
        if (pooled is not None) != conv.pool:
            raise ValueError(f"conv {name}: pooled output given {pooled is not None}, "
                             f"the layer table says pool {conv.pool}")
        h, w = self.H >> conv.level, self.W >> conv.level
        return ops.conv3x3(self.rt, a, b, self.weights[name], out, conv.cin_a, conv.cin_b, h, w,
                           conv.lrelu, label=conv_label(conv), pooled=pooled,
                           store_full=conv.store_full, a_lanes=a_lanes)

    def _scratch(self, nbytes):
        """A zeroed scratch buffer of this network (kernels rewrite only its interior)."""
        buf = self.rt.alloc(nbytes, zero=True)
        self._owned.append(buf)
        return buf

    def _build_giga(self, t, e3, h3, w3):
        rt, up = self.rt, self._upload
        self.h8, self.w8 = h3, w3
        q = self._pl(64, h3, w3)
        ra, self.r = self._blk(18, h3, w3), self._blk(18, h3, w3)
        # a straight into mapped_graph's Pe table (no graph_tables a frame); k and W_c are
        # written into reference sets (_reference_set)
        # giga-tof-st's graph is giga-tof's (docs/MODEL.md §8)
        self.form = "giga-tof-paper" if self.architecture == "giga-tof-paper" else "giga-tof"
        self.pe = self._scratch(giga_ops.mapped_graph_scratch_nbytes(h3, w3)[0])
        self.lq = (up(giga_ops.project_weight(t["attn.q.weight"])), up(t["attn.q.bias"]), q)
        self.lk = (e3, up(giga_ops.project_weight(t["attn.k.weight"])), up(t["attn.k.bias"]))
        self.conf_w, self.conf_b = up(t["attn.conf.weight"]), up(t["attn.conf.bias"])
        self.ref_convs = [self._conv("ref_graph.0", e3, None, ra),
                          self._conv("ref_graph.1", ra, None, self.r)]
        # the set the next frame of any stream writes its own into (_stream_chain)
        self.spare = self._reference_set()
        self.q = q
        self.conf = self._pl(1, h3, w3)
        self.mapped = self._pl(18, h3, w3)
        # up8 of conf and mapped: the x step here, the y step inside the fusion (and
        # temporal) kernels (ops.fuse_release / fuse_paper / temporal_inputs rows=...), so
        # the 19 full-resolution planes are never written (ops.up_matrix: the composed
        # three up2 steps).
        W = self.W
        self.conf_rows, self.mapped_rows = self._pl(1, h3, W), self._pl(18, h3, W)
        up8_x = self._table(ops.up_matrix(w3, 8))
        self.up8_rows = (self._table(ops.up_matrix(h3, 8)), h3)
        self.upsample_graph = [ops.resample_x(rt, self.conf, self.conf_rows, up8_x, 1, h3, w3,
                                              then=(self.mapped, self.mapped_rows, 18))]

    def _fusion(self, k_ref, wc_ref) -> list:
        """Attention and mapped graph against a given reference (k, W_c), then up8."""
        rt, h3, w3, form = self.rt, self.h8, self.w8, self.form
        return [
            *giga_ops.attention(rt, self.q, None, k_ref, self.conf_w, self.conf_b,
                                self.pe, self.conf, h3, w3, self_loop=form == "giga-tof",
                                pe_table=True),
            *giga_ops.mapped_graph(rt, None, None, self.pe, wc_ref, self.mapped,
                                   h3, w3, form),
            *self.upsample_graph,
        ]

    def _reference_set(self) -> dict:
        """Buffers for what a frame hands to the next (k in attention's zero-bordered layout,
        W_c as mapped_graph's Qe table; giga-tof-st: the H/2 mean of the input) and the
        launches that write a frame's own into them: `encoder` (the network's, with
        giga-tof-st's motion_pool) and `reference` (k and W_c of its e3, and the frame's q
        with k). A frame writes
        into the network's spare set and reads its stream's; then the two swap (no copy):
        sets = streams + 1, as many buffers as a frame's own plus a slot per stream."""
        rt, h3, w3 = self.rt, self.h8, self.w8
        e3, lk_w, lk_b = self.lk
        k = self._scratch(giga_ops.attention_scratch_nbytes(h3, w3))
        wc = self._scratch(giga_ops.mapped_graph_scratch_nbytes(h3, w3)[1])
        # k = Lk e3 and (for the frame's own attention) q = Lq e3 in one launch
        ref = {"k": k, "wc": wc, "pooled": None, "encoder": self.encoder, "reference": [
            giga_ops.project(rt, e3, lk_w, lk_b, k, h3, w3, padded=True,
                             second=(*self.lq, False)), *self.ref_convs,
            giga_ops.reference_graph_softmax(rt, self.r, wc, h3, w3, qe_form=self.form)]}
        if self.temporal:
            ref["pooled"] = self._scratch(giga_ops.motion_pooled_nbytes(self.H, self.W))
            ref["encoder"] = self.encoder + [giga_ops.motion_pool(rt, self.x0, ref["pooled"],
                                                                  self.H, self.W)]
            # the frame's delivered (cropped) output, padded like the input (docs/MODEL.md
            # §8): the next frame's temporal term warps it
            ref["v"] = self._host((2, self.H, self.W))
        ref["own"] = ref["encoder"] + ref["reference"]      # run_pair's reference frame
        return ref

    def _tails(self, ref) -> dict:
        """giga-tof-st: the GLR launches that end a frame whose set is `ref`, by temporal
        term (False: a stream's first frame): without padding the GLR writes the output
        slot ref["v"] itself (no output buffer, no copy); else the crop's output is padded
        into it (pad_edge_pl), as the frame delivered it."""
        if "tails" not in ref:
            term, v = self.temporal_term, ref["v"].buffer
            if self.output is None:
                head, iterations = self._glr_head, self._iterations
                ref["tails"] = {False: [*head, *iterations(None, v)],
                                True: [*head, *iterations(term, v)]}
            else:
                save = ops.pad_edge_pl(self.rt, self.output, v, 2, self.h, self.w, self.H,
                                       self.W)
                ref["tails"] = {False: [*self.glr, save], True: [*self.glr_temporal, save]}
        return ref["tails"]

    def _stream(self, key):
        """Per-stream state: its reference set (the previous frame's k, W_c; giga-tof-st: its
        input's H/2 mean and its delivered output) and its chains."""
        s = self._streams.get(key)
        if s is None:
            s = self._streams[key] = {"primed": False, "slot": self._reference_set(),
                                      "chains": {}}
        return s

    def _stream_chain(self, s, own_reference: bool, temporal: bool) -> list:
        """A frame's launches: its own k and W_c (and H/2 mean, and output) into the spare
        set, the graph against its own (own_reference) or the stream's set, with or without
        the temporal term (which reads the stream's set's output); then the spare set
        becomes the stream's and the stream's the spare. Built once per combination (and
        pair of sets)."""
        write, slot = self.spare, s["slot"]
        read = write if own_reference else slot
        key = (own_reference, temporal, id(write), id(read))
        tails = self._tails(write) if self.temporal else None
        if self.temporal and self.output is None:
            self._result = write["v"]
        if key not in s["chains"]:
            glr = self.glr if tails is None else tails[False]
            if temporal:
                term = self.temporal_term
                g_rows, g_up, tg_first, bias = self.temporal_rows
                warp = [*giga_ops.region_motion(self.rt, write["pooled"], read["pooled"],
                                                self.region_costs, self.region_motion,
                                                self.H, self.W),
                        ops.temporal_inputs(self.rt, read["v"].buffer, self.conf_rows,
                                            self.region_motion,
                                            g_rows, bias, term.target, term.tau, self.H, self.W,
                                            tg_first, self.regions, giga_ops.REGION_CELL,
                                            rows=self.up8_rows, g_rows=g_up, bias_first=BIAS_FIRST)]
                # the graph fusion first, then the motion, the target and tau, then the
                # temporal GLR
                glr = [tails[True][0], *warp, *tails[True][1:]]
            s["chains"][key] = (write["own"] + self._fusion(read["k"], read["wc"])
                                + self.decoder + glr)
        s["slot"], self.spare = write, slot
        return s["chains"][key]

    # -- frames --------------------------------------------------------------------------
    def upload(self, iq: np.ndarray):
        """Enqueue the upload of a (2, h, w) frame without waiting; -> its event, to be held
        until the frame's download (pyopencl keeps the host array alive until the copy is
        done, and a dropped event waits for it)."""
        return self.rt.cl.enqueue_copy(self.rt.queue, self.input,
                                       np.ascontiguousarray(iq, np.float32), is_blocking=False)

    def _enqueue(self, launches, iq):
        """Upload iq, then enqueue `launches` behind it, bound as a frame's are (a list
        that lives as long as the network: BoundChains keeps one entry per list); -> the
        upload's event."""
        upload = self.upload(iq)
        self._bound.enqueue(launches)
        return upload

    def _download(self) -> np.ndarray:
        return self.rt.download(self._result.buffer, (2, self.h, self.w))

    # the streams' state, for a call refused after its frames ran (denoise_frames)
    def checks_values(self, frames: int) -> bool:
        """Whether a denoise_frames call of `frames` frames may check the input's values on
        the device, i.e. can be undone once it ran: with one frame, all it writes for the
        next lies in the spare reference set. With several, the second writes into the set
        the first read, which the first's stream would need back: there the host checks
        before anything is enqueued."""
        return frames == 1

    def stream_state(self, streams: int):
        """What denoise_frames changes on the host for `streams` streams (None: glrun)."""
        if not self.giga:
            return None
        for k in range(streams):
            self._stream(k)
        return self.spare, {k: (s["slot"], s["primed"]) for k, s in self._streams.items()}

    def restore_stream_state(self, state) -> None:
        """Undo the frames since stream_state: each stream reads what it read before."""
        if state is None:
            return
        self.spare, streams = state
        for k, (slot, primed) in streams.items():
            self._streams[k]["slot"], self._streams[k]["primed"] = slot, primed

    def denoise_frames(self, x: np.ndarray, out: np.ndarray) -> bool:
        """Frames x (F, 2, h, w) float32, C-contiguous, one a stream (k), results into out
        (the same shape), one wait at the end; -> whether an input value was out of range
        (NaN, Inf, |v| > MAX_NETWORK_IQ: the padding's check). Zero-copy (ops.HostArray):
        the first frame's input is written into the input buffer and the last result read
        from the output buffer in place (the queue is idle before and after); the frames
        between are queued copies, as everything is elsewhere. A returned result is `out`'s
        own memory, which no later frame touches."""
        f = x.shape[0]
        cl, q = self.rt.cl, self.rt.queue
        zero_copy = self.input_host.zero_copy
        self.bad.array[0] = 0
        events = [self.bad.to_device()]     # held: a dropped copy event waits for its copy
        for k in range(f):
            if k == 0 and zero_copy:
                np.copyto(self.input_host.array, x[0])
            else:
                events.append(self.upload(x[k]))
            last = self._bound.enqueue(self._chain(k))
            result = self._result       # giga-tof-st without padding: its set's output slot
            if k < f - 1 or not result.zero_copy:
                last = cl.enqueue_copy(q, out[k], result.buffer, is_blocking=False)
                events.append(last)
        flag = self.bad.from_device()
        (flag or last).wait()      # the queue is in order: every frame is done
        if result.zero_copy:
            np.copyto(out[f - 1], result.array[:, :self.h, :self.w])
        del events
        return bool(self.bad.array[0])

    def _chain(self, stream):
        """The launches of the next frame of `stream` (GIGA forms: marks it primed). The
        first frame of a stream is its own reference, without a temporal term."""
        if not self.giga:
            return self._single
        s = self._stream(stream)
        chain = self._stream_chain(s, not s["primed"], self.temporal and s["primed"])
        s["primed"] = True
        return chain

    def run(self, iq: np.ndarray, stream=0) -> np.ndarray:
        """Denoise one network-space (2, h, w) frame; GIGA forms continue stream `stream`."""
        upload = self._enqueue(self._chain(stream), iq)
        out = self._download()
        del upload          # done: the download waited behind it
        return out

    def enqueue_device(self, src, src_offset: int, dst, dst_offset: int, stream=0) -> None:
        """Enqueue one frame that is already on the device: network-space (2, h, w) at byte
        `src_offset` of buffer src, the result written at `dst_offset` of dst (may be src).
        Nothing waits: the caller downloads once after its whole chain."""
        q, cl, n = self.rt.queue, self.rt.cl, 2 * self.h * self.w * F32
        cl.enqueue_copy(q, self.input, src, byte_count=n, src_offset=src_offset)
        self._bound.enqueue(self._chain(stream))
        cl.enqueue_copy(q, dst, self._result.buffer, byte_count=n, dst_offset=dst_offset)

    def run_pair(self, iq: np.ndarray, iq_ref: np.ndarray | None,
                 ref_out: np.ndarray | None = None) -> np.ndarray:
        """Recompute: frame iq against reference iq_ref (None: its own) and, giga-tof-st,
        the previous delivered output ref_out (2, h, w) (None: no temporal term); no stream
        state kept. The reference's k and W_c are computed here from iq_ref itself."""
        if ref_out is not None and not self.temporal:
            raise InputError(f"a previous output is an input of giga-tof-st only, "
                             f"not of {self.architecture}")
        if ref_out is not None and iq_ref is None:     # as the torch reference refuses it
            raise InputError("a previous output needs its reference frame (iq_ref)")
        if not self.giga:
            return self.run(iq)
        s = self._stream("pair")
        uploads = []
        if iq_ref is not None:       # the reference frame's own, into the stream's set
            write = self.spare
            uploads.append(self._enqueue(write["own"], iq_ref))
            s["slot"], self.spare = write, s["slot"]
        if ref_out is not None:    # into that set's output slot, padded as a frame pads it
            slot = s["slot"]
            if "load_v" not in slot:
                slot["load_v"] = [ops.pad_edge_pl(self.rt, self.input, slot["v"].buffer, 2,
                                                  self.h, self.w, self.H, self.W)]
            uploads.append(self._enqueue(slot["load_v"], ref_out))
        uploads.append(self._enqueue(self._stream_chain(s, iq_ref is None, ref_out is not None),
                                     iq))
        out = self._download()
        del uploads
        return out

    def reset(self):
        for s in self._streams.values():
            s["primed"] = False

    def release(self):
        self.rt.queue.finish()
        for buf in self._owned:
            self.rt.free(buf)
        self._owned.clear()
        self._streams.clear()
        self._bound.clear()
