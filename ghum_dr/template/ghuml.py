"""The GHUML low-resolution template: its own quad topology on the GHUM surface.

GHUML (paper: 3,194 vertices, quads) is built here from the GHUM template
(:func:`~ghum_dr.template.mesh.ghum_mesh`) by a designed, graded remesh -- not a uniform
decimation. See ``docs/ghuml_template.md`` for the method, parameters and statistics.

1. Sizing field on GHUM: target edge ``BODY_EDGE`` on trunk and limbs, divided by the
   region density of :data:`REGIONS` on the face (vertices moved by MakeHuman's 52 face
   units), ears, hands, rest of the head and feet, blended geodesically over a few cm, and
   locally refined (bounded) where the surface bends sharply (lips, eyelids, fingers).
2. The left half of the GHUM body (``x <= 0``; its border is the sagittal midline, a loop
   of GHUM edges at ``x == 0``) is remeshed by an adaptive isotropic remesher (split /
   collapse / valence flips / density-weighted tangential smoothing; interior vertices are
   projected on GHUM, border vertices slide along the midline by arc length).
3. The half is mirrored and welded on the midline (``x == 0`` exactly).
4. Triangles are paired into quads mirror-symmetrically: greedily by quad shape plus
   alignment with GHUM's artist (hm08) edge flow, then the leftovers along augmenting paths
   (Edmonds' blossom algorithm); quad-valence-2 vertices are dissolved.
5. The quad mesh is relaxed (each face pulled towards a square, tangentially, re-projected
   on GHUM, right half = exact mirror of the left).
6. Every vertex gets its GHUM triangle and barycentric coordinates (the positions *are*
   those barycentric combinations), so per-vertex GHUM attributes :func:`transfer`.
7. Two 32-vertex all-quad eyeballs (a subset of GHUM's eyeball vertices) are appended.

Deterministic on one CPU: no random numbers, stable orders. Not across CPUs: the remesh's
floating-point decisions can end in another mesh, so builds keep the shipped topology
(:func:`shipped_topology`). Builds in ~15 s (cached per process).
"""
from __future__ import annotations

import dataclasses
import functools
import heapq
import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from ghum_dr.template import makehuman as mh
from ghum_dr.template.mesh import TemplateMesh, closest_on_triangles, ghum_mesh, triangulate

# ---------------------------------------------------------------------------- parameters
BODY_EDGE = 0.034          # target edge length on trunk / limbs, metres
# region: (density = BODY_EDGE / region edge length, extra curvature refinement allowed,
#          blend width in metres over which the region's values fade into the body's)
REGIONS = {
    "face": (2.5, 2.0, 0.030),     # vertices moved by the 52 face units
    "ear": (2.0, 1.75, 0.020),     # vertices moved by the ear-shape modifiers
    "hand": (2.5, 1.6, 0.050),     # finger / metacarpal / wrist skinning
    "head": (1.5, 1.0, 0.040),     # scalp, back of the head, jaw underside
    "foot": (1.4, 1.3, 0.040),     # foot / toe skinning
}
CURVATURE_TOLERANCE = 0.001    # curved detail: edges short enough for ~1 mm chord deviation
REMESH_ITERATIONS = 12
RELAX_ITERATIONS = 30
FLOW_WEIGHT = 1.0              # pairing: degrees of edge-flow misalignment per degree of skew
# pairing tiers (max quad cost = worst |corner - 90 deg| + dihedral / 4, max dihedral, deg):
# the greedy pass takes the first; augmenting paths may then use each looser one in turn
PAIRING_TIERS = ((55.0, 50.0), (85.0, 70.0), (120.0, 90.0), (180.0, 120.0))
GHUM_BODY_VERTICES = 13380
EYE_LATITUDES_DEG = (67.5, 22.5, -22.5, -67.5)   # rings kept from GHUM's 9-ring eyeballs

_EAR_TARGETS = ("flap", "lobe", "wing", "shape")
_FACIAL_BONES = ("oris", "levator", "risorius", "orbicularis", "oculi", "temporalis",
                 "eye", "tongue", "special")


@dataclasses.dataclass(frozen=True)
class Correspondence:
    """Where each GHUML vertex lies on GHUM.

    triangle: (V,) int64 index into ``ghum_mesh().triangles``. barycentric: (V, 3) float64,
    non-negative, rows sum to 1. ``GHUML vertex = sum_k barycentric[:, k] *
    ghum.vertices[ghum.triangles[triangle, k]]``.
    """

    triangle: np.ndarray
    barycentric: np.ndarray


def transfer(attribute: np.ndarray, corr: Correspondence, triangles: np.ndarray) -> np.ndarray:
    """Interpolate a per-vertex GHUM attribute (V_ghum, ...) onto GHUML vertices.

    ``triangles`` is ``ghum_mesh().triangles`` (the triangulation ``corr`` indexes).
    """
    attribute = np.asarray(attribute)
    corners = np.asarray(triangles)[corr.triangle]          # (V, 3)
    values = attribute[corners]                              # (V, 3, ...)
    weights = corr.barycentric.reshape(corr.barycentric.shape + (1,) * (attribute.ndim - 1))
    return (weights * values).sum(axis=1)


# ---------------------------------------------------------------------------- geometry
class _Surface:
    """Closest-point projection onto a triangle set, with a normal-compatibility filter."""

    def __init__(self, vertices, triangles, ids, k=16):
        self.v, self.t, self.ids, self.k = vertices, triangles[ids], ids, k
        corners = vertices[self.t]
        self.tree = cKDTree(corners.mean(1))
        n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        self.normal = n / np.linalg.norm(n, axis=1, keepdims=True)

    def project(self, points, normals=None):
        k = min(self.k, len(self.t))
        _, cand = self.tree.query(points, k=k)
        corners = self.v[self.t[cand]]                        # (n, k, 3, 3)
        bary = closest_on_triangles(points[:, None], corners[:, :, 0], corners[:, :, 1],
                                     corners[:, :, 2])
        q = np.einsum("nkj,nkjd->nkd", bary, corners)
        dist = np.linalg.norm(q - points[:, None], axis=-1)
        if normals is not None:
            bad = (self.normal[cand] * normals[:, None]).sum(-1) < 0.0
            dist = np.where(bad & ~bad.all(1, keepdims=True), np.inf, dist)
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(points))
        return self.ids[cand[rows, best]], bary[rows, best], q[rows, best]


class _Midline:
    """The border of the GHUM left half: a closed loop of GHUM edges at x == 0.

    Border vertices of the half are parametrised by arc length ``s`` along this loop, so
    they can only slide along the exact GHUM midline (and keep x == 0 exactly).
    """

    def __init__(self, vertices, seg, seg_tri, seg_slots):
        nxt = {int(a): i for i, (a, _) in enumerate(seg)}
        order, i = [], 0
        for _ in range(len(seg)):
            order.append(i)
            i = nxt[int(seg[i, 1])]
        if i != 0 or len(set(order)) != len(seg):
            raise ValueError("the GHUM midline is not a single closed loop")
        order = np.asarray(order)
        self.seg, self.tri, self.slots = seg[order], seg_tri[order], seg_slots[order]
        self.a, self.b = vertices[self.seg[:, 0]], vertices[self.seg[:, 1]]
        self.len = np.linalg.norm(self.b - self.a, axis=1)
        self.cum = np.r_[0.0, np.cumsum(self.len)]
        self.total = self.cum[-1]

    def start_of(self, ghum_vertex_ids):
        """Arc parameter of GHUM midline vertices."""
        where = {int(a): self.cum[i] for i, a in enumerate(self.seg[:, 0])}
        return np.asarray([where[int(v)] for v in ghum_vertex_ids])

    def forward(self, sa, sb):
        return np.mod(sb - sa, self.total)

    def arc(self, sa, sb):
        d = self.forward(sa, sb)
        return np.minimum(d, self.total - d)

    def mid(self, sa, sb):
        d = self.forward(sa, sb)
        if d <= 0.5 * self.total:
            return float(np.mod(sa + 0.5 * d, self.total))
        return float(np.mod(sb + 0.5 * (self.total - d), self.total))

    def at(self, s):
        s = np.mod(np.atleast_1d(np.asarray(s, float)), self.total)
        i = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg) - 1)
        t = np.clip((s - self.cum[i]) / self.len[i], 0.0, 1.0)
        rows = np.arange(len(s))
        bary = np.zeros((len(s), 3))
        bary[rows, self.slots[i, 0]] = 1 - t
        bary[rows, self.slots[i, 1]] = t
        q = self.a[i] + t[:, None] * (self.b[i] - self.a[i])
        q[:, 0] = 0.0
        return self.tri[i], bary, q


# ---------------------------------------------------------------------------- sizing field
def _region_weights(ghum):
    """Per-GHUM-body-vertex region masks.

    face: moved by any of MakeHuman's 52 face units (ARKit-style expressions; the paper's
    'facial expression vertices'). ear: moved by the ear-shape modifiers (flap, lobe, wing,
    shape). hand: finger/metacarpal/wrist skinning > 0.5. head: head/jaw/facial skinning >
    0.5, minus the face. foot: foot/toe skinning > 0.5.
    """
    nb = GHUM_BODY_VERTICES
    inv = np.full(len(mh.base_mesh().vertices), -1)
    inv[ghum.source[:nb]] = np.arange(nb)
    weights = mh.rig_weights()

    def bones(pred):
        acc = np.zeros(nb)
        for bone, pairs in sorted(weights.items()):
            if pred(bone):
                ids = inv[pairs[:, 0].astype(np.int64)]
                ok = ids >= 0
                np.add.at(acc, ids[ok], pairs[ok, 1])
        return acc

    hand = bones(lambda b: b.startswith(("finger", "metacarpal", "wrist"))) > 0.5
    head = bones(lambda b: b in ("head", "jaw") or b.startswith(_FACIAL_BONES)) > 0.5
    foot = bones(lambda b: b.startswith(("foot", "toe"))) > 0.5
    moved = np.zeros(len(inv))
    for name in mh.face_unit_names():
        moved = np.maximum(moved, np.linalg.norm(mh.face_unit(name), axis=1))
    face = moved[ghum.source[:nb]] * mh.DECIMETRE > 5e-4       # moved > 0.5 mm by a face unit
    moved[:] = 0.0
    for path in sorted(mh.mpfb("targets", "ears").glob("*.target.gz")):
        if any(f"-ear-{kind}" in path.name for kind in _EAR_TARGETS):
            moved = np.maximum(moved, np.linalg.norm(mh.read_target(path), axis=1))
    ear = moved[ghum.source[:nb]] * mh.DECIMETRE > 1e-3         # the ear-shape modifiers
    return {"face": face, "ear": ear & ~face, "hand": hand, "head": head & ~face,
            "foot": foot}


def _edge_graph(vertices, triangles):
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    return coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()


def _curvature(vertices, triangles, graph):
    """Per-vertex largest normal curvature estimate (1/m), lightly smoothed."""
    n = np.zeros_like(vertices)
    cr = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                  vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    for k in range(3):
        np.add.at(n, triangles[:, k], cr)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    g = graph.tocoo()
    kappa_e = np.linalg.norm(n[g.row] - n[g.col], axis=1) / g.data
    kappa = np.zeros(len(vertices))
    np.maximum.at(kappa, g.row, kappa_e)
    adj = coo_matrix((np.ones_like(g.data), (g.row, g.col)), shape=graph.shape).tocsr()
    return 0.5 * kappa + 0.5 * (adj @ kappa) / np.asarray(adj.sum(1)).ravel()


def _sizing(ghum, body_triangles):
    """Target edge length (metres) at each GHUM body vertex, and the region masks.

    ``h = max(h_region / refine, min(h_region, sqrt(8 * tol / curvature)))``: the region
    density, locally refined where the surface bends sharply (fingers, lips, eyelids, ears,
    toes) so that chords deviate at most ~``tol`` -- but never more than ``refine`` times.
    """
    nb = GHUM_BODY_VERTICES
    regions = _region_weights(ghum)
    graph = _edge_graph(ghum.vertices[:nb], body_triangles)
    log_density, log_refine = np.zeros(nb), np.zeros(nb)
    for name, mask in regions.items():
        density, refine, width = REGIONS[name]
        d = dijkstra(graph, directed=False, indices=np.flatnonzero(mask), min_only=True,
                     limit=width * 1.01)
        x = np.clip(1.0 - d / width, 0.0, 1.0)
        w = x * x * (3 - 2 * x)                                  # smoothstep
        log_density = np.maximum(log_density, w * np.log(density))
        log_refine = np.maximum(log_refine, w * np.log(refine))
    h = BODY_EDGE / np.exp(log_density)
    kappa = np.maximum(_curvature(ghum.vertices[:nb], body_triangles, graph), 1e-6)
    h_curv = np.sqrt(8.0 * CURVATURE_TOLERANCE / kappa)
    return np.maximum(h / np.exp(log_refine), np.minimum(h, h_curv)), regions


# ---------------------------------------------------------------------------- remesher
class _HalfRemesher:
    """Adaptive isotropic remeshing of an open triangle mesh whose border is the midline.

    Interior vertices live on the GHUM left half (closest-point projection with a normal
    filter, so thin folds -- lips, fingers, ears -- do not swap sheets); border vertices
    carry an arc parameter ``s`` on the midline loop (NaN for interior vertices).
    """

    SPLIT, COLLAPSE = 4.0 / 3.0, 0.8

    def __init__(self, vertices, faces, arc, surface, midline, size_of):
        self.P = [tuple(p) for p in np.asarray(vertices, float).tolist()]
        self.s = [float(x) for x in arc]
        self.F = [list(f) for f in faces]
        self.vf = [set() for _ in self.P]
        for i, f in enumerate(self.F):
            for v in f:
                self.vf[v].add(i)
        self.surface, self.midline, self.size_of = surface, midline, size_of
        P, _, _ = self.arrays()
        self.h = list(size_of(*self.locate(P)))

    def on_border(self, v):
        return self.s[v] == self.s[v]        # not NaN

    # --- connectivity helpers
    def _edge_faces(self, a, b):
        return self.vf[a] & self.vf[b]

    def _nbrs(self, v):
        out = set()
        for f in self.vf[v]:
            out.update(self.F[f])
        out.discard(v)
        return out

    def _edges(self):
        t = np.asarray([f for f in self.F if f is not None], np.int64)
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        return np.unique(np.sort(e, 1), axis=0)

    def _edge_ratios(self, e):
        P, h = np.asarray(self.P), np.asarray(self.h)
        s = np.asarray(self.s)
        length = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1)
        both = ~np.isnan(s[e[:, 0]]) & ~np.isnan(s[e[:, 1]])   # border edges
        length[both] = self.midline.arc(s[e[both, 0]], s[e[both, 1]])
        return length / (0.5 * (h[e[:, 0]] + h[e[:, 1]]))

    def _length_ratio(self, a, b):
        if self.on_border(a) and self.on_border(b):
            length = self.midline.arc(self.s[a], self.s[b])
        else:
            length = _dist(self.P[a], self.P[b])
        return length / (0.5 * (self.h[a] + self.h[b]))

    # --- operations
    def split(self, a, b):
        faces = self._edge_faces(a, b)
        m = len(self.P)
        if len(faces) == 1:                  # border edge: split at the arc midpoint
            sm = self.midline.mid(self.s[a], self.s[b])
            self.P.append(tuple(self.midline.at(sm)[2][0].tolist()))
            self.s.append(sm)
        else:
            self.P.append(_mid(self.P[a], self.P[b]))
            self.s.append(float("nan"))
        self.h.append(0.5 * (self.h[a] + self.h[b]))
        self.vf.append(set())
        for f in sorted(faces):
            tri = self.F[f]
            k = next(i for i in range(3) if {tri[i], tri[(i + 1) % 3]} == {a, b})
            x, y, z = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            self.F[f] = [x, m, z]
            g = len(self.F)
            self.F.append([m, y, z])
            self.vf[y].discard(f)
            self.vf[y].add(g)
            self.vf[z].add(g)
            self.vf[m].update((f, g))

    def try_collapse(self, a, b):
        faces = self._edge_faces(a, b)
        if not faces or len(faces) > 2:
            return False
        ba, bb = self.on_border(a), self.on_border(b)
        if len(faces) == 2 and ba and bb:
            return False                      # chord between two border vertices
        keep, rem = min(a, b), max(a, b)
        s_new = float("nan")
        if ba and not bb:
            keep, rem, pos, s_new = a, b, self.P[a], self.s[a]
        elif bb and not ba:
            keep, rem, pos, s_new = b, a, self.P[b], self.s[b]
        elif ba and bb:                       # border edge: arc midpoint
            s_new = self.midline.mid(self.s[a], self.s[b])
            pos = tuple(self.midline.at(s_new)[2][0].tolist())
        else:
            pos = _mid(self.P[a], self.P[b])
        opposite = {v for f in faces for v in self.F[f]} - {a, b}
        na, nb_ = self._nbrs(a), self._nbrs(b)
        if (na & nb_) != opposite:
            return False                      # link condition
        for c in opposite:
            if len(self._nbrs(c)) - 1 < (2 if self.on_border(c) else 3):
                return False
        ring = (na | nb_) - {a, b}
        if len(ring) < 3:
            return False
        h_new = 0.5 * (self.h[a] + self.h[b])
        for w in ring:
            if _dist(pos, self.P[w]) > self.SPLIT * 0.5 * (h_new + self.h[w]):
                return False
        changed = (self.vf[a] | self.vf[b]) - faces
        for f in changed:
            tri = self.F[f]
            old = self._normal(*[self.P[v] for v in tri])
            pts = [pos if v in (a, b) else self.P[v] for v in tri]
            new = self._normal(*pts)
            nn, no = _norm(new), _norm(old)
            if nn < 1e-12 or _dot(new, old) < 0.5 * nn * no or _min_angle_cos(pts) > 0.985:
                return False
        if ba or bb:                          # border vertices only joined by border edges
            count = {}
            for f in changed:
                tri = [keep if v == rem else v for v in self.F[f]]
                for i in range(3):
                    e = tuple(sorted((tri[i], tri[(i + 1) % 3])))
                    count[e] = count.get(e, 0) + 1
            for (x, y), c in count.items():
                if keep in (x, y) and self.on_border(x if y == keep else y) and c != 1:
                    return False
        for f in faces:
            for v in self.F[f]:
                self.vf[v].discard(f)
            self.F[f] = None
        for f in list(self.vf[rem]):
            self.F[f] = [keep if v == rem else v for v in self.F[f]]
            self.vf[keep].add(f)
        self.vf[rem] = set()
        self.P[keep] = pos
        self.h[keep] = h_new
        self.s[keep] = s_new
        return True

    @staticmethod
    def _normal(pa, pb, pc):
        return _cross(_sub(pb, pa), _sub(pc, pa))

    def try_flip(self, a, b):
        faces = sorted(self._edge_faces(a, b))
        if len(faces) != 2:
            return False
        f1, f2 = faces
        t1, t2 = self.F[f1], self.F[f2]
        k1 = t1.index(a)
        if t1[(k1 + 1) % 3] != b:             # orient so that f1 runs a -> b
            f1, f2, t1, t2 = f2, f1, t2, t1
        c = next(v for v in t1 if v not in (a, b))
        d = next(v for v in t2 if v not in (a, b))
        gain = 0                                  # valence deviation (6 inside, 4 on border)
        for v, delta in ((a, -1), (b, -1), (c, 1), (d, 1)):
            border = self.s[v] == self.s[v]
            val = len(self.vf[v]) + (1 if border else 0) - (4 if border else 6)
            gain += abs(val) - abs(val + delta)
        if gain <= 0:
            return False
        if c == d or (self.on_border(c) and self.on_border(d)) or d in self._nbrs(c):
            return False
        P = self.P
        n1, n2 = self._normal(P[a], P[d], P[c]), self._normal(P[d], P[b], P[c])
        o1 = self._normal(P[t1[0]], P[t1[1]], P[t1[2]])
        o2 = self._normal(P[t2[0]], P[t2[1]], P[t2[2]])
        o = (o1[0] + o2[0], o1[1] + o2[1], o1[2] + o2[2])
        if _dot(n1, o) <= 0 or _dot(n2, o) <= 0:
            return False
        if _dot(n1, n2) < 0.5 * _norm(n1) * _norm(n2):
            return False
        if _min_angle_cos([P[a], P[d], P[c]]) > 0.985 or _min_angle_cos([P[d], P[b], P[c]]) > 0.985:
            return False
        self.F[f1] = [a, d, c]
        self.F[f2] = [d, b, c]
        self.vf[b].discard(f1)
        self.vf[a].discard(f2)
        self.vf[d].add(f1)
        self.vf[c].add(f2)
        return True

    # --- passes
    def split_pass(self):
        e = self._edges()
        ratio = self._edge_ratios(e)
        order = np.argsort(-ratio, kind="stable")
        n = 0
        for i in order[ratio[order] > self.SPLIT]:
            a, b = int(e[i, 0]), int(e[i, 1])
            if self._edge_faces(a, b):
                self.split(a, b)
                n += 1
        return n

    def collapse_pass(self):
        e = self._edges()
        ratio = self._edge_ratios(e)
        heap = [(float(r), int(a), int(b)) for r, (a, b) in zip(ratio, e) if r < self.COLLAPSE]
        heapq.heapify(heap)
        n = 0
        while heap:
            r, a, b = heapq.heappop(heap)
            if not self.vf[a] or not self.vf[b] or not self._edge_faces(a, b):
                continue
            now = self._length_ratio(a, b)
            if now > r + 1e-12:
                if now < self.COLLAPSE:
                    heapq.heappush(heap, (now, a, b))
                continue
            if self.try_collapse(a, b):
                n += 1
                keep = a if self.vf[a] else b
                for w in sorted(self._nbrs(keep)):
                    rr = self._length_ratio(keep, w)
                    if rr < self.COLLAPSE:
                        heapq.heappush(heap, (rr, min(keep, w), max(keep, w)))
        return n

    def flip_pass(self):
        n = 0
        for a, b in self._edges():
            if self.try_flip(int(a), int(b)):
                n += 1
        return n

    def compact(self):
        alive = np.array([bool(x) for x in self.vf])
        new = np.cumsum(alive) - 1
        faces = np.asarray([f for f in self.F if f is not None], np.int64)
        self.P = [p for p, ok in zip(self.P, alive) if ok]
        self.h = list(np.asarray(self.h)[alive])
        self.s = list(np.asarray(self.s)[alive])
        self.F = [list(f) for f in new[faces]]
        self.vf = [set() for _ in self.P]
        for i, f in enumerate(self.F):
            for v in f:
                self.vf[v].add(i)

    def arrays(self):
        """(vertices, faces, arc) of the compacted mesh (call after ``compact``)."""
        return (np.asarray(self.P), np.asarray([f for f in self.F if f is not None], np.int64),
                np.asarray(self.s))

    def locate(self, points, normals=None, arc=None):
        """GHUM triangle, barycentric, position for each vertex (interior: projected)."""
        arc = np.asarray(self.s) if arc is None else arc
        return _locate(points, arc, self.surface, self.midline, normals)

    def smooth(self, lam=0.5):
        """Density-weighted tangential relaxation, then projection onto GHUM (compact mesh)."""
        P, F, arc = self.arrays()
        border = ~np.isnan(arc)
        h = np.asarray(self.h)
        n = len(P)
        cr = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
        w = 0.5 * np.linalg.norm(cr, axis=1) / h[F].mean(1) ** 2
        cen = P[F].mean(1)
        num, den, vn = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3))
        for k in range(3):
            np.add.at(num, F[:, k], w[:, None] * cen)
            np.add.at(den, F[:, k], w)
            np.add.at(vn, F[:, k], cr)
        vn /= np.linalg.norm(vn, axis=1, keepdims=True)
        d = num / den[:, None] - P
        d -= (d * vn).sum(1, keepdims=True) * vn
        newP = P + lam * d
        # border vertices: relax the arc parameter between the two border neighbours
        new_arc = arc.copy()
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        be = e[border[e[:, 0]] & border[e[:, 1]]]       # border edges, oriented
        if len(be):
            nxt = np.full(n, -1)
            prv = np.full(n, -1)
            nxt[be[:, 0]] = be[:, 1]
            prv[be[:, 1]] = be[:, 0]
            for v in np.flatnonzero(border):
                sp, sn = arc[prv[v]], arc[nxt[v]]
                target = self.midline.mid(sp, sn)
                step = self.midline.forward(arc[v], target)
                if step > 0.5 * self.midline.total:
                    step -= self.midline.total
                new_arc[v] = np.mod(arc[v] + lam * step, self.midline.total)
        tri, bary, q = self.locate(newP, vn, new_arc)
        # reject moves that fold faces
        cr2 = np.cross(q[F[:, 1]] - q[F[:, 0]], q[F[:, 2]] - q[F[:, 0]])
        bad = (cr2 * cr).sum(1) <= 0.2 * np.linalg.norm(cr2, axis=1) * np.linalg.norm(cr, axis=1)
        if bad.any():
            stuck = np.zeros(n, bool)
            stuck[F[bad].ravel()] = True
            q[stuck] = P[stuck]
            new_arc[stuck] = arc[stuck]
            tri, bary, q = self.locate(q, vn, new_arc)
        self.P = [tuple(p) for p in q.tolist()]
        self.s = list(new_arc)
        self.h = list(self.size_of(tri, bary, q))

    def run(self, iterations):
        for _ in range(iterations):
            self.split_pass()
            self.collapse_pass()
            self.flip_pass()
            self.compact()
            for _ in range(2):
                self.smooth()
        for _ in range(3):
            self.flip_pass()
            self.compact()
            self.smooth()


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _mid(a, b):
    return (0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2]))


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _dist(a, b):
    return _norm(_sub(a, b))


def _min_angle_cos(pts):
    """Largest cosine of the three corner angles of a triangle (1.0 if degenerate)."""
    a, b, c = pts
    best = -1.0
    for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
        u, v = _sub(q, p), _sub(r, p)
        nu, nv = _norm(u), _norm(v)
        if nu < 1e-15 or nv < 1e-15:
            return 1.0
        best = max(best, _dot(u, v) / (nu * nv))
    return best


def _locate(points, arc, surface, midline, normals=None):
    """Interior points: projected on the surface; border points (arc not NaN): on the midline."""
    border = ~np.isnan(arc)
    tri, bary, q = surface.project(points, normals)
    if border.any():
        t2, b2, q2 = midline.at(arc[border])
        tri[border], bary[border], q[border] = t2, b2, q2
    return tri, bary, q


# ---------------------------------------------------------------------------- the build
def _left_half(ghum):
    """GHUM body triangles with x <= 0, and the midline polyline bounding them."""
    nb = GHUM_BODY_VERTICES
    v = ghum.vertices
    T = ghum.triangles
    body = np.flatnonzero((T < nb).all(1))
    left = body[(v[T[body], 0] <= 0).all(1)]
    e = np.concatenate([T[left][:, [0, 1]], T[left][:, [1, 2]], T[left][:, [2, 0]]])
    owner = np.tile(left, 3)
    slot = np.repeat(np.arange(3), len(left))
    key = np.sort(e, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    is_border = cnt[inv] == 1
    seg = e[is_border]
    seg_tri = owner[is_border]
    s0 = slot[is_border]
    seg_slots = np.stack([s0, (s0 + 1) % 3], 1)
    assert np.all(v[seg, 0] == 0.0)
    return body, left, seg, seg_tri, seg_slots


def _mirror_triangles(ghum):
    """For each GHUM triangle: its mirror triangle and the corner permutation.

    ``ghum.mirror[T[t, k]] == T[mirror_tri[t], perm[t, k]]``.
    """
    T = ghum.triangles
    key = {tuple(sorted(t)): i for i, t in enumerate(T.tolist())}
    mt = np.asarray([key[tuple(sorted(ghum.mirror[t]))] for t in T])
    mirrored = ghum.mirror[T]                                  # (F, 3)
    perm = np.argmax(T[mt][:, None, :] == mirrored[:, :, None], axis=2)
    assert np.all(T[mt][np.arange(len(T))[:, None], perm] == mirrored)
    return mt, perm


def _remesh_half(ghum, left, midline, surface, size_of):
    T = ghum.triangles[left]
    used = np.unique(T)
    index = np.full(len(ghum.vertices), -1)
    index[used] = np.arange(len(used))
    P = ghum.vertices[used]
    arc = np.full(len(P), np.nan)
    on_mid = P[:, 0] == 0.0
    arc[on_mid] = midline.start_of(used[on_mid])
    remesher = _HalfRemesher(P, index[T], arc, surface, midline, size_of)
    remesher.run(REMESH_ITERATIONS)
    return remesher


# ---------------------------------------------------------------------------- quads
def _quad_cost(X):
    """Quality of quads X (n, 4, 3): max |corner angle - 90 deg|; inf if non-convex."""
    prev, nxt = np.roll(X, 1, axis=1) - X, np.roll(X, -1, axis=1) - X
    cosang = (prev * nxt).sum(-1) / (np.linalg.norm(prev, axis=-1) * np.linalg.norm(nxt, axis=-1))
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    corner_n = np.cross(nxt, prev)
    quad_n = np.cross(X[:, 2] - X[:, 0], X[:, 3] - X[:, 1])[:, None]
    convex = ((corner_n * quad_n).sum(-1) > 0).all(1)
    return np.where(convex, np.abs(ang - 90).max(1), np.inf)


def _edge_flow(ghum, surface, V, F):
    """Per face: the direction of GHUM's (artist, hm08) quad edge flow under its centroid."""
    X = V[F]
    n = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tri, _, _ = surface.project(X.mean(1), n)
    q = ghum.quads[tri // 2]                     # ghum.triangles: two per quad, in order
    Y = ghum.vertices[q]
    u = (Y[:, 1] - Y[:, 0]) + (Y[:, 2] - Y[:, 3])
    u -= (u * n).sum(1, keepdims=True) * n
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _misalignment(X, flow):
    """Mean angle (degrees, 0..45) between quad edges and the nearest flow / cross direction."""
    e = np.roll(X, -1, axis=1) - X
    n = np.cross(X[:, 2] - X[:, 0], X[:, 3] - X[:, 1])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d1 = flow - (flow * n).sum(1, keepdims=True) * n
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = np.cross(n, d1)
    ang = np.degrees(np.arctan2((e * d2[:, None]).sum(-1), (e * d1[:, None]).sum(-1)))
    ang = np.mod(ang, 90.0)
    return np.minimum(ang, 90.0 - ang).mean(1)


def _pair_triangles(V, F, n_left, flow=None, tiers=PAIRING_TIERS):
    """Mirror-symmetric pairing of the welded triangle mesh into quads.

    Faces [0, n_left) are the left half and face n_left + i mirrors face i, so decisions are
    made on the left faces only: ``mate[x] = y`` (y < n_left) pairs x with y (and their
    mirrors), ``mate[x] = n_left + x`` pairs x with its own mirror across the midline,
    -1 leaves x a triangle. ``tiers``: (max shape cost, max dihedral degrees) -- the greedy
    pass uses the first, augmenting paths then may use each looser tier in turn.
    Returns (mate, {(x, y): quad corners}).
    """
    # dual edges among left faces + cross-midline candidates (f, mirror f)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    owner = np.tile(np.arange(len(F)), 3)
    opp = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    key = np.sort(e, 1)
    order = np.lexsort((owner, key[:, 1], key[:, 0]))
    ks = key[order]
    same = np.all(ks[1:] == ks[:-1], axis=1)
    i1, i2 = order[:-1][same], order[1:][same]             # the two sides of each edge
    f, g = owner[i1], owner[i2]
    # quad corners: f has a->b (e[i1]), g has b->a; quad = a, opp_g, b, opp_f
    a, b = e[i1, 0], e[i1, 1]
    quads = np.stack([a, opp[i2], b, opp[i1]], 1)
    left_left = (f < n_left) & (g < n_left)
    across = np.abs(f - g) == n_left                  # a midline edge: f and its mirror
    keep = left_left | across
    f, g, quads = f[keep], g[keep], quads[keep]
    lo, hi = np.minimum(f, g), np.maximum(f, g)
    nf = np.cross(V[F[lo, 1]] - V[F[lo, 0]], V[F[lo, 2]] - V[F[lo, 0]])
    ng = np.cross(V[F[hi, 1]] - V[F[hi, 0]], V[F[hi, 2]] - V[F[hi, 0]])
    dihedral = np.degrees(np.arccos(np.clip((nf * ng).sum(1) / (
        np.linalg.norm(nf, axis=1) * np.linalg.norm(ng, axis=1)), -1, 1)))
    shape = _quad_cost(V[quads]) + 0.25 * dihedral
    ok = np.isfinite(shape) & (shape < tiers[-1][0]) & (dihedral < tiers[-1][1])
    lo, hi, quads, shape, dihedral = lo[ok], hi[ok], quads[ok], shape[ok], dihedral[ok]
    cost = shape
    if flow is not None:                                    # follow the artist's edge flow
        cost = shape + FLOW_WEIGHT * _misalignment(V[quads], flow[lo])
    # greedy only takes good, well-aligned quads; the augmenting paths then pair the rest
    tier = [(cost < tiers[0][0]) & (dihedral < tiers[0][1])]
    tier += [(shape < c) & (dihedral < d) for c, d in tiers[1:]]
    strict = tier[0]
    # Quotient graph on the left faces (the right half mirrors every decision): y < n_left
    # is a left-left pair (mirrored on the right), y == n_left + x pairs x with its mirror.
    mate = np.full(n_left, -1)
    for k in np.lexsort((hi, lo, cost)):                    # greedy, best quads first
        x, y = lo[k], hi[k]
        if not strict[k] or mate[x] >= 0:
            continue
        if y >= n_left:
            mate[x] = y
        elif mate[y] < 0:
            mate[x], mate[y] = y, x
    for allowed in tier:                                    # then leftovers, along paths
        adj = [[] for _ in range(n_left)]
        for k in np.lexsort((hi, lo, cost)):
            if allowed[k]:
                adj[lo[k]].append(int(hi[k]))
                if hi[k] < n_left:
                    adj[hi[k]].append(int(lo[k]))
        _augment(mate, adj, n_left)
    pair_quad = {(int(x), int(y)): quads[k] for k, (x, y) in enumerate(zip(lo, hi))}
    return mate, pair_quad


def _augment(mate, adj, n_left):
    """Grow the matching along augmenting paths (Edmonds' blossom algorithm), rooted at each
    unpaired left face. Node n_left + x is x's mirror twin (a cross-midline quad)."""
    n = 2 * n_left
    graph = [list(a) for a in adj] + [[] for _ in range(n_left)]
    for x in range(n_left):
        for y in adj[x]:
            if y >= n_left:
                graph[y].append(x)
    match = np.full(n, -1)
    for x in range(n_left):
        if mate[x] >= 0:
            match[x] = mate[x]
            match[mate[x]] = x
    for root in range(n_left):
        if match[root] < 0:
            v = _blossom_path(graph, match, root)
            while v != -1:                       # flip the augmenting path
                pv = _blossom_path.parent[v]
                ppv = match[pv]
                match[v], match[pv] = pv, v
                v = ppv
    mate[:] = match[:n_left]


def _blossom_path(graph, match, root):
    """Edmonds: find an augmenting path from ``root``; returns its free end (or -1), and
    leaves the alternating-tree parents in ``_blossom_path.parent``."""
    n = len(graph)
    used = np.zeros(n, bool)
    parent = np.full(n, -1)
    base = np.arange(n)
    _blossom_path.parent = parent

    def lca(a, b):
        seen = set()
        while True:
            a = base[a]
            seen.add(a)
            if match[a] == -1:
                break
            a = parent[match[a]]
        while True:
            b = base[b]
            if b in seen:
                return b
            b = parent[match[b]]

    def mark(v, b, child, blossom):
        while base[v] != b:
            blossom[base[v]] = blossom[base[match[v]]] = True
            parent[v] = child
            child = match[v]
            v = parent[match[v]]

    used[root] = True
    queue = [root]
    head = 0
    while head < len(queue):
        v = queue[head]
        head += 1
        for to in graph[v]:
            if base[v] == base[to] or match[v] == to:
                continue
            if to == root or (match[to] != -1 and parent[match[to]] != -1):
                cur = lca(v, to)
                blossom = np.zeros(n, bool)
                mark(v, cur, to, blossom)
                mark(to, cur, v, blossom)
                inside = blossom[base]
                base[inside] = cur
                for i in np.flatnonzero(inside & ~used):
                    used[i] = True
                    queue.append(int(i))
            elif parent[to] == -1:
                parent[to] = v
                if match[to] == -1:
                    return to
                used[match[to]] = True
                queue.append(int(match[to]))
    return -1


def _polygons_from_pairing(F, n_left, mate, pair_quad, mirror):
    out = []
    for x in range(n_left):
        y = int(mate[x])
        if y < 0:
            out += [np.r_[F[x], -1], np.r_[F[n_left + x], -1]]
        elif y >= n_left:
            out.append(pair_quad[(x, y)])
        elif x < y:
            q = pair_quad[(x, y)]
            out += [q, mirror[q][::-1]]
    return np.asarray(out, np.int64)


def _remove_doublets(V, polys, n_left, arc, mirror):
    """Dissolve quad-valence-2 vertices (two quads sharing two consecutive edges) by merging
    their two quads, mirror-symmetrically. Returns compacted (V, polys, n_left, arc, mirror)."""
    polys = polys.copy()
    alive_face = np.ones(len(polys), bool)
    alive_vert = np.ones(len(V), bool)
    while True:
        q = polys[alive_face]
        fid = np.flatnonzero(alive_face)
        val = np.bincount(polygon_edges(q).ravel(), minlength=len(V))
        cand = np.flatnonzero((val == 2) & alive_vert)
        cand = cand[cand < n_left]
        merged_any = False
        for v in cand:
            for w in sorted({int(v), int(mirror[v])}):
                faces = fid[(q == w).any(1)]
                if len(faces) != 2 or not alive_face[faces].all():
                    continue
                f1, f2 = faces
                a = polys[f1].tolist()
                b = polys[f2].tolist()
                if -1 in a or -1 in b:
                    continue
                i = a.index(w)
                loop1 = a[i + 1:] + a[:i]                  # w's successor ... predecessor
                j = b.index(w)
                loop2 = b[j + 1:] + b[:j]
                merged = loop1 + loop2[1:-1]
                if len(merged) != 4 or len(set(merged)) != 4:
                    continue
                polys[f1] = merged
                alive_face[f2] = False
                alive_vert[w] = False
                merged_any = True
            q = polys[alive_face]
            fid = np.flatnonzero(alive_face)
        if not merged_any:
            break
    new = np.cumsum(alive_vert) - 1
    polys = polys[alive_face]
    polys = np.where(polys >= 0, new[np.maximum(polys, 0)], -1)
    keep = np.flatnonzero(alive_vert)
    return (V[keep], polys, int(alive_vert[:n_left].sum()), arc[alive_vert[:n_left]],
            new[mirror[keep]])


# ---------------------------------------------------------------------------- relaxation
def _shape_targets(V, polys):
    """Each face fitted (similarity, in its plane) by a square / equilateral triangle; the
    mean of the fitted corners over a vertex's faces is where relaxation pulls it."""
    n = len(V)
    acc, cnt = np.zeros((n, 3)), np.zeros(n)
    for k, nc in ((4, 4), (3, 3)):
        sel = polys[:, 3] >= 0 if k == 4 else polys[:, 3] < 0
        idx = polys[sel][:, :k]
        if not len(idx):
            continue
        X = V[idx]
        c = X.mean(1, keepdims=True)
        normal = np.zeros((len(X), 3))
        for j in range(k):                                     # Newell normal
            normal += np.cross(X[:, j], X[:, (j + 1) % k])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        e1 = X[:, 0] - c[:, 0]
        e1 -= (e1 * normal).sum(1, keepdims=True) * normal
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(normal, e1)
        z = ((X - c) * e1[:, None]).sum(-1) + 1j * ((X - c) * e2[:, None]).sum(-1)
        zeta = np.exp(2j * np.pi * np.arange(k) / k)
        a = (np.conj(zeta) * z).sum(1) / k
        t = a[:, None] * zeta
        Y = c + t.real[..., None] * e1[:, None] + t.imag[..., None] * e2[:, None]
        for j in range(nc):
            np.add.at(acc, idx[:, j], Y[:, j])
            np.add.at(cnt, idx[:, j], 1)
    return acc / np.maximum(cnt, 1)[:, None]


def _vertex_normals(V, polys):
    n = np.zeros_like(V)
    for q in (polys[polys[:, 3] >= 0], polys[polys[:, 3] < 0]):
        if not len(q):
            continue
        k = 4 if q[0, 3] >= 0 else 3
        X = V[q[:, :k]]
        nn = np.zeros((len(q), 3))
        for j in range(k):
            nn += np.cross(X[:, j], X[:, (j + 1) % k])
        for j in range(k):
            np.add.at(n, q[:, j], nn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _face_normals(V, polys):
    nn = np.zeros((len(polys), 3))
    for j in range(4):
        a = polys[:, j]
        b = np.where(polys[:, (j + 1) % 4] >= 0, polys[:, (j + 1) % 4], polys[:, 0])
        ok = a >= 0
        nn[ok] += np.cross(V[a[ok]], V[b[ok]])
    return nn


def _relax(V, polys, n_left, arc, mirror, surface, midline, iterations, lam=0.5):
    """Pull faces towards squares / equilateral triangles, tangentially, on the GHUM surface.

    Only the left vertices [0, n_left) move; right ones are their exact mirror images.
    Midline vertices slide along the midline (their arc parameter).
    """
    V = V.copy()
    arc = arc.copy()
    border = ~np.isnan(arc)
    right = np.arange(n_left, len(V))
    for _ in range(iterations):
        target = _shape_targets(V, polys)
        vn = _vertex_normals(V, polys)
        d = (target - V)[:n_left]
        d -= (d * vn[:n_left]).sum(1, keepdims=True) * vn[:n_left]
        new = V[:n_left] + lam * d
        new_arc = arc.copy()
        if border.any():
            _, _, q0 = midline.at(arc[border])
            eps = 1e-4
            _, _, q1 = midline.at(arc[border] + eps)
            tangent = (q1 - q0) / eps
            tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
            step = ((target[:n_left][border] - V[:n_left][border]) * tangent).sum(1)
            new_arc[border] = np.mod(arc[border] + lam * step, midline.total)
        _, _, q = _locate(new, new_arc, surface, midline, vn[:n_left])
        W = V.copy()
        W[:n_left] = q
        W[right] = W[mirror[right]] * (-1.0, 1.0, 1.0)
        n_old, n_new = _face_normals(V, polys), _face_normals(W, polys)
        norms = np.linalg.norm(n_old, axis=1) * np.linalg.norm(n_new, axis=1)
        bad = (n_old * n_new).sum(1) <= 0.3 * norms
        quad = polys[:, 3] >= 0                 # ... or that would turn a quad non-convex
        was_convex = np.isfinite(_quad_cost(V[polys[quad]]))
        bad[quad] |= was_convex & ~np.isfinite(_quad_cost(W[polys[quad]]))
        if bad.any():                       # freeze the vertices of faces that would fold
            stuck = np.zeros(len(V), bool)
            corners = polys[bad].ravel()
            stuck[corners[corners >= 0]] = True
            stuck[mirror[np.flatnonzero(stuck)]] = True
            W[stuck] = V[stuck]
            new_arc[stuck[:n_left]] = arc[stuck[:n_left]]
        V, arc = W, new_arc
    return V, arc


# ---------------------------------------------------------------------------- eyes
def _eye(ghum, ids):
    """A 32-vertex, 30-quad eyeball: 4 of GHUM's 9 latitude rings x 8 longitudes, with
    octagonal caps split into 3 quads. Returns (GHUM vertex ids (32,), quads (30, 4))."""
    v = ghum.vertices[ids]
    d = v - v.mean(0)
    lat = np.degrees(np.arcsin(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))
    lon = np.arctan2(d[:, 1], d[:, 0])
    rings = []
    for target in EYE_LATITUDES_DEG:
        sel = np.flatnonzero(np.abs(lat - target) < 3.0)
        if len(sel) != 8:
            raise ValueError("unexpected GHUM eyeball layout")
        rings.append(sel[np.argsort(lon[sel], kind="stable")])
    rings = np.asarray(rings)                                  # local indices (4, 8)
    quads = []
    for i in range(3):
        for j in range(8):
            quads.append([rings[i, j], rings[i, (j + 1) % 8], rings[i + 1, (j + 1) % 8],
                          rings[i + 1, j]])
    for o in (rings[0], rings[3]):
        quads += [[o[0], o[1], o[2], o[3]], [o[0], o[3], o[4], o[7]], [o[4], o[5], o[6], o[7]]]
    keep = rings.ravel()
    local = np.full(len(ids), -1)
    local[keep] = np.arange(len(keep))
    quads = local[np.asarray(quads)]
    pts = v[keep]
    centre = v.mean(0)
    out = []
    for q in quads:                                            # orient outwards
        X = pts[q]
        n = np.cross(X[2] - X[0], X[3] - X[1])
        out.append(q if n @ (X.mean(0) - centre) > 0 else q[::-1])
    return ids[keep], np.asarray(out, np.int64)


def _vertex_corr(ghum, vertex_ids):
    """Correspondence of GHUM vertices themselves: the first triangle holding each one."""
    T = ghum.triangles
    first = np.full(len(ghum.vertices), len(T))
    for k in range(3):
        np.minimum.at(first, T[:, k], np.arange(len(T)))
    tri = first[vertex_ids]
    slot = np.argmax(T[tri] == np.asarray(vertex_ids)[:, None], axis=1)
    bary = np.zeros((len(vertex_ids), 3))
    bary[np.arange(len(vertex_ids)), slot] = 1.0
    return tri.astype(np.int64), bary


# ---------------------------------------------------------------------------- assembly
@dataclasses.dataclass(frozen=True)
class _Build:
    mesh: TemplateMesh
    corr: Correspondence
    n_body: int
    regions: dict            # region name -> (V,) bool over GHUML vertices


def _build() -> _Build:
    ghum = ghum_mesh()
    body, left, seg, seg_tri, seg_slots = _left_half(ghum)
    h_v, regions = _sizing(ghum, ghum.triangles[body])
    surface = _Surface(ghum.vertices, ghum.triangles, left)
    midline = _Midline(ghum.vertices, seg, seg_tri, seg_slots)

    def size_of(tri, bary, _q):
        return (h_v[ghum.triangles[tri]] * bary).sum(1)

    # 1-2. adaptive remesh of the left half
    P, F, arc = _remesh_half(ghum, left, midline, surface, size_of).arrays()
    border = ~np.isnan(arc)
    n = len(P)
    # 3. mirror and weld the midline: left vertices first, then mirrors of the non-midline ones
    off = np.flatnonzero(~border)
    right_of = np.arange(n)
    right_of[off] = n + np.arange(len(off))
    V = np.vstack([P, P[off] * (-1.0, 1.0, 1.0)])
    mirror = np.concatenate([right_of, off])
    FF = np.vstack([F, right_of[F][:, ::-1]])
    # 4. symmetric triangle pairing
    flow = _edge_flow(ghum, surface, V, F) if FLOW_WEIGHT else None
    mate, pair_quad = _pair_triangles(V, FF, len(F), flow)
    polys = _polygons_from_pairing(FF, len(F), mate, pair_quad, mirror)
    V, polys, n, arc, mirror = _remove_doublets(V, polys, n, arc, mirror)
    off = np.flatnonzero(np.isnan(arc))
    # 5. relaxation towards squares
    V, arc = _relax(V, polys, n, arc, mirror, surface, midline, RELAX_ITERATIONS)
    # 6. correspondence (left: closest point -- the vertices already lie on GHUM, so this
    # only reads off triangle and barycentrics; right: mirrored triangles)
    tri_l, bary_l, _ = _locate(V[:n], arc, surface, midline)
    mt, perm = _mirror_triangles(ghum)
    tri_r = mt[tri_l[off]]
    bary_r = np.zeros((len(off), 3))
    bary_r[np.arange(len(off))[:, None], perm[tri_l[off]]] = bary_l[off]
    # 7. eyes (GHUM order: left eye (x > 0) then right eye)
    nb = GHUM_BODY_VERTICES
    r_ids, eye_quads = _eye(ghum, np.arange(nb + 72, nb + 144))
    l_ids = ghum.mirror[r_ids]
    eye_tri, eye_bary = _vertex_corr(ghum, np.r_[l_ids, r_ids])
    n_body = len(V)
    tri = np.concatenate([tri_l, tri_r, eye_tri]).astype(np.int64)
    bary = np.concatenate([bary_l, bary_r, eye_bary])
    corr = Correspondence(tri, bary)
    vertices = np.einsum("vk,vkd->vd", bary, ghum.vertices[ghum.triangles[tri]])
    vertices[n:n_body] = vertices[off] * (-1.0, 1.0, 1.0)      # exact mirror images
    vertices[n_body + 32:] = vertices[n_body:n_body + 32] * (-1.0, 1.0, 1.0)
    quads = np.vstack([polys, eye_quads[:, ::-1] + n_body, eye_quads + n_body + 32])
    full_mirror = np.concatenate([mirror, n_body + 32 + np.arange(32), n_body + np.arange(32)])
    mesh = TemplateMesh(vertices, quads, triangulate(vertices, quads), full_mirror)
    pad = len(ghum.vertices) - nb
    region_masks = {name: transfer(np.r_[mask, np.zeros(pad, bool)].astype(float), corr,
                                   ghum.triangles) > 0.5
                    for name, mask in regions.items()}
    return _Build(mesh, corr, n_body, region_masks)


@functools.lru_cache(maxsize=None)
def _cached_build() -> _Build:
    return _build()


@functools.lru_cache(maxsize=None)
def ghuml_mesh() -> tuple[TemplateMesh, Correspondence]:
    """The GHUML template (about 3,200 vertices, quad-dominant) and its GHUM correspondence.

    Vertex order: body (left half including the midline, then the right half), then the left
    eye (x > 0), then the right eye, like GHUM. ``mesh.mirror`` is the left/right counterpart
    (itself on the midline); ``mesh.source`` and ``mesh.uvs`` are None.
    """
    b = _cached_build()
    return b.mesh, b.corr


def shipped_topology(path) -> tuple[TemplateMesh, Correspondence]:
    """The GHUML topology stored in a built asset (``ghum_dr/assets/ghuml.npz``): quads,
    triangles, mirror table and GHUM correspondence, with the vertices at their places on
    the GHUM template (like :func:`ghuml_mesh`).

    The remesh behind :func:`ghuml_mesh` takes thousands of split / collapse / flip
    decisions on floating-point comparisons, so a CPU whose numpy and OpenBLAS kernels round
    differently can end in another mesh (3,184 vertices instead of 3,182 on an AVX2-only AMD
    EPYC). The shipped topology is what every GHUML asset, trained model and scan world
    refers to, so rebuilds start from it (``python -m ghum_dr.template.build``;
    ``--remesh-ghuml`` redoes the remesh)."""
    with np.load(path, allow_pickle=False) as data:
        corr = Correspondence(data["correspondence_triangle"].astype(np.int64),
                              data["correspondence_barycentric"].astype(np.float64))
        quads, triangles = data["quads"].astype(np.int64), data["triangles"].astype(np.int64)
        mirror = data["mirror"].astype(np.int64)
    ghum = ghum_mesh()
    return TemplateMesh(transfer(ghum.vertices, corr, ghum.triangles), quads, triangles, mirror), corr


def ghuml_regions() -> dict[str, np.ndarray]:
    """Disjoint boolean masks over the GHUML vertices: ``face`` (moved by MakeHuman's face
    units), ``ear``, ``head`` (rest of the head), ``hand``, ``foot``, ``eye`` and ``body``
    (trunk, limbs, neck: everything else)."""
    b = _cached_build()
    n = len(b.mesh.vertices)
    out, taken = {}, np.zeros(n, bool)
    taken[b.n_body:] = True
    for name in ("face", "ear", "hand", "foot", "head"):
        out[name] = b.regions[name] & ~taken
        taken |= out[name]
    out["eye"] = np.zeros(n, bool)
    out["eye"][b.n_body:] = True
    out["body"] = ~taken
    return out


def polygon_edges(quads: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of a -1 padded quad/triangle array (no diagonals)."""
    quads = np.asarray(quads)
    nxt = np.roll(quads, -1, axis=1)
    tri = quads[:, 3] < 0
    nxt[tri, 2] = quads[tri, 0]                  # triangles: corner 2 closes to corner 0
    e = np.stack([quads, nxt], -1).reshape(-1, 2)
    e = e[(e >= 0).all(1)]
    return np.unique(np.sort(e, 1), axis=0)


def ghuml_statistics() -> dict:
    """Counts and edge-length statistics (metres) per region, for the docs and the tests."""
    mesh, _ = ghuml_mesh()
    regions = ghuml_regions()
    q = mesh.quads
    e = polygon_edges(q)
    length = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    out = {"vertices": len(mesh.vertices), "faces": len(q), "quads": int((q[:, 3] >= 0).sum()),
           "triangles": int((q[:, 3] < 0).sum())}
    out["quad_share"] = out["quads"] / out["faces"]
    valence = np.bincount(e.ravel(), minlength=len(mesh.vertices))
    body = ~regions["eye"]
    out["valence"] = {int(k): int(c) for k, c in enumerate(np.bincount(valence[body])) if c}
    for name, mask in regions.items():
        sel = mask[e[:, 0]] & mask[e[:, 1]]
        ls = length[sel]
        out[name] = {"vertices": int(mask.sum()), "edge_mean": float(ls.mean()),
                     "edge_median": float(np.median(ls)), "edge_std": float(ls.std()),
                     "edge_min": float(ls.min()), "edge_max": float(ls.max()),
                     "edge_cv": float(ls.std() / ls.mean())}
    return out


# ---------------------------------------------------------------------------- picture
_REGION_COLOURS = {"face": (0.62, 0.78, 0.95), "ear": (0.70, 0.70, 0.95),
                   "head": (0.80, 0.86, 0.95), "hand": (0.66, 0.88, 0.66),
                   "foot": (0.95, 0.85, 0.62), "eye": (1.0, 1.0, 1.0),
                   "body": (0.86, 0.86, 0.86)}


def _draw(ax, vertices, polys, colours, view, up, centre=None, half=None, lw=0.3):
    """Orthographic flat-shaded wireframe by the painter's algorithm (back faces culled)."""
    from matplotlib.collections import PolyCollection

    d = np.asarray(view, float) / np.linalg.norm(view)
    u = np.asarray(up, float) - d * (np.asarray(up, float) @ d)
    u /= np.linalg.norm(u)
    r = np.cross(u, d)
    screen = np.stack([vertices @ r, vertices @ u, vertices @ d], 1)
    normal = _face_normals(vertices, polys)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    facing = normal @ d
    items = []
    for i in np.flatnonzero(facing > 0):
        corners = polys[i][polys[i] >= 0]
        shade = 0.45 + 0.55 * facing[i]
        items.append((screen[corners, 2].mean(), screen[corners, :2],
                      np.clip(np.asarray(colours[i]) * shade, 0, 1)))
    items.sort(key=lambda t: t[0])
    ax.add_collection(PolyCollection([t[1] for t in items], facecolors=[t[2] for t in items],
                                     edgecolors="k", linewidths=lw))
    if centre is None:
        lo, hi = screen[:, :2].min(0), screen[:, :2].max(0)
        c, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.03
    else:
        c = np.array([np.asarray(centre) @ r, np.asarray(centre) @ u])
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal")
    ax.axis("off")


def save_wireframe(path) -> None:
    """Write a wireframe picture of GHUML: front, back, face and (left) hand close-ups,
    faces coloured by region (face blue, ears violet, head pale blue, hands green, feet
    orange, eyes white, body grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh, _ = ghuml_mesh()
    v, q = mesh.vertices, mesh.quads
    regions = ghuml_regions()
    label = np.full(len(v), "body", dtype=object)
    for name in ("face", "ear", "head", "hand", "foot", "eye"):
        label[regions[name]] = name
    colours = []
    for face in q:
        names = [label[c] for c in face if c >= 0]
        best = max(set(names), key=lambda n: (names.count(n), n != "body", n))
        colours.append(_REGION_COLOURS[best])
    hand = regions["hand"] & (v[:, 0] > 0)
    face_c = v[regions["face"]].mean(0)
    fig, axes = plt.subplots(1, 4, figsize=(24, 8), gridspec_kw={"wspace": 0.02})
    _draw(axes[0], v, q, colours, (0, 0, 1), (0, 1, 0), lw=0.15)
    _draw(axes[1], v, q, colours, (0, 0, -1), (0, 1, 0), lw=0.15)
    _draw(axes[2], v, q, colours, (0.25, 0, 1), (0, 1, 0), face_c + (0, 0.02, 0), 0.105, 0.5)
    _draw(axes[3], v, q, colours, (1, -0.3, 0.2), (0, 1, 0), v[hand].mean(0), 0.075, 0.5)
    for ax, title in zip(axes, ("front", "back", "face", "left hand (back of the hand)")):
        ax.set_title(title, fontsize=14)
    stats = ghuml_statistics()
    fig.suptitle(f"GHUML: {stats['vertices']} vertices, {stats['quads']} quads, "
                 f"{stats['triangles']} triangles (face {stats['face']['vertices']}, hands "
                 f"{stats['hand']['vertices']}, eyes {stats['eye']['vertices']})", fontsize=16)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
