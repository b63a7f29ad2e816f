"""Rigged glTF 2.0 export of a GHUM/GHUML body (Blender, three.js, game engines).

What the file holds (one mesh, one skin, optionally one animation):

- Bind (rest) pose: the subject's rest mesh X~(beta_b, beta_f) — the A-pose with its body
  shape and facial expression applied — and its joint centres c(beta) (metres, Y up, the
  body facing +Z, as everywhere in ghum_dr). Normals, triangle indices and a skin-coloured
  PBR material.
- Skeleton: 63 joint nodes named as the skeleton table, parented as in the model; node
  translation = c_j - c_parent (the root: c_root + translation), node rotation = the model's
  local rotation F_j Rx Ry Rz F_j^T as a unit quaternion (x, y, z, w). Inverse bind matrices
  [I | -c_j] (joint frames at rest are axis-aligned, as in the model).
- Skin weights: the model's 4 influences per vertex (JOINTS_0 / WEIGHTS_0).
- The nodes' own TRS is the pose of ``params`` row ``index``; with ``animate=True`` every row
  of ``params`` is a keyframe (``fps``): rotation channels for all joints and a translation
  channel for the root.
- Pose-space deformation (trained models, a :class:`~ghum_dr.model_drjit.PoseSpaceDeformation`
  as ``model.pose_correctives``): D(theta) = sum_k h_k(theta) B_k is linear in its r latents
  h(theta) (the rank-r factorised output layer; r = 8 for the shipped models, or the H hidden
  units when not factorised), and glTF morph targets are added to the bind positions before
  skinning -- exactly where the model adds D(theta). So each basis row B_k (V, 3) becomes a
  morph target (POSITION deltas in the bind frame, named ``psd_<k>``), the mesh's default
  weights are h(theta) of the nodes' pose, and an animation also animates the mesh node's
  ``weights`` (h of every keyframe). The model's joint centres do not depend on D.

So glTF's skinning, sum_k w_k G_jk IBM_jk (x~ + sum_m h_m B_m), equals the model's eq. (3) on
the same shape: the exported posed mesh matches ``model(params)`` to float32 rounding (at the
keyframes: glTF interpolates quaternions and morph weights between them). Not representable,
and therefore left out: normal deltas of the morph targets (normals are the bind mesh's), any
other ``pose_correctives`` callable (a warning is issued; the bind mesh has its rest-pose
value, its pose dependence is dropped) and changing shape or expression over an animation
(all frames must share beta_b and beta_f).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

SKIN_COLOR = (0.80, 0.60, 0.50, 1.0)
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    from scipy.spatial.transform import Rotation

    shape = rotations.shape[:-2]
    q = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat()
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q.reshape(*shape, 4)


def pose_transforms(model, theta, translation, rest_joints):
    """Local joint transforms of poses: (rotations (T, J, 3, 3), translations (T, J, 3)).

    theta (T, n_dofs) radians, translation (T, 3) metres, rest_joints (J, 3) the subject's
    joint centres. Rotation j = F_j Rx Ry Rz F_j^T, translation j = c_j - c_parent (root:
    c_root + translation) — the model's forward kinematics, written as glTF node TRS.
    """
    from ghum_dr.kinematics import local_rotations

    s = model.skeleton
    frames = np.asarray(model.joint_frames, np.float64)
    theta = np.atleast_2d(np.asarray(theta, np.float64))
    local = frames @ local_rotations(s, theta) @ np.swapaxes(frames, -1, -2)
    offsets = np.array([rest_joints[j] - (rest_joints[p] if p >= 0 else 0.0)
                        for j, p in enumerate(s.parents)])
    trans = np.broadcast_to(offsets, (len(theta), *offsets.shape)).copy()
    root = int(np.flatnonzero(s.parents < 0)[0])
    trans[:, root] += np.atleast_2d(np.asarray(translation, np.float64))
    return local, trans


def _morph_targets(model, theta):
    """The PSD as morph targets: (bases (r, V, 3) bind-frame POSITION deltas, weights (T, r) =
    h(theta) of every pose), or None for a model without a :class:`PoseSpaceDeformation`.
    theta (T, n_dofs) radians."""
    from ghum_dr.model_drjit import PoseSpaceDeformation, TensorXf

    psd = model.pose_correctives
    if type(psd) is not PoseSpaceDeformation:
        return None
    bases = np.asarray(psd.output_weight.numpy(), np.float64).reshape(-1, model.n_vertices, 3)
    weights = psd.latents(TensorXf(np.asarray(theta, np.float32))).numpy().astype(np.float64)
    return bases, weights.reshape(len(theta), len(bases))


def _skin_arrays(model):
    """(V, 4) joint ids and weights (the model's current, possibly trained, weights;
    renormalised as glTF requires)."""
    joints = np.asarray(model.arrays["skin_joints"], np.int64)
    weights = np.asarray(model.trainable["skin_weights"].numpy(), np.float64).reshape(joints.shape)
    weights = np.where(weights > 0, weights, 0.0)
    return joints, weights / weights.sum(axis=1, keepdims=True)


def export_gltf(path, model, params, index: int = 0, animate: bool = False, fps: float = 30.0,
                name: str = "ghum") -> str:
    """Write a rigged glTF 2.0 body (``.glb`` binary or ``.gltf`` with an embedded buffer).

    model: a :class:`~ghum_dr.model_drjit.GhumModel`; params: :class:`Params` (numpy or
    Dr.Jit), batch B. The shape and expression of row ``index`` give the bind mesh; that
    row's pose is the nodes' pose. animate: every row becomes a keyframe at ``fps`` (the
    rows must share beta_b and beta_f). Returns the path. Atomic.
    """
    import pygltflib as g

    from ghum_dr.io import atomic_path, commit
    from ghum_dr.model_drjit import Params
    from ghum_dr.synth.render import vertex_normals

    path = Path(path)
    if path.suffix.lower() not in (".glb", ".gltf"):
        raise ValueError(f"glTF files end in .glb or .gltf, got {path.name!r}.")
    p = params.numpy()
    if not 0 <= index < p.batch_size:
        raise ValueError(f"index {index} is outside the {p.batch_size} rows of params.")
    if animate:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}.")
        if not (np.allclose(p.beta_b, p.beta_b[index]) and np.allclose(p.beta_f, p.beta_f[index])):
            raise ValueError("an animation needs one shape: all rows of params must share "
                             "beta_b and beta_f (glTF animates the skeleton only).")
    rows = slice(None) if animate else slice(index, index + 1)
    morphs = _morph_targets(model, p.theta[rows])
    if model.pose_correctives is not None and morphs is None:
        warnings.warn("model.pose_correctives is not a PoseSpaceDeformation, so it is not "
                      "representable as glTF morph targets; the export skins the rest-pose "
                      "shape and drops its pose dependence.", stacklevel=2)
    rest = Params(np.zeros_like(p.theta[index:index + 1]), np.zeros((1, 3)),
                  p.beta_b[index:index + 1], p.beta_f[index:index + 1])
    out = model(rest)
    rest_vertices = out.vertices.numpy()[0].astype(np.float64)
    rest_joints = out.joints.numpy()[0].astype(np.float64)
    faces = np.asarray(model.faces, np.int64)
    skin_joints, skin_weights = _skin_arrays(model)
    rotations, translations = pose_transforms(model, p.theta[rows], p.translation[rows], rest_joints)
    pose = index if animate else 0
    quats = _quaternions(rotations)

    blob = bytearray()
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="ghum_dr"))

    def add(array, component, kind, target=None, minmax=False):
        data = np.ascontiguousarray(array)
        while len(blob) % 4:
            blob.append(0)
        gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(blob),
                                             byteLength=data.nbytes, target=target))
        blob.extend(data.tobytes())
        count = data.shape[0] if kind != "SCALAR" or data.ndim > 0 else 1
        accessor = g.Accessor(bufferView=len(gltf.bufferViews) - 1, componentType=component,
                              count=int(count), type=kind)
        if minmax:
            flat = data.reshape(count, -1)
            accessor.min = flat.min(axis=0).tolist()
            accessor.max = flat.max(axis=0).tolist()
        gltf.accessors.append(accessor)
        return len(gltf.accessors) - 1

    position = add(rest_vertices.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)
    normal = add(vertex_normals(rest_vertices, faces), _FLOAT, "VEC3", _ARRAY_BUFFER)
    joints0 = add(skin_joints.astype(np.uint16), _USHORT, "VEC4", _ARRAY_BUFFER)
    weights0 = add(skin_weights.astype(np.float32), _FLOAT, "VEC4", _ARRAY_BUFFER)
    indices = add(faces.astype(np.uint32).ravel(), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER, minmax=True)
    ibm = np.tile(np.eye(4), (model.skeleton.n_joints, 1, 1))
    ibm[:, :3, 3] = -rest_joints
    inverse_bind = add(np.swapaxes(ibm, 1, 2).astype(np.float32).reshape(-1, 16), _FLOAT, "MAT4")

    gltf.materials.append(g.Material(name="skin", doubleSided=False, pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=list(SKIN_COLOR), metallicFactor=0.0, roughnessFactor=0.6)))
    primitive = g.Primitive(
        attributes=g.Attributes(POSITION=position, NORMAL=normal, JOINTS_0=joints0, WEIGHTS_0=weights0),
        indices=indices, material=0)
    gltf.meshes.append(g.Mesh(name=name, primitives=[primitive]))
    if morphs is not None:
        bases, morph_weights = morphs
        primitive.targets = [g.Attributes(POSITION=add(b.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER,
                                                          minmax=True)) for b in bases]
        gltf.meshes[0].weights = morph_weights[pose].tolist()
        gltf.meshes[0].extras = {"targetNames": [f"psd_{k}" for k in range(len(bases))]}
    s = model.skeleton
    children = [[] for _ in range(s.n_joints)]
    for j, parent in enumerate(s.parents):
        if parent >= 0:
            children[parent].append(j)
    for j, joint_name in enumerate(s.names):
        gltf.nodes.append(g.Node(name=joint_name, children=children[j] or None,
                                 translation=translations[pose, j].tolist(),
                                 rotation=quats[pose, j].tolist()))
    root = int(np.flatnonzero(s.parents < 0)[0])
    mesh_node = len(gltf.nodes)
    gltf.nodes.append(g.Node(name=f"{name}_mesh", mesh=0, skin=0))
    gltf.skins.append(g.Skin(name=f"{name}_skeleton", joints=list(range(s.n_joints)),
                             inverseBindMatrices=inverse_bind, skeleton=root))
    gltf.scenes.append(g.Scene(name=name, nodes=[root, mesh_node]))
    gltf.scene = 0
    if animate:
        times = add((np.arange(p.batch_size) / float(fps)).astype(np.float32), _FLOAT, "SCALAR", minmax=True)
        animation = g.Animation(name=f"{name}_poses", samplers=[], channels=[])
        for j in range(s.n_joints):
            animation.samplers.append(g.AnimationSampler(
                input=times, output=add(quats[:, j].astype(np.float32), _FLOAT, "VEC4"),
                interpolation="LINEAR"))
            animation.channels.append(g.AnimationChannel(
                sampler=len(animation.samplers) - 1, target=g.AnimationChannelTarget(node=j, path="rotation")))
        animation.samplers.append(g.AnimationSampler(
            input=times, output=add(translations[:, root].astype(np.float32), _FLOAT, "VEC3"),
            interpolation="LINEAR"))
        animation.channels.append(g.AnimationChannel(
            sampler=len(animation.samplers) - 1, target=g.AnimationChannelTarget(node=root, path="translation")))
        if morphs is not None:  # one scalar per target and keyframe, keyframe-major
            animation.samplers.append(g.AnimationSampler(
                input=times, output=add(morphs[1].astype(np.float32).ravel(), _FLOAT, "SCALAR"),
                interpolation="LINEAR"))
            animation.channels.append(g.AnimationChannel(
                sampler=len(animation.samplers) - 1, target=g.AnimationChannelTarget(node=mesh_node, path="weights")))
        gltf.animations.append(animation)
    gltf.buffers.append(g.Buffer(byteLength=len(blob)))
    gltf.set_binary_blob(bytes(blob))
    final, tmp = atomic_path(path)
    try:
        if final.suffix.lower() == ".glb":
            gltf.save_binary(str(tmp))
        else:
            gltf.convert_buffers(g.BufferFormat.DATAURI)
            gltf.save_json(str(tmp))
        return commit(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()


# ---------------------------------------------------------------------------- reading back
def _accessor(gltf, blob, index):
    sizes = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
    dtypes = {_FLOAT: np.float32, _USHORT: np.uint16, _UINT: np.uint32, 5121: np.uint8}
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    width = sizes[acc.type]
    data = np.frombuffer(blob, dtypes[acc.componentType], acc.count * width, start)
    return data.reshape(acc.count, width) if width > 1 else data


def skin_gltf(path, frame: int | None = None) -> dict:
    """Read a skinned glTF file (pygltflib) and pose it with glTF's own skinning rule.

    Returns ``vertices`` (V, 3) = sum_k w_k G_jk IBM_jk (x_bind + sum_m h_m d_m) (G from the
    nodes' TRS, morph weights h from the mesh's default ``weights``; both from keyframe
    ``frame`` of the first animation when given), ``bind_vertices`` (V, 3) (without the
    morph targets), ``morph_weights`` (M,) (h; empty without morph targets), ``faces``
    (F, 3), ``joint_names`` and ``joints`` (J, 3) world joint positions. A reader
    independent of ghum_dr's model code, for checking exports.
    """
    import pygltflib as g
    from scipy.spatial.transform import Rotation

    gltf = g.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    if blob is None:  # .gltf with a data URI
        gltf.convert_buffers(g.BufferFormat.BINARYBLOB)
        blob = gltf.binary_blob()
    prim = gltf.meshes[0].primitives[0]
    bind = _accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    faces = _accessor(gltf, blob, prim.indices).reshape(-1, 3).astype(np.int64)
    joints0 = _accessor(gltf, blob, prim.attributes.JOINTS_0).astype(np.int64)
    weights0 = _accessor(gltf, blob, prim.attributes.WEIGHTS_0).astype(np.float64)
    targets = [_accessor(gltf, blob, t["POSITION"]).astype(np.float64)  # pygltflib reads targets as dicts
               for t in prim.targets or []]
    mesh_node = next(i for i, node in enumerate(gltf.nodes) if node.mesh == 0)
    morph_weights = np.array(gltf.meshes[0].weights or [0.0] * len(targets), np.float64)
    skin = gltf.skins[0]
    ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    n = len(gltf.nodes)
    trs = [(np.array(node.translation or [0, 0, 0], np.float64),
            np.array(node.rotation or [0, 0, 0, 1], np.float64)) for node in gltf.nodes]
    if frame is not None:
        trs = [list(x) for x in trs]
        for channel in gltf.animations[0].channels:
            sampler = gltf.animations[0].samplers[channel.sampler]
            values = _accessor(gltf, blob, sampler.output).astype(np.float64)
            if channel.target.path == "weights" and channel.target.node == mesh_node:
                morph_weights = values.reshape(-1, len(targets))[frame]
            elif channel.target.path in ("translation", "rotation"):
                trs[channel.target.node][0 if channel.target.path == "translation" else 1] = values[frame]
    local = np.tile(np.eye(4), (n, 1, 1))
    for i, (t, q) in enumerate(trs):
        local[i, :3, :3] = Rotation.from_quat(q).as_matrix()
        local[i, :3, 3] = t
    parent = {c: i for i, node in enumerate(gltf.nodes) for c in (node.children or [])}
    world = [None] * n

    def world_of(i):
        if world[i] is None:
            world[i] = local[i] if i not in parent else world_of(parent[i]) @ local[i]
        return world[i]

    skin_mats = np.stack([world_of(j) for j in skin.joints]) @ ibm       # (J, 4, 4)
    blended = np.einsum("vk,vkij->vij", weights0, skin_mats[joints0])    # (V, 4, 4)
    morphed = bind + sum(h * d for h, d in zip(morph_weights, targets))  # glTF: morph, then skin
    vertices = np.einsum("vij,vj->vi", blended[:, :3, :3], morphed) + blended[:, :3, 3]
    return {"vertices": vertices, "bind_vertices": bind, "morph_weights": morph_weights, "faces": faces,
            "joint_names": [gltf.nodes[j].name for j in skin.joints],
            "joints": np.stack([world_of(j)[:3, 3] for j in skin.joints])}
