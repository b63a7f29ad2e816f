"""Speed of the GHUM / GHUML forward model (Dr.Jit, LLVM CPU) against numpy and anny.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_model.py --out benchmarks/results --repeats 200
    .venv/bin/python benchmarks/bench_model.py --out /tmp/r --models ghum --repeats 50 --no-peer

Writes ``OUT/model_speed.json`` and prints a table. See ``benchmarks/README.md`` for what every
number means. In short:

- ``first_call``: a fresh process (subprocess) per model and batch size; the time of the
  first forward / forward+backward call, which records the frozen functions and compiles
  (or loads) their kernels. ``cold``: ``DRJIT_CACHE_DIR`` set to a new empty folder;
  ``warm``: the same folder again, now filled (a new process, so only the disk cache helps).
- ``steady``: after warm-up, median and p10/p90 over ``--repeats`` calls, each on fresh inputs
  of the same shape, timed to ``dr.sync_thread()``. ``numpy`` path: ``model(Params of numpy)``;
  ``tensor`` path: ``model(Params of TensorXf)`` built beforehand. Forward+backward: a fixed
  random linear loss on vertices + joints, ``dr.backward``, gradients w.r.t. theta,
  translation, beta_b, beta_f evaluated (numpy path: also converted to numpy).
- ``numpy_baseline``: the same model in plain vectorised float32 numpy (no gradients).
- ``breakdown``: where the batch-1 time goes (validation, replay, wrapping, kernels).
- ``peer``: anny (PyTorch) via ``benchmarks/peer_anny.py`` in a separate interpreter.

Never imports torch or anny: the peer runs in its own virtual environment.
"""
from __future__ import annotations

import argparse
import cProfile
import collections
import io
import json
import os
import platform
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

DEFAULT_PEER_PYTHON = "/tmp/torchvenv/bin/python"
PAPER_GHUML_SPEEDUP = 2.0
TARGET_GHUML_SPEEDUP = 1.8


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------
def stats(samples_s) -> dict:
    a = np.asarray(samples_s, float) * 1e3
    return {"median_ms": float(np.median(a)), "p10_ms": float(np.percentile(a, 10)),
            "p90_ms": float(np.percentile(a, 90)), "mean_ms": float(a.mean()),
            "min_ms": float(a.min()), "n": int(a.size)}


def time_calls(fn, inputs, warmup_inputs) -> dict:
    """Median/p10/p90 of ``fn(x)`` over ``inputs`` after calling it on ``warmup_inputs``.
    ``fn`` must finish its own work (``dr.sync_thread()``) before returning."""
    for x in warmup_inputs:
        fn(x)
    samples = []
    for x in inputs:
        t = time.perf_counter()
        fn(x)
        samples.append(time.perf_counter() - t)
    return stats(samples)


def code_version() -> dict:
    """sha256 (first 12 hex) and mtime of the model code being timed."""
    import hashlib
    path = os.path.join(REPO, "ghum_dr", "model_drjit.py")
    try:
        with open(path, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()[:12]
        return {"model_drjit_sha256": digest,
                "model_drjit_mtime": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(os.path.getmtime(path)))}
    except OSError as error:
        return {"model_drjit_sha256": f"unavailable ({error})"}


def loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def error_entry(error: BaseException) -> dict:
    return {"error": f"{type(error).__name__}: {error}", "traceback": traceback.format_exc(limit=8)}


def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__}
    try:
        info["affinity_cpus"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
        models = [ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")]
        flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
        info["cpu_model"] = models[0] if models else platform.processor()
        info["cpu_simd"] = [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16") if f in flags]
        mhz = [ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("cpu MHz")]
        if mhz:
            info["cpu_mhz"] = mhz[0]
    except OSError:
        info["cpu_model"] = platform.processor()
    try:
        with open("/proc/meminfo") as f:
            info["mem_total"] = f.readline().split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        info["numpy_blas"] = f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # noqa: BLE001
        pass
    import drjit as dr
    import mitsuba as mi
    info["drjit"] = dr.__version__
    info["mitsuba"] = mi.__version__
    info["mitsuba_variant"] = mi.variant()
    info["drjit_threads"] = dr.thread_count()
    try:
        info["llvm_version"] = ".".join(map(str, dr.detail.llvm_version()))
    except Exception:  # noqa: BLE001
        pass
    info["DRJIT_LIBLLVM_PATH"] = os.environ.get("DRJIT_LIBLLVM_PATH")
    info["DRJIT_CACHE_DIR"] = os.environ.get("DRJIT_CACHE_DIR")
    try:
        import ghum_dr
        info["ghum_dr"] = ghum_dr.__version__
    except Exception:  # noqa: BLE001
        pass
    return info


# --------------------------------------------------------------------------------------------
# Dr.Jit side
# --------------------------------------------------------------------------------------------
def to_tensor_params(p, requires_grad=False):
    """numpy Params -> Params of TensorXf in Dr.Jit-owned memory.

    ``TensorXf(float64 array)`` is *not* safe: the converted buffer is host memory mapped into
    Dr.Jit with whatever alignment malloc gave it, and grad-enabled inputs made that way
    re-record the frozen functions every few calls (measured: 4-5 recordings in 60 calls
    instead of 1). ``+ dr.opaque(TensorXf, 0)`` evaluates into a Dr.Jit-owned, aligned buffer.
    """
    import drjit as dr
    from drjit.llvm.ad import TensorXf
    import ghum_dr
    fields = []
    for f in ("theta", "translation", "beta_b", "beta_f"):
        x = TensorXf(np.ascontiguousarray(getattr(p, f), np.float32)) + dr.opaque(TensorXf, 0)
        fields.append(x)
    dr.eval(*fields)
    if requires_grad:
        for x in fields:
            dr.enable_grad(x)
    return ghum_dr.Params(*fields)


def user_to_drjit(p, requires_grad):
    """What a user calls: ``Params.to_drjit`` where the model has it, else our converter."""
    if hasattr(p, "to_drjit"):
        return p.to_drjit(requires_grad=requires_grad)
    return to_tensor_params(p, requires_grad)


def param_list(P):
    return [P.theta, P.translation, P.beta_b, P.beta_f]


class LinearLoss:
    """Fixed random linear loss on vertices + joints: sum(wv * v) + sum(wj * j)."""

    def __init__(self, batch, n_vertices, n_joints, seed=7):
        import drjit as dr
        from drjit.llvm.ad import Float
        rng = np.random.default_rng(seed)
        self.wv_np = rng.normal(size=(batch, n_vertices, 3)).astype(np.float32)
        self.wj_np = rng.normal(size=(batch, n_joints, 3)).astype(np.float32)
        self.wv = Float(self.wv_np.astype(np.float64).ravel())
        self.wj = Float(self.wj_np.astype(np.float64).ravel())
        dr.eval(self.wv, self.wj)

    def __call__(self, out):
        import drjit as dr
        return dr.sum(out.vertices.array * self.wv) + dr.sum(out.joints.array * self.wj)


def make_fns(model, loss):
    import drjit as dr

    def forward(p):
        out = model(p)
        dr.eval(out.vertices, out.joints)
        dr.sync_thread()
        return out

    def forward_backward_tensor(P):
        out = model(P)
        dr.backward(loss(out))
        grads = [dr.grad(x) for x in param_list(P)]
        dr.eval(*grads)
        dr.sync_thread()
        return grads

    def forward_backward_numpy(p):
        P = user_to_drjit(p, requires_grad=True)
        out = model(P)
        dr.backward(loss(out))
        grads = [dr.grad(x) for x in param_list(P)]
        dr.eval(*grads)
        dr.sync_thread()
        return [g.numpy().copy() for g in grads]

    return forward, forward_backward_tensor, forward_backward_numpy


def steady_state(model, batch, repeats, warmup) -> dict:
    import drjit as dr
    n = warmup + repeats
    pool = [model.sample(batch=batch, seed=1000 + i) for i in range(n)]
    loss = LinearLoss(batch, model.n_vertices, model.skeleton.n_joints)
    forward, fb_tensor, fb_numpy = make_fns(model, loss)
    res = {}
    res["forward_numpy"] = time_calls(forward, pool[warmup:], pool[:warmup])
    tensors = [to_tensor_params(p) for p in pool]
    res["forward_tensor"] = time_calls(forward, tensors[warmup:], tensors[:warmup])
    del tensors
    grad_tensors = [to_tensor_params(p, requires_grad=True) for p in pool]
    res["fwd_bwd_tensor"] = time_calls(fb_tensor, grad_tensors[warmup:], grad_tensors[:warmup])
    del grad_tensors
    res["fwd_bwd_numpy"] = time_calls(fb_numpy, pool[warmup:], pool[:warmup])
    # Sanity check of the gradients the benchmark computes: a root translation moves every
    # vertex and joint rigidly (skin weights sum to one), so d loss / d translation =
    # sum_v wv + sum_j wj per batch element.
    g = fb_numpy(pool[0])[1]
    expect = loss.wv_np.sum(1) + loss.wj_np.sum(1)
    res["grad_check_translation_max_rel_err"] = float(np.abs(g - expect).max() / np.abs(expect).max())
    res["frozen_recordings"] = frozen_recordings(model, batch)
    return res


def used_runner(model, batch):
    """The frozen functions a plain ``model(params)`` call replays (trained models: the
    structure with their decoders and PSD inside the kernels)."""
    if hasattr(model, "_kernel_parts"):
        return model._runner(batch, model._kernel_parts()[0])
    return model._runner(batch)


def frozen_recordings(model, batch):
    """How often the frozen primal and VJPs were recorded (1 each = no re-recording)."""
    try:
        runner = used_runner(model, batch)
        vjps = getattr(runner, "_vjps", None)
        vjp = sum(int(f.n_recordings) for f in vjps.values()) if vjps is not None else int(runner.vjp.n_recordings)
        return {"primal": int(runner.primal.n_recordings), "vjp": vjp}
    except Exception as error:  # noqa: BLE001
        return f"unavailable ({type(error).__name__})"


# --------------------------------------------------------------------------------------------
# first call (fresh process per model and batch size)
# --------------------------------------------------------------------------------------------
def kernel_summary(history) -> dict:
    jit = [k for k in history if "JIT" in str(k.get("type"))]
    compiled = [k for k in jit if not k.get("cache_hit") and not k.get("cache_disk")]
    disk = [k for k in jit if k.get("cache_disk")]
    return {"kernels": len(history), "jit_kernels": len(jit), "compiled": len(compiled),
            "loaded_from_disk": len(disk),
            "codegen_ms": float(sum(k.get("codegen_time", 0.0) for k in jit)),
            "backend_compile_ms": float(sum(k.get("backend_time", 0.0) for k in jit))}


def first_call_worker(model_name: str, batch: int) -> dict:
    t = time.perf_counter()
    import ghum_dr  # first: it picks libLLVM before drjit is imported
    import drjit as dr
    res = {"import_s": time.perf_counter() - t, "cache_dir": os.environ.get("DRJIT_CACHE_DIR"),
           **code_version(), "loadavg": loadavg()}
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    t = time.perf_counter()
    model = ghum_dr.load(model_name)
    res["load_s"] = time.perf_counter() - t
    dr.kernel_history()
    loss = LinearLoss(batch, model.n_vertices, model.skeleton.n_joints)
    forward, fb_tensor, _ = make_fns(model, loss)
    for k in range(3):
        p = model.sample(batch=batch, seed=k)
        t = time.perf_counter()
        forward(p)
        res[f"forward_call{k + 1}_ms"] = (time.perf_counter() - t) * 1e3
        res[f"forward_call{k + 1}_kernels"] = kernel_summary(dr.kernel_history())
    for k in range(3):
        P = to_tensor_params(model.sample(batch=batch, seed=10 + k), requires_grad=True)
        dr.kernel_history()
        t = time.perf_counter()
        fb_tensor(P)
        res[f"fwd_bwd_call{k + 1}_ms"] = (time.perf_counter() - t) * 1e3
        res[f"fwd_bwd_call{k + 1}_kernels"] = kernel_summary(dr.kernel_history())
    return res


def run_worker(model_name, batch, cache_dir, timeout=600) -> dict:
    env = dict(os.environ, DRJIT_CACHE_DIR=cache_dir)
    cmd = [sys.executable, os.path.abspath(__file__), "--first-call-worker", model_name, str(batch)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": f"worker exited {proc.returncode}", "stderr_tail": proc.stderr[-2000:]}
    return json.loads(lines[-1])


def first_call(model_name, batch) -> dict:
    root = tempfile.mkdtemp(prefix="ghum_bench_drjit_cache_")
    try:
        cold = run_worker(model_name, batch, root)
        warm = run_worker(model_name, batch, root)
        n_files = sum(len(files) for _, _, files in os.walk(root))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"cold": cold, "warm": warm, "cache_files": n_files}


# --------------------------------------------------------------------------------------------
# numpy baseline
# --------------------------------------------------------------------------------------------
class NumpyModel:
    """The GHUM forward in plain vectorised float32 numpy, no gradients.

    Planar layout throughout (x, y, z planes of V contiguous floats), so every elementwise
    pass is contiguous. Stages (each a method, timed separately by :meth:`stage_times`):

    - ``rest``: mean + beta_b S (one GEMM on the planar shape basis) + beta_f E added on the
      expression vertices only (compact basis).
    - ``centres``: joint centres C rest. ``regress="sparse"``: gather the 3157 regressor
      entries + ``np.add.reduceat``; ``"bases"``: C applied once, at set-up, to mean / S / E,
      then a (B, 36) x (36, 189) product per call (exact: the regression is linear).
    - ``fk``: Rx Ry Rz in closed form, F R F^T, then the tree level by level (14 levels).
    - ``lbs``: the (B, 12, V) blended 3x4 transforms, from 4 gathered influences
      (``lbs="gather"``) or a dense (V, J) weight GEMM (``lbs="dense"``), applied to rest.
    """

    def __init__(self, arrays, skeleton, regress="bases", lbs="dense"):
        f32 = np.float32
        self.regress, self.lbs = regress, lbs
        V = self.V = len(arrays["vertices"])
        J = self.J = skeleton.n_joints
        self.n_dofs = skeleton.n_dofs
        kb, ke = arrays["shape_basis"].shape[0], arrays["expression_basis"].shape[0]
        self.ev = np.asarray(arrays["expression_vertices"], np.int64)
        self.Vf = len(self.ev)
        planar = lambda x, k, n: np.ascontiguousarray(  # noqa: E731  (k, n*3) xyz-interleaved -> (k, 3n)
            np.asarray(x, f32).reshape(k, n, 3).transpose(0, 2, 1).reshape(k, 3 * n))
        self.mean = planar(arrays["vertices"], 1, V)
        self.S = planar(arrays["shape_basis"], kb, V)
        self.E = planar(arrays["expression_basis"], ke, self.Vf)
        rows = np.asarray(arrays["regressor_rows"], np.int64)
        cols = np.asarray(arrays["regressor_cols"], np.int64)
        vals = np.asarray(arrays["regressor_values"], f32)
        order = np.argsort(rows, kind="stable")
        self.r_cols, self.r_vals = cols[order], vals[order]
        r_rows = rows[order]
        self.r_starts = np.flatnonzero(np.r_[True, np.diff(r_rows) != 0])
        self.r_present = r_rows[self.r_starts]
        dense_c = np.zeros((J, V), np.float64)
        np.add.at(dense_c, (rows, cols), vals.astype(np.float64))
        mean64 = np.asarray(arrays["vertices"], np.float64)
        self.Jmean = (dense_c @ mean64).astype(f32).reshape(1, J * 3)
        S64 = np.asarray(arrays["shape_basis"], np.float64).reshape(kb, V, 3)
        E64 = np.asarray(arrays["expression_basis"], np.float64).reshape(ke, self.Vf, 3)
        self.JSE = np.concatenate([np.einsum("jv,kvc->kjc", dense_c, S64),
                                   np.einsum("jv,kvc->kjc", dense_c[:, self.ev], E64)]).astype(f32).reshape(kb + ke, J * 3)
        dof_index = np.full((J, 3), self.n_dofs, np.int64)
        dof_index[skeleton.dof_joint, skeleton.dof_axis] = np.arange(self.n_dofs)
        self.dof_index = dof_index
        self.parents = np.asarray(skeleton.parents, np.int64).clip(0)
        levels = [np.asarray(d, np.int64) for d in skeleton.depth_order]
        self.levels = [(d, np.asarray(skeleton.parents, np.int64)[d]) for d in levels[1:]]
        frames = np.asarray(arrays["joint_frames"], f32)
        self.F, self.Ft = frames, np.ascontiguousarray(np.swapaxes(frames, -1, -2))
        sj = np.asarray(arrays["skin_joints"], np.int64)
        sw = np.asarray(arrays["skin_weights"], f32)
        self.skin = [(np.ascontiguousarray(sj[:, k]), np.ascontiguousarray(sw[:, k])) for k in range(sj.shape[1])]
        dense_w = np.zeros((V, J), f32)
        np.add.at(dense_w, (np.repeat(np.arange(V), sj.shape[1]), sj.ravel()), sw.ravel())
        self.WT = np.ascontiguousarray(dense_w.T)  # (J, V)

    # -- stages --------------------------------------------------------------------------
    def rest(self, beta_b, beta_f):
        B = beta_b.shape[0]
        r = beta_b @ self.S
        r += self.mean
        r = r.reshape(B, 3, self.V)
        r[:, :, self.ev] += (beta_f @ self.E).reshape(B, 3, self.Vf)
        return r  # (B, 3, V)

    def centres(self, rest, beta_b, beta_f):
        B = rest.shape[0]
        if self.regress == "bases":
            c = np.concatenate([beta_b, beta_f], axis=1) @ self.JSE
            c += self.Jmean
            return c.reshape(B, self.J, 3)
        pts = rest[:, :, self.r_cols] * self.r_vals  # (B, 3, nnz)
        c = np.zeros((B, 3, self.J), np.float32)
        c[:, :, self.r_present] = np.add.reduceat(pts, self.r_starts, axis=2)
        return c.transpose(0, 2, 1)

    def fk(self, theta, translation, c):
        f32 = np.float32
        B = theta.shape[0]
        th = np.concatenate([theta, np.zeros((B, 1), f32)], axis=1)
        ang = th[:, self.dof_index]  # (B, J, 3)
        cs, sn = np.cos(ang), np.sin(ang)
        cx, cy, cz = cs[..., 0], cs[..., 1], cs[..., 2]
        sx, sy, sz = sn[..., 0], sn[..., 1], sn[..., 2]
        R = np.empty((B, self.J, 3, 3), f32)
        sxsy, cxsy = sx * sy, cx * sy
        R[..., 0, 0] = cy * cz
        R[..., 0, 1] = -cy * sz
        R[..., 0, 2] = sy
        R[..., 1, 0] = sxsy * cz + cx * sz
        R[..., 1, 1] = cx * cz - sxsy * sz
        R[..., 1, 2] = -sx * cy
        R[..., 2, 0] = sx * sz - cxsy * cz
        R[..., 2, 1] = cxsy * sz + sx * cz
        R[..., 2, 2] = cx * cy
        local = self.F @ R @ self.Ft
        off = c - c[:, self.parents]
        off[:, 0] = c[:, 0] + translation
        Rw = np.empty_like(local)
        Pw = np.empty((B, self.J, 3), f32)
        Rw[:, 0], Pw[:, 0] = local[:, 0], off[:, 0]
        for idx, par in self.levels:
            Rp = Rw[:, par]
            Rw[:, idx] = Rp @ local[:, idx]
            Pw[:, idx] = Pw[:, par] + (Rp @ off[:, idx, :, None])[..., 0]
        # skinning transforms [Rw | Pw - Rw c] as (B, 12, J): row r of the 3x4 at 4r..4r+3
        A = np.empty((B, self.J, 3, 4), f32)
        A[..., :3] = Rw
        A[..., 3] = Pw - (Rw @ c[..., None])[..., 0]
        return np.ascontiguousarray(A.reshape(B, self.J, 12).transpose(0, 2, 1)), Pw

    def blend(self, A):
        B = A.shape[0]
        if self.lbs == "rows":  # (J, B*12) rows gathered per vertex -> (V, B*12)
            AJ = np.ascontiguousarray(A.transpose(2, 0, 1).reshape(self.J, B * 12))
            (j0, w0), *rest = self.skin
            M = np.take(AJ, j0, axis=0)
            M *= w0[:, None]
            for j, w in rest:
                t = np.take(AJ, j, axis=0)
                t *= w[:, None]
                M += t
            return M
        if self.lbs == "dense":
            return (A.reshape(B * 12, self.J) @ self.WT).reshape(B, 12, self.V)
        (j0, w0), *rest = self.skin
        M = np.take(A, j0, axis=2)
        M *= w0
        for j, w in rest:
            t = np.take(A, j, axis=2)
            t *= w
            M += t
        return M

    def apply(self, M, rest):
        if self.lbs == "rows":  # M (V, B*12)
            B = rest.shape[0]
            M = M.reshape(self.V, B, 12)
            out = np.empty((B, self.V, 3), np.float32)
            x, y, z = (rest[:, k].T for k in range(3))  # (V, B) views
            for r in range(3):
                t = M[..., 4 * r] * x
                t += M[..., 4 * r + 1] * y
                t += M[..., 4 * r + 2] * z
                t += M[..., 4 * r + 3]
                out[..., r] = t.T
            return out
        B = M.shape[0]
        out = np.empty((B, self.V, 3), np.float32)
        x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
        for r in range(3):
            t = M[:, 4 * r] * x
            t += M[:, 4 * r + 1] * y
            t += M[:, 4 * r + 2] * z
            t += M[:, 4 * r + 3]
            out[..., r] = t
        return out

    def __call__(self, theta, translation, beta_b, beta_f):
        f32 = np.float32
        theta, translation = np.asarray(theta, f32), np.asarray(translation, f32)
        beta_b, beta_f = np.asarray(beta_b, f32), np.asarray(beta_f, f32)
        rest = self.rest(beta_b, beta_f)
        c = self.centres(rest, beta_b, beta_f)
        A, joints = self.fk(theta, translation, c)
        return self.apply(self.blend(A), rest), joints

    def stage_times(self, p, n=50) -> dict:
        """Median ms of each stage on ``p`` (numpy Params)."""
        f32 = np.float32
        theta, translation = np.asarray(p.theta, f32), np.asarray(p.translation, f32)
        bb, bf = np.asarray(p.beta_b, f32), np.asarray(p.beta_f, f32)
        rest = self.rest(bb, bf)
        c = self.centres(rest, bb, bf)
        A, _ = self.fk(theta, translation, c)
        M = self.blend(A)
        stages = {"rest_shape": lambda: self.rest(bb, bf), "joint_regression": lambda: self.centres(rest, bb, bf),
                  "fk": lambda: self.fk(theta, translation, c), "lbs_blend": lambda: self.blend(A),
                  "lbs_apply": lambda: self.apply(M, rest)}
        return {k: timed(f, n, warmup=5)["median_ms"] for k, f in stages.items()}


def numpy_baseline(model, batch, repeats, warmup, dr_out_fn) -> dict:
    res = {"variants": {}}
    pool = [model.sample(batch=batch, seed=5000 + i) for i in range(warmup + repeats)]
    best = None
    for regress in ("bases", "sparse"):
        for lbs in ("gather", "rows", "dense"):
            nm = NumpyModel(model.arrays, model.skeleton, regress=regress, lbs=lbs)
            st = time_calls(lambda p: nm(p.theta, p.translation, p.beta_b, p.beta_f), pool[warmup:], pool[:warmup])
            key = f"regress={regress},lbs={lbs}"
            res["variants"][key] = st
            if best is None or st["median_ms"] < res["variants"][best]["median_ms"]:
                best = key
    res["best"] = best
    res["forward"] = res["variants"][best]
    regress, lbs = (kv.split("=")[1] for kv in best.split(","))
    res["stage_ms"] = NumpyModel(model.arrays, model.skeleton, regress=regress, lbs=lbs).stage_times(pool[0])
    # accuracy: numpy float32 baseline and the float64 kinematics.py reference vs Dr.Jit
    p = model.sample(batch=batch, seed=99)
    dv, dj = dr_out_fn(p)
    nv, nj = NumpyModel(model.arrays, model.skeleton, regress=regress, lbs=lbs)(p.theta, p.translation, p.beta_b, p.beta_f)
    res["max_abs_diff_vs_drjit_m"] = {"vertices": float(np.abs(nv - dv).max()), "joints": float(np.abs(nj - dj).max())}
    try:
        rv, rj = reference_float64(model, p)
        res["max_abs_diff_float64_reference_m"] = {
            "drjit_vertices": float(np.abs(dv - rv).max()), "drjit_joints": float(np.abs(dj - rj).max()),
            "numpy32_vertices": float(np.abs(nv - rv).max()), "numpy32_joints": float(np.abs(nj - rj).max())}
    except Exception as error:  # noqa: BLE001
        res["max_abs_diff_float64_reference_m"] = error_entry(error)
    return res


def reference_float64(model, p):
    """ghum_dr.kinematics (numpy float64) forward: the reference the tests use."""
    from ghum_dr import kinematics
    a = model.arrays
    V = len(a["vertices"])
    B = p.theta.shape[0]
    rest = np.asarray(a["vertices"], np.float64).reshape(1, -1) + p.beta_b @ np.asarray(a["shape_basis"], np.float64)
    rest = rest.reshape(B, V, 3)
    rest[:, a["expression_vertices"]] += (p.beta_f @ np.asarray(a["expression_basis"], np.float64)).reshape(B, -1, 3)
    dense_c = np.zeros((model.skeleton.n_joints, V))
    np.add.at(dense_c, (a["regressor_rows"], a["regressor_cols"]), a["regressor_values"])
    centres = np.einsum("jv,bvc->bjc", dense_c, rest)
    rot, pos = kinematics.forward_kinematics(model.skeleton, p.theta, p.translation, centres,
                                             np.asarray(a["joint_frames"], np.float64))
    verts = kinematics.skin(rot, pos, centres, rest, a["skin_joints"], a["skin_weights"])
    return verts, pos


# --------------------------------------------------------------------------------------------
# breakdown at batch 1
# --------------------------------------------------------------------------------------------
def timed(fn, n=200, warmup=20):
    for _ in range(warmup):
        fn()
    s = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        s.append(time.perf_counter() - t)
    return stats(s)


def kernel_table(history) -> dict:
    by_type = collections.defaultdict(lambda: {"count": 0, "execution_ms": 0.0})
    for k in history:
        t = str(k.get("type")).split(".")[-1]
        by_type[t]["count"] += 1
        by_type[t]["execution_ms"] += float(k.get("execution_time", 0.0))
    top = sorted(history, key=lambda k: -float(k.get("execution_time", 0.0)))[:10]
    return {"launches": len(history), "by_type": dict(by_type),
            "sum_execution_ms": float(sum(float(k.get("execution_time", 0.0)) for k in history)),
            "top": [{"type": str(k.get("type")).split(".")[-1], "size": int(k.get("size", 0)),
                     "ops": int(k.get("operation_count", 0)), "inputs": int(k.get("input_count", 0)),
                     "execution_ms": float(k.get("execution_time", 0.0)),
                     "mode": str(k.get("recording_mode")).split(".")[-1]} for k in top],
            "sequence": [f"{str(k.get('type')).split('.')[-1]}:{int(k.get('size', 0))}" for k in history]}


class _Probe:
    """Wraps a callable (instance attribute) to time each call to completion."""

    def __init__(self, owner, attr):
        import drjit as dr
        self.owner, self.attr, self.orig, self.samples = owner, attr, getattr(owner, attr), []
        probe = self

        def wrapped(*a, **k):
            t = time.perf_counter()
            r = probe.orig(*a, **k)
            dr.eval(r)
            dr.sync_thread()
            probe.samples.append(time.perf_counter() - t)
            return r

        setattr(owner, attr, wrapped)

    def restore(self):
        setattr(self.owner, self.attr, self.orig)


def breakdown(model, repeats) -> dict:
    """Where the batch-1 time goes. Internals are reached by wrapping (not re-calling) the
    model's private pieces -- ``_as_inputs``, the runner's frozen ``primal`` / ``vjp`` --
    so this keeps working while their signatures change; a missing piece is reported."""
    import drjit as dr
    from drjit.llvm.ad import TensorXf
    res = {}
    n = max(50, repeats)
    batch = 1
    p = model.sample(batch=batch, seed=3)
    P = to_tensor_params(p)
    loss = LinearLoss(batch, model.n_vertices, model.skeleton.n_joints)
    forward, fb_tensor, _ = make_fns(model, loss)

    res["full_forward_numpy"] = timed(lambda: forward(p), n)
    res["full_forward_tensor"] = timed(lambda: forward(P), n)
    res["full_forward_tensor_no_sync"] = timed(lambda: model(P), n)
    dr.sync_thread()
    res["sync_thread_idle"] = timed(dr.sync_thread, n)

    # time spent inside the pieces of a full call (probes wrap them for the duration)
    probes = {}
    try:
        probes["validate_convert"] = _Probe(model, "_as_inputs")
    except AttributeError as error:
        res["validate_convert"] = f"unavailable ({error})"
    try:
        runner = used_runner(model, batch)
        probes["frozen_primal"] = _Probe(runner, "primal")
        probes["frozen_vjp"] = _Probe(runner, "vjp")
    except AttributeError as error:
        res["frozen_replay"] = f"unavailable ({error})"
    try:
        for path, x in (("numpy", p), ("tensor", P)):
            for pr in probes.values():
                pr.samples.clear()
            total = timed(lambda: forward(x), n)
            parts = {k: stats(pr.samples[-n:])["median_ms"] for k, pr in probes.items() if pr.samples}
            parts["total"] = total["median_ms"]
            parts["rest_custom_op_wrap_python"] = total["median_ms"] - sum(
                v for k, v in parts.items() if k != "total")
            res[f"forward_{path}_parts_ms"] = parts
        for pr in probes.values():
            pr.samples.clear()
        G = [to_tensor_params(model.sample(batch=batch, seed=s), requires_grad=True) for s in range(n + 10)]
        it = iter(G)
        total = timed(lambda: fb_tensor(next(it)), n, warmup=10)
        parts = {k: stats(pr.samples[-n:])["median_ms"] for k, pr in probes.items() if pr.samples}
        parts["total"] = total["median_ms"]
        parts["rest_loss_ad_python"] = total["median_ms"] - sum(v for k, v in parts.items() if k != "total")
        res["fwd_bwd_tensor_parts_ms"] = parts
    finally:
        for pr in probes.values():
            pr.restore()

    out = forward(P)
    v, j = out.vertices.array, out.joints.array
    res["output_wrap"] = timed(lambda: (TensorXf(v, (batch, model.n_vertices, 3)),
                                        TensorXf(j, (batch, model.skeleton.n_joints, 3))), n)
    res["output_to_numpy"] = timed(lambda: (out.vertices.numpy(), out.joints.numpy()), n)
    res["numpy_to_tensor_params"] = timed(lambda: to_tensor_params(p), n)
    try:
        res["unfrozen_forward"] = timed(lambda: forward_unfrozen(model, P), max(20, n // 5), warmup=3)
    except Exception as error:  # noqa: BLE001
        res["unfrozen_forward"] = error_entry(error)

    # forward + backward split, outside the model
    def fb_split():
        G = to_tensor_params(p, requires_grad=True)
        t0 = time.perf_counter()
        o = model(G)
        dr.eval(o.vertices, o.joints)
        dr.sync_thread()
        t1 = time.perf_counter()
        lo = loss(o)
        dr.eval(lo)
        dr.sync_thread()
        t2 = time.perf_counter()
        dr.backward(lo)
        grads = [dr.grad(x) for x in param_list(G)]
        dr.eval(*grads)
        dr.sync_thread()
        t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2

    for _ in range(10):
        fb_split()
    parts = np.array([fb_split() for _ in range(n)])
    res["fwd_bwd_split"] = {"forward_grad_enabled": stats(parts[:, 0]), "loss": stats(parts[:, 1]),
                            "backward_incl_vjp_replay": stats(parts[:, 2])}

    # kernel launches (KernelHistory re-keys the frozen functions: warm up after enabling)
    try:
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        G = [to_tensor_params(model.sample(batch=batch, seed=s), requires_grad=True) for s in range(6)]
        for s in range(3):
            forward(to_tensor_params(model.sample(batch=batch, seed=s)))
            forward(model.sample(batch=batch, seed=s))
            fb_tensor(G[s])
        dr.kernel_history()
        forward(P)
        res["kernels_forward_tensor"] = kernel_table(dr.kernel_history())
        forward(p)
        res["kernels_forward_numpy"] = kernel_table(dr.kernel_history())
        fb_tensor(G[4])
        res["kernels_fwd_bwd_tensor"] = kernel_table(dr.kernel_history())
        try:
            for _ in range(2):
                forward_unfrozen(model, P)
            dr.kernel_history()
            forward_unfrozen(model, P)
            res["kernels_forward_unfrozen"] = kernel_table(dr.kernel_history())
        except Exception as error:  # noqa: BLE001
            res["kernels_forward_unfrozen"] = error_entry(error)
    except Exception as error:  # noqa: BLE001
        res["kernels"] = error_entry(error)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        dr.kernel_history()

    # Python-side profile of the tensor-path forward
    for _ in range(10):
        forward(P)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(200):
        forward(P)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(14)
    res["cprofile_forward_tensor_200_calls"] = [ln for ln in buf.getvalue().splitlines() if ln.strip()][-16:]
    res["frozen_recordings"] = frozen_recordings(model, batch)
    return res


def forward_unfrozen(model, P):
    import drjit as dr
    out = model(P, frozen=False)
    dr.eval(out.vertices, out.joints)
    dr.sync_thread()
    return out


def interleaved_speedup(model_a, model_b, batch, repeats, warmup) -> dict:
    """time(a) / time(b), both timed in one loop, alternating calls, so that load from other
    processes hits both alike (separate steady-state runs minutes apart do not)."""
    sides = []
    for m in (model_a, model_b):
        loss = LinearLoss(batch, m.n_vertices, m.skeleton.n_joints)
        forward, fb_tensor, _ = make_fns(m, loss)
        pool = [m.sample(batch=batch, seed=7000 + i) for i in range(warmup + repeats)]
        sides.append({"forward": forward, "fb": fb_tensor, "numpy": pool,
                      "tensor": [to_tensor_params(p) for p in pool],
                      "grad": [to_tensor_params(p, requires_grad=True) for p in pool],
                      "t": {"forward_numpy": [], "forward_tensor": [], "fwd_bwd_tensor": []}})
    for i in range(warmup + repeats):
        for key, fn, data in (("forward_numpy", "forward", "numpy"), ("forward_tensor", "forward", "tensor"),
                              ("fwd_bwd_tensor", "fb", "grad")):
            for side in sides:  # a pair back to back, each after the same kind of call
                t = time.perf_counter()
                side[fn](side[data][i])
                if i >= warmup:
                    side["t"][key].append(time.perf_counter() - t)
    out = {}
    for key in sides[0]["t"]:
        a, b = np.asarray(sides[0]["t"][key]), np.asarray(sides[1]["t"][key])
        out[key] = {"ratio_of_medians": float(np.median(a) / np.median(b)),
                    "median_of_paired_ratios": float(np.median(a / b)),
                    "ratio_of_mins": float(a.min() / b.min()),
                    "a_median_ms": float(np.median(a) * 1e3), "b_median_ms": float(np.median(b) * 1e3),
                    "a_min_ms": float(a.min() * 1e3), "b_min_ms": float(b.min() * 1e3)}
    return out


# --------------------------------------------------------------------------------------------
# peer
# --------------------------------------------------------------------------------------------
def run_peer(peer_python, repeats, batches, timeout) -> dict:
    script = os.path.join(REPO, "benchmarks", "peer_anny.py")
    if not peer_python or not os.path.exists(peer_python):
        return {"status": "unavailable", "reason": f"peer interpreter {peer_python!r} does not exist "
                "(create /tmp/torchvenv with torch and anny, see benchmarks/README.md)"}
    cmd = [peer_python, script, "--repeats", str(repeats), "--batches", *map(str, batches)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    except subprocess.TimeoutExpired:
        return {"status": "unavailable", "reason": f"peer timed out after {timeout} s", "command": cmd}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"status": "unavailable", "reason": f"peer exited {proc.returncode}",
                "stderr_tail": proc.stderr[-3000:], "command": cmd}
    data = json.loads(lines[-1])
    data["status"] = "ok"
    data["command"] = cmd
    return data


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def med(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def fmt(x, spec="{:8.2f}"):
    return spec.format(x) if isinstance(x, (int, float)) else f"{'-':>8}"


def summarise(results) -> list[str]:
    lines = []
    hdr = (f"{'model':6} {'B':>3} | {'1st cold':>8} {'1st warm':>8} | {'fwd np':>8} {'fwd T':>8} "
           f"{'f+b T':>8} {'f+b np':>8} | {'numpy':>8} {'dr/np':>6} | {'anny f':>8} {'anny fb':>8}")
    lines += ["steady-state medians in ms (p10-p90 in JSON); first calls in ms, fresh process", hdr, "-" * len(hdr)]
    peer = results.get("peer", {})
    for name, m in results["models"].items():
        if m.get("status") != "ok":
            lines.append(f"{name:6} {'':>3} | {m.get('status')}: {m.get('reason', '')[:100]}")
            continue
        for b, r in m["batches"].items():
            fc = r.get("first_call", {})
            st = r.get("steady", {})
            fwd_np = med(st, "forward_numpy", "median_ms")
            base = med(r, "numpy_baseline", "forward", "median_ms")
            anny_f, anny_fb = best_peer(peer, b)
            lines.append(
                f"{name:6} {b:>3} | {fmt(med(fc, 'cold', 'forward_call1_ms'))} {fmt(med(fc, 'warm', 'forward_call1_ms'))} | "
                f"{fmt(fwd_np)} {fmt(med(st, 'forward_tensor', 'median_ms'))} "
                f"{fmt(med(st, 'fwd_bwd_tensor', 'median_ms'))} {fmt(med(st, 'fwd_bwd_numpy', 'median_ms'))} | "
                f"{fmt(base)} {fmt(fwd_np / base if fwd_np and base else None, '{:6.2f}')} | "
                f"{fmt(anny_f)} {fmt(anny_fb)}")
    lines += ["", "steady state, median [p10, p90] (min) ms:"]
    for name, m in results["models"].items():
        if m.get("status") != "ok":
            continue
        for b, r in m["batches"].items():
            cells = []
            for key, label in (("forward_numpy", "fwd numpy"), ("forward_tensor", "fwd tensor"),
                               ("fwd_bwd_tensor", "fwd+bwd tensor"), ("fwd_bwd_numpy", "fwd+bwd numpy")):
                st = med(r, "steady", key)
                if isinstance(st, dict) and "median_ms" in st:
                    cells.append(f"{label} {st['median_ms']:.2f} [{st['p10_ms']:.2f}, {st['p90_ms']:.2f}] ({st['min_ms']:.2f})")
            st = med(r, "numpy_baseline", "forward")
            if isinstance(st, dict) and "median_ms" in st:
                cells.append(f"numpy {st['median_ms']:.2f} [{st['p10_ms']:.2f}, {st['p90_ms']:.2f}] ({st['min_ms']:.2f})")
            lines.append(f"  {name} B={b}: " + "; ".join(cells))
    ratios = results.get("ghuml_speedup")
    if ratios:
        lines.append("")
        lines.append(f"GHUML speed-up over GHUM, interleaved (paper {PAPER_GHUML_SPEEDUP}x, target >= {TARGET_GHUML_SPEEDUP}x): "
                     + (json.dumps(ratios) if isinstance(ratios, dict) and "status" not in ratios else str(ratios)))
        if results.get("ghuml_speedup_min_based"):
            lines.append("  same on min times (least disturbed by other load): "
                         + json.dumps(results["ghuml_speedup_min_based"]))
    if results.get("ratio_vs_anny"):
        lines.append("ghum_dr / anny time (below 1: ghum_dr faster; fastest anny config per cell), medians: "
                     + json.dumps(results["ratio_vs_anny"]))
        lines.append("  same on min times (least disturbed by other load): " + json.dumps(results.get("ratio_vs_anny_min")))
    return lines


def best_peer(peer, batch, stat="median_ms"):
    """(forward, forward+backward) ``stat`` of the fastest anny configuration at ``batch``."""
    if not isinstance(peer, dict) or peer.get("status") != "ok":
        return None, None
    f = fb = None
    for cfg in peer.get("configs", {}).values():
        r = cfg.get("batches", {}).get(str(batch))
        if not r:
            continue
        a, b = med(r, "forward", stat), med(r, "forward_backward", stat)
        f = a if f is None or (a is not None and a < f) else f
        fb = b if fb is None or (b is not None and b < fb) else fb
    return f, fb


def trained_comparison(ghum_dr, results, args) -> dict:
    """Trained models (``ghum_dr.train``) against the artist ones and GHUML-trained against
    GHUM-trained, interleaved like :func:`interleaved_speedup`, for every pair whose both
    models were measured. Values: time(a) / time(b) and both sides' medians and minima."""
    files = ghum_dr.model_drjit.MODEL_FILES  # "ghum" and "ghum-trained" are one asset
    measured = {files.get(n, n): n for n, m in results["models"].items() if m.get("status") == "ok"}
    pairs = [(f"{n}-trained", f"{n}-artist") for n in ("ghum", "ghuml")] + [("ghum-trained", "ghuml-trained")]
    out = {}
    for a, b in pairs:
        if not {files[a], files[b]} <= set(measured):
            continue
        ma, mb = ghum_dr.load(a), ghum_dr.load(b)
        for batch in args.batches:
            print(f"# {a} vs {b} interleaved B={batch} ...", flush=True)
            try:
                out[f"{a}/{b}_B{batch}"] = interleaved_speedup(ma, mb, batch, max(20, args.repeats // (1 if batch <= 8 else 4)), 5)
            except Exception as error:  # noqa: BLE001
                out[f"{a}/{b}_B{batch}"] = error_entry(error)
        del ma, mb
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO, "benchmarks", "results"))
    ap.add_argument("--json", default="model_speed.json", help="file name of the results in --out")
    ap.add_argument("--repeats", type=int, default=200, help="timed calls per steady-state number")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--models", nargs="+", default=["ghum", "ghuml"])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--peer-python", default=DEFAULT_PEER_PYTHON)
    ap.add_argument("--peer-repeats", type=int, default=None, help="default: min(--repeats, 50)")
    ap.add_argument("--peer-timeout", type=int, default=1800)
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--no-first-call", action="store_true")
    ap.add_argument("--first-call-worker", nargs=2, metavar=("MODEL", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.first_call_worker:
        name, batch = args.first_call_worker
        print(json.dumps(first_call_worker(name, int(batch))))
        return 0

    import ghum_dr  # first: it picks libLLVM before drjit is imported
    import drjit as dr  # noqa: F401

    os.makedirs(args.out, exist_ok=True)
    results = {"machine": machine_info(),
               "settings": {"repeats": args.repeats, "warmup": args.warmup, "batches": args.batches,
                            "models": args.models, "timer": "time.perf_counter around the call, "
                            "ending with dr.sync_thread()", "command": [sys.executable] + sys.argv},
               "code": code_version(), "loadavg_start": loadavg(), "models": {}}
    t_start = time.perf_counter()
    for name in args.models:
        entry = results["models"][name] = {}
        try:
            t = time.perf_counter()
            model = ghum_dr.load(name)
            entry["load_s"] = time.perf_counter() - t
        except (FileNotFoundError, ValueError, KeyError) as error:
            entry.update(status="missing", reason=f"{type(error).__name__}: {error}")
            print(f"# {name}: skipped ({entry['reason']})", flush=True)
            continue
        entry.update(status="ok", repr=repr(model), n_vertices=model.n_vertices,
                     n_faces=int(len(model.faces)), n_joints=model.skeleton.n_joints,
                     n_dofs=model.skeleton.n_dofs, n_shape=model.n_shape,
                     n_expression=model.n_expression, batches={})
        for batch in args.batches:
            r = entry["batches"][str(batch)] = {}
            print(f"# {name} B={batch}: first call ...", flush=True)
            if not args.no_first_call:
                try:
                    r["first_call"] = first_call(name, batch)
                except Exception as error:  # noqa: BLE001
                    r["first_call"] = error_entry(error)
            print(f"# {name} B={batch}: steady state ...", flush=True)
            r["loadavg"] = loadavg()
            try:
                r["steady"] = steady_state(model, batch, args.repeats, args.warmup)
            except Exception as error:  # noqa: BLE001
                r["steady"] = error_entry(error)
            print(f"# {name} B={batch}: numpy baseline ...", flush=True)

            def dr_out(p):
                out = model(p)
                return out.vertices.numpy().copy(), out.joints.numpy().copy()

            try:
                r["numpy_baseline"] = numpy_baseline(model, batch, args.repeats, args.warmup, dr_out)
                if getattr(model, "shape_decoder", None) is not None or getattr(model, "pose_correctives", None) is not None:
                    r["numpy_baseline"]["note"] = ("trained model: the numpy baseline and the float64 reference "
                                                   "are its linear part only (no VAE decoders, no PSD)")
            except Exception as error:  # noqa: BLE001
                r["numpy_baseline"] = error_entry(error)
        print(f"# {name}: breakdown at batch 1 ...", flush=True)
        try:
            entry["breakdown_b1"] = breakdown(model, args.repeats)
        except Exception as error:  # noqa: BLE001
            entry["breakdown_b1"] = error_entry(error)
        del model

    # GHUML / GHUM speed ratio (time of GHUM / time of GHUML)
    g, gl = results["models"].get("ghum", {}), results["models"].get("ghuml", {})
    if g.get("status") == "ok" and gl.get("status") == "ok":
        ratios = {}
        for b in map(str, args.batches):
            for key in ("forward_numpy", "forward_tensor", "fwd_bwd_tensor", "fwd_bwd_numpy"):
                a = med(g, "batches", b, "steady", key, "median_ms")
                c = med(gl, "batches", b, "steady", key, "median_ms")
                if a and c:
                    ratios[f"B{b}_{key}"] = round(a / c, 3)
        results["ghuml_speedup_separate_runs"] = ratios
        inter = {}
        try:
            ma, mb = ghum_dr.load("ghum"), ghum_dr.load("ghuml")
            for b in args.batches:
                print(f"# GHUML/GHUM interleaved B={b} ...", flush=True)
                inter[str(b)] = interleaved_speedup(ma, mb, b, max(20, args.repeats // (1 if b <= 8 else 4)), 5)
            del ma, mb
        except Exception as error:  # noqa: BLE001
            inter = error_entry(error)
        results["ghuml_speedup_interleaved"] = inter
        if isinstance(inter, dict) and "error" not in inter:
            results["ghuml_speedup"] = {f"B{b}_{k}": round(v["median_of_paired_ratios"], 3)
                                        for b, r in inter.items() for k, v in r.items()}
            results["ghuml_speedup_min_based"] = {f"B{b}_{k}": round(v["ratio_of_mins"], 3)
                                                  for b, r in inter.items() for k, v in r.items()}
        else:
            results["ghuml_speedup"] = ratios
        sp = results["ghuml_speedup"]
        results["ghuml_speedup_meets_target"] = bool(sp) and min(sp.values()) >= TARGET_GHUML_SPEEDUP
    else:
        missing = [n for n, m in (("ghum", g), ("ghuml", gl)) if m.get("status") != "ok"]
        results["ghuml_speedup"] = {"status": "unavailable", "reason": f"model(s) not measured: {missing}"}

    results["trained_vs_artist"] = trained_comparison(ghum_dr, results, args)

    if args.no_peer:
        results["peer"] = {"status": "unavailable", "reason": "--no-peer"}
    else:
        print("# peer (anny) ...", flush=True)
        load_before = loadavg()
        results["peer"] = run_peer(args.peer_python, args.peer_repeats or min(args.repeats, 50),
                                   args.batches, args.peer_timeout)
        results["peer"]["loadavg_before_after"] = [load_before, loadavg()]
    if results["peer"].get("status") == "ok" and g.get("status") == "ok":
        for stat, out_key in (("median_ms", "ratio_vs_anny"), ("min_ms", "ratio_vs_anny_min")):
            ratio = {}
            for b in map(str, args.batches):
                af, afb = best_peer(results["peer"], b, stat)
                for label, key, ref in (("forward_numpy", "forward_numpy", af), ("forward_tensor", "forward_tensor", af),
                                        ("fwd_bwd_tensor", "fwd_bwd_tensor", afb)):
                    mine = med(g, "batches", b, "steady", key, stat)
                    if mine and ref:
                        ratio[f"ghum_B{b}_{label}"] = round(mine / ref, 3)
            results[out_key] = ratio
    results["total_s"] = time.perf_counter() - t_start
    results["loadavg_end"] = loadavg()
    results["code_end"] = code_version()

    path = os.path.join(args.out, args.json)
    with open(path, "w") as f:
        json.dump(results, f, indent=1)
    table = summarise(results)
    print("\n".join(table))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
