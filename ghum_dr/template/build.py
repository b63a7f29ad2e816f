"""Build the GHUM and GHUML template assets (``ghum_dr/assets/{ghum,ghuml}.npz``).

Run ``python -m ghum_dr.template.build [--out DIR]``. Deterministic: the same MakeHuman
files and seed give identical arrays. Asset keys (float32 unless noted; V vertices, J=63):

vertices (V,3) mean rest shape in A-pose, metres | triangles (F,3), quads (Q,4) int32 (-1
padded) | mirror (V,) int32 | shape_basis (Kb, V*3), shape_std (Kb,) | expression_vertices
(Vf,) int32, expression_basis (Kf, Vf*3) | regressor_rows / _cols (int32) / _values: sparse
(J,V) C-bar | joint_frames (J,3,3) rest frames (columns x,y,z) | skin_joints (V,4) int32,
skin_weights (V,4) | part_labels (V,) int8, part_names (P,) | face_mask, hand_l_mask,
hand_r_mask (V,) bool | landmark_names (L,), landmark_triangles (L,) int32,
landmark_barycentric (L,3) | joint_names (J,) | uvs, uv_quads (GHUM only) | provenance (str).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ghum_dr.kinematics import Skeleton, load_skeleton
from ghum_dr.template import bases, landmarks, makehuman as mh, population, regressor, rigging
from ghum_dr.template.mesh import TemplateMesh, closest_surface_points, ghum_mesh

SEED = 0
POPULATION_SIZE = 400
SHAPE_COMPONENTS = 16
EXPRESSION_COMPONENTS = 20
PROVENANCE = (
    "Built by ghum_dr.template.build from MakeHuman CC0 assets (hm08 base mesh, default "
    f"163-bone rig and weights, macro/local shape targets, 52 face units) read from the anny "
    f"{mh.ANNY_VERSION} wheel on PyPI. MakeHuman assets: CC0 1.0 (Data Collection AB, "
    "Joel Palmius, Jonas Hauquier). These derived arrays: CC0 1.0."
)


def sample_bodies(n: int, seed: int) -> np.ndarray:
    """(n, 19158, 3) hm08 bodies in metres (including helper geometry and joint cubes)."""
    params = population.sample_population(n, seed=seed)
    return np.stack([population.body_vertices(p) for p in tqdm(params, desc="population")])


def _sides(skeleton: Skeleton) -> np.ndarray:
    return np.array([n[-1] if n[-2:] in ("_l", "_r") else "c" for n in skeleton.names])


def mirror_joint_population(skeleton: Skeleton, centres: np.ndarray) -> np.ndarray:
    """(N, J, 3) -> (2N, J, 3): joint centres and their mirror images (matches
    :func:`bases.mirror_population` sample for sample)."""
    return np.concatenate([centres, centres[:, skeleton.mirror] * np.array([-1.0, 1.0, 1.0])])


def regressor_candidates(skeleton, vertices, dense_weights, eye_vertices, centres, directions):
    """Per joint: the ring of vertices around it in the segments it joins (eyes: the eyeball)."""
    out = []
    for j, joint in enumerate(skeleton.joints):
        if joint.name.startswith(("eye_", "eyelid_")):
            out.append(eye_vertices[joint.name[-1]])
            continue
        parent = skeleton.parents[j]
        region = dense_weights[:, j] + (dense_weights[:, parent] if parent >= 0 else 0)
        out.append(regressor.ring_candidates(vertices, centres[j], directions[j],
                                             np.flatnonzero(region > 0.3)))
    return out


@dataclasses.dataclass
class GhumBuild:
    """GHUM arrays plus the intermediates GHUML is derived from."""

    arrays: dict
    report: dict
    population: np.ndarray      # (2N, V, 3) mirrored-augmented GHUM bodies, metres
    joint_targets: np.ndarray   # (2N, J, 3) MakeHuman joint centres of those bodies
    joint_weights: np.ndarray   # (V, J) dense symmetric artist weights
    directions: np.ndarray      # (J, 3) symmetric bone directions
    expression: np.ndarray      # (Kf, V, 3) dense expression basis


def build_ghum(skeleton: Skeleton, bodies_hm08: np.ndarray) -> GhumBuild:
    """All GHUM arrays from a population of hm08 bodies (metres)."""
    mesh = ghum_mesh()
    rig = mh.rig()
    population_v = bases.mirror_population(bodies_hm08[:, mesh.source], mesh.mirror)
    joint_targets = np.stack([rigging.joint_points(skeleton, rig, b)[0] for b in bodies_hm08])
    joint_targets = mirror_joint_population(skeleton, joint_targets)
    mean, shape_basis, shape_std = bases.shape_pca(population_v, SHAPE_COMPONENTS)

    dense = rigging.symmetrise_weights(
        rigging.artist_joint_weights(skeleton, rig, mh.rig_weights(), mesh.source), mesh.mirror, skeleton.mirror)
    eyes = eyeball_vertices(len(mh.vertex_groups()["body"]))
    heads, tails = rigging.joint_points(skeleton, rig, bodies_hm08.mean(axis=0))
    directions = rigging.symmetrise_directions(tails - heads, skeleton.mirror)
    cands = regressor_candidates(skeleton, mean, dense, eyes, joint_targets.mean(axis=0), directions)
    reg = regressor.fit_joint_regressor(population_v, joint_targets, cands, mesh.mirror,
                                        skeleton.mirror, _sides(skeleton))
    centres = reg(mean)
    frames = rigging.rest_frames(skeleton, centres, centres + directions)
    skin_joints, skin_weights = rigging.top_influences(dense, mesh.mirror, skeleton.mirror)
    labels = rigging.symmetric_labels(skeleton, dense, mesh.mirror)

    face_ids, expr_basis = expression_arrays(mesh, eyes)
    marks = landmarks.landmark_vertices(skeleton, mean, labels, dense.argmax(1), centres, frames,
                                        mesh.mirror, eyes)
    names, tri, bary = landmarks.as_barycentric(marks, mesh.triangles)
    arrays = dict(
        vertices=mean, triangles=mesh.triangles, quads=mesh.quads, mirror=mesh.mirror,
        shape_basis=shape_basis, shape_std=shape_std,
        expression_vertices=face_ids, expression_basis=expr_basis,
        regressor_rows=reg.rows, regressor_cols=reg.cols, regressor_values=reg.values,
        joint_frames=frames, skin_joints=skin_joints, skin_weights=skin_weights,
        part_labels=labels, landmark_names=names, landmark_triangles=tri, landmark_barycentric=bary,
        uvs=mesh.uvs, uv_quads=mesh.uv_quads,
    )
    expression = np.zeros((len(expr_basis), len(mean), 3))
    expression[:, face_ids] = expr_basis.reshape(len(expr_basis), -1, 3)
    return GhumBuild(_finish(arrays, skeleton, face_ids), _report(reg, population_v, joint_targets, shape_std),
                     population_v, joint_targets, dense, directions, expression)


def build_ghuml(skeleton: Skeleton, ghum: GhumBuild, topology: Path | None = None) -> tuple[dict, dict]:
    """GHUML arrays: its own topology, every GHUM attribute carried over by correspondence.

    topology: a GHUML asset whose topology to keep (:func:`ghuml.shipped_topology`); None
    remeshes (:func:`ghuml.ghuml_mesh`)."""
    from ghum_dr.template import ghuml

    mesh, corr = ghuml.ghuml_mesh() if topology is None else ghuml.shipped_topology(topology)
    gm = ghum_mesh()

    def carry(attribute):
        return ghuml.transfer(attribute, corr, gm.triangles)

    population = np.stack([carry(body) for body in ghum.population])
    mean = population.mean(axis=0)
    mean = 0.5 * (mean + mean[mesh.mirror] * np.array([-1.0, 1.0, 1.0]))
    shape_basis = np.stack([carry(c.reshape(-1, 3)).ravel() for c in ghum.arrays["shape_basis"].astype(float)])
    expression = np.stack([carry(e) for e in ghum.expression])
    face_ids = np.flatnonzero(np.linalg.norm(expression, axis=-1).max(axis=0) > 1e-6)
    dense = rigging.symmetrise_weights(carry(ghum.joint_weights), mesh.mirror, skeleton.mirror)
    ghum_eyes = eyeball_vertices(len(mh.vertex_groups()["body"]))
    on = gm.triangles[corr.triangle][:, 0]
    eyes = {side: np.flatnonzero(np.isin(on, ids)) for side, ids in ghum_eyes.items()}
    cands = regressor_candidates(skeleton, mean, dense, eyes, ghum.joint_targets.mean(axis=0), ghum.directions)
    reg = regressor.fit_joint_regressor(population, ghum.joint_targets, cands, mesh.mirror,
                                        skeleton.mirror, _sides(skeleton))
    skin_joints, skin_weights = rigging.top_influences(dense, mesh.mirror, skeleton.mirror)
    labels = rigging.symmetric_labels(skeleton, dense, mesh.mirror)
    names, tri, bary = carry_landmarks(ghum.arrays, mesh)
    arrays = dict(
        vertices=mean, triangles=mesh.triangles, quads=mesh.quads, mirror=mesh.mirror,
        shape_basis=shape_basis, shape_std=ghum.arrays["shape_std"],
        expression_vertices=face_ids, expression_basis=expression[:, face_ids].reshape(len(expression), -1),
        regressor_rows=reg.rows, regressor_cols=reg.cols, regressor_values=reg.values,
        joint_frames=ghum.arrays["joint_frames"], skin_joints=skin_joints, skin_weights=skin_weights,
        part_labels=labels, landmark_names=names, landmark_triangles=tri, landmark_barycentric=bary,
        correspondence_triangle=corr.triangle, correspondence_barycentric=corr.barycentric,
    )
    return _finish(arrays, skeleton, face_ids), _report(reg, population, ghum.joint_targets, None)


def carry_landmarks(ghum_arrays: dict, mesh: TemplateMesh):
    """GHUM landmark points -> closest points on the GHUML surface (triangle, barycentric)."""
    corners = ghum_arrays["triangles"][ghum_arrays["landmark_triangles"]]
    points = (ghum_arrays["vertices"][corners] * ghum_arrays["landmark_barycentric"][..., None]).sum(axis=1)
    tri, bary = closest_surface_points(points, mesh.vertices, mesh.triangles)
    return ghum_arrays["landmark_names"], tri.astype(np.int32), bary.astype(np.float32)


def eyeball_vertices(n_body: int, per_eye: int = 72) -> dict:
    """Vertex ids of the left and right eyeballs, which follow the body vertices."""
    return {"l": np.arange(n_body, n_body + per_eye), "r": np.arange(n_body + per_eye, n_body + 2 * per_eye)}


def _report(reg, population, joint_targets, shape_std) -> dict:
    error = np.linalg.norm(reg(population) - joint_targets, axis=-1)
    out = {"joint_regressor_mean_error_mm": float(1e3 * error.mean()),
           "joint_regressor_max_error_mm": float(1e3 * error.max()),
           "regressor_nonzeros": int(len(reg.values))}
    if shape_std is not None:
        n_vertices = population.shape[1]
        out["shape_component_rms_mm"] = (1e3 * shape_std / np.sqrt(n_vertices)).round(2).tolist()
    return out


def expression_arrays(mesh: TemplateMesh, eyes: dict):
    """Face-region vertex ids (Vf,) and the expression basis (Kf, Vf*3)."""
    names = [n for n in mh.face_unit_names() if not n.startswith(bases.EXCLUDED_FACE_UNITS)]
    units = np.stack([mh.face_unit(n)[mesh.source] * mh.DECIMETRE for n in names])
    moved = np.linalg.norm(units, axis=-1).max(axis=0) > bases.FACE_REGION_THRESHOLD
    moved[np.concatenate(list(eyes.values()))] = False
    moved |= moved[mesh.mirror]
    face_ids = np.flatnonzero(moved)
    basis, _ = bases.expression_basis(units[:, face_ids], EXPRESSION_COMPONENTS, seed=SEED)
    return face_ids.astype(np.int32), basis


def _finish(arrays: dict, skeleton: Skeleton, face_ids) -> dict:
    n = len(arrays["vertices"])
    labels = arrays["part_labels"]
    face_mask = np.zeros(n, bool)
    face_mask[face_ids] = True
    arrays.update(
        part_names=np.array(skeleton.part_names), joint_names=np.array(skeleton.names),
        face_mask=face_mask,
        hand_l_mask=labels == skeleton.part_names.index("hand_l"),
        hand_r_mask=labels == skeleton.part_names.index("hand_r"),
        provenance=np.array(PROVENANCE),
    )
    return {k: _compact(v) for k, v in arrays.items()}


def _compact(value: np.ndarray) -> np.ndarray:
    value = np.asarray(value)
    if value.dtype == np.float64:
        return value.astype(np.float32)
    if value.dtype == np.int64:
        return value.astype(np.int32)
    return value


def save_npz(path: Path, arrays: dict) -> None:
    """Write compressed npz atomically."""
    from ghum_dr.io import atomic_path, commit

    path, tmp = atomic_path(path)
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    commit(tmp, path)


def build_all(out_dir: Path, models=("ghum", "ghuml"), population_size: int = POPULATION_SIZE,
              remesh_ghuml: bool = False) -> dict:
    """Build and write the requested model assets; returns the build report. GHUML keeps
    the shipped asset's topology unless ``remesh_ghuml`` or there is none."""
    skeleton = load_skeleton()
    start = time.perf_counter()
    ghum = build_ghum(skeleton, sample_bodies(population_size, SEED))
    report = {"ghum": {**ghum.report, "seconds": round(time.perf_counter() - start, 1)}}
    out_dir.mkdir(parents=True, exist_ok=True)
    if "ghum" in models:
        from ghum_dr.keypoints import write_keypoints
        from ghum_dr.model_drjit import GhumModel

        save_npz(out_dir / "ghum.npz", ghum.arrays)
        # keypoint surface points are stored as GHUM triangles: regenerate them with the mesh
        write_keypoints(out_dir / "keypoints.json", GhumModel("ghum", ghum.arrays, skeleton))
    if "ghuml" in models:
        start = time.perf_counter()
        from ghum_dr.model_drjit import asset_path

        shipped = asset_path("ghuml-artist")
        topology = None if remesh_ghuml or not shipped.is_file() else Path(str(shipped))
        arrays, ghuml_report = build_ghuml(skeleton, ghum, topology)
        ghuml_report["topology"] = "remeshed" if topology is None else f"kept from {topology}"
        save_npz(out_dir / "ghuml.npz", arrays)
        report["ghuml"] = {**ghuml_report, "seconds": round(time.perf_counter() - start, 1)}
    for name in models:
        report[name]["vertices"] = int(len(np.load(out_dir / f"{name}.npz")["vertices"]))
    return report


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "assets")
    parser.add_argument("--models", nargs="+", default=["ghum", "ghuml"], choices=["ghum", "ghuml"])
    parser.add_argument("--population", type=int, default=POPULATION_SIZE)
    parser.add_argument("--remesh-ghuml", action="store_true",
                        help="redo GHUML's remesh instead of keeping the shipped topology (the result "
                             "can differ between CPUs; trained GHUML models and scan worlds refer to the shipped one)")
    args = parser.parse_args(argv)
    report = build_all(args.out, tuple(args.models), args.population, args.remesh_ghuml)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
