"""Build the ONE ONNX graph of docs/model-contract.md from an ``export_weights()`` dict.

The graph (standard ONNX operators only, opset 18):

    measurements [N, K] --Relu, *in_scale, log1p, -in_mean, /in_std--> x [N, K (+3 position/pos_scale_mm)]
    x --b gating subnets (Gemm, LeakyRelu, ..., Gemm, Sigmoid)--> g_j [N, 1]
      --Pr(a) by doubling: p <- Concat(p (1 - g_j), p g_j)--> Pr [N, n]
      --ArgMax (first maximum)--> expert [N] int64,  ReduceMax--> gate [N]
    Loop e = 0 .. n-1:                                   (top-1 routing, for every input)
        idx = Compress(row ids, expert == e)
        If |idx| > 0: z_e = decoder_e(Gather(x, idx)), the decoder's weights
                      Gather-ed from stacked [n, in, out] initializers;
                      append z_e and idx to two sequences
    z [N, D] = ScatterND(zeros, ConcatFromSequence(idx), ConcatFromSequence(z_e))
    z --latent transform (Gemm, LeakyRelu, ...)--> h; diffuse = h W_d + b_d,
      specular = expm1(h W_s + b_s)                      (the last layer split in two;
                                                          expm1(2a) = tanh(a) (e^a e^a + 1), a = y / 2)
      or, for a per-panel low-rank head (``specular_rank`` r > 0): f = h W_f + b_f, per panel
      p of R x C LEDs y_p = U_p^T V_p (MatMul of its [N, r, R] and [N, r, C] factor slices),
      y = Gather(Concat(y_p), led_cell), specular = expm1(y)

So each row runs exactly one decoder, chosen in the graph from that row's own
gating output: nothing is fixed at export time.  The shared latent transform runs
once on all rows.  LDAE (n = 1) has no gating: ``expert`` is 0 and ``gate`` 1.

An extra optional input ``specular_leds`` int64 [M] (default: empty = all LEDs)
restricts the specular output to those LEDs (columns of the last layer gathered
in the graph), so a caller that needs M << L LEDs pays M/L of the last layer.

The loop accumulates into sequences and scatters once after the loop; carrying an
[N, D] tensor through the loop was measured much slower (ONNX Runtime copies a
loop-carried tensor every iteration).  The If guard skips empty experts (cheap
small batches).

The graph is put together from public building blocks, each adding its nodes to a
:class:`GraphBuilder`: :func:`add_normalisation`, :func:`add_gating`,
:func:`add_decoder_bank`, :func:`add_latent_transform`, and below them
:func:`add_mlp` and :func:`add_specular`.  :func:`build_model` composes them into the
one graph; benchmarks/hostside.py composes them into the comparison variants
(host-side routing, all experts, a low-rank last layer).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 18
IR_VERSION = 9  # onnxruntime >= 1.16 reads it

INPUT_MEASUREMENTS = "measurements"
INPUT_POSITION = "position"
INPUT_SPECULAR_LEDS = "specular_leds"
OUTPUTS = ("diffuse", "specular", "expert", "gate")


class WeightsError(ValueError):
    """An ``export_weights()`` dict that does not follow docs/model-contract.md."""


# --------------------------------------------------------------------------- checks


def _layers(name, layers, n_in, n_out=None):
    if not isinstance(layers, (list, tuple)) or not layers:
        raise WeightsError(f"{name}: expected a non-empty list of (W, b) layers")
    out = []
    d = n_in
    for i, layer in enumerate(layers):
        if len(layer) != 2:
            raise WeightsError(f"{name}[{i}]: expected a (W, b) pair")
        W = np.asarray(layer[0], np.float32)
        b = np.asarray(layer[1], np.float32)
        if W.ndim != 2 or W.shape[0] != d or b.shape != (W.shape[1],):
            raise WeightsError(f"{name}[{i}]: W {W.shape} / b {b.shape} do not continue width {d}")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise WeightsError(f"{name}[{i}]: weights hold NaN or Inf")
        out.append((W, b))
        d = W.shape[1]
    if n_out is not None and d != n_out:
        raise WeightsError(f"{name}: output width {d}, expected {n_out}")
    return out


def check_weights(w: dict) -> dict:
    """Validate an ``export_weights()`` dict; returns a float32 copy (raises :class:`WeightsError`)."""
    need = ("n_patterns", "n_experts", "n_groups", "n_leds", "latent_dim", "leaky_slope", "use_position",
            "pos_scale_mm", "in_scale", "in_mean", "in_std", "gating", "decoders", "latent")
    missing = [k for k in need if k not in w]
    if missing:
        raise WeightsError(f"missing keys {missing}")
    K, n, G, L, D = (int(w[k]) for k in ("n_patterns", "n_experts", "n_groups", "n_leds", "latent_dim"))
    if n < 1 or n & (n - 1):
        raise WeightsError(f"n_experts must be a power of two >= 1, got {n}")
    b = n.bit_length() - 1
    out = {k: w[k] for k in need}
    out.update(n_patterns=K, n_experts=n, n_groups=G, n_leds=L, latent_dim=D,
               leaky_slope=float(w["leaky_slope"]), use_position=bool(w["use_position"]),
               pos_scale_mm=float(w["pos_scale_mm"]))
    for k in ("in_scale", "in_mean", "in_std"):
        v = np.asarray(w[k], np.float32)
        if v.shape != (K,) or not np.all(np.isfinite(v)):
            raise WeightsError(f"{k}: expected {K} finite values, got shape {v.shape}")
        out[k] = v
    if np.any(out["in_std"] <= 0):
        raise WeightsError("in_std must be > 0")
    if out["pos_scale_mm"] <= 0:
        raise WeightsError("pos_scale_mm must be > 0")
    n_in = K + (3 if out["use_position"] else 0)
    if len(w["gating"]) != b:
        raise WeightsError(f"{n} experts need {b} gating subnets, got {len(w['gating'])}")
    out["gating"] = [_layers(f"gating[{j}]", sub, n_in, 1) for j, sub in enumerate(w["gating"])]
    if len(w["decoders"]) != n:
        raise WeightsError(f"expected {n} decoders, got {len(w['decoders'])}")
    out["decoders"] = [_layers(f"decoders[{e}]", dec, n_in, D) for e, dec in enumerate(w["decoders"])]
    shapes = [[W.shape for W, _ in dec] for dec in out["decoders"]]
    if any(s != shapes[0] for s in shapes):
        raise WeightsError("decoders differ in shape (the bank is stored as stacked [n, in, out] tensors)")
    rank = int(w.get("specular_rank") or 0)
    if rank:
        shapes = [tuple(int(v) for v in sh) for sh in w["panel_shapes"]]
        if rank < 0 or not shapes or any(len(sh) != 2 or min(sh) < 1 for sh in shapes):
            raise WeightsError(f"specular_rank {rank} needs panel_shapes of (rows, cols) >= 1, got {shapes}")
        cells = np.asarray(w["led_cell"], np.int64)
        n_cells = sum(r * c for r, c in shapes)
        if cells.shape != (L,) or cells.min() < 0 or cells.max() >= n_cells or np.unique(cells).size != L:
            raise WeightsError(f"led_cell: expected {L} distinct cells in [0, {n_cells})")
        out.update(specular_rank=rank, panel_shapes=shapes, led_cell=cells)
        out["latent"] = _layers("latent", w["latent"], D, G + rank * sum(r + c for r, c in shapes))
    else:
        out["latent"] = _layers("latent", w["latent"], D, G + L)
    return out


# --------------------------------------------------------------------------- builder
# Each add_* function appends its nodes (and initializers) to a GraphBuilder and returns the
# names of the tensors it produced.


class GraphBuilder:
    """Accumulates nodes and initializers with unique names."""

    def __init__(self, prefix=""):
        self.nodes = []
        self.inits = []
        self.prefix = prefix
        self._n = 0

    def name(self, hint):
        self._n += 1
        return f"{self.prefix}{hint}_{self._n}"

    def const(self, name, value, dtype=None):
        arr = np.asarray(value, dtype=dtype)
        self.inits.append(numpy_helper.from_array(arr, name))
        return name

    def op(self, op_type, inputs, hint=None, n_out=1, **attrs):
        outs = [self.name(hint or op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=f"{outs[0]}.{op_type}", **attrs))
        return outs[0] if n_out == 1 else outs


def add_mlp(g: GraphBuilder, x, weight_names, slope):
    """Chain of Gemm (+ LeakyRelu on all but the last) over (W, b) initializer names."""
    for i, (W, b) in enumerate(weight_names):
        x = g.op("Gemm", [x, W, b], "gemm")
        if i < len(weight_names) - 1:
            x = g.op("LeakyRelu", [x], "act", alpha=slope)
    return x


def _log1p(g: GraphBuilder, v):
    """Accurate log1p for v >= 0: log(u) * v / (u - 1) with u = 1 + v, and v where u == 1."""
    one = g.const(g.name("one"), np.float32(1))
    u = g.op("Add", [v, one], "u")
    d = g.op("Sub", [u, one], "d")
    ratio = g.op("Mul", [g.op("Log", [u]), g.op("Div", [v, d])], "log1p_ratio")
    zero = g.const(g.name("zero"), np.float32(0))
    return g.op("Where", [g.op("Equal", [d, zero]), v, ratio], "log1p")


def _expm1_of_double(g: GraphBuilder, a):
    """expm1(2 a) = tanh(a) (exp(a)^2 + 1), accurate to ~5e-7 relative for every a (no cancellation).

    ``exp(y) - 1`` in float32 loses everything below 6e-8 absolute (a specular
    lumitexel peaking at 1e-4 device units would be 6e-4 off); this form costs two
    transcendental passes (Tanh, Exp) and three products over the (N, L) values.
    Overflows only for a > 44 (specular values > 1e38).
    """
    one = g.const(g.name("one"), np.float32(1))
    t = g.op("Tanh", [a], "specular_expm1_tanh")
    ea = g.op("Exp", [a], "specular_expm1_exp")
    u1 = g.op("Add", [g.op("Mul", [ea, ea], "specular_expm1_sq"), one], "specular_expm1_add")
    return g.op("Mul", [t, u1], "specular_expm1")


def add_specular(g: GraphBuilder, h, W, b):
    """expm1(h W + b): a Gemm with alpha = beta = 1/2 gives a = y / 2 exactly (power-of-two scaling)."""
    return _expm1_of_double(g, g.op("Gemm", [h, W, b], "specular_y", alpha=0.5, beta=0.5))


def add_gating(g: GraphBuilder, x, w, N1):
    """Returns (expert [N] int64, gate [N] float32)."""
    slope = w["leaky_slope"]
    n = w["n_experts"]
    if n == 1:
        expert = g.op("ConstantOfShape", [N1], "expert0",
                      value=numpy_helper.from_array(np.zeros(1, np.int64)))
        gate = g.op("ConstantOfShape", [N1], "gate1",
                    value=numpy_helper.from_array(np.ones(1, np.float32)))
        return expert, gate
    one = g.const("gating.one", np.float32(1))
    p = None
    for j, sub in enumerate(w["gating"]):
        names = [(g.const(f"gating.{j}.{i}.W", W), g.const(f"gating.{j}.{i}.b", b)) for i, (W, b) in enumerate(sub)]
        gj = g.op("Sigmoid", [add_mlp(g, x, names, slope)], f"g{j}")  # [N, 1]
        notg = g.op("Sub", [one, gj], f"not_g{j}")
        if p is None:
            p = g.op("Concat", [notg, gj], "pr", axis=1)
        else:  # index a = a_low + 2^j bit_j: the bit-j = 1 half comes second
            p = g.op("Concat", [g.op("Mul", [p, notg]), g.op("Mul", [p, gj])], "pr", axis=1)
    expert = g.op("ArgMax", [p], "expert", axis=1, keepdims=0, select_last_index=0)
    gate = g.op("ReduceMax", [p, g.const("gating.axes", np.array([1], np.int64))], "gate", keepdims=0)
    return expert, gate


def add_decoder_bank(g: GraphBuilder, x, expert, w, N1):
    """Top-1 routed decoders: latent [N, D]."""
    slope = w["leaky_slope"]
    n, D = w["n_experts"], w["latent_dim"]
    decs = w["decoders"]
    n_layers = len(decs[0])
    stacked = []
    for i in range(n_layers):
        Ws = np.stack([d[i][0] for d in decs])
        bs = np.stack([d[i][1] for d in decs])
        stacked.append((g.const(f"decoders.{i}.W", Ws), g.const(f"decoders.{i}.b", bs)))
    if n == 1:
        sq = [(g.op("Squeeze", [W, g.const(g.name("ax0"), np.array([0], np.int64))]),
               g.op("Squeeze", [b, g.const(g.name("ax0"), np.array([0], np.int64))])) for W, b in stacked]
        return add_mlp(g, x, sq, slope)

    zero_i = g.const("bank.zero", np.array(0, np.int64))
    one_i = g.const("bank.one", np.array(1, np.int64))
    N = g.op("Squeeze", [N1, g.const("bank.ax0", np.array([0], np.int64))], "N")
    row_ids = g.op("Range", [zero_i, N, one_i], "row_ids")

    # ---- the If(then) branch: run decoder e on its rows, append to the sequences
    it, cond_in, seq_z_in, seq_i_in = "loop.e", "loop.cond_in", "loop.seq_z_in", "loop.seq_i_in"
    t = GraphBuilder("then.")
    idx_then = "body.idx"
    h = t.op("Gather", [x, idx_then], "rows", axis=0)
    for i, (Wn, bn) in enumerate(stacked):
        W = t.op("Gather", [Wn, it], "W", axis=0)
        b = t.op("Gather", [bn, it], "b", axis=0)
        h = t.op("Gemm", [h, W, b], "gemm")
        if i < n_layers - 1:
            h = t.op("LeakyRelu", [h], "act", alpha=slope)
    seq_z_t = t.op("SequenceInsert", [seq_z_in, h], "seq_z")
    seq_i_t = t.op("SequenceInsert", [seq_i_in, idx_then], "seq_i")
    then_graph = helper.make_graph(
        t.nodes, "then_run_expert", [],
        [helper.make_tensor_sequence_value_info(seq_z_t, TensorProto.FLOAT, None),
         helper.make_tensor_sequence_value_info(seq_i_t, TensorProto.INT64, None)])
    e_ = GraphBuilder("else.")
    seq_z_e = e_.op("Identity", [seq_z_in], "seq_z")
    seq_i_e = e_.op("Identity", [seq_i_in], "seq_i")
    else_graph = helper.make_graph(
        e_.nodes, "else_skip_expert", [],
        [helper.make_tensor_sequence_value_info(seq_z_e, TensorProto.FLOAT, None),
         helper.make_tensor_sequence_value_info(seq_i_e, TensorProto.INT64, None)])

    # ---- the Loop body
    body = GraphBuilder("body.")
    mask = body.op("Equal", [expert, it], "mask")
    body.nodes.append(helper.make_node("Compress", [row_ids, mask], [idx_then], axis=0, name="body.compress"))
    count = body.op("Size", [idx_then], "count")
    has_rows = body.op("Greater", [count, zero_i], "has_rows")
    seq_z_out, seq_i_out = "loop.seq_z_out", "loop.seq_i_out"
    body.nodes.append(helper.make_node("If", [has_rows], [seq_z_out, seq_i_out], name="body.if_rows",
                                       then_branch=then_graph, else_branch=else_graph))
    cond_out = body.op("Identity", [cond_in], "cond_out")
    body_graph = helper.make_graph(
        body.nodes, "expert_loop_body",
        [helper.make_tensor_value_info(it, TensorProto.INT64, []),
         helper.make_tensor_value_info(cond_in, TensorProto.BOOL, []),
         helper.make_tensor_sequence_value_info(seq_z_in, TensorProto.FLOAT, None),
         helper.make_tensor_sequence_value_info(seq_i_in, TensorProto.INT64, None)],
        [helper.make_tensor_value_info(cond_out, TensorProto.BOOL, []),
         helper.make_tensor_sequence_value_info(seq_z_out, TensorProto.FLOAT, None),
         helper.make_tensor_sequence_value_info(seq_i_out, TensorProto.INT64, None)])

    trip = g.const("bank.n_experts", np.array(n, np.int64))
    true = g.const("bank.true", np.array(True))
    seq_z0 = g.op("SequenceEmpty", [], "seq_z0", dtype=TensorProto.FLOAT)
    seq_i0 = g.op("SequenceEmpty", [], "seq_i0", dtype=TensorProto.INT64)
    seq_z, seq_i = g.op("Loop", [trip, true, seq_z0, seq_i0], "bank", n_out=2, body=body_graph)
    z_rows = g.op("ConcatFromSequence", [seq_z], "z_rows", axis=0)  # [N, D], rows grouped by expert
    i_rows = g.op("ConcatFromSequence", [seq_i], "i_rows", axis=0)  # [N]
    i_rows = g.op("Unsqueeze", [i_rows, g.const("bank.ax1", np.array([1], np.int64))], "i_rows2")
    zshape = g.op("Concat", [N1, g.const("bank.D", np.array([D], np.int64))], "zshape", axis=0)
    zeros = g.op("ConstantOfShape", [zshape], "zeros", value=numpy_helper.from_array(np.zeros(1, np.float32)))
    return g.op("ScatterND", [zeros, i_rows, z_rows], "latent")


def add_latent_transform(g: GraphBuilder, z, w, specular_leds: bool):
    """(diffuse [N, G], specular [N, L or M])."""
    slope = w["leaky_slope"]
    G = w["n_groups"]
    layers = w["latent"]
    names = [(g.const(f"latent.{i}.W", W), g.const(f"latent.{i}.b", b)) for i, (W, b) in enumerate(layers[:-1])]
    h = z
    if names:  # hidden layers: each followed by LeakyRelu
        h = g.op("LeakyRelu", [add_mlp(g, z, names, slope)], "act", alpha=slope)
    i = len(layers) - 1
    W, b = layers[-1]
    Wd, bd = g.const(f"latent.{i}.W_diffuse", W[:, :G]), g.const(f"latent.{i}.b_diffuse", b[:G])
    Ws, bs = g.const(f"latent.{i}.W_specular", W[:, G:]), g.const(f"latent.{i}.b_specular", b[G:])
    diffuse = g.op("Gemm", [h, Wd, bd], "diffuse_y")
    if w.get("specular_rank"):
        return diffuse, _panel_specular(g, h, Ws, bs, w, specular_leds)
    if not specular_leds:
        return diffuse, add_specular(g, h, Ws, bs)
    # the listed LEDs' columns gathered before the product: only those are computed
    return diffuse, _if_all_leds(
        g, lambda t: add_specular(t, h, Ws, bs),
        lambda s: add_specular(s, h, s.op("Gather", [Ws, INPUT_SPECULAR_LEDS], "W_sub", axis=1),
                               s.op("Gather", [bs, INPUT_SPECULAR_LEDS], "b_sub", axis=0)))


def _if_all_leds(g: GraphBuilder, all_leds, some_leds):
    """``If(specular_leds is empty)``: the output ``all_leds(builder)`` builds, else ``some_leds(builder)``'s
    (each callable adds its nodes to the branch's own builder and returns its output's name)."""
    branches = {}
    for key, tag, build in (("then_branch", "all_leds", all_leds), ("else_branch", "some_leds", some_leds)):
        b = GraphBuilder(f"{tag}.")
        out = build(b)
        branches[key] = helper.make_graph(b.nodes, tag, [], [helper.make_tensor_value_info(out, TensorProto.FLOAT, None)],
                                          b.inits)
    empty = g.op("Equal", [g.op("Size", [INPUT_SPECULAR_LEDS]), g.const("leds.zero", np.array(0, np.int64))], "all")
    return g.op("If", [empty], "specular_sel", **branches)


def _panel_specular(g: GraphBuilder, h, Ws, bs, w, specular_leds: bool):
    """expm1 of the per-panel rank-r products (models.expand_panels), optionally at ``specular_leds`` only.

    The products cost r multiply-adds per LED, so all LEDs are formed and the listed ones gathered.
    """
    r = w["specular_rank"]
    f = g.op("Gemm", [h, Ws, bs], "factors")
    grids, o = [], 0
    for p, (R, C) in enumerate(w["panel_shapes"]):
        def part(tag, n, start):
            sl = g.op("Slice", [f, g.const(f"latent.panel{p}.{tag}_start", np.array([start], np.int64)),
                                g.const(f"latent.panel{p}.{tag}_end", np.array([start + r * n], np.int64)),
                                g.const(f"latent.panel{p}.{tag}_axis", np.array([1], np.int64))], f"panel{p}_{tag}")
            return g.op("Reshape", [sl, g.const(f"latent.panel{p}.{tag}_shape", np.array([-1, r, n], np.int64))],
                        f"panel{p}_{tag}3")
        u = g.op("Transpose", [part("u", R, o)], f"panel{p}_ut", perm=[0, 2, 1])
        v = part("v", C, o + r * R)
        o += r * (R + C)
        grid = g.op("MatMul", [u, v], f"panel{p}_grid")
        grids.append(g.op("Reshape", [grid, g.const(f"latent.panel{p}.flat", np.array([-1, R * C], np.int64))],
                          f"panel{p}_flat"))
    y = grids[0] if len(grids) == 1 else g.op("Concat", grids, "panels", axis=1)
    cells = w["led_cell"]
    if not np.array_equal(cells, np.arange(cells.size)):
        y = g.op("Gather", [y, g.const("latent.led_cell", cells)], "specular_cells", axis=1)
    if specular_leds:  # all LEDs, else the listed ones gathered
        y = _if_all_leds(g, lambda t: t.op("Identity", [y], "y_all"),
                         lambda s: s.op("Gather", [y, INPUT_SPECULAR_LEDS], "y_sub", axis=1))
    return _expm1_of_double(g, g.op("Mul", [y, g.const("latent.half", np.float32(0.5))], "specular_half"))


def add_normalisation(g: GraphBuilder, w):
    """Input normalisation of the contract (step 1): ``x`` and the row count ``N1`` [1]."""
    v = g.op("Mul", [g.op("Relu", [INPUT_MEASUREMENTS]), g.const("in_scale", w["in_scale"])], "scaled")
    x = g.op("Div", [g.op("Sub", [_log1p(g, v), g.const("in_mean", w["in_mean"])]), g.const("in_std", w["in_std"])],
             "x_meas")
    if w["use_position"]:
        pos = g.op("Div", [INPUT_POSITION, g.const("pos_scale_mm", np.float32(w["pos_scale_mm"]))], "x_pos")
        x = g.op("Concat", [x, pos], "x", axis=1)
    N1 = g.op("Slice", [g.op("Shape", [INPUT_MEASUREMENTS]), g.const("s0", np.array([0], np.int64)),
                        g.const("s1", np.array([1], np.int64))], "N1")
    return x, N1


def build_model(weights: dict, metadata: dict | None = None, specular_leds: bool = True,
                graph_name: str = "svbrdf_capture_net") -> onnx.ModelProto:
    """The single-graph model of docs/model-contract.md.

    Parameters
    ----------
    weights : dict
        ``export_weights()`` output (float32 numpy, BatchNorm folded).
    metadata : dict of str -> str, optional
        Written to ``metadata_props``.
    specular_leds : bool
        Add the optional input ``specular_leds`` (int64 [M], default empty = all LEDs).
    """
    w = check_weights(weights)
    K, G, L = w["n_patterns"], w["n_groups"], w["n_leds"]
    g = GraphBuilder()
    inputs = [helper.make_tensor_value_info(INPUT_MEASUREMENTS, TensorProto.FLOAT, ["N", K])]
    if w["use_position"]:
        inputs.append(helper.make_tensor_value_info(INPUT_POSITION, TensorProto.FLOAT, ["N", 3]))
    if specular_leds:
        inputs.append(helper.make_tensor_value_info(INPUT_SPECULAR_LEDS, TensorProto.INT64, ["M"]))
        g.const(INPUT_SPECULAR_LEDS, np.zeros(0, np.int64))  # the default: all LEDs

    # 1. normalisation
    x, N1 = add_normalisation(g, w)
    # 2. gating, 3. routed decoder bank, 4. latent transform
    expert, gate = add_gating(g, x, w, N1)
    z = add_decoder_bank(g, x, expert, w, N1)
    diffuse, specular = add_latent_transform(g, z, w, specular_leds)
    for src, dst in zip((diffuse, specular, expert, gate), OUTPUTS):
        g.nodes.append(helper.make_node("Identity", [src], [dst], name=f"out_{dst}"))
    outputs = [
        helper.make_tensor_value_info("diffuse", TensorProto.FLOAT, ["N", G]),
        helper.make_tensor_value_info("specular", TensorProto.FLOAT, ["N", "n_specular" if specular_leds else L]),
        helper.make_tensor_value_info("expert", TensorProto.INT64, ["N"]),
        helper.make_tensor_value_info("gate", TensorProto.FLOAT, ["N"]),
    ]
    graph = helper.make_graph(g.nodes, graph_name, inputs, outputs, g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="svbrdf-tool", doc_string=__doc__.splitlines()[0])
    model.ir_version = IR_VERSION
    for k, val in (metadata or {}).items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=str(k), value=str(val)))
    return model


def check_model(model: onnx.ModelProto) -> onnx.ModelProto:
    """``onnx.checker`` (full) and strict shape inference; returns the inferred model."""
    onnx.checker.check_model(model, full_check=True)
    return onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)


# --------------------------------------------------------------------------- inverse


def weights_from_model(model: onnx.ModelProto) -> dict:
    """Recover the ``export_weights()`` dict from a graph written by :func:`build_model`.

    Used by the host-side benchmark variants and to check a shipped model against the
    numpy reference without its training run.
    """
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    K = int(init["in_scale"].shape[0])
    use_position = any(i.name == INPUT_POSITION for i in model.graph.input)
    slope = None
    for node in model.graph.node:
        if node.op_type == "LeakyRelu":
            slope = float(helper.get_attribute_value(node.attribute[0]))
            break
    def chain(prefix):
        out, i = [], 0
        while f"{prefix}.{i}.W" in init:
            out.append((init[f"{prefix}.{i}.W"], init[f"{prefix}.{i}.b"]))
            i += 1
        return out
    gating = []
    while f"gating.{len(gating)}.0.W" in init:
        gating.append(chain(f"gating.{len(gating)}"))
    bank = chain("decoders")
    n = int(bank[0][0].shape[0])
    decoders = [[(W[e], b[e]) for W, b in bank] for e in range(n)]
    latent = chain("latent")
    last = len(latent)
    Wd, Ws = init[f"latent.{last}.W_diffuse"], init[f"latent.{last}.W_specular"]
    bd, bs = init[f"latent.{last}.b_diffuse"], init[f"latent.{last}.b_specular"]
    latent.append((np.concatenate([Wd, Ws], axis=1), np.concatenate([bd, bs])))
    meta = {p.key: p.value for p in model.metadata_props}
    panel = {}
    shapes = []
    while f"latent.panel{len(shapes)}.u_shape" in init:
        p = len(shapes)
        rank, R = (int(v) for v in init[f"latent.panel{p}.u_shape"][1:])
        shapes.append((R, int(init[f"latent.panel{p}.v_shape"][2])))
    n_leds = int(Ws.shape[1])
    if shapes:
        n_cells = sum(r * c for r, c in shapes)
        cells = init.get("latent.led_cell", np.arange(n_cells))
        panel = {"specular_rank": rank, "panel_shapes": shapes, "led_cell": np.asarray(cells, np.int64)}
        n_leds = int(panel["led_cell"].size)
    return {
        **panel,
        "n_patterns": K, "n_experts": n, "n_groups": int(Wd.shape[1]), "n_leds": n_leds,
        "latent_dim": int(bank[-1][0].shape[2]), "leaky_slope": slope if slope is not None else 0.2,
        "use_position": use_position,
        "pos_scale_mm": float(init["pos_scale_mm"]) if "pos_scale_mm" in init else float(meta.get("pos_scale_mm", 100.0)),
        "in_scale": init["in_scale"], "in_mean": init["in_mean"], "in_std": init["in_std"],
        "gating": gating, "decoders": decoders, "latent": latent,
    }
