"""The scan world: a GHS3D-like synthetic dataset of textured 3D scans with ground truth.

Subjects from MakeHuman's shape targets, posed with MakeHuman's full artist rig and
dual-quaternion skinning, scanned by virtual range cameras (holes, noise, outliers),
coloured with a procedural albedo and MakeHuman's region masks. See ``docs/world.md``.

    from ghum_dr.world import World, generate_world
    world = generate_world("out/world", subjects=3, poses=2, seed=0)
    item = World.open("out/world").items_in(split="train", kind="body")[0]
    scan, truth = item.load_scan(), item.load_truth()
"""
from ghum_dr.world.dataset import KINDS, POSE_KINDS, SPLITS, Scan, Truth, World, WorldError, WorldItem
from ghum_dr.world.generate import WorldConfig, generate_world

__all__ = ["World", "WorldItem", "Scan", "Truth", "WorldError", "WorldConfig", "generate_world",
           "KINDS", "POSE_KINDS", "SPLITS"]
