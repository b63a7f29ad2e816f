"""Generating a scan world: subjects, poses, scans, ground truth, manifest; resumable.

``generate_world(out, subjects=N, poses=M, seed=S)`` plans, per subject, one neutral
A-pose body scan, ``poses`` posed body scans (mocap frames alternating with random poses
when ``ghum_dr.prior`` ships mocap, else random poses), ``heads`` head close-ups with
expressions and ``hands`` hand close-ups with gestures (left, right, left, ...). Subjects
are split by subject into train / val / test.

Determinism: subject k is the k-th draw of ``sample_population(subjects,
population_seed(seed))`` -- a stream of its own, so no world subject is one of the bodies
the template's shape space was built from (``sample_population(400, 0)``); every
item draws from its own generator seeded by (seed, subject, item index), so an item is the
same whether generated in one run, after a resume, or alone.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ghum_dr.io import atomic_path, commit
from ghum_dr.kinematics import load_skeleton
from ghum_dr.template import makehuman as mh
from ghum_dr.template import population as pop
from ghum_dr.template.mesh import ghum_mesh
from ghum_dr.world import appearance, rig, scanner
from ghum_dr.world import poses as pose_sources
from ghum_dr.world.dataset import FORMAT, World, WorldError, WorldItem, write_ply

MAX_HELD_OUT = 4  # the paper holds out 4 validation + 4 test subjects
_OWN_ENTRIES = ("world.json", "scans", "truth", "meta", "contact")


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world (stored in the manifest; a resume must match it).

    subjects >= 1; poses, heads, hands >= 0 per subject. val_subjects / test_subjects:
    held-out subjects (default min(4, subjects // 3) each). noise_sigma: depth noise of the
    body scanner, m; closeup_noise_sigma: that of the head and hand scanners.
    outlier_fraction: share of points thrown off the surface. *_spacing: scanner pixel
    footprints, m. local_sigma: spread of MakeHuman's local shape modifiers.
    """

    subjects: int
    poses: int = 3
    heads: int = 1
    hands: int = 2
    seed: int = 0
    val_subjects: int | None = None
    test_subjects: int | None = None
    noise_sigma: float = 0.001
    closeup_noise_sigma: float = 0.0005
    outlier_fraction: float = 0.001
    body_spacing: float = scanner.BODY_SCANNER.spacing
    head_spacing: float = scanner.HEAD_SCANNER.spacing
    hand_spacing: float = scanner.HAND_SCANNER.spacing
    local_sigma: float = 0.15
    contact_sheets: bool = True

    def __post_init__(self):
        for name in ("subjects", "poses", "heads", "hands", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {value!r}.")
        if self.subjects < 1:
            raise ValueError(f"subjects must be >= 1, got {self.subjects}.")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0 (numpy seed sequences), got {self.seed}.")
        for name in ("poses", "heads", "hands"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 per subject, got {getattr(self, name)}.")
        held = min(MAX_HELD_OUT, self.subjects // 3)
        for name in ("val_subjects", "test_subjects"):
            value = getattr(self, name)
            object.__setattr__(self, name, held if value is None else int(value))
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {value}.")
        if self.val_subjects + self.test_subjects >= self.subjects:
            raise ValueError(f"val_subjects + test_subjects = {self.val_subjects + self.test_subjects} "
                             f"leaves no training subject out of {self.subjects}.")
        for name in ("noise_sigma", "closeup_noise_sigma"):
            if not 0.0 <= getattr(self, name) <= 0.05:
                raise ValueError(f"{name} must be in [0, 0.05] m, got {getattr(self, name)}.")
        if not 0.0 <= self.outlier_fraction <= 0.1:
            raise ValueError(f"outlier_fraction must be in [0, 0.1], got {self.outlier_fraction}.")
        for name in ("body_spacing", "head_spacing", "hand_spacing"):
            if not 1e-4 <= getattr(self, name) <= 0.05:
                raise ValueError(f"{name} must be in [0.0001, 0.05] m, got {getattr(self, name)}.")


# ---------------------------------------------------------------------- planning

def plan_items(config: WorldConfig, have_mocap: bool) -> tuple[list[dict], list[str]]:
    """Manifest item entries (id, subject, kind, pose_kind, split) and the subject splits."""
    rng = np.random.default_rng([config.seed, 7])
    order = rng.permutation(config.subjects)
    splits = ["train"] * config.subjects
    for k in order[:config.val_subjects]:
        splits[k] = "val"
    for k in order[config.val_subjects:config.val_subjects + config.test_subjects]:
        splits[k] = "test"
    items = []
    for s in range(config.subjects):
        plan = [("body", "neutral")]
        plan += [("body", "mocap" if have_mocap and k % 2 == 0 else "random") for k in range(config.poses)]
        plan += [("head", "expression")] * config.heads
        plan += [(("hand_l", "hand_r")[k % 2], "gesture") for k in range(config.hands)]
        for k, (kind, pose_kind) in enumerate(plan):
            items.append({"id": f"s{s:03d}_{k:02d}_{kind}_{pose_kind}", "subject": s, "kind": kind,
                          "pose_kind": pose_kind, "split": splits[s]})
    return items, splits


# ---------------------------------------------------------------------- subjects

@dataclasses.dataclass
class Subject:
    index: int
    params: pop.MacroParameters
    body: np.ndarray          # (19158, 3) hm08 rest vertices, m
    rest: rig.RestRig
    look: appearance.Look

    @property
    def rest_ghum(self) -> np.ndarray:
        return self.body[ghum_mesh().source]


@functools.lru_cache(maxsize=None)
def model_frames() -> np.ndarray:
    """(63, 3, 3) the GHUM template's joint frames: world theta is expressed in them, so a
    world pose is a GHUM pose (the same frames for every subject, as in the model)."""
    from importlib import resources

    with resources.files("ghum_dr.assets").joinpath("ghum.npz").open("rb") as f:
        frames = np.load(f)["joint_frames"].astype(np.float64)
    u, _, vt = np.linalg.svd(frames)  # stored as float32: re-orthonormalise in float64
    return u @ vt


WORLD_STREAM = 0x776F726C64  # "world": keeps world subjects out of other population draws


def population_seed(seed: int) -> int:
    """The population seed of world ``seed``: distinct from the plain integer seeds the
    template build (0) and training (seed + 11, + 12) give :func:`sample_population`."""
    return int(np.random.SeedSequence([WORLD_STREAM, seed]).generate_state(1, np.uint64)[0])


def make_subject(config: WorldConfig, index: int) -> Subject:
    params = pop.sample_population(index + 1, seed=population_seed(config.seed),
                                   local_sigma=config.local_sigma)[index]
    body = pop.body_vertices(params)
    look = appearance.sample_look(np.random.default_rng([config.seed, index, 11]),
                                  {r: getattr(params, r) for r in pop.RACES})
    return Subject(index, params, body, rig.rest_rig(body, frames=model_frames()), look)


def subject_record(subject: Subject, split: str) -> dict:
    stats = pop.anthropometrics(subject.body)
    return {"subject": subject.index, "split": split, "macro": dataclasses.asdict(subject.params),
            "age_years": subject.params.age_years, **stats, "look": dataclasses.asdict(subject.look)}


# ------------------------------------------------------------------------- poses

def _item_pose(entry: dict, rng: np.random.Generator, mocap: np.ndarray | None):
    """(theta (121,), expression {unit: intensity}, description dict) for an item."""
    skeleton = load_skeleton()
    kind, pose_kind = entry["kind"], entry["pose_kind"]
    expression, info = {}, {}
    if pose_kind == "neutral":
        theta = pose_sources.neutral_pose(skeleton)
    elif pose_kind == "random":
        theta, info = pose_sources.random_pose(rng, skeleton=skeleton)
    elif pose_kind == "mocap":
        if mocap is None:
            raise WorldError(f"item {entry['id']} needs mocap poses, but ghum_dr.prior provides none now.")
        theta, info = pose_sources.mocap_pose(mocap, rng, skeleton=skeleton)
    elif pose_kind == "expression":
        theta = pose_sources.neutral_pose(skeleton)
        for joint, sd in (("neck_upper", 6.0), ("head", 8.0)):
            for axis in skeleton.joints[skeleton.index(joint)].axes:
                theta[skeleton.dof_index(joint, axis)] = np.radians(sd * rng.standard_normal())
        face = skeleton.group_dofs("face")
        theta[face] = rng.uniform(skeleton.lower[face], skeleton.upper[face]) * 0.5
        expression = pose_sources.random_expression(rng)
    elif pose_kind == "gesture":
        side = kind[-1]
        gesture = str(rng.choice(sorted(pose_sources.GESTURES)))
        theta = pose_sources.neutral_pose(skeleton)
        # hold the hand away from the body (left side angles, mirrored for the right)
        arm = np.zeros_like(theta)
        arm[skeleton.dof_index("shoulder_l", "y")] = np.radians(rng.uniform(30.0, 50.0))
        arm[skeleton.dof_index("elbow_l", "x")] = np.radians(rng.uniform(-40.0, -10.0))
        arm[skeleton.dof_index("forearm_l", "z")] = np.radians(rng.uniform(-40.0, 40.0))
        arm[skeleton.dof_index("wrist_l", "x")] = np.radians(rng.uniform(-25.0, 25.0))
        arm[skeleton.dof_index("wrist_l", "y")] = np.radians(rng.uniform(-10.0, 10.0))
        theta += skeleton.mirror_theta(arm) if side == "r" else arm
        theta = pose_sources.gesture_pose(gesture, side, rng, theta=theta, skeleton=skeleton)
        info = {"gesture": gesture}
    else:
        raise WorldError(f"unknown pose_kind {pose_kind!r}.")
    return skeleton.clamp(theta), expression, info


# ------------------------------------------------------------------------- items

@functools.lru_cache(maxsize=None)
def _part_labels() -> tuple[np.ndarray, list]:
    from importlib import resources

    with resources.files("ghum_dr.assets").joinpath("ghum.npz").open("rb") as f:
        data = np.load(f)
        return data["part_labels"].astype(int), [str(n) for n in data["part_names"]]


def _scanner_for(kind: str, config: WorldConfig) -> scanner.ScannerSpec:
    if kind == "body":
        return dataclasses.replace(scanner.BODY_SCANNER, spacing=config.body_spacing)
    if kind == "head":
        return dataclasses.replace(scanner.HEAD_SCANNER, spacing=config.head_spacing)
    return dataclasses.replace(scanner.HAND_SCANNER, spacing=config.hand_spacing, parts=(kind,))


def pose_subject(subject: Subject, theta: np.ndarray, expression: dict, rng: np.random.Generator):
    """Posed world body: (ghum_vertices (13524, 3), joints (63, 3), translation (3,),
    expressed rest (13524, 3)). The translation puts the lowest vertex on y = 0 and shifts
    the body up to 5 cm horizontally."""
    mesh = ghum_mesh()
    expressed = subject.body + pose_sources.expression_offsets(expression) if expression else subject.body
    expressed = expressed[mesh.source]
    W = rig.skin_weight_matrix(mesh.source.astype(np.int64).tobytes())
    R, t = rig.bone_transforms(subject.rest, theta)
    posed = rig.dual_quaternion_skin(expressed, W, R, t)
    joints = rig.posed_joints(subject.rest, R, t)
    shift = rng.uniform(-0.05, 0.05, 3)
    shift[1] = -posed[:, 1].min()
    return posed + shift, joints + shift, shift, expressed


@functools.lru_cache(maxsize=1)
def shipped_ghuml_correspondence():
    """Where each vertex of the shipped GHUML template (``ghum_dr.load("ghuml-artist")``;
    the trained GHUML shares its topology) lies on GHUM: the truth's GHUML vertices must be
    in the topology users register (a remesh of the template from source can differ, see
    :func:`ghuml.shipped_topology`)."""
    from ghum_dr.model_drjit import asset_path
    from ghum_dr.template.ghuml import shipped_topology

    return shipped_topology(asset_path("ghuml-artist"))[1]


def make_item(config: WorldConfig, subject: Subject, entry: dict, index_in_subject: int,
              mocap: np.ndarray | None):
    """Generate one item: (Scan arrays dict, truth arrays dict, params dict)."""
    from ghum_dr.template import ghuml

    rng = np.random.default_rng([config.seed, subject.index, index_in_subject])
    theta, expression, info = _item_pose(entry, rng, mocap)
    posed, joints, translation, expressed = pose_subject(subject, theta, expression, rng)
    mesh = ghum_mesh()
    labels, names = _part_labels()
    spec = _scanner_for(entry["kind"], config)
    if spec.parts is None:
        region = np.arange(len(posed))
        keep = np.ones(len(mesh.triangles), bool)
    else:
        wanted = np.isin(labels, [names.index(p) for p in spec.parts])
        region = np.flatnonzero(wanted)
        keep = wanted[mesh.triangles].all(axis=1)
    centre = 0.5 * (posed[region].min(0) + posed[region].max(0))
    sigma = config.noise_sigma if entry["kind"] == "body" else config.closeup_noise_sigma
    scan = scanner.scan_range_images(posed, mesh.triangles, spec, centre, region, keep, rng,
                                     sigma, config.outlier_fraction)
    rest = subject.rest_ghum
    corners = mesh.triangles[scan.triangle]
    interp = lambda a: np.einsum("nk,nk...->n...", scan.barycentric, a[corners])  # noqa: E731
    regions = {k: interp(v) for k, v in appearance.region_weights().items()}
    n_body = len(mh.vertex_groups()["body"])
    eye_centres = np.stack([rest[n_body:n_body + 72].mean(0), rest[n_body + 72:].mean(0)])
    colors = appearance.point_colors(subject.look, interp(rest), regions, eye_centres, rng)
    truth = {"ghum_vertices": posed, "ghuml_vertices": ghuml.transfer(posed, shipped_ghuml_correspondence(),
                                                                        mesh.triangles),
             "joints": joints, "rest_ghum_vertices": rest,
             "rest_joints": subject.rest.centres, "theta": theta, "translation": translation,
             "expressed_rest_ghum_vertices": expressed,
             "scan_triangle": scan.triangle.astype(np.int32),
             "scan_barycentric": scan.barycentric.astype(np.float32), "scan_outlier": scan.outlier}
    params = {"format": FORMAT, **entry, "seed": config.seed, "index_in_subject": index_in_subject,
              "subject_params": subject_record(subject, entry["split"]),
              "theta": theta.tolist(), "translation": translation.tolist(),
              "theta_convention": "GHUM skeleton DOF order, radians, GHUM template joint frames",
              "expression": expression, "pose": info,
              "scanner": {**dataclasses.asdict(spec), "noise_sigma": sigma,
                          "outlier_fraction": config.outlier_fraction,
                          "cameras": [{"K": c.K.tolist(), "R": c.R.tolist(), "t": c.t.tolist(),
                                       "width": c.width, "height": c.height} for c in scan.cameras]},
              "n_points": int(len(scan.points)), "n_faces": int(len(scan.faces)),
              "n_outliers": int(scan.outlier.sum()),
              "skinning": "MakeHuman default rig (163 bones), artist weights, dual quaternions"}
    arrays = {"points": scan.points, "normals": scan.normals, "colors": colors, "faces": scan.faces}
    return arrays, truth, params


def write_item(item: WorldItem, arrays: dict, truth: dict, params: dict) -> None:
    """Scan, truth, then meta (the completion marker), each atomically."""
    write_ply(item.scan_path, arrays["points"], arrays["normals"], arrays["colors"], arrays["faces"])
    path, tmp = atomic_path(item.truth_path)
    with open(tmp, "wb") as f:
        np.savez(f, **truth)  # float arrays barely compress; zlib cost ~0.2 s per scan
    commit(tmp, path)
    _write_json(item.meta_path, params)


def _write_json(path: Path, data: dict) -> None:
    path, tmp = atomic_path(path)
    tmp.write_text(json.dumps(data, indent=1))
    commit(tmp, path)


# ------------------------------------------------------------------------ driver

def _prepare_folder(out: Path, manifest: dict, overwrite: bool) -> dict:
    """Check ``out`` for a resumable world with the same config; returns the manifest to use."""
    manifest_path = out / "world.json"
    if manifest_path.is_file():
        old = json.loads(manifest_path.read_text())
        same = old.get("format") == FORMAT and old.get("config") == manifest["config"]
        if same and not overwrite:
            return old  # resume: keep the stored plan (e.g. its pose sources)
        if not overwrite:
            raise WorldError(
                f"{out} holds a different scan world (config {old.get('config')}); "
                "pass overwrite=True / --overwrite to replace it, or choose another --out.")
    elif out.exists() and any(out.iterdir()) and not overwrite:
        raise WorldError(f"{out} is not empty and holds no scan world (no world.json); "
                         "pass overwrite=True / --overwrite to write into it anyway, or choose another --out.")
    if overwrite:
        for name in _OWN_ENTRIES:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    return manifest


def generate_world(out, subjects: int, poses: int = 3, seed: int = 0, *, heads: int = 1,
                   hands: int = 2, overwrite: bool = False, progress: bool = True,
                   **options) -> World:
    """Generate (or resume) a scan world in ``out``; returns the opened :class:`World`.

    subjects, poses (posed body scans per subject besides the neutral one), heads, hands:
    counts per subject. options: other :class:`WorldConfig` fields (noise_sigma, ...).
    Refuses a folder holding a different dataset unless ``overwrite``.
    """
    config = WorldConfig(subjects=subjects, poses=poses, heads=heads, hands=hands, seed=seed, **options)
    out = Path(out)
    mocap = pose_sources.mocap_poses()
    items, splits = plan_items(config, mocap is not None)
    manifest = {"format": FORMAT, "config": dataclasses.asdict(config),
                "pose_sources": {"mocap": mocap is not None,
                                 "note": None if mocap is not None else
                                 "ghum_dr.prior provides no retargeted mocap poses: random poses instead"},
                "subjects": [], "items": items, "complete": False}
    manifest = _prepare_folder(out, manifest, overwrite)
    if mocap is None and any(i["pose_kind"] == "mocap" for i in manifest["items"]):
        raise WorldError(f"{out} was planned with mocap poses, but ghum_dr.prior provides none "
                         "now; restore it or regenerate with --overwrite.")
    out.mkdir(parents=True, exist_ok=True)
    world = World(out, manifest)
    by_subject: dict[int, list[WorldItem]] = {}
    for item in world.planned:
        by_subject.setdefault(item.subject, []).append(item)
    if not manifest["subjects"]:
        manifest["subjects"] = [None] * config.subjects
    started = time.perf_counter()
    bar = tqdm(total=len(world.planned), desc="scan world", unit="scan", disable=not progress)
    for s in range(config.subjects):
        todo = [(k, item) for k, item in enumerate(by_subject[s]) if not item.complete]
        bar.update(len(by_subject[s]) - len(todo))
        if todo or manifest["subjects"][s] is None:
            subject = make_subject(config, s)
            manifest["subjects"][s] = subject_record(subject, splits[s])
            _write_json(out / "world.json", manifest)
            for k, item in todo:
                write_item(item, *make_item(config, subject, _entry(item), k, mocap))
                bar.update(1)
        sheet = out / "contact" / f"s{s:03d}.png"
        if config.contact_sheets and (todo or not sheet.exists()):
            from ghum_dr.world.contact import contact_sheet

            contact_sheet(World(out, manifest), s, sheet)
    bar.close()
    manifest["complete"] = True
    manifest["last_run_seconds"] = round(time.perf_counter() - started, 1)
    _write_json(out / "world.json", manifest)
    return World.open(out)


def _entry(item: WorldItem) -> dict:
    return {f: getattr(item, f) for f in ("id", "subject", "kind", "pose_kind", "split")}
