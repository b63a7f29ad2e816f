"""ghum_dr: GHUM and GHUML statistical 3D human models fitted by differentiable rendering.

Quick start::

    import ghum_dr
    model = ghum_dr.load("ghum")            # or "ghuml"
    params = model.sample(seed=0)            # shape, expression and pose
    out = model(params)                      # posed vertices, joints, faces
"""
from ghum_dr import backend  # noqa: F401  (selects libLLVM and the Mitsuba variant first)
from ghum_dr.backend import deterministic
from ghum_dr.kinematics import load_skeleton
from ghum_dr.model_drjit import GhumModel, Output, Params, ParamsError, available_models, load

__version__ = "0.1.0"

__all__ = ["GhumModel", "Output", "Params", "ParamsError", "available_models", "deterministic", "load",
           "load_skeleton"]
