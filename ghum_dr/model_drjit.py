"""GHUM / GHUML forward model in Dr.Jit: eqs. (1)-(3) of the paper.

    X~(beta)  = X-bar + S beta_b + E beta_f (+ D(theta))       rest shape, expression, PSD
    c         = C X~                                            joint centres (sparse C-bar)
    T_j       = T_p(j) [F_j R_j(theta_j) F_j^T | c_j - c_p(j)]   forward kinematics
    x_i       = sum_k w_ik T_jk [I | -c_jk] [x~_i; 1]           linear blend skinning

Shapes: ``theta`` (B, 121) radians, ``translation`` (B, 3) metres, ``beta_b`` (B, Kb),
``beta_f`` (B, Kf); outputs ``vertices`` (B, V, 3) and ``joints`` (B, 63, 3) in metres.
The artist model's shape and expression decoders are linear (PCA of a MakeHuman population
and of MakeHuman's face units) and it has no pose-space correctives; a trained model
(``ghum_dr.train``) adds VAE decoders (:class:`LatentMLP` in front of the linear bases) and
a :class:`PoseSpaceDeformation` as ``pose_correctives``, both evaluated inside the same
frozen kernels.

Speed: the whole forward is one frozen Dr.Jit function (replayed kernels, no re-tracing);
gradients flow through a :class:`drjit.CustomOp` whose backward is a second frozen
function, so the model composes with any Dr.Jit/Mitsuba loss. Gathers on AD paths use
``ReduceMode.Direct`` (see DRJIT_NOTES: ``Auto`` gave wrong gradients with 2 threads).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ghum_dr import backend  # libLLVM + variant before drjit
import drjit as dr

_ad = backend.array_namespace()
Array3f, Float, Matrix3f, Matrix4f, TensorXf, UInt32 = (
    _ad.Array3f, _ad.Float, _ad.Matrix3f, _ad.Matrix4f, _ad.TensorXf, _ad.UInt32)

from ghum_dr.kinematics import Skeleton

DIRECT = dr.ReduceMode.Direct
# Adjoints of gathers from tiny arrays read by every vertex (latents, joint transforms)
# are reductions onto a few addresses: per-thread copies avoid atomic contention.
LATENT = TRANSFORM = dr.ReduceMode.Expand
# ... but not in the tiny kernels of the learned layers (a few hundred lanes): plain atomics
# need no per-thread copies to clear and reduce, and compile fastest (measured, cold cache:
# GHUM-trained forward+backward 17 s with Direct, 29 s with Local).
SMALL = DIRECT
# From this batch size on, the rest shape is two GEMMs instead of per-vertex gathers
# (measured: gathers win at batch 1, where GEMM launches dominate; GEMMs win at 64).
GEMM_MIN_BATCH = 8
# numpy inputs of at most this many values are copied, not mapped (see _aligned_float).
LIST_COPY_MAX = 2048
# Model arrays a user may train (gradients flow to them when grad-enabled).
TRAINABLE = ("mean", "shape_basis", "expression_basis", "regressor_values", "skin_weights")
REGRESSOR_INPUTS = {"mean", "shape_basis", "expression_basis", "regressor_values"}


@dataclasses.dataclass
class Params:
    """Model inputs, batched. Fields are numpy arrays or Dr.Jit ``TensorXf``.

    theta: (B, n_dofs) joint angles, radians, in the skeleton table's order.
    translation: (B, 3) root translation, metres. beta_b: (B, Kb) body shape latent.
    beta_f: (B, Kf) facial expression latent.
    """

    theta: object
    translation: object
    beta_b: object
    beta_f: object

    @property
    def batch_size(self) -> int:
        return int(np.shape(self.theta)[0])

    def numpy(self) -> "Params":
        """A numpy copy (float64) of the parameters."""
        return Params(*(np.array(_to_numpy(getattr(self, f)), np.float64) for f in _FIELDS))

    def to_drjit(self, requires_grad: bool = False) -> "Params":
        """Dr.Jit ``TensorXf`` copies of the fields (grad-enabled when asked), for optimising."""
        fields = []
        for f in _FIELDS:
            value = np.asarray(_to_numpy(getattr(self, f)))
            fields.append(TensorXf(_aligned_float(value), value.shape))
        if requires_grad:
            for x in fields:
                dr.enable_grad(x)
        return Params(*fields)

    def save(self, path, model: str = "") -> str:
        """Write to ``.npz`` (the parameter format fit, synth and train share): the four
        fields, ``format`` = :data:`PARAMS_FORMAT` and the model name. Atomic."""
        from ghum_dr.io import atomic_path, commit, npz_bytes

        path, tmp = atomic_path(path)
        tmp.write_bytes(npz_bytes(self.file_arrays(model)))
        return commit(tmp, path)

    def file_arrays(self, model: str = "") -> dict:
        """The arrays of the ``.npz`` file :meth:`save` writes (byte-identical for equal
        params: fixed zip dates)."""
        p = self.numpy()
        return {"format": np.array(PARAMS_FORMAT), "model": np.array(model),
                **{k: getattr(p, k) for k in _FIELDS}}

    @classmethod
    def load(cls, path) -> "Params":
        """Read a file written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data.get("format", "")) != PARAMS_FORMAT:
                    raise ValueError
                return cls(*(np.array(data[k]) for k in _FIELDS))
        except (OSError, ValueError, KeyError, EOFError) as error:
            raise ValueError(f"{path} is not a ghum_dr parameter file ({PARAMS_FORMAT}).") from error


_FIELDS = ("theta", "translation", "beta_b", "beta_f")
PARAMS_FORMAT = "ghum_dr.params/1"


def _to_numpy(value):
    return value.numpy() if isinstance(value, TensorXf) else np.asarray(value)


@dataclasses.dataclass
class Output:
    """vertices (B, V, 3) and joints (B, J, 3) TensorXf in metres; faces (F, 3) numpy."""

    vertices: TensorXf
    joints: TensorXf
    faces: np.ndarray


def _axis_rotation(axis: int, angle: Float) -> Matrix3f:
    c, s = dr.cos(angle), dr.sin(angle)
    one, zero = Float(1.0), Float(0.0)
    if axis == 0:
        return Matrix3f(one, zero, zero, zero, c, -s, zero, s, c)
    if axis == 1:
        return Matrix3f(c, zero, s, zero, one, zero, -s, zero, c)
    return Matrix3f(c, -s, zero, s, c, zero, zero, zero, one)


@dataclasses.dataclass(frozen=True)
class _Structure:
    """Static (Python-side) structure baked into the frozen kernels."""

    n_vertices: int
    n_joints: int
    n_dofs: int
    n_shape: int
    n_expression: int
    n_face: int
    max_depth: int
    influences: int
    # Learned layers evaluated inside the kernels (trained models; empty for the artist):
    shape_layers: tuple = ()       # shape-decoder widths, e.g. (16, 128, 128, 16)
    expression_layers: tuple = ()  # expression-decoder widths
    psd_hidden: int = 0            # PSD hidden units H (0: no PSD inside the kernels)
    psd_rank: int = 0              # rank r of a factorised PSD output layer (0: not factorised)
    psd_groups: tuple = ()         # PSD group (index into PSD_GROUPS) of every joint
    psd_angles: tuple = ()         # theta index of every joint's x/y/z angle (n_dofs: not free)
    psd_chunks: tuple = ()         # joints of each PSD chunk (<= PSD_CHUNK joints of one group)
    learned_layout: tuple = ()     # (name, offset) of every small learned array in model["learned"]

    def learned(self, model: dict, name: str) -> "_Slice":
        """The learned array ``name`` inside the packed buffer ``model["learned"]``."""
        return _Slice(model["learned"], dict(self.learned_layout)[name])

    def layer_lanes(self, widths: tuple, l: int) -> int:
        """Lanes per batch row of decoder layer l's output: the latent width for the last
        layer, for the first the PSD pre-activations' (chunks x units) when they are wider,
        so that both share stage 0's kernel (one launch), else the layer's width."""
        if l == len(widths) - 2:
            return self.latent_width
        if l == 0 and self.psd_hidden:
            return max(widths[1], len(self.psd_chunks) * self.psd_hidden)
        return widths[l + 1]

    @property
    def psd_chunk_groups(self) -> tuple:
        """PSD group of every chunk."""
        return tuple(self.psd_groups[chunk[0]] for chunk in self.psd_chunks)

    @property
    def psd_latents(self) -> int:
        """Rows of the PSD output layer the kernels read: r, or H when not factorised."""
        return self.psd_rank or self.psd_hidden

    @property
    def latent_width(self) -> int:
        """Lanes per batch row of the front's last kernel: the decoders' outputs and the PSD
        projection are padded to one width W, so they share one kernel launch (0: none)."""
        outs = [w[-1] for w in (self.shape_layers, self.expression_layers) if w]
        return max(outs + ([self.psd_rank] if self.psd_rank else []), default=0)

    @property
    def shape_stride(self) -> int:
        """Row stride of the shape latents: W when decoded inside, else n_shape (beta_b)."""
        return self.latent_width if self.shape_layers else self.n_shape

    @property
    def expression_stride(self) -> int:
        return self.latent_width if self.expression_layers else self.n_expression

    @property
    def psd_stride(self) -> int:
        return self.latent_width if self.psd_rank else self.psd_hidden


@dataclasses.dataclass(frozen=True)
class _Slice:
    """One small learned array (a decoder layer's weights, the PSD's hidden layer) at
    ``offset`` in a packed buffer: the learned front's ~25 arrays are one frozen input, not
    25 (the replay traverses every input: measured ~0.6 us per array)."""

    buffer: Float
    offset: int

    def gather(self, index: UInt32, active=True) -> Float:
        return dr.gather(Float, self.buffer, index + self.offset, active, mode=DIRECT)


def forward_arrays(s: _Structure, batch: int, model: dict, theta, translation, beta_b, beta_f,
                   correctives=None, regress_from_vertices: bool = False):
    """The model on flat Dr.Jit arrays (see module docstring). Returns (vertices, joints)
    as flat Float arrays of sizes B*V*3 and B*J*3. ``model`` holds the model's arrays;
    ``correctives`` (flat B*V*3 or None) are pose-space offsets added to the rest shape.

    Three fused kernels: joint centres, forward kinematics (one thread per joint walks its
    ancestor chain), skinning (rest position, expression and LBS per vertex). The rest
    shape is never materialised, and no GEMM is launched: at batch 1 launches, not flops,
    dominate. Joint centres are linear in the latents, c = C X-bar + (C S) beta_b + (C E)
    beta_f, so they come from cached joint bases -- unless the regressor's inputs are being
    trained (``regress_from_vertices``), when they are regressed from the rest vertices.

    Trained models (``s.shape_layers`` / ``expression_layers`` / ``psd_hidden``) add a few
    tiny kernels in front (:func:`_learned_front`): the VAE decoders' hidden layers turn
    beta into the latents of the linear bases, and the PSD's hidden units become one more
    set of latents of the rest shape, with its output layer as their basis.
    """
    front = _learned_front(s, batch, model, theta, beta_b, beta_f)
    return _posed(s, batch, model, theta, translation, front.latents, front.psd, correctives,
                  regress_from_vertices)


@dataclasses.dataclass
class _Front:
    """What :func:`_learned_front` computes: the latents (beta_b', beta_f') of the linear
    bases (rows of ``s.shape_stride`` / ``s.expression_stride`` lanes), the PSD latents
    (rows of ``s.psd_stride``, or None), and the pre-activations the VJP reads:
    ``decoder_pre[prefix]`` one array per decoder layer (the last one padded like the
    latents), ``psd_pre`` the (B*C*H) hidden pre-activations of the C PSD chunks."""

    latents: tuple
    psd: Float | None
    decoder_pre: dict
    psd_pre: Float | None


def _front_state(s: _Structure, front: _Front) -> dict:
    """The arrays of ``front`` a frozen primal returns for its VJP: only those it computed
    (a frozen function must not return its inputs, here the latents of linear spaces)."""
    state = {"decoder_pre": front.decoder_pre}
    for key, latent, layers in zip(_DECODERS, front.latents, (s.shape_layers, s.expression_layers)):
        if layers:
            state[key] = latent
    if front.psd is not None:
        state["psd"], state["psd_pre"] = front.psd, front.psd_pre
    return state


def _front_from_state(state: dict, beta_b, beta_f) -> _Front:
    """The inverse of :func:`_front_state`, given the primal's beta inputs."""
    latents = (state.get("shape_decoder", beta_b), state.get("expression_decoder", beta_f))
    return _Front(latents, state.get("psd"), state["decoder_pre"], state.get("psd_pre"))


def _learned_front(s: _Structure, batch: int, model: dict, theta, beta_b, beta_f) -> _Front:
    """The learned layers in front of the linear model (pass-through for the artist).

    One kernel launch per stage: stage l evaluates layer l of both VAE decoders
    (:class:`LatentMLP`; equal widths share a kernel), stage 0 also the PSD's chunk
    pre-activations (B*C*H lanes: the decoders' first layer is padded to C*H lanes per row,
    see :meth:`_Structure.layer_lanes`), and the last stage the decoders' output layers and
    the PSD projection, padded to one width.
    """
    x = dict(zip(_DECODERS, (beta_b, beta_f)))
    pre = {prefix: [] for prefix in _DECODERS}
    widths = _decoder_widths(s)
    stages = max([len(w) - 1 for w in widths.values()] + [2 if s.psd_hidden else 0])
    psd_pre = psd = None
    for l in range(stages):
        pending = []
        for prefix, w in widths.items():
            if l < len(w) - 1:
                last = l == len(w) - 2
                z, x[prefix] = _dense_prelu(x[prefix], *(s.learned(model, f"{prefix}_{p}{l}") for p in "wba"),
                                            batch, w[l], w[l + 1], lanes=s.layer_lanes(w, l),
                                            in_lanes=s.layer_lanes(w, l - 1) if l else w[0])
                pre[prefix].append(z)
                if last:  # zero latents stay the mean body (GhumModel._fold_decoder_offsets)
                    o = dr.arange(UInt32, batch * s.latent_width) % s.latent_width
                    x[prefix] = x[prefix] - s.learned(model, f"{prefix}_offset").gather(o, o < w[-1])
                pending += [x[prefix], z]
        if s.psd_hidden and l == 0:
            psd_pre = _psd_preactivations(s, batch, model, theta)
            pending.append(psd_pre)
        if s.psd_hidden and l == stages - 1:
            psd = _psd_latents(s, batch, model, psd_pre)
            pending.append(psd)
        dr.eval(*pending)
    return _Front((x["shape_decoder"], x["expression_decoder"]), psd, pre, psd_pre)


def _posed(s: _Structure, batch: int, model: dict, theta, translation, latents, psd, correctives,
           regress_from_vertices: bool):
    """Joint centres, forward kinematics and skinning from the latents of the linear bases."""
    rest = _rest_by_gemm(s, batch, model, latents, psd) if batch >= GEMM_MIN_BATCH else None
    if regress_from_vertices:
        centres = _regress_joints(s, batch, model, latents)
    else:
        centres = _linear_joints(s, batch, model, latents)
    dr.eval(centres)  # read ~30 times per joint by the kinematics kernel
    transforms, joints = _forward_kinematics(s, batch, model, theta, translation, centres)
    return _skin(s, batch, model, latents, transforms, correctives, rest, psd), joints


def _uniform(lane: UInt32, value: int) -> UInt32:
    """``value`` in every lane, as an expression of a lane index: a gather at a literal
    index first reads that element back (one Memcpy per gather, replayed by frozen
    functions)."""
    return lane * 0 + value


def _dense(x: Float, weight: _Slice, batch: int, n_in: int, n_out: int, bias: _Slice | None = None,
           lanes: int | None = None, in_lanes: int | None = None) -> Float:
    """x W (+ b) on flat arrays: x (rows of ``in_lanes`` >= n_in, default n_in), W (n_in*n_out)
    row-major, b (n_out); one lane per output, the n_in products unrolled. ``lanes`` >= n_out
    pads every output row (extra lanes 0)."""
    lanes, in_lanes = lanes or n_out, in_lanes or n_in
    i = dr.arange(UInt32, batch * lanes)
    b, o = i // lanes, i % lanes
    valid = o < n_out
    value = Float(0.0) if bias is None else bias.gather(o, valid)
    for k in range(n_in):
        value = dr.fma(dr.gather(Float, x, b * in_lanes + k, mode=SMALL), weight.gather(k * n_out + o, valid), value)
    return value


def _dense_prelu(x: Float, weight: _Slice, bias: _Slice, slope: _Slice, batch: int, n_in: int,
                 n_out: int, lanes: int | None = None, in_lanes: int | None = None) -> tuple[Float, Float]:
    """One decoder layer: (z, PReLU(z)) with z = x W + b (see :func:`_dense`; slopes (n_out))."""
    z = _dense(x, weight, batch, n_in, n_out, bias, lanes, in_lanes)
    lanes = lanes or n_out
    o = dr.arange(UInt32, batch * lanes) % lanes
    return z, dr.maximum(z, 0) + slope.gather(o, o < n_out) * dr.minimum(z, 0)


def _dense_prelu_vjp(grad: Float, z: Float, weight: _Slice, slope: _Slice, batch: int, n_in: int,
                     n_out: int, lanes: int | None = None, grad_lanes: int | None = None) -> Float:
    """The input gradient (B*n_in) of :func:`_dense_prelu` from its output gradient (rows of
    ``grad_lanes`` >= n_out; z in rows of ``lanes``, as the primal padded it): W (PReLU'(z) *
    grad), one lane per input and the n_out products unrolled -- gathers only, where
    reverse-mode AD would scatter-add every product onto the few inputs."""
    lanes = lanes or n_out
    grad_lanes = grad_lanes or lanes
    i = dr.arange(UInt32, batch * n_in)
    b, k = i // n_in, i % n_in
    value = Float(0.0)
    for o in range(n_out):
        pre = dr.gather(Float, z, b * lanes + o, mode=DIRECT)
        g = dr.gather(Float, grad, b * grad_lanes + o, mode=DIRECT)
        g = dr.select(pre > 0, g, g * slope.gather(_uniform(k, o)))
        value = dr.fma(g, weight.gather(k * n_out + o), value)
    return value


_DECODERS = ("shape_decoder", "expression_decoder")


def _decoder_widths(s: _Structure) -> dict:
    return {"shape_decoder": s.shape_layers, "expression_decoder": s.expression_layers}


def _decoders_vjp(s: _Structure, batch: int, model: dict, pre: dict, grads: tuple) -> tuple:
    """(beta_b, beta_f) gradients from the gradients of the decoded latents, layer by layer
    backwards (:func:`_dense_prelu_vjp`); linear spaces pass through."""
    g = dict(zip(_DECODERS, grads))
    widths = _decoder_widths(s)
    for l in reversed(range(max(len(w) for w in widths.values()) - 1)):
        for prefix, w in widths.items():
            if l < len(w) - 1 and g[prefix] is not None:
                last = l == len(w) - 2  # the posing stage's gradient has the latents' rows
                g[prefix] = _dense_prelu_vjp(g[prefix], pre[prefix][l], s.learned(model, f"{prefix}_w{l}"),
                                             s.learned(model, f"{prefix}_a{l}"), batch, w[l], w[l + 1],
                                             s.layer_lanes(w, l), s.latent_width if last else w[l + 1])
        dr.eval(*(v for v in g.values() if v is not None))
    return g["shape_decoder"], g["expression_decoder"]


def _rotation_features(theta: Float, dof_index: UInt32, batch: int, n_joints: int, n_dofs: int) -> Float:
    """PSD pose feature (B*9J): local rotation Rx Ry Rz of every joint minus I, row-major 3x3
    (one lane per entry: each lane computes its joint's rotation and keeps one entry)."""
    i = dr.arange(UInt32, batch * n_joints * 9)
    row, e = i // 9, i % 9
    b, j = row // n_joints, row % n_joints
    rotation = dr.identity(Matrix3f)
    for axis in range(3):
        dof = dr.gather(UInt32, dof_index, j * 3 + axis)
        angle = dr.gather(Float, theta, b * n_dofs + dof, dof < n_dofs, mode=DIRECT)
        rotation = rotation @ _axis_rotation(axis, angle)
    value = Float(0.0)
    for k in range(9):
        value = dr.select(e == k, rotation[k // 3][k % 3] - (1.0 if k % 4 == 0 else 0.0), value)
    return value


def _pick(lane_chunk: UInt32, values: list) -> UInt32:
    """``values[c]`` in the lanes of chunk c: the chunks' static tables as a select chain."""
    out = _uniform(lane_chunk, values[0])
    for c, value in enumerate(values[1:], 1):
        if value != values[0]:
            out = dr.select(lane_chunk == c, value, out)
    return out


def _psd_preactivations(s: _Structure, batch: int, model: dict, theta: Float) -> Float:
    """(B*C*H) partial pre-activations of :class:`PoseSpaceDeformation`'s hidden units, one
    per (row, chunk, unit): pre[b, c, k] = sum over chunk c's joints of feature . W[:, k]
    (+ bias_k in a group's first chunk); a group's pre-activation is the sum of its chunks.
    Chunks of at most ``PSD_CHUNK`` joints of one group balance the lanes' work: each lane
    computes only its chunk's rotation features (joint and angle indices picked from static
    tables), not the whole skeleton's."""
    n, chunks = s.psd_hidden, s.psd_chunks
    i = dr.arange(UInt32, batch * len(chunks) * n)
    b, c, k = i // (len(chunks) * n), (i // n) % len(chunks), i % n
    weights = s.learned(model, "psd_hidden_weight")
    group_first = [s.psd_chunk_groups.index(g) == ci for ci, g in enumerate(s.psd_chunk_groups)]
    value = dr.select(_pick(c, [int(f) for f in group_first]) == 1,
                      s.learned(model, "psd_hidden_bias").gather(k), 0.0)
    for m in range(max(len(chunk) for chunk in chunks)):
        joints = [chunk[m] if m < len(chunk) else s.n_joints for chunk in chunks]
        rotation = dr.identity(Matrix3f)
        for axis in range(3):
            dofs = [s.psd_angles[3 * j + axis] if j < s.n_joints else s.n_dofs for j in joints]
            if min(dofs) < s.n_dofs:
                dof = _pick(c, dofs)
                angle = dr.gather(Float, theta, b * s.n_dofs + dof, dof < s.n_dofs, mode=DIRECT)
                rotation = rotation @ _axis_rotation(axis, angle)
        joint = _pick(c, joints)
        for e in range(9):
            feature = rotation[e // 3][e % 3] - (1.0 if e % 4 == 0 else 0.0)
            value = dr.fma(feature, weights.gather((9 * joint + e) * n + k, joint < s.n_joints), value)
    return value


def _psd_group_preactivation(s: _Structure, pre: Float, b: UInt32, g: int, k) -> Float:
    """Group g's pre-activation of hidden unit k in batch rows b: the sum of its chunks."""
    n, n_chunks = s.psd_hidden, len(s.psd_chunks)
    value = Float(0.0)
    for c, group in enumerate(s.psd_chunk_groups):
        if group == g:
            value += dr.gather(Float, pre, (b * n_chunks + c) * n + k, mode=SMALL)
    return value


def _psd_hidden(s: _Structure, model: dict, pre: Float, b: UInt32, k) -> Float:
    """Hidden unit k of batch row b: sum_g ReLU(pre[b, g, k]) - 4 ReLU(bias_k), the rest
    response subtracted so that D(0) = 0."""
    n_groups = len(PSD_GROUPS)
    value = -n_groups * dr.maximum(s.learned(model, "psd_hidden_bias").gather(k), 0)
    for g in range(n_groups):
        value += dr.maximum(_psd_group_preactivation(s, pre, b, g, k), 0)
    return value


def _psd_latents(s: _Structure, batch: int, model: dict, pre: Float) -> Float:
    """The PSD output layer's latents from the chunks' pre-activations: the hidden units times
    the projection (H, r) when factorised (rows of ``s.psd_stride`` lanes, padded to the
    decoders' output width), else the (B*H) hidden units themselves."""
    n = s.psd_hidden
    i = dr.arange(UInt32, batch * s.psd_stride)
    b, o = i // s.psd_stride, i % s.psd_stride
    if not s.psd_rank:
        return _psd_hidden(s, model, pre, b, o)
    valid = o < s.psd_rank
    projection = s.learned(model, "psd_projection")
    value = Float(0.0)
    for k in range(n):
        value = dr.fma(_psd_hidden(s, model, pre, b, _uniform(o, k)),
                       projection.gather(k * s.psd_rank + o, valid), value)
    return value


def _axis_rotation_derivative(axis: int, angle: Float) -> Matrix3f:
    """d/d(angle) of :func:`_axis_rotation`."""
    c, s = dr.cos(angle), dr.sin(angle)
    zero = Float(0.0)
    if axis == 0:
        return Matrix3f(zero, zero, zero, zero, -s, -c, zero, c, -s)
    if axis == 1:
        return Matrix3f(-s, zero, c, zero, zero, zero, -c, zero, -s)
    return Matrix3f(-s, -c, zero, c, -s, zero, zero, zero, zero)


def _psd_vjp(s: _Structure, batch: int, model: dict, theta: Float, pre: Float, grad: Float) -> Float:
    """The theta gradient (B*n_dofs) of the PSD latents from their gradient (rows of
    ``s.psd_stride``): one lane per (row, angle) takes the hidden units' gradient (projection
    transposed, ReLU mask of its joint's group), the 9 features' gradient (its joint's rows
    of the hidden layer) and the rotation's derivative -- gathers only, no atomics."""
    n, rank = s.psd_hidden, s.psd_rank
    i = dr.arange(UInt32, batch * s.n_dofs)
    b, d = i // s.n_dofs, i % s.n_dofs
    slot = dr.gather(UInt32, model["dof_slot"], d)
    j, own_axis = slot // 3, slot % 3
    group = dr.gather(UInt32, model["psd_joint_group"], j)
    projection = s.learned(model, "psd_projection") if rank else None
    weights = s.learned(model, "psd_hidden_weight")
    unit = []
    for k in range(n):
        if rank:
            g = Float(0.0)
            for r in range(rank):
                g = dr.fma(dr.gather(Float, grad, b * s.psd_stride + r, mode=DIRECT),
                           projection.gather(_uniform(d, k * rank + r)), g)
        else:
            g = dr.gather(Float, grad, b * s.psd_stride + k, mode=DIRECT)
        mine = Float(0.0)
        for c, chunk_group in enumerate(s.psd_chunk_groups):
            mine += dr.gather(Float, pre, (b * len(s.psd_chunks) + c) * n + k, group == chunk_group, mode=DIRECT)
        unit.append(dr.select(mine > 0, g, 0.0))
    angles = []
    for axis in range(3):
        dof = dr.gather(UInt32, model["dof_index"], j * 3 + axis)
        angles.append(dr.gather(Float, theta, b * s.n_dofs + dof, dof < s.n_dofs, mode=DIRECT))
    rotations = [_axis_rotation(axis, a) for axis, a in enumerate(angles)]
    derivative = dr.zeros(Matrix3f)
    for axis in range(3):
        factors = list(rotations)
        factors[axis] = _axis_rotation_derivative(axis, angles[axis])
        derivative = dr.select(own_axis == axis, factors[0] @ factors[1] @ factors[2], derivative)
    value = Float(0.0)
    for e in range(9):
        feature_grad = Float(0.0)
        for k in range(n):
            feature_grad = dr.fma(unit[k], weights.gather((9 * j + e) * n + k), feature_grad)
        value = dr.fma(feature_grad, derivative[e // 3][e % 3], value)
    return value


def _rows(flat: Float, batch: int, stride: int, width: int) -> TensorXf:
    """(batch, width) TensorXf of the first ``width`` lanes of every ``stride``-lane row."""
    rows = TensorXf(flat, (batch, stride))
    return rows if stride == width else rows[:, :width]


def _rest_by_gemm(s: _Structure, batch: int, model: dict, latents, psd=None):
    """Large batches: the rest shape (B*3V) and face offsets (B*3Vf) as two GEMMs (three
    with the PSD's latents (B*r) times its output layer (r, 3V))."""
    beta_b, beta_f = latents
    shape = dr.matmul(_rows(beta_b, batch, s.shape_stride, s.n_shape),
                      TensorXf(model["shape_basis"], (s.n_shape, 3 * s.n_vertices)))
    face = dr.matmul(_rows(beta_f, batch, s.expression_stride, s.n_expression),
                     TensorXf(model["expression_basis"], (s.n_expression, 3 * s.n_face)))
    rest = shape + TensorXf(model["mean"], (1, 3 * s.n_vertices))
    if psd is not None:
        rest = rest + dr.matmul(_rows(psd, batch, s.psd_stride, s.psd_latents),
                                TensorXf(model["psd_output"], (s.psd_latents, 3 * s.n_vertices)))
    dr.eval(rest, face)
    return rest.array, face.array


def _rest_points(s: _Structure, model: dict, latents, b: UInt32, v: UInt32, psd=None) -> Array3f:
    """Rest positions X-bar + S beta_b + E beta_f (+ PSD) of vertices ``v`` in batch rows ``b``.

    Bases are row-major: shape_basis[k * 3V + 3v + c], expression_basis[k * 3Vf + 3f + c]
    over the face region (``expression_slot[v]`` = f, or Vf outside it), so neighbouring
    SIMD lanes (vertices) read neighbouring memory. ``psd`` (B*r PSD latents, or None)
    with its output layer psd_output[k * 3V + 3v + c], read like the shape basis.
    """
    beta_b, beta_f = latents
    slot = dr.gather(UInt32, model["expression_slot"], v)
    in_face = slot < s.n_face
    coords = []
    for c in range(3):
        i = 3 * v + c
        value = dr.gather(Float, model["mean"], i, mode=DIRECT)
        for k in range(s.n_shape):
            value = dr.fma(dr.gather(Float, beta_b, b * s.shape_stride + k, mode=LATENT),
                           dr.gather(Float, model["shape_basis"], k * 3 * s.n_vertices + i, mode=DIRECT), value)
        for k in range(s.n_expression):
            value = dr.fma(dr.gather(Float, beta_f, b * s.expression_stride + k, in_face, mode=LATENT),
                           dr.gather(Float, model["expression_basis"], k * 3 * s.n_face + 3 * slot + c,
                                     in_face, mode=DIRECT), value)
        for k in range(s.psd_latents if psd is not None else 0):
            value = dr.fma(dr.gather(Float, psd, b * s.psd_stride + k, mode=LATENT),
                           dr.gather(Float, model["psd_output"], k * 3 * s.n_vertices + i, mode=DIRECT), value)
        coords.append(value)
    return Array3f(*coords)


def _linear_joints(s: _Structure, batch: int, model: dict, latents) -> Float:
    """Joint centres (flat B*J*3) from the cached joint bases (see :meth:`GhumModel._joint_bases`)."""
    beta_b, beta_f = latents
    width = 3 * s.n_joints
    i = dr.arange(UInt32, batch * width)
    b, r = i // width, i % width
    value = dr.gather(Float, model["joint_mean"], r)
    for k in range(s.n_shape):
        value = dr.fma(dr.gather(Float, beta_b, b * s.shape_stride + k, mode=LATENT),
                       dr.gather(Float, model["joint_shape"], k * width + r), value)
    for k in range(s.n_expression):
        value = dr.fma(dr.gather(Float, beta_f, b * s.expression_stride + k, mode=LATENT),
                       dr.gather(Float, model["joint_expression"], k * width + r), value)
    return value


def _regress_joints(s: _Structure, batch: int, model: dict, latents) -> Float:
    """Joint centres C X~ (flat B*J*3) from the regressor's vertices only."""
    rows, cols, values = model["regressor_rows"], model["regressor_cols"], model["regressor_values"]
    nnz = dr.width(rows)
    i = dr.arange(UInt32, batch * nnz)
    b, k = i // nnz, i % nnz
    weight = dr.gather(Float, values, k, mode=DIRECT)
    point = _rest_points(s, model, latents, b, dr.gather(UInt32, cols, k)) * weight
    centres = dr.zeros(Float, batch * s.n_joints * 3)
    target = b * s.n_joints + dr.gather(UInt32, rows, k)
    for axis in range(3):
        dr.scatter_reduce(dr.ReduceOp.Add, centres, point[axis], target * 3 + axis)
    return centres


def _local_affine(s: _Structure, model: dict, theta, translation, centres, b, j) -> Matrix4f:
    """A_j = [F_j Rx Ry Rz F_j^T | c_j - c_p(j)] (root: [.. | c_0 + translation])."""
    angles = []
    for axis in range(3):
        dof = dr.gather(UInt32, model["dof_index"], j * 3 + axis)
        angles.append(dr.gather(Float, theta, b * s.n_dofs + dof, dof < s.n_dofs, mode=DIRECT))
    local = _axis_rotation(0, angles[0]) @ _axis_rotation(1, angles[1]) @ _axis_rotation(2, angles[2])
    frame = dr.gather(Matrix3f, model["frames"], j)
    local = frame @ local @ _transpose(frame)
    parent = dr.gather(UInt32, model["parents"], j)
    c = dr.gather(Array3f, centres, b * s.n_joints + j, mode=DIRECT)
    c_parent = dr.gather(Array3f, centres, b * s.n_joints + parent, mode=DIRECT)
    offset = dr.select(parent == j, c + dr.gather(Array3f, translation, b, mode=DIRECT), c - c_parent)
    return _affine(local, offset)


def _forward_kinematics(s: _Structure, batch: int, model: dict, theta, translation, centres):
    """Skinning transforms T_j [I | -c_j] (Matrix4f of width B*J) and posed joints (flat B*J*3).

    One thread per (batch row, joint) multiplies the local affines of its ancestors,
    recomputing them from theta (at most depth+1 of them): the whole skeleton is one
    kernel of width B*J, with no dependency between joints to serialise on.
    """
    n = s.n_joints
    i = dr.arange(UInt32, batch * n)
    b, j = i // n, i % n
    world = dr.identity(Matrix4f)
    for k in range(s.max_depth + 1):
        ancestor = dr.gather(UInt32, model["ancestors"], k * n + j)
        valid = ancestor < n
        step = _local_affine(s, model, theta, translation, centres, b, dr.select(valid, ancestor, 0))
        world = dr.select(valid, step @ world, world)
    position = Array3f(world[0][3], world[1][3], world[2][3])
    c = dr.gather(Array3f, centres, i, mode=DIRECT)
    transforms = world @ _affine(dr.identity(Matrix3f), -c)
    joints = dr.ravel(position)
    dr.eval(transforms, joints)  # one kernel (the ravel's scatter included); skinning gathers from it
    return transforms, joints


def _transpose(m: Matrix3f) -> Matrix3f:
    return Matrix3f(*(m[c][r] for r in range(3) for c in range(3)))


def _affine(rotation: Matrix3f, offset: Array3f) -> Matrix4f:
    zero, one = Float(0.0), Float(1.0)
    return Matrix4f(rotation[0][0], rotation[0][1], rotation[0][2], offset[0],
                    rotation[1][0], rotation[1][1], rotation[1][2], offset[1],
                    rotation[2][0], rotation[2][1], rotation[2][2], offset[2],
                    zero, zero, zero, one)


def _skin(s: _Structure, batch: int, model: dict, latents, transforms: Matrix4f, correctives,
          rest=None, psd=None) -> Float:
    """x_i = sum_k w_ik G_jk [x~_i; 1] for every (batch row, vertex): flat (B*V*3)."""
    i = dr.arange(UInt32, batch * s.n_vertices)
    b, v = i // s.n_vertices, i % s.n_vertices
    blended = [Float(0.0) for _ in range(12)]
    for k in range(s.influences):
        joint = dr.gather(UInt32, model["skin_joints"], v * s.influences + k)
        weight = dr.gather(Float, model["skin_weights"], v * s.influences + k, mode=DIRECT)
        g = dr.gather(Matrix4f, transforms, b * s.n_joints + joint, mode=TRANSFORM)
        for e in range(12):
            blended[e] = dr.fma(weight, g[e // 4][e % 4], blended[e])
    if rest is None:
        x = _rest_points(s, model, latents, b, v, psd)
    else:
        shape, face = rest
        slot = dr.gather(UInt32, model["expression_slot"], v)
        x = (dr.gather(Array3f, shape, i, mode=DIRECT)
             + dr.gather(Array3f, face, b * s.n_face + slot, slot < s.n_face, mode=DIRECT))
    if correctives is not None:
        x = x + dr.gather(Array3f, correctives, i, mode=DIRECT)
    out = Array3f(*(blended[4 * r] * x[0] + blended[4 * r + 1] * x[1] + blended[4 * r + 2] * x[2]
                    + blended[4 * r + 3] for r in range(3)))
    return dr.ravel(out)


class _Hidden:
    """Python constants a frozen function's code reads, kept out of its input traversal.

    ``dr.freeze`` traverses the globals and closure variables its function names on every
    call; a dataclass is traversed field by field, so the trained model's structure (PSD
    tables, ~400 ints) cost ~0.2 ms per call (measured: a captured tuple of 400 ints
    0.49 ms, a plain object holding it 6 us). Safe because what a runner hides never
    changes: structure and batch are its cache key, a VJP's flags the key of its copy."""

    def __init__(self, **values):
        self.__dict__.update(values)


class _Runner:
    """Frozen primal and VJP functions for one model structure and batch size."""

    def __init__(self, structure: _Structure, batch: int):
        hidden = _Hidden(structure=structure, batch=batch)

        def primal(model, theta, translation, beta_b, beta_f, correctives=None, regress_from_vertices=False):
            """(vertices, joints, front): the learned front's arrays are kept for the VJP."""
            structure, batch = hidden.structure, hidden.batch
            front = _learned_front(structure, batch, model, theta, beta_b, beta_f)
            vertices, joints = _posed(structure, batch, model, theta, translation, front.latents, front.psd,
                                      correctives, regress_from_vertices)
            return vertices, joints, _front_state(structure, front)

        def primal_unfrozen(model, theta, translation, beta_b, beta_f, correctives=None, regress_from_vertices=False):
            return forward_arrays(structure, batch, model, theta, translation, beta_b, beta_f,
                                  correctives, regress_from_vertices)

        def vjp(model, inputs, front, grad_vertices, grad_joints, flags):
            """Reverse mode through the posing stage; the learned front (the primal's, not
            recomputed) is transposed by hand (:func:`_decoders_vjp`, :func:`_psd_vjp`)."""
            structure, batch = hidden.structure, hidden.batch
            model_flags, input_flags = flags  # fixed per frozen copy (see _vjp_for)
            model = dict(model)
            for key in model_flags:
                model[key] = Float(model[key])
                dr.enable_grad(model[key])
            theta, translation, beta_b, beta_f, *correctives = [Float(x) for x in inputs]
            front = _front_from_state(front, beta_b, beta_f)
            latents = tuple(Float(x) for x in front.latents)  # leaves of the posing stage
            leaves = [theta, translation, *latents, *correctives]
            for x, on in zip(leaves, input_flags):
                if on:
                    dr.enable_grad(x)
            psd = None if front.psd is None else Float(front.psd)
            if psd is not None and input_flags[0]:
                dr.enable_grad(psd)
            vertices, joints = _posed(structure, batch, model, theta, translation, latents, psd,
                                      correctives[0] if correctives else None,
                                      bool(set(model_flags) & REGRESSOR_INPUTS))
            dr.set_grad(vertices, grad_vertices)
            dr.set_grad(joints, grad_joints)
            dr.enqueue(dr.ADMode.Backward, vertices, joints)
            dr.traverse(dr.ADMode.Backward)
            grads = [dr.grad(x) if on else None for x, on in zip(leaves, input_flags)]
            grads[2:4] = _decoders_vjp(structure, batch, model, front.decoder_pre, tuple(grads[2:4]))
            if psd is not None and input_flags[0]:
                grads[0] = grads[0] + _psd_vjp(structure, batch, model, Float(inputs[0]), front.psd_pre, dr.grad(psd))
            return ([dr.grad(model[k]) for k in model_flags], [g for g in grads if g is not None])

        self.primal = dr.freeze(primal)
        self._vjp_source = vjp
        self._vjps = {}
        self.primal_unfrozen = primal_unfrozen

    def vjp(self, model, inputs, front, grad_vertices, grad_joints, flags):
        """The frozen VJP for this combination of gradient flags. One frozen function per
        combination: a frozen function replayed with other Python-side flags would return
        the recorded (wrong) set of gradients."""
        if flags not in self._vjps:
            hidden = _Hidden(source=self._vjp_source, flags=flags)
            self._vjps[flags] = dr.freeze(lambda m, i, f, gv, gj: hidden.source(m, i, f, gv, gj, hidden.flags))
        return self._vjps[flags](model, inputs, front, grad_vertices, grad_joints)


class _ForwardOp(dr.CustomOp):
    """The frozen forward as a Dr.Jit custom op whose backward replays a frozen VJP."""

    def eval(self, mean, shape_basis, expression_basis, regressor_values, skin_weights,
             static: dict, inputs: list, runner: _Runner, flags: tuple):
        self.model = {"mean": mean, "shape_basis": shape_basis, "expression_basis": expression_basis,
                      "regressor_values": regressor_values, "skin_weights": skin_weights, **static}
        self.inputs = list(inputs)
        self.model_flags, self.input_flags = flags  # dr.custom detaches before eval
        self.runner = runner
        vertices, joints, self.front = runner.primal(
            self.model, *self.inputs, regress_from_vertices=bool(set(self.model_flags) & REGRESSOR_INPUTS))
        return vertices, joints

    def backward(self):
        grad_vertices, grad_joints = self.grad_out()
        model_grads, input_grads = self.runner.vjp(
            self.model, self.inputs, self.front, grad_vertices, grad_joints, (self.model_flags, self.input_flags))
        for key, grad in zip(self.model_flags, model_grads):
            self.set_grad_in(key, grad)
        grads = iter(input_grads)
        self.set_grad_in("inputs", [next(grads) if on else dr.zeros(Float, dr.width(x))
                                    for on, x in zip(self.input_flags, self.inputs)])

    def name(self):
        return "GhumForward"


def _prelu(x: TensorXf, slope: TensorXf) -> TensorXf:
    return dr.maximum(x, 0) + slope * dr.minimum(x, 0)


class LatentMLP:
    """The nonlinear part of a VAE decoder: h = g(beta), TensorXf (B, L) -> (B, L).

    Layers ``x <- PReLU(x W_l + b_l)`` (weights (n_in, n_out), biases and PReLU slopes
    (1, n_out), all TensorXf). The decoder's last, linear layer is the model's basis, so
    the rest shape is ``mean + basis^T g(beta)``: with identity layers and slopes 1 (the
    PCA initialisation) g is the identity and the model is exactly the linear one.
    """

    def __init__(self, weights: list, biases: list, slopes: list):
        if not (len(weights) == len(biases) == len(slopes)) or not weights:
            raise ValueError("LatentMLP needs matching, non-empty weight/bias/slope lists.")
        self.weights, self.biases, self.slopes = list(weights), list(biases), list(slopes)

    @property
    def parameters(self) -> list:
        return self.weights + self.biases + self.slopes

    def __call__(self, x: TensorXf) -> TensorXf:
        for w, b, a in zip(self.weights, self.biases, self.slopes):
            x = _prelu(dr.matmul(x, w) + b, a)
        return x

    def arrays(self, prefix: str) -> dict:
        """numpy arrays for an asset: ``{prefix}_w{l}``, ``_b{l}``, ``_a{l}``."""
        out = {}
        for l, (w, b, a) in enumerate(zip(self.weights, self.biases, self.slopes)):
            out.update({f"{prefix}_w{l}": w.numpy(), f"{prefix}_b{l}": b.numpy().ravel(),
                        f"{prefix}_a{l}": a.numpy().ravel()})
        return out

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str):
        """The MLP stored by :meth:`arrays`, or None when the asset has none."""
        n = sum(1 for k in arrays if k.startswith(f"{prefix}_w"))
        if not n:
            return None
        as_row = lambda a: TensorXf(np.asarray(a, np.float32).reshape(1, -1))
        return cls([TensorXf(np.asarray(arrays[f"{prefix}_w{l}"], np.float32)) for l in range(n)],
                   [as_row(arrays[f"{prefix}_b{l}"]) for l in range(n)],
                   [as_row(arrays[f"{prefix}_a{l}"]) for l in range(n)])

    @classmethod
    def identity(cls, latent: int, hidden=(128, 128)):
        """Identity-initialised layers latent -> hidden... -> latent (g(beta) = beta)."""
        sizes = (latent, *hidden, latent)
        weights = [TensorXf(np.eye(a, b, dtype=np.float32)) for a, b in zip(sizes[:-1], sizes[1:])]
        return cls(weights, [TensorXf(np.zeros((1, n), np.float32)) for n in sizes[1:]],
                   [TensorXf(np.ones((1, n), np.float32)) for n in sizes[1:]])


PSD_GROUPS = ("face", "body", "hand_l", "hand_r")  # the paper's head, body and hand masks
PSD_CHUNK = 16  # joints per lane of the kernels' PSD pre-activations (see _psd_preactivations)


class PoseSpaceDeformation:
    """Pose-space correctives D(theta) (paper sec. 3.3, fig. 5): TensorXf (B, n_dofs) -> (B, 3V).

    Feature f = R_j(theta_j) - I per joint (local Rx Ry Rz, 9 numbers, (B, 9J)), masked
    into the skeleton's 4 groups; every group goes through the *same* ReLU layer
    (``hidden_weight`` (9J, H), ``hidden_bias`` (1, H)), the H-vectors are summed and a
    linear layer ``output_weight`` (H, 3V) (L1-sparse in training) gives the offsets. The
    rest pose's response is subtracted, so D(0) = 0 exactly.

    A shipped model may store the output layer factorised, ``projection`` (H, r) times
    ``output_weight`` (r, 3V) (``ghum_dr.train.psd.factorise``): the model then reads r
    PSD latents per vertex instead of H.
    """

    def __init__(self, skeleton: Skeleton, hidden_weight: TensorXf, hidden_bias: TensorXf,
                 output_weight: TensorXf, projection: TensorXf | None = None):
        self.hidden_weight, self.hidden_bias, self.output_weight = hidden_weight, hidden_bias, output_weight
        self.projection = projection
        self.skeleton = skeleton
        n = skeleton.n_joints
        dof_index = np.full((n, 3), skeleton.n_dofs, np.uint32)
        dof_index[skeleton.dof_joint, skeleton.dof_axis] = np.arange(skeleton.n_dofs)
        self._n_dofs, self._n_joints = skeleton.n_dofs, n
        self._dof_index = UInt32(dof_index.ravel())
        groups = np.array([j.group for j in skeleton.joints])
        self._masks = [TensorXf(np.repeat(groups == g, 9).astype(np.float32).reshape(1, -1))
                       for g in PSD_GROUPS]

    @property
    def parameters(self) -> list:
        extra = [] if self.projection is None else [self.projection]
        return [self.hidden_weight, self.hidden_bias, self.output_weight, *extra]

    def features(self, theta: TensorXf) -> TensorXf:
        """(B, 9J) local rotation minus identity, row-major 3x3 per joint."""
        batch = theta.shape[0]
        value = _rotation_features(theta.array, self._dof_index, batch, self._n_joints, self._n_dofs)
        return TensorXf(value, (batch, 9 * self._n_joints))

    def hidden(self, features: TensorXf) -> TensorXf:
        """(B, H): sum over the 4 groups of ReLU(masked features W + b), minus the rest response."""
        total = None
        for mask in self._masks:
            h = dr.maximum(dr.matmul(features * mask, self.hidden_weight) + self.hidden_bias, 0)
            total = h if total is None else total + h
        return total - 4 * dr.maximum(self.hidden_bias, 0)

    def __call__(self, theta: TensorXf) -> TensorXf:
        return dr.matmul(self.latents(theta), self.output_weight)

    def latents(self, theta: TensorXf) -> TensorXf:
        """(B, r) inputs of the output layer: the hidden units (times the projection)."""
        h = self.hidden(self.features(theta))
        return h if self.projection is None else dr.matmul(h, self.projection)

    def arrays(self) -> dict:
        out = {"psd_hidden_weight": self.hidden_weight.numpy(),
               "psd_hidden_bias": self.hidden_bias.numpy().ravel(),
               "psd_output_weight": self.output_weight.numpy()}
        if self.projection is not None:
            out["psd_projection"] = self.projection.numpy()
        return out

    @classmethod
    def from_arrays(cls, arrays: dict, skeleton: Skeleton):
        if "psd_hidden_weight" not in arrays:
            return None
        f32 = lambda k: np.asarray(arrays[k], np.float32)
        projection = TensorXf(f32("psd_projection")) if "psd_projection" in arrays else None
        return cls(skeleton, TensorXf(f32("psd_hidden_weight")),
                   TensorXf(f32("psd_hidden_bias").reshape(1, -1)), TensorXf(f32("psd_output_weight")),
                   projection)


class ParamsError(ValueError):
    """Model inputs of the wrong shape, batch size or with non-finite values."""


class GhumModel:
    """A GHUM-family body model: ``model(params) -> Output``.

    Attributes (numpy unless noted): ``skeleton``, ``faces`` (F, 3) triangles, ``quads``
    (Q, 4) (-1 padded), ``rest_vertices`` (V, 3) mean rest shape, ``part_labels`` (V,),
    ``part_names``, ``face_mask`` / ``hand_l_mask`` / ``hand_r_mask`` (V,) bool, ``mirror``
    (V,), ``landmarks`` name -> (triangle, barycentric), ``joint_frames`` (J, 3, 3).
    ``trainable``: the model's differentiable Dr.Jit arrays (see :data:`TRAINABLE`).
    ``pose_correctives``: None, or a callable TensorXf (B, n_dofs) -> TensorXf (B, 3V); a
    :class:`PoseSpaceDeformation` runs inside the frozen kernels (unless its weights are
    grad-enabled), any other callable in front of them. ``shape_decoder`` /
    ``expression_decoder``: None (linear) or a :class:`LatentMLP`, likewise.
    """

    def __init__(self, name: str, arrays: dict, skeleton: Skeleton):
        _check_arrays(name, arrays, skeleton)
        self.name = name
        self.family = model_family(name)  # "ghum" or "ghuml": the mesh topology
        self.skeleton = skeleton
        self.faces = np.asarray(arrays["triangles"], np.int64)
        self.quads = np.asarray(arrays["quads"], np.int64)
        self.rest_vertices = np.asarray(arrays["vertices"], np.float64)
        self.mirror = np.asarray(arrays["mirror"], np.int64)
        self.part_labels = np.asarray(arrays["part_labels"], np.int64)
        self.part_names = [str(n) for n in arrays["part_names"]]
        self.face_mask, self.hand_l_mask, self.hand_r_mask = (
            np.asarray(arrays[k], bool) for k in ("face_mask", "hand_l_mask", "hand_r_mask"))
        self.joint_frames = np.asarray(arrays["joint_frames"], np.float64)
        self.landmarks = {str(n): (int(t), np.asarray(b, np.float64)) for n, t, b in zip(
            arrays["landmark_names"], arrays["landmark_triangles"], arrays["landmark_barycentric"])}
        self.arrays = arrays
        n_vertices = len(self.rest_vertices)
        self.n_shape = int(arrays["shape_basis"].shape[0])
        self.n_expression = int(arrays["expression_basis"].shape[0])
        self.trainable = {  # flattened row-major: mean (3V), bases (Kb, 3V) and (Kf, 3Vf)
            "mean": _float(arrays["vertices"]),
            "shape_basis": _float(arrays["shape_basis"]),
            "expression_basis": _float(arrays["expression_basis"]),
            "regressor_values": _float(arrays["regressor_values"]),
            "skin_weights": _float(arrays["skin_weights"]),
        }
        self.static = {
            "regressor_rows": UInt32(np.asarray(arrays["regressor_rows"], np.uint32)),
            "regressor_cols": UInt32(np.asarray(arrays["regressor_cols"], np.uint32)),
            "skin_joints": UInt32(np.asarray(arrays["skin_joints"], np.uint32).ravel()),
            "expression_slot": UInt32(_expression_slots(arrays["expression_vertices"], n_vertices)),
            **_skeleton_arrays(skeleton, self.joint_frames),
        }
        self.structure = _Structure(
            n_vertices=n_vertices, n_joints=skeleton.n_joints, n_dofs=skeleton.n_dofs,
            n_shape=self.n_shape, n_expression=self.n_expression,
            n_face=len(arrays["expression_vertices"]),
            max_depth=len(skeleton.depth_order) - 1,
            influences=int(arrays["skin_joints"].shape[1]))
        self.shape_decoder = LatentMLP.from_arrays(arrays, "shape_decoder")
        self.expression_decoder = LatentMLP.from_arrays(arrays, "expression_decoder")
        self._latent_offsets = self._fold_decoder_offsets(arrays)
        self.pose_correctives = PoseSpaceDeformation.from_arrays(arrays, skeleton)
        self._runners = {}
        self._joint_cache = (None, {})
        self._kernel_cache = (None, None)

    def _fold_decoder_offsets(self, arrays: dict) -> dict:
        """Make zero latents the mean body for VAE models too: the decoder's g(0) (nonzero
        after training) is moved into the mean, ``rest_vertices`` and the joint bases, and
        :meth:`__call__` feeds ``g(beta) - g(0)`` to the linear kernels. Returns {input slot:
        g(0) (1, L)}; empty for linear models (and identity decoders change nothing)."""
        offsets, mean = {}, self.rest_vertices.copy()
        for slot, decoder, key in ((2, self.shape_decoder, "shape_basis"), (3, self.expression_decoder, "expression_basis")):
            if decoder is None:
                continue
            width = arrays[key].shape[0]
            h0 = decoder(TensorXf(np.zeros((1, width), np.float32))).numpy().astype(np.float64)
            shift = (h0 @ np.asarray(arrays[key], np.float64)).reshape(-1, 3)
            if key == "shape_basis":
                mean += shift
            else:
                mean[arrays["expression_vertices"]] += shift
            offsets[slot] = TensorXf(h0.astype(np.float32))
        if offsets:
            self.rest_vertices = mean
            self.trainable["mean"] = _float(mean)
        return offsets

    def __repr__(self) -> str:
        return (f"GhumModel({self.name!r}: {self.n_vertices} vertices, {self.skeleton.n_joints} joints, "
                f"{self.skeleton.n_dofs} angles + 3 translations, beta_b {self.n_shape}, beta_f {self.n_expression})")

    @property
    def n_vertices(self) -> int:
        return self.structure.n_vertices

    # -- parameters ------------------------------------------------------------------
    def zero_params(self, batch: int = 1, requires_grad: bool = False) -> Params:
        """All-zero parameters (the mean body in the rest A-pose): numpy arrays to edit, or
        grad-enabled Dr.Jit tensors with ``requires_grad=True``."""
        shapes = self._shapes(batch)
        params = Params(*(np.zeros(shapes[f]) for f in _FIELDS))
        return params.to_drjit(requires_grad=True) if requires_grad else params

    def set_angle(self, params: Params, joint: str, axis: str, value: float,
                  degrees: bool = True, rows=slice(None)) -> Params:
        """Set ``joint``'s rotation about ``axis`` (numpy params, in place; returns them)."""
        params.theta[rows, self.skeleton.dof_index(joint, axis)] = np.radians(value) if degrees else value
        return params

    def sample(self, batch: int = 1, seed: int = 0, shape_scale: float = 1.0,
               expression_scale: float = 0.5, pose_scale: float = 0.15) -> Params:
        """Random plausible parameters (numpy), deterministic in ``seed``.

        beta_b ~ N(0, shape_scale^2), beta_f ~ N(0, expression_scale^2); joint angles
        ~ N(0, (pose_scale * range)^2) clipped to the joint limits (root rotation and
        translation zero).
        """
        rng = np.random.default_rng(seed)
        s = self.skeleton
        span = np.minimum(s.upper - s.lower, np.pi)
        theta = s.clamp(rng.normal(size=(batch, s.n_dofs)) * pose_scale * span)
        theta[:, s.dof_joint == 0] = 0.0
        return Params(theta, np.zeros((batch, 3)),
                      rng.normal(size=(batch, self.n_shape)) * shape_scale,
                      rng.normal(size=(batch, self.n_expression)) * expression_scale)

    def _shapes(self, batch: int) -> dict:
        return {"theta": (batch, self.skeleton.n_dofs), "translation": (batch, 3),
                "beta_b": (batch, self.n_shape), "beta_f": (batch, self.n_expression)}

    def _as_inputs(self, params: Params) -> tuple[int, list]:
        if not isinstance(params, Params):
            raise ParamsError(f"Expected ghum_dr.Params, got {type(params).__name__}.")
        batch = np.shape(params.theta)[0] if np.ndim(params.theta) else 0
        shapes = self._shapes(batch)
        inputs = []
        for field in _FIELDS:
            value = getattr(params, field)
            shape = tuple(value.shape) if isinstance(value, TensorXf) else np.shape(value)
            if shape != shapes[field]:
                raise ParamsError(f"{field} has shape {shape}; expected {shapes[field]} "
                                  f"(batch {batch}, taken from theta).")
            if batch < 1:
                raise ParamsError("theta must have shape (B, n_dofs) with B >= 1.")
            if isinstance(value, TensorXf):
                flat = value.array
                dr.make_opaque(flat)  # literal inputs would be baked into the frozen kernels
                finite = np.isfinite(flat.numpy()).all()
            else:
                finite = np.isfinite(value).all()
                flat = _aligned_float(value)
            if not finite:
                raise ParamsError(f"{field} contains NaN or infinite values.")
            inputs.append(flat)
        return batch, inputs

    # -- evaluation ------------------------------------------------------------------
    def __call__(self, params: Params, frozen: bool = True) -> Output:
        """Posed vertices (B, V, 3) and joints (B, J, 3), differentiable w.r.t. the params
        (and :attr:`trainable`) when they are grad-enabled Dr.Jit tensors."""
        batch, inputs = self._as_inputs(params)
        structure, learned = self._kernel_parts()
        for slot, decoder, width, inside in ((2, self.shape_decoder, self.n_shape, structure.shape_layers),
                                             (3, self.expression_decoder, self.n_expression, structure.expression_layers)):
            if decoder is not None and not inside:  # VAE being trained: decoded in front
                h = decoder(TensorXf(inputs[slot], (batch, width)))
                if slot in self._latent_offsets:
                    h = h - self._latent_offsets[slot]
                inputs[slot] = _opaque(h.array)
        if self.pose_correctives is not None and not structure.psd_hidden:  # any Dr.Jit callable
            inputs.append(self._correctives(inputs[0], batch))
        runner = self._runner(batch, structure, len(inputs) > len(_FIELDS))
        static = {**self.static, **self._joint_bases(), **learned}
        if frozen:
            flags = (tuple(k for k, v in self.trainable.items() if dr.grad_enabled(v)),
                     tuple(dr.grad_enabled(x) for x in inputs))
            if flags[0] or any(flags[1]):
                vertices, joints = dr.custom(_ForwardOp, *(self.trainable[k] for k in TRAINABLE),
                                             static, inputs, runner, flags)
            else:  # nothing to differentiate: the custom op's set-up would cost ~10 % of a GHUML call
                vertices, joints, _ = runner.primal({**self.trainable, **static}, *inputs,
                                                    regress_from_vertices=False)  # the op's call: one recording
        else:
            model = {**self.trainable, **static}
            regress = any(dr.grad_enabled(self.trainable[k]) for k in REGRESSOR_INPUTS)
            vertices, joints = runner.primal_unfrozen(model, *inputs, regress_from_vertices=regress)
        return Output(TensorXf(vertices, (batch, self.n_vertices, 3)),
                      TensorXf(joints, (batch, self.skeleton.n_joints, 3)), self.faces)

    def _joint_bases(self) -> dict:
        """Joint centres as a linear function of the latents: C X-bar (3J), C S (Kb, 3J),
        C E (Kf, 3J). Cached; recomputed when a trainable array is replaced."""
        key = tuple(id(self.trainable[k]) for k in sorted(REGRESSOR_INPUTS))
        if self._joint_cache[0] != key:
            t = {k: self.trainable[k].numpy().astype(np.float64) for k in REGRESSOR_INPUTS}
            regressor = np.zeros((self.skeleton.n_joints, self.n_vertices))
            np.add.at(regressor, (self.arrays["regressor_rows"], self.arrays["regressor_cols"]), t["regressor_values"])
            face = regressor[:, self.arrays["expression_vertices"]]
            shape = t["shape_basis"].reshape(self.n_shape, -1, 3)
            expression = t["expression_basis"].reshape(self.n_expression, -1, 3)
            self._joint_cache = (key, {
                "joint_mean": _float(regressor @ t["mean"].reshape(-1, 3)),
                "joint_shape": _float(np.einsum("jv,kvc->kjc", regressor, shape)),
                "joint_expression": _float(np.einsum("jv,kvc->kjc", face, expression)),
            })
        return self._joint_cache[1]

    def _correctives(self, theta: Float, batch: int) -> Float:
        """Flat (B*V*3) pose-space offsets from :attr:`pose_correctives`, shape-checked."""
        out = self.pose_correctives(TensorXf(theta, (batch, self.skeleton.n_dofs)))
        expected = (batch, 3 * self.n_vertices)
        if tuple(out.shape) != expected:
            raise ValueError(f"pose_correctives returned shape {tuple(out.shape)}; expected {expected}.")
        return _opaque(out.array)

    def _kernel_parts(self) -> tuple[_Structure, dict]:
        """The structure and arrays that evaluate the learned parts inside the frozen kernels:
        each VAE decoder (:class:`LatentMLP`) and the PSD (:class:`PoseSpaceDeformation`)
        whose weights are not grad-enabled. Parts being trained, and a ``pose_correctives``
        that is any other callable, run in front of the kernels instead (:meth:`__call__`).
        Cached on the Dr.Jit variables of the parts' tensors (an in-place edit is a new one)."""
        parts = {"shape_decoder": self.shape_decoder, "expression_decoder": self.expression_decoder,
                 "psd": self.pose_correctives}
        sources = {}  # part -> the flat arrays of its weights, for the parts that go inside
        for key, part in parts.items():
            if isinstance(part, LatentMLP) if key != "psd" else type(part) is PoseSpaceDeformation:
                flat = [p.array for p in part.parameters]
                if not dr.grad_enabled(flat):
                    sources[key] = flat
        variables = [(k, [x.index for x in xs]) for k, xs in sources.items()]
        if self._kernel_cache[0] == variables:
            return self._kernel_cache[1]
        inside = {k: parts[k] for k in sources if k != "psd"}
        psd = parts["psd"] if "psd" in sources else None
        small, arrays, widths = {}, {}, {}  # small: packed into one buffer (see _Slice)
        for key, decoder in inside.items():
            widths[key] = (int(decoder.weights[0].shape[0]), *(int(w.shape[1]) for w in decoder.weights))
            latent = self.n_shape if key == "shape_decoder" else self.n_expression
            if widths[key][0] != latent or widths[key][-1] != latent:
                raise ValueError(f"{key} maps {widths[key][0]} -> {widths[key][-1]} latents; expected {latent} -> {latent}.")
            small.update(decoder.arrays(key))
            slot = 2 if key == "shape_decoder" else 3
            small[f"{key}_offset"] = (self._latent_offsets[slot].numpy() if slot in self._latent_offsets
                                      else np.zeros(widths[key][-1]))
        groups = chunks = ()
        if psd is not None:
            if tuple(psd.hidden_weight.shape)[0] != 9 * self.skeleton.n_joints:
                raise ValueError(f"pose_correctives has {psd.hidden_weight.shape[0]} pose features; "
                                 f"expected 9 x {self.skeleton.n_joints} joints.")
            groups = tuple(PSD_GROUPS.index(j.group) for j in self.skeleton.joints)
            chunks = _psd_chunks(groups)
            arrays["psd_joint_group"] = UInt32(np.array(groups, np.uint32))
            arrays["psd_output"] = _float(psd.output_weight.numpy())
            small["psd_hidden_weight"] = psd.hidden_weight.numpy()
            small["psd_hidden_bias"] = psd.hidden_bias.numpy()
            if psd.projection is not None:
                small["psd_projection"] = psd.projection.numpy()
        layout, offset = [], 0
        for name, value in small.items():
            layout.append((name, offset))
            offset += np.size(value)
        if small:
            arrays["learned"] = _float(np.concatenate([np.ravel(v) for v in small.values()]))
        structure = dataclasses.replace(
            self.structure, shape_layers=widths.get("shape_decoder", ()),
            expression_layers=widths.get("expression_decoder", ()),
            psd_hidden=0 if psd is None else int(psd.hidden_weight.shape[1]), psd_groups=groups,
            psd_angles=() if psd is None else tuple(int(x) for x in self.static["dof_index"].numpy()),
            psd_rank=0 if psd is None or psd.projection is None else int(psd.projection.shape[1]),
            psd_chunks=chunks, learned_layout=tuple(layout))
        dr.make_opaque(*arrays.values())  # evaluated inputs: a rebuilt dict replays the same recording
        self._kernel_cache = (variables, (structure, arrays), sources)  # sources: keeps the indices taken
        return structure, arrays

    def _runner(self, batch: int, structure: _Structure | None = None, external_correctives: bool = False) -> _Runner:
        """The frozen functions for ``batch`` (default structure: the linear kernels only)."""
        structure = self.structure if structure is None else structure
        # The thread count is part of the key: a recording's per-thread gradient copies
        # (ReduceMode.Expand) are laid out for the workers it was recorded with, and replayed
        # on another count they reduce wrongly (measured: 1 backward in 4 off by up to 98 %).
        key = (batch, structure, external_correctives, dr.thread_count())
        if key not in self._runners:
            self._runners[key] = _Runner(structure, batch)
        return self._runners[key]

    def rest_joints(self) -> np.ndarray:
        """(J, 3) joint centres of the mean rest shape, metres."""
        dense = np.zeros((self.skeleton.n_joints, self.n_vertices))
        np.add.at(dense, (self.arrays["regressor_rows"], self.arrays["regressor_cols"]),
                  self.arrays["regressor_values"])
        return dense @ self.rest_vertices

    # -- limits and export -------------------------------------------------------------
    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) box bounds on theta, radians, shape (n_dofs,) each."""
        return self.skeleton.lower.copy(), self.skeleton.upper.copy()

    def clamp(self, params: Params) -> Params:
        p = params.numpy()
        return Params(self.skeleton.clamp(p.theta), p.translation, p.beta_b, p.beta_f)

    def limit_violations(self, params: Params) -> list[tuple[int, str, str, float]]:
        """(pose index, joint, axis, degrees outside the limit) for every pose in ``params``."""
        theta = params.numpy().theta
        return [(b, *v) for b in range(len(theta)) for v in self.skeleton.violations(theta[b])]

    def vertices_of(self, joint: str, min_weight: float = 0.5) -> np.ndarray:
        """Ids of the vertices skinned to ``joint`` with at least ``min_weight``."""
        j = self.skeleton.index(joint)
        w = np.where(self.arrays["skin_joints"] == j, self.arrays["skin_weights"], 0).sum(axis=1)
        return np.flatnonzero(w >= min_weight)

    def landmark_positions(self, output: Output) -> dict[str, np.ndarray]:
        """Landmark name -> (B, 3) positions on the posed surface of ``output``."""
        vertices = output.vertices.numpy()
        return {name: np.einsum("k,bkc->bc", bary, vertices[:, self.faces[tri]])
                for name, (tri, bary) in self.landmarks.items()}

    def export(self, path, output: Output, index: int = 0, quads: bool = False) -> str:
        """Write one posed mesh of ``output`` to PLY or OBJ (by extension); returns the path."""
        from ghum_dr.io import write_mesh
        vertices = output.vertices.numpy()[index]
        return write_mesh(path, vertices, self.quads if quads else self.faces)


def _psd_chunks(groups: tuple) -> tuple:
    """The PSD's joints split into chunks of at most ``PSD_CHUNK`` joints of one group, as
    even as possible (GHUM: body 28 -> 14 + 14, hands 15 each, face 5)."""
    chunks = []
    for g in sorted(set(groups)):
        joints = [j for j, group in enumerate(groups) if group == g]
        parts = -(-len(joints) // PSD_CHUNK)
        chunks += [tuple(int(j) for j in part) for part in np.array_split(joints, parts)]
    return tuple(chunks)


def _skeleton_arrays(skeleton: Skeleton, frames: np.ndarray) -> dict:
    """Index arrays for the vectorised forward kinematics.

    dof_index (J*3): theta position of each joint's x/y/z angle (n_dofs if not free);
    dof_slot (n_dofs): the inverse, 3 * joint + axis of every angle;
    parents (J): parent index (the root points to itself); ancestors ((D+1)*J): k-th
    ancestor of each joint (J past the root); frames (J, 3, 3) as Matrix3f.
    """
    n = skeleton.n_joints
    dof_index = np.full((n, 3), skeleton.n_dofs, np.uint32)
    dof_index[skeleton.dof_joint, skeleton.dof_axis] = np.arange(skeleton.n_dofs)
    parents = np.where(skeleton.parents < 0, np.arange(n), skeleton.parents)
    depth = len(skeleton.depth_order)
    ancestors = np.full((depth, n), n, np.uint32)
    ancestors[0] = np.arange(n)
    for k in range(1, depth):
        previous = ancestors[k - 1]
        has = previous < n
        ancestors[k, has] = np.where(skeleton.parents[previous[has]] < 0, n, skeleton.parents[previous[has]])
    return {"dof_index": UInt32(dof_index.ravel()),
            "dof_slot": UInt32((3 * skeleton.dof_joint + skeleton.dof_axis).astype(np.uint32)),
            "parents": UInt32(parents.astype(np.uint32)),
            "ancestors": UInt32(ancestors.ravel()),
            "frames": Matrix3f(np.ascontiguousarray(np.transpose(frames, (1, 2, 0)), np.float32))}


def _opaque(flat: Float) -> Float:
    """Evaluated (never a literal baked into the frozen kernels), gradients kept."""
    dr.make_opaque(flat)
    return flat


def _aligned_float(array) -> Float:
    """numpy -> Float in aligned memory: the alignment of input buffers is part of a frozen
    function's key, so unaligned inputs re-record it. Small arrays (a few rows of params)
    are copied through a Python list into Dr.Jit's own memory: a Float mapping numpy memory
    costs a host callback in the kernel queue when it is released (measured ~30 us at
    batch 1, more than the forward's PSD kernel). Larger ones map a 64-byte aligned
    float32 buffer (the list would cost more: ~100 us for 8k values)."""
    a = np.asarray(array, np.float32).ravel()
    if a.size <= LIST_COPY_MAX:
        return Float(a.tolist())
    buffer = np.empty(a.size + 16, np.float32)
    start = (-buffer.ctypes.data % 64) // 4
    out = buffer[start:start + a.size]
    out[:] = a
    return Float(out)


def _float(array) -> Float:
    """numpy -> Float (float64 input forces a copy into Dr.Jit-owned, aligned memory)."""
    return Float(np.asarray(array, np.float64).ravel())


def _expression_slots(face_vertices: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) position of each vertex in the face region, len(face_vertices) outside it."""
    slots = np.full(n_vertices, len(face_vertices), np.uint32)
    slots[face_vertices] = np.arange(len(face_vertices))
    return slots


REQUIRED = ("vertices", "triangles", "quads", "mirror", "shape_basis", "expression_vertices",
            "expression_basis", "regressor_rows", "regressor_cols", "regressor_values",
            "joint_frames", "skin_joints", "skin_weights", "part_labels", "part_names",
            "face_mask", "hand_l_mask", "hand_r_mask", "landmark_names", "landmark_triangles",
            "landmark_barycentric", "joint_names")


def _check_arrays(name: str, arrays: dict, skeleton: Skeleton) -> None:
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"Model asset {name!r} lacks arrays {missing}; rebuild it with "
                         "`python -m ghum_dr.template.build`.")
    names = [str(n) for n in arrays["joint_names"]]
    if names != skeleton.names:
        raise ValueError(f"Model asset {name!r} was built for another skeleton; rebuild it.")
    v = len(arrays["vertices"])
    if arrays["shape_basis"].shape[1] != 3 * v or arrays["skin_joints"].shape[0] != v:
        raise ValueError(f"Model asset {name!r} has inconsistent vertex counts; rebuild it.")


MODEL_NAMES = ("ghum", "ghuml")


def model_family(name: str) -> str:
    """The topology family of a model name: "ghum-trained" -> "ghum", "ghuml-artist" -> "ghuml"."""
    return str(name).lower().split("-")[0]


# Every loadable name -> its asset file stem in ghum_dr/assets/. "ghum"/"ghuml" are the
# default models, the trained ones (docs/training.md, "Default model"); "-artist" is the
# untrained template (MakeHuman's rig and PCA spaces),
# which registration deforms and training starts from; "-trained" the end-to-end learned
# model (ghum_dr.train; VAE shape/expression spaces, PSD, learned skinning and joint
# regressor) and "-trained-pca" its linear variant.
MODEL_FILES = {
    "ghum": "trained_ghum", "ghuml": "trained_ghuml", "ghum-artist": "ghum", "ghuml-artist": "ghuml",
    "ghum-trained": "trained_ghum", "ghuml-trained": "trained_ghuml",
    "ghum-trained-pca": "trained_ghum_pca", "ghuml-trained-pca": "trained_ghuml_pca",
}


def available_models() -> list[str]:
    """Names of the models whose assets are installed."""
    return [name for name in MODEL_FILES if asset_path(name).is_file()]


def asset_path(name: str):
    """Path of the shipped asset of model ``name`` (a :data:`MODEL_FILES` name or a file stem)."""
    from importlib import resources

    return resources.files("ghum_dr.assets").joinpath(f"{MODEL_FILES.get(name, name)}.npz")


def load(name: str = "ghum") -> GhumModel:
    """Load a shipped model by name (:data:`MODEL_FILES`): ``"ghum"`` (13,524 vertices),
    ``"ghuml"`` (low resolution), their ``-artist``, ``-trained`` and ``-trained-pca`` forms."""
    from ghum_dr.kinematics import load_skeleton

    key = str(name).lower()
    if key not in MODEL_FILES:
        raise ValueError(f"Unknown model {name!r}; choose one of {tuple(MODEL_FILES)}.")
    path = asset_path(key)
    if not path.is_file():
        base = model_family(key)
        hint = (f"reinstall ghum_dr or train it with `ghum-dr train ghum_dr/train/configs/full_{base}.json "
                f"--install` (the artist model {base + '-artist'!r} is rebuilt by `python -m ghum_dr.template.build`)"
                if MODEL_FILES[key].startswith("trained")
                else "rebuild it with `python -m ghum_dr.template.build` (or reinstall ghum_dr)")
        raise FileNotFoundError(f"Model asset {path} is missing; {hint}.")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"Model asset {path} is corrupt ({error}); rebuild it with "
                         "`python -m ghum_dr.template.build`.") from error
    return GhumModel(key, arrays, load_skeleton())
