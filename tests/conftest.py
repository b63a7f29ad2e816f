"""Shared fixtures: models are loaded once per test session (first Dr.Jit compile ~5 s)."""
import os

import numpy as np
import pytest

import ghum_dr

SHARED_DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


@pytest.fixture(scope="session")
def ghum():
    return ghum_dr.load("ghum")


@pytest.fixture(scope="session")
def ghuml():
    if not ghum_dr.model_drjit.asset_path("ghuml").is_file():
        pytest.skip("GHUML asset not built")
    return ghum_dr.load("ghuml")


@pytest.fixture(params=["ghum", "ghuml"], scope="session")
def model(request):
    return request.getfixturevalue(request.param)


_NAMED = {}  # one instance per named model for the whole session


def load_named(request, name):
    """Model ``name`` by name, whatever ``load("ghum")`` is: the default fixture's instance
    when both names load the same asset (one set of compiled kernels), skipped when absent."""
    files = ghum_dr.model_drjit.MODEL_FILES
    default = ghum_dr.model_drjit.model_family(name)
    if files[name] == files[default]:
        return request.getfixturevalue(default)
    if not ghum_dr.model_drjit.asset_path(name).is_file():
        pytest.skip(f"{name} asset not installed")
    if name not in _NAMED:
        _NAMED[name] = ghum_dr.load(name)
    return _NAMED[name]


@pytest.fixture(scope="session")
def ghum_artist(request):
    """The artist GHUM (for tests of artist-only properties: linear spaces, no PSD)."""
    return load_named(request, "ghum-artist")


@pytest.fixture(scope="session")
def ghuml_artist(request):
    return load_named(request, "ghuml-artist")


@pytest.fixture(scope="session")
def ghum_trained(request):
    return load_named(request, "ghum-trained")


@pytest.fixture(params=["ghum-artist", "ghuml-artist"], scope="session")
def artist_model(request):
    return load_named(request, request.param)


@pytest.fixture(params=["ghum-artist", "ghuml-artist", "ghum-trained", "ghuml-trained"], scope="session")
def any_model(request):
    """Every shipped kind: artist (linear, no PSD) and trained (VAE decoders, rank-8 PSD)."""
    return load_named(request, request.param)


def rest_params(model, batch=1):
    """Numpy Params of the mean body in the rest pose."""
    return model.zero_params(batch)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def one_thread():
    """Bit-reproducible Dr.Jit runs (``ghum_dr.deterministic``): float scatter reductions are
    order-dependent with 2 threads, and optimisations amplify that noise."""
    with ghum_dr.deterministic():
        yield
