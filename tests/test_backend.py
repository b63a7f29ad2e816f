"""Back-end set-up: libLLVM discovery, kernel cache, variant selection errors."""
import os

import pytest

from ghum_dr import backend


def test_finds_llvm_16_or_newer(tmp_path):
    for name in ("libLLVM-14.so.1", "libLLVM-15.so", "libLLVM.so.19.1", "libLLVM-17.so"):
        (tmp_path / name).write_bytes(b"")
    assert os.path.basename(backend.find_libllvm([str(tmp_path)])) == "libLLVM.so.19.1"


def test_no_suitable_llvm(tmp_path):
    (tmp_path / "libLLVM-15.so").write_bytes(b"")
    assert backend.find_libllvm([str(tmp_path)]) is None
    assert "apt-get install libllvm19" in backend.INSTALL_HINT


def test_environment_configured():
    assert os.environ["DRJIT_LIBLLVM_PATH"]
    assert os.path.isdir(os.environ["DRJIT_CACHE_DIR"])
    assert backend.variant() == "llvm_ad_rgb"


def test_unknown_variant():
    with pytest.raises(backend.BackendError, match="not available"):
        backend.set_variant("scalar_spectral_unknown")


def test_cuda_without_gpu():
    import drjit as dr

    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("a CUDA device is present")
    with pytest.raises(backend.BackendError, match="CUDA"):
        backend.set_variant("cuda_ad_rgb")
    assert backend.variant() == "llvm_ad_rgb"


def test_deterministic_runs_on_one_thread_and_restores(any_model):
    """Inside ``ghum_dr.deterministic()`` Dr.Jit runs on one thread, so the same batch-64
    forward + backward (scatter-add reductions in every gradient) is bit-identical; the
    thread count comes back afterwards, also after an error."""
    import drjit as dr
    import numpy as np

    import ghum_dr

    before = dr.thread_count()
    p = any_model.sample(64, seed=4, pose_scale=0.3)

    def gradient():
        q = p.to_drjit(requires_grad=True)
        dr.backward(dr.sum(any_model(q).vertices.array * dr.arange(type(q.theta.array), 3 * 64 * any_model.n_vertices)))
        return dr.grad(q.theta).numpy().copy()

    with ghum_dr.deterministic():
        assert dr.thread_count() == 1
        first, second = gradient(), gradient()
    assert np.array_equal(first, second)
    assert dr.thread_count() == before
    with pytest.raises(RuntimeError), ghum_dr.deterministic():
        raise RuntimeError("inside")
    assert dr.thread_count() == before


def test_gradients_right_after_a_deterministic_block(any_model):
    """A frozen function recorded on one thread (inside ``deterministic()``) and replayed
    on two reduced its per-thread gradient copies wrongly: about one backward pass in four
    was off by up to 98 % (seen as an intermittent finite-difference failure in CI). The
    frozen functions are now kept per thread count."""
    import drjit as dr
    import numpy as np

    import ghum_dr

    p = any_model.sample(3, seed=5, pose_scale=0.3)  # a batch size no other test records
    weights = np.random.default_rng(0).normal(size=3 * 3 * any_model.n_vertices)

    def gradient():
        q = p.to_drjit(requires_grad=True)
        w = type(q.theta.array)(weights.astype(np.float32))
        dr.backward(dr.sum(any_model(q).vertices.array * w))
        return dr.grad(q.theta).numpy().copy()

    with ghum_dr.deterministic():
        reference = gradient()
    scale = np.abs(reference).max()
    worst = max(np.abs(gradient() - reference).max() for _ in range(24)) / scale
    assert worst < 1e-4, worst
