"""End-to-end model learning (paper sec. 3): shape and expression VAEs, pose-space
deformation, joint-centre correction, skinning weights, the pose estimator and the
block-coordinate-descent loop. See ``docs/training.md``; ``ghum-dr train CONFIG``.
"""
