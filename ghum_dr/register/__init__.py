"""Scan registration (the paper's supplementary section 1).

``register_scan(scan, model)`` registers the GHUM or GHUML template to a scan: initial
alignment, a fit in the model's pose and shape space, then free-form per-vertex affine
deformation under the as-conformal-as-possible prior (:mod:`ghum_dr.register.acap`), all by
Gauss-Newton / Levenberg-Marquardt with closed-form Jacobians. ``triangulate`` is the robust
landmark triangulation of supp. eq. 9; ``registration_metrics`` the Table 1 metrics;
``fuse_rest_shape`` a subject's rest shape from its neutral body and close-up scans (supp.
1.1), ``register_posed`` / ``register_subject`` posed scans pulled towards it (supp. 1.2).
"""
from ghum_dr.register.acap import ACAP, mesh_edges
from ghum_dr.register.fusion import (FusionConfig, RestShape, SubjectScan, fuse_rest_shape, register_neutral,
                                     register_posed, register_subject)
from ghum_dr.register.metrics import region_masks, registration_metrics
from ghum_dr.register.output import save_registration
from ghum_dr.register.register import Landmarks, RegisterConfig, Registration, RegistrationWarning, register_scan
from ghum_dr.register.scan import Scan, ScanError, load_scan, prepare_scan
from ghum_dr.register.triangulate import Triangulation, triangulate

__all__ = ["register_scan", "Registration", "RegistrationWarning", "RegisterConfig", "Landmarks", "Scan", "ScanError",
           "load_scan", "prepare_scan", "ACAP", "mesh_edges", "triangulate", "Triangulation",
           "registration_metrics", "region_masks", "save_registration", "fuse_rest_shape", "register_neutral",
           "register_posed", "register_subject", "FusionConfig", "RestShape", "SubjectScan"]
