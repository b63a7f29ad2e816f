"""The learned components inside the forward model: trained assets built from
initial (untrained) components reproduce the artist model exactly, gradients flow for any
combination of inputs, and the model names resolve."""
import numpy as np
import pytest

import drjit as dr
import ghum_dr
from ghum_dr.model_drjit import GhumModel, TensorXf
from ghum_dr.train.assemble import model_arrays
from ghum_dr.train.psd import factorise, initial_psd
from ghum_dr.train.regressor import JointCorrection
from ghum_dr.train.vae import VAE


@pytest.fixture(scope="module")
def ghuml():
    """The artist GHUML by name (whatever ``ghum_dr.load("ghuml")`` is): training starts from it."""
    return ghum_dr.load("ghuml-artist")


def test_initial_components_reproduce_the_artist_model(ghuml):
    a = ghuml.arrays
    # a VAE whose PCA *is* the artist space: mean and basis of the artist, identity layers
    shape = VAE._assemble(a["vertices"].ravel(), a["shape_basis"].astype(np.float64),
                          np.zeros((a["shape_basis"].shape[1], ghuml.n_shape)), ghuml.n_shape, (128, 128))
    expression = VAE._assemble(np.zeros(a["expression_basis"].shape[1]), a["expression_basis"].astype(np.float64),
                               np.zeros((a["expression_basis"].shape[1], ghuml.n_expression)), ghuml.n_expression, (128, 128))
    corr = JointCorrection(a["regressor_rows"], a["regressor_cols"], a["regressor_values"], a["skin_joints"],
                           a["skin_weights"] > 0, ghuml.skeleton.n_joints)
    rows, cols, values = corr.merged()
    arrays = model_arrays(a, shape=shape, expression=expression, regressor=(rows, cols, values.numpy()),
                          psd=initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=1))
    trained = GhumModel("ghuml", arrays, ghuml.skeleton)
    assert trained.shape_decoder is not None and trained.pose_correctives is not None
    p = ghuml.sample(3, seed=4, pose_scale=0.4)
    out, ref = trained(p), ghuml(p)
    assert np.abs(out.vertices.numpy() - ref.vertices.numpy()).max() < 1e-5
    assert np.abs(out.joints.numpy() - ref.joints.numpy()).max() < 1e-5


@pytest.mark.parametrize("fields", [("theta",), ("theta", "beta_f"), ("beta_b",), ("theta", "translation", "beta_b")])
def test_gradients_for_any_combination_of_inputs(ghuml, fields):
    """One frozen VJP per gradient-flag combination (a replay with other flags once
    returned the wrong number of gradients); compare each with the all-inputs gradient."""
    p = ghuml.sample(2, seed=8, pose_scale=0.3)
    probe = TensorXf(np.random.default_rng(1).normal(size=(2, ghuml.n_vertices, 3)).astype(np.float32))

    def grads(names):
        q = p.to_drjit()
        for f in names:
            dr.enable_grad(getattr(q, f))
        dr.backward(dr.sum((ghuml(q).vertices * probe).array))
        return {f: dr.grad(getattr(q, f)).numpy() for f in names}

    everything = grads(("theta", "translation", "beta_b", "beta_f"))
    for f, g in grads(fields).items():
        assert np.allclose(g, everything[f], rtol=1e-4, atol=1e-4 * np.abs(everything[f]).max()), f


def test_model_names():
    assert "ghum-artist" in ghum_dr.available_models()
    assert ghum_dr.load("ghum-artist").n_vertices == ghum_dr.load("ghum").n_vertices
    if not ghum_dr.model_drjit.asset_path("ghuml-trained-pca").is_file():
        with pytest.raises(FileNotFoundError, match="ghum-dr train"):
            ghum_dr.load("ghuml-trained-pca")


def test_model_arrays_replace_only_what_is_given(ghuml):
    psd = initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=0)
    vae = VAE.from_pca(np.random.default_rng(0).normal(size=(20, 3 * ghuml.n_vertices)), 4)
    arrays = model_arrays(ghuml.arrays, shape=vae, psd=psd)
    assert "psd_output_weight" in arrays and "shape_decoder_w0" in arrays
    pca = model_arrays(arrays, shape=(np.zeros(3 * ghuml.n_vertices), np.eye(4, 3 * ghuml.n_vertices)))
    assert "psd_output_weight" in pca and "shape_decoder_w0" not in pca  # linear variant keeps the PSD
    skin = model_arrays(arrays, skin_weights=ghuml.arrays["skin_weights"])
    assert "psd_output_weight" in skin and "shape_decoder_w0" in skin


def test_zero_latents_give_rest_vertices_for_a_trained_vae(ghuml):
    """After training g(0) != 0; the model folds it into the mean, so zero params are still
    ``rest_vertices`` and the rest joints match, and the posed output is unchanged."""
    rng = np.random.default_rng(3)
    vae = VAE.from_pca(ghuml.arrays["vertices"].ravel() + rng.normal(size=(30, 3 * ghuml.n_vertices)) * 1e-3, 4)
    vae.decoder.biases = [b + TensorXf(rng.normal(size=b.shape).astype(np.float32) * 0.3) for b in vae.decoder.biases]
    model = GhumModel("ghuml", model_arrays(ghuml.arrays, shape=vae), ghuml.skeleton)
    out = model(model.zero_params(1))
    assert np.abs(out.vertices.numpy()[0] - model.rest_vertices).max() < 1e-5
    assert np.abs(out.joints.numpy()[0] - model.rest_joints()).max() < 1e-5
    beta = rng.normal(size=(1, 4)).astype(np.float32)
    expected = vae.decode(TensorXf(beta)).numpy().reshape(-1, 3)  # rest shape of beta
    p = model.zero_params(1)
    p.beta_b[:] = beta
    assert np.abs(model(p).vertices.numpy()[0] - expected).max() < 1e-5


@pytest.fixture(scope="module")
def learned(ghuml):
    """GHUML with non-trivial learned parts in every slot: VAE decoders away from identity
    and a PSD with a random output layer (centimetre offsets, so its gradients show)."""
    rng = np.random.default_rng(5)
    shape = VAE.from_pca(ghuml.arrays["vertices"].ravel() + rng.normal(size=(40, 3 * ghuml.n_vertices)) * 1e-2, ghuml.n_shape)
    face = ghuml.arrays["expression_basis"].shape[1]
    expression = VAE.from_pca(rng.normal(size=(40, face)) * 2e-2, ghuml.n_expression, centred=False)
    for vae in (shape, expression):
        d = vae.decoder
        d.weights = [w + TensorXf((rng.normal(size=w.shape) * 0.05).astype(np.float32)) for w in d.weights]
        d.biases = [b + TensorXf((rng.normal(size=b.shape) * 0.05).astype(np.float32)) for b in d.biases]
        d.slopes = [TensorXf(np.full(a.shape, 0.7, np.float32)) for a in d.slopes]
    psd = initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=2, scale=3.0)
    psd.output_weight = TensorXf((rng.normal(size=psd.output_weight.shape) * 1e-2).astype(np.float32))
    return GhumModel("ghuml", model_arrays(ghuml.arrays, shape=shape, expression=expression, psd=psd), ghuml.skeleton)


def _in_front(model):
    """The same parts as opaque callables: evaluated in front of the kernels (the path
    training and custom correctives take)."""
    shape, expression, psd = model.shape_decoder, model.expression_decoder, model.pose_correctives
    model.shape_decoder, model.expression_decoder = (lambda x: shape(x)), (lambda x: expression(x))
    model.pose_correctives = lambda theta: psd(theta)
    return shape, expression, psd


@pytest.mark.parametrize("factorised", [False, True])
def test_learned_parts_inside_the_kernels_match_the_layers(learned, factorised):
    """Decoders and PSD inside the frozen kernels (batch 1: per-vertex gathers; 9: GEMMs)
    give what the LatentMLP / PoseSpaceDeformation layers give in front of them."""
    psd = learned.pose_correctives
    if factorised:
        learned.pose_correctives = factorise(psd, learned.sample(64, seed=3, pose_scale=0.4).theta, 5)[0]
    try:
        assert learned._kernel_parts()[0].psd_hidden == 32
        assert learned._kernel_parts()[0].psd_rank == (5 if factorised else 0)
        for batch in (1, 9):
            p = learned.sample(batch, seed=batch, pose_scale=0.4)
            inside = learned(p)
            offsets = learned.pose_correctives(TensorXf(p.theta.astype(np.float32))).numpy()
            assert np.abs(offsets).max() > 3e-4  # the PSD does something
            parts = _in_front(learned)
            try:
                front = learned(p)
            finally:
                learned.shape_decoder, learned.expression_decoder, learned.pose_correctives = parts
            assert np.abs(inside.vertices.numpy() - front.vertices.numpy()).max() < 2e-6
            assert np.abs(inside.joints.numpy() - front.joints.numpy()).max() < 2e-6
    finally:
        learned.pose_correctives = psd


@pytest.mark.parametrize("field", ["theta", "beta_b", "beta_f"])
def test_learned_model_gradients_match_finite_differences(learned, field):
    """AD through the in-kernel decoders and PSD (one frozen VJP) against central FD."""
    rng = np.random.default_rng(7)
    p = learned.sample(2, seed=5, pose_scale=0.3)
    w = rng.normal(size=(2, learned.n_vertices, 3))
    q = p.to_drjit(requires_grad=True)
    dr.backward(dr.sum(learned(q).vertices.array * TensorXf(w.astype(np.float32)).array))
    grad = dr.grad(getattr(q, field)).numpy()
    picks = [(0, int(k)) for k in np.argsort(-np.abs(grad[0]))[:3]] + [(1, int(rng.integers(grad.shape[1])))]
    if field == "theta":  # a PSD group each: body, hand, face
        s = learned.skeleton
        picks += [(1, s.dof_index("spine_lumbar", "x")), (0, s.dof_index("index_2_l", "x")), (1, s.dof_index("jaw", "x"))]

    def loss(params):
        return float((learned(params).vertices.numpy().astype(np.float64) * w).sum())
    eps = 1e-3
    for idx in picks:
        plus, minus = p.numpy(), p.numpy()
        getattr(plus, field)[idx] += eps
        getattr(minus, field)[idx] -= eps
        fd = (loss(plus) - loss(minus)) / (2 * eps)
        assert grad[idx] == pytest.approx(fd, rel=3e-2, abs=1e-2 * np.abs(grad).max()), (field, idx)


@pytest.mark.parametrize("factorised", [False, True])
def test_hand_transposed_vjp_matches_reverse_mode_ad(learned, factorised):
    """The frozen VJP transposes the decoders and the PSD by hand (gathers, no atomics);
    reverse-mode AD through the same kernels (``frozen=False``) gives the same gradients
    of every input, at batch 1 (per-vertex gathers) and 9 (GEMMs)."""
    psd = learned.pose_correctives
    if factorised:
        learned.pose_correctives = factorise(psd, learned.sample(64, seed=3, pose_scale=0.4).theta, 5)[0]
    try:
        for batch in (1, 9):
            p = learned.sample(batch, seed=batch + 20, pose_scale=0.4)
            w = np.random.default_rng(batch).normal(size=(batch, learned.n_vertices, 3)).astype(np.float32)
            grads = []
            for frozen in (True, False):
                q = p.to_drjit(requires_grad=True)
                out = learned(q, frozen=frozen)
                dr.backward(dr.sum(out.vertices.array * TensorXf(w).array) + dr.sum(out.joints.array))
                grads.append({f: dr.grad(getattr(q, f)).numpy().copy() for f in ("theta", "translation", "beta_b", "beta_f")})
            for field, value in grads[1].items():
                assert np.abs(value).max() > 0, field
                assert np.abs(grads[0][field] - value).max() <= 1e-5 * np.abs(value).max(), (batch, field)
    finally:
        learned.pose_correctives = psd


def test_trainable_learned_parts_run_in_front_with_gradients(learned):
    """Grad-enabled PSD weights take the in-front path: same output, and the gradient of
    an output-layer entry matches finite differences."""
    p = learned.sample(1, seed=6, pose_scale=0.4)
    w = np.random.default_rng(2).normal(size=(1, learned.n_vertices, 3)).astype(np.float32)
    psd = learned.pose_correctives
    reference = learned(p).vertices.numpy()
    weight = dr.detach(psd.output_weight)
    base = weight.numpy().copy()
    try:
        psd.output_weight = TensorXf(base)
        dr.enable_grad(psd.output_weight)
        assert learned._kernel_parts()[0].psd_hidden == 0  # trained parts leave the kernels
        out = learned(p.to_drjit())
        assert np.abs(out.vertices.numpy() - reference).max() < 2e-6
        dr.backward(dr.sum(out.vertices.array * TensorXf(w).array))
        grad = dr.grad(psd.output_weight).numpy()
        k = np.unravel_index(np.argmax(np.abs(grad)), grad.shape)
        values = []
        for sign in (1, -1):
            changed = base.copy()
            changed[k] += sign * 1e-2
            psd.output_weight = TensorXf(changed)
            values.append(float((learned(p).vertices.numpy() * w).sum()))
        assert grad[k] == pytest.approx((values[0] - values[1]) / 2e-2, rel=3e-2)
    finally:
        psd.output_weight = weight


def test_factorise_is_exact_at_the_output_layer_rank(ghuml):
    """A rank-3 output layer factorised to rank 3 reproduces the offsets; rank H is a no-op;
    a lower rank reports its error."""
    rng = np.random.default_rng(0)
    psd = initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=1, scale=3.0)
    low = rng.normal(size=(32, 3)) @ rng.normal(size=(3, 3 * ghuml.n_vertices)) * 1e-4
    psd.output_weight = TensorXf(low.astype(np.float32))
    theta = ghuml.sample(80, seed=2, pose_scale=0.4).theta
    exact, error = factorise(psd, theta, 3)
    assert exact.projection.shape == (32, 3) and exact.output_weight.shape == (3, 3 * ghuml.n_vertices)
    test = TensorXf(ghuml.sample(5, seed=9, pose_scale=0.4).theta.astype(np.float32))
    assert error < 1e-5
    assert np.abs(exact(test).numpy() - psd(test).numpy()).max() < 1e-6 * np.abs(psd(test).numpy()).max() + 1e-9
    assert factorise(psd, theta, 32) == (psd, 0.0)
    psd.output_weight = TensorXf(rng.normal(size=(32, 3 * ghuml.n_vertices)).astype(np.float32) * 1e-4)
    assert 0.05 < factorise(psd, theta, 3)[1] < 1.0
    again = type(psd).from_arrays(exact.arrays(), ghuml.skeleton)  # the asset round trip keeps the factors
    assert np.abs(again(test).numpy() - exact(test).numpy()).max() < 1e-9


def test_learned_model_replays_one_recording(learned):
    """The in-kernel arrays are cached: repeated calls (numpy inputs, grad-enabled tensors)
    replay one recording of the frozen primal and VJP instead of recording every call."""
    for seed in range(4):
        learned(learned.sample(3, seed=seed))
        q = learned.sample(3, seed=seed).to_drjit(requires_grad=True)
        dr.backward(dr.sum(learned(q).vertices.array))
    runner = learned._runner(3, learned._kernel_parts()[0])
    assert runner.primal.n_recordings == 1
    assert [f.n_recordings for f in runner._vjps.values()] == [1]


def test_frozen_functions_capture_no_traversed_python_state(learned):
    """dr.freeze traverses the globals and closure variables its function names on every
    call, tuples and dataclasses element by element: the runner hides the trained
    structure (hundreds of ints of PSD tables) and the VJP flags in a plain object."""
    import dataclasses
    import inspect

    learned(learned.sample(3, seed=0))
    dr.backward(dr.sum(learned(learned.sample(3, seed=0).to_drjit(requires_grad=True)).vertices.array))
    runner = learned._runner(3, learned._kernel_parts()[0])
    assert len(runner._vjps) == 1
    for frozen in (runner.primal, *runner._vjps.values()):
        captured = inspect.getclosurevars(frozen.f)
        for name, value in {**captured.nonlocals, **captured.globals}.items():
            traversed = isinstance(value, (tuple, list, dict)) or dataclasses.is_dataclass(value)
            assert not traversed, f"{frozen.f.__name__} captures {name} ({type(value).__name__})"


def test_psd_chunks_split_every_group_evenly():
    """The kernels' PSD chunks (GHUM's skeleton): every joint once, each chunk inside one
    group and at most PSD_CHUNK joints, a group's chunks as even as possible."""
    from ghum_dr.model_drjit import PSD_CHUNK, PSD_GROUPS, _psd_chunks
    skeleton = ghum_dr.load("ghum-artist").skeleton
    groups = tuple(PSD_GROUPS.index(j.group) for j in skeleton.joints)
    chunks = _psd_chunks(groups)
    assert sorted(j for chunk in chunks for j in chunk) == list(range(skeleton.n_joints))
    assert all(len({groups[j] for j in chunk}) == 1 and len(chunk) <= PSD_CHUNK for chunk in chunks)
    sizes = {}
    for chunk in chunks:
        sizes.setdefault(groups[chunk[0]], []).append(len(chunk))
    assert sorted(sizes[PSD_GROUPS.index("body")]) == [14, 14]
    assert all(max(s) - min(s) <= 1 for s in sizes.values())


@pytest.mark.parametrize("name", ["ghuml-trained", "ghum-trained"])
def test_shipped_trained_models_rest_and_translation(name):
    """The shipped trained models: zero parameters give ``rest_vertices`` / ``rest_joints``
    (PSD(0) = 0, decoder offsets folded into the mean), a root translation moves every
    vertex rigidly, and the PSD output layer is the factorised one the export writes."""
    if not ghum_dr.model_drjit.asset_path(name).is_file():
        pytest.skip(f"{name} is not installed")
    model = ghum_dr.load(name)
    assert model.shape_decoder is not None and model.pose_correctives is not None
    assert model._kernel_parts()[0].psd_rank == model.pose_correctives.projection.shape[1] == 8
    out = model(model.zero_params(1))
    assert np.abs(out.vertices.numpy()[0] - model.rest_vertices).max() < 2e-6
    assert np.abs(out.joints.numpy()[0] - model.rest_joints()).max() < 2e-6
    p = model.sample(1, seed=3)
    moved = p.numpy()
    moved.translation[0] = [0.3, -0.1, 0.2]
    shift = model(moved).vertices.numpy() - model(p).vertices.numpy()
    assert np.abs(shift - [0.3, -0.1, 0.2]).max() < 2e-6
