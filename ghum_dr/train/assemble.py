"""Model arrays from learned components: the training model and the shipped assets.

:func:`model_arrays` is the one place where a VAE, the PSD network, skinning weights and
the joint-regressor correction become arrays of a :class:`ghum_dr.model_drjit.GhumModel`
(the asset format of ``ghum_dr/assets/*.npz``, plus ``shape_decoder_*``,
``expression_decoder_*`` and ``psd_*``).
"""
from __future__ import annotations

import numpy as np

from ghum_dr.model_drjit import GhumModel


def model_arrays(artist: dict, shape=None, expression=None, skin_weights=None, regressor=None,
                 psd=None, provenance: str = "") -> dict:
    """``artist`` arrays with the given learned parts swapped in (numpy; None keeps what
    ``artist`` has, learned parts included: a replaced space drops its old decoder).

    shape / expression: a :class:`~ghum_dr.train.vae.VAE` (mean, basis and decoder MLP) or
    a (mean, basis) pair for the linear (PCA) variant; skin_weights (V, I); regressor
    (rows, cols, values); psd: a PoseSpaceDeformation.
    """
    replaced = tuple(prefix for prefix, part in (("shape_decoder_", shape), ("expression_decoder_", expression),
                                                 ("psd_", psd)) if part is not None)
    out = {k: v for k, v in artist.items() if not (replaced and k.startswith(replaced))}
    if shape is not None:
        mean, basis, decoder = _parts(shape)
        out["vertices"] = mean.reshape(-1, 3).astype(np.float32)
        out["shape_basis"] = basis.astype(np.float32)
        out["shape_std"] = np.ones(len(basis), np.float32)
        if decoder is not None:
            out.update(decoder.arrays("shape_decoder"))
    if expression is not None:
        _, basis, decoder = _parts(expression)
        out["expression_basis"] = basis.astype(np.float32)
        if decoder is not None:
            out.update(decoder.arrays("expression_decoder"))
    if skin_weights is not None:
        out["skin_weights"] = np.asarray(skin_weights, np.float32).reshape(artist["skin_weights"].shape)
    if regressor is not None:
        rows, cols, values = regressor
        out["regressor_rows"], out["regressor_cols"] = np.asarray(rows, np.int32), np.asarray(cols, np.int32)
        out["regressor_values"] = np.asarray(values, np.float32)
    if psd is not None:
        out.update(psd.arrays())
    if provenance:
        out["provenance"] = np.array(str(artist.get("provenance", "")) + " " + provenance)
    return out


def _parts(space):
    if isinstance(space, tuple):
        mean, basis = space
        return np.asarray(mean), np.asarray(basis), None
    return space.mean.numpy().ravel(), space.basis.numpy(), space.decoder


def build_model(name: str, arrays: dict, skeleton) -> GhumModel:
    return GhumModel(name, arrays, skeleton)
