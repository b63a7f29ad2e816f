"""Interchange formats: rigged glTF 2.0 bodies (:func:`export_gltf`, read back by
:func:`skin_gltf`)."""
from ghum_dr.export.gltf import export_gltf, pose_transforms, skin_gltf

__all__ = ["export_gltf", "skin_gltf", "pose_transforms"]
