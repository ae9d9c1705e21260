#!/usr/bin/env python3
"""PyTorch CPU peer of facefit's reference training step.

What it measures: one full-batch training step of the problem that
`crates/fit/benches/train_step.rs` times -- the ICT face model (V = 26,719 vertices,
K = 53 identity components, E = 53 expressions, 4 joints) against N = 101 synthetic
scans, every loss term of `fit/default.toml` on -- written in PyTorch (float64, CPU,
eager autograd) the way a PyTorch user would write it for speed: GEMMs for the dense
products, `torch.sparse.mm` for the regressor and the Laplacians, gathers
(`index_select`) and in-place scatters (`index_add_`) for skinning and the mesh terms,
and `torch.optim.Adam` with the recipe's learning rate per parameter group. `--compile`
runs the same loss through `torch.compile`.

The problem is read from the folder that the Rust example `export_step_problem` writes
(plain .npy arrays, `problem.json` with the sizes and weights, `reference.json` with
facefit's own loss and gradients). Before timing, the script checks that it computes the
same function as facefit: at the exported ground truth and at a perturbed point where
every term is active, the loss total and each weighted term must agree with
`reference.json` to 1e-9 relative, each parameter group's gradient norm to 1e-6 relative
(and a few sampled gradient entries to 1e-6 of that norm); two Adam steps must move each
group as far as facefit's do. Any disagreement stops the script with exit status 1.

Then it times steps (forward + backward + Adam update) for each thread count asked for
(`torch.set_num_threads`) and prints, per thread count, the median wall-clock ms per
step, the median of each phase (forward = every loss term, backward, Adam), the CPU time
per step and the process's peak resident memory. It re-executes itself under jemalloc
when that is installed (see ALLOCATORS below and `--malloc`).

Run (from the repository root; benches/peer/README.md has the install and the results):

    (cd crates/fit && cargo run --release --example export_step_problem -- /tmp/step_problem)
    /path/to/venv/bin/python benches/peer/torch_train_step.py /tmp/step_problem

Formulas: crates/fit/src/problem.rs (module docs, `forward`, `loss`),
crates/fit/src/surface_terms.rs (normal, edge, curvature and degenerate terms) and
crates/autodiff/src/ops/rigid.rs (Euler angles, joint chain, skinning).
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time
import warnings

import numpy as np
import torch

DTYPE = torch.float64
GROUPS = ["basis", "identity", "expression", "pose", "translation"]
# Term order of `problem::loss` (the total is their sum in this order).
TERMS = [
    "vertex",
    "normal",
    "expression_barrier",
    "pose_barrier",
    "identity_l2",
    "basis_l2",
    "smoothness",
    "edge_length",
    "curvature",
    "degenerate",
]


# ---- the problem's constants ---------------------------------------------------------


class StepProblem:
    """Every constant of the step, as torch tensors in facefit's own point layout.

    A point array `[3V, N]` (as exported) holds point p's xyz at rows 3p..3p+3 of each
    scan column; here it is used as `[V, 3, N]` without a copy. In that vertex-major
    layout a gather or scatter of points moves whole contiguous rows of 3N values, which
    is what `index_select`, `index_add_` and `torch.sparse.mm` do fastest on CPU.
    """

    def __init__(self, folder):
        def npy(name):
            return np.load(os.path.join(folder, name + ".npy"))

        def t(name):
            return torch.from_numpy(npy(name))

        def csr(rows, cols, vals, shape):
            coo = torch.sparse_coo_tensor(
                torch.stack([rows, cols]), vals, shape, check_invariants=True
            )
            return coo.coalesce().to_sparse_csr()

        with open(os.path.join(folder, "problem.json")) as f:
            self.meta = json.load(f)
        sizes = self.meta["sizes"]
        self.n, self.nv, self.k, self.e = sizes["N"], sizes["V"], sizes["K"], sizes["E"]
        self.nj, self.ns = sizes["J"], sizes["V_s"]
        n, nv, ns = self.n, self.nv, self.ns

        # Forward pass: V̄0 `[3V, 1]`, Ψ `[3V, E]`, the scans `[V, 3, N]`.
        self.template = t("template")[:, None].contiguous()
        self.expression_basis = t("expression_basis")
        self.scans = t("scans").view(nv, 3, n)
        # Joint regressor `[J, V]`: joint positions t = J S, S seen as `[V, 3N]`.
        self.regressor = csr(t("regressor_rows"), t("regressor_cols"), t("regressor_vals"),
                             (self.nj, nv))
        # Skin weights `[V, J + 1]`, kept per influence: the vertices it moves and their
        # weights. Influence 0 is the static base frame [I | 0].
        rows, cols, vals = t("skin_rows"), t("skin_cols"), t("skin_vals")
        self.skin = []
        for i in range(self.nj + 1):
            m = cols == i
            self.skin.append((rows[m].contiguous(), vals[m][:, None, None].contiguous()))
        self.parents = [int(p) for p in npy("joint_parents")]
        limits = t("joint_limits").reshape(3 * self.nj, 2)  # row 3j + axis: [lo, hi]
        self.pose_lo = limits[:, :1].contiguous()
        self.pose_hi = limits[:, 1:].contiguous()
        # Vertex term: one weight per row of `[3V]` (1 on data vertices).
        self.data_rows = t("data_rows").view(nv, 3, 1)
        self.all_data = bool(torch.all(self.data_rows == 1.0))
        self.n_data_vertices = sizes["data_vertices"]
        # Whole-mesh uniform Laplacian `[V, V]` for the smoothness of Φ.
        self.laplacian = csr(t("laplacian_rows"), t("laplacian_cols"), t("laplacian_vals"),
                             (nv, nv))
        # Surface region (surface_terms::SurfaceIndex). The normal term gathers the
        # posed points by global index; the mesh-quality terms first gather the surface's
        # points of S (`[V_s, 3, N]`) and then work in local indices.
        self.surface_vertices = t("surface_vertices")
        tri = t("surface_triangles")
        tri_local = t("surface_triangles_local")
        self.n_triangles = tri.shape[0]
        # Corners a, b, c of every triangle, one gather: indices [a..., b..., c...].
        self.tri_corners = tri.T.reshape(-1).contiguous()
        self.tri_corners_local = tri_local.T.reshape(-1).contiguous()
        self.tri_local = [tri_local[:, c].contiguous() for c in range(3)]
        local = torch.full((nv,), -1, dtype=torch.int64)
        local[self.surface_vertices] = torch.arange(ns)
        edges = local[t("surface_edges")]
        if bool((edges < 0).any()):
            fail("an edge of the surface leaves its vertices")
        self.n_edges = edges.shape[0]
        self.edge_ends_local = edges.T.reshape(-1).contiguous()  # [a..., b...]
        self.template_edges_sq = t("surface_template_edges_sq")[:, None].contiguous()
        self.inv_min_area_sq = t("surface_inv_min_area_sq")[:, None].contiguous()
        # Surface Laplacian `[V_s, V_s]` (local indices) from its CSR rows.
        row_ptr = npy("surface_lap_row_ptr")
        lap_rows = torch.from_numpy(np.repeat(np.arange(ns), np.diff(row_ptr)))
        self.surface_laplacian = csr(lap_rows, t("surface_lap_cols"), t("surface_lap_vals"),
                                     (ns, ns))
        self.template_laplacian = t("surface_template_laplacian").view(ns, 3, 1)
        # Target unit normals `[V_s, 3, N]` and the normalisation floor ε.
        self.scan_normals = t("scan_normals").view(ns, 3, n)
        self.normal_eps = self.meta["normal_eps"]
        self.scales = self.term_scales()

    def term_scales(self):
        """Weight × normalising constant of each term, as in `problem::loss`."""
        w = self.meta["weights"]
        n, nv, k, ns = self.n, self.nv, self.k, self.ns
        norm = {
            "vertex": 100.0 / (n * self.n_data_vertices),
            "normal": 1.0 / (n * ns),
            "expression_barrier": 1.0 / n,
            "pose_barrier": 1.0 / n,
            "identity_l2": 1.0 / (n * k),
            "basis_l2": 100.0 / (nv * k),
            "smoothness": 100.0 / (nv * k),
            "edge_length": 1e4 / (n * max(self.n_edges, 1)),
            "curvature": 100.0 / (n * ns),
            "degenerate": 1.0 / (n * max(self.n_triangles, 1)),
        }
        scales = {name: w[name] * norm[name] for name in TERMS}
        for name, s in scales.items():
            exported = self.meta["term_scales"][name]
            if abs(s - exported) > 1e-14 * abs(exported):
                fail(f"term scale {name}: {s!r} here, {exported!r} exported")
        return scales

    def params(self, folder, prefix=""):
        """The five parameter groups as leaf tensors in facefit's shapes: Φ `[3V, K]`,
        α `[K, N]`, β `[E, N]`, γ `[3J, N]` (row 3j + axis), τ `[3, N]`."""
        return [
            torch.from_numpy(np.load(os.path.join(folder, prefix + g + ".npy")))
            .clone()
            .requires_grad_(True)
            for g in GROUPS
        ]


# ---- forward pass (problem::forward, ops::rigid) -------------------------------------


def euler_to_rotation(angles):
    """`[..., 3]` angles (a, b, c) -> `[..., 3, 3]` rotations R = Rx(a)·Ry(b)·Rz(c)."""
    sa, sb, sc = torch.sin(angles).unbind(-1)
    ca, cb, cc = torch.cos(angles).unbind(-1)
    r = torch.stack(
        [
            cb * cc,
            -cb * sc,
            sb,
            sa * sb * cc + ca * sc,
            -sa * sb * sc + ca * cc,
            -sa * cb,
            -ca * sb * cc + sa * sc,
            ca * sb * sc + sa * cc,
            ca * cb,
        ],
        dim=-1,
    )
    return r.unflatten(-1, (3, 3))


def rigid_chain(rot, joints, parents):
    """Global transforms of the joint tree: `rot [N, J, 3, 3]`, rest joints `[N, J, 3]`.

    Local transform L_j = [R_j | t_j − R_j t_j] (a rotation about the joint), global
    G_j = G_parent ∘ L_j. Returns a list of (rotation `[N, 3, 3]`, translation `[N, 3]`).
    """
    frames = []
    for j, p in enumerate(parents):
        r, t = rot[:, j], joints[:, j]
        lt = t - (r @ t.unsqueeze(-1)).squeeze(-1)
        if p < 0:
            frames.append((r, lt))
        else:
            pr, pt = frames[p]
            frames.append((pr @ r, (pr @ lt.unsqueeze(-1)).squeeze(-1) + pt))
    return frames


def rigid_apply(r, t, x):
    """R x + t for points `x [M, 3, N]` with one transform per scan column:
    `r [3, 3, N]`, `t [3, N]` -> `[M, 3, N]` (three broadcast multiply-adds)."""
    y = torch.addcmul(t, r[:, 0], x[:, 0:1])
    y = torch.addcmul(y, r[:, 1], x[:, 1:2])
    return torch.addcmul(y, r[:, 2], x[:, 2:3])


def forward(p, params):
    """Identity meshes S = V̄0 + Φα and posed meshes F(θ, Φ), both `[V, 3, N]`."""
    basis, identity, expression, pose, translation = params
    n, nv = p.n, p.nv
    s = torch.addmm(p.template, basis, identity)  # [3V, N]
    joints = torch.sparse.mm(p.regressor, s.view(nv, 3 * n)).view(p.nj, 3, n)
    rest = torch.addmm(s, p.expression_basis, expression).view(nv, 3, n)
    # The joint chain on small per-scan matrices: [N, J, 3, 3] and [N, J, 3].
    rot = euler_to_rotation(pose.view(p.nj, 3, n).permute(2, 0, 1))
    frames = rigid_chain(rot, joints.permute(2, 0, 1), p.parents)
    # Linear blend skinning y_v = Σ_i w_vi (R_i x_v + t_i), one influence at a time over
    # the vertices it moves, added in place; influence 0 is the static base frame.
    posed = torch.zeros(nv, 3, n, dtype=DTYPE)
    for i, (verts, w) in enumerate(p.skin):
        if verts.numel() == 0:
            continue
        x = rest.index_select(0, verts)  # [V_i, 3, N]
        if i == 0:
            y = x  # [I | 0]
        else:
            r, t = frames[i - 1]
            y = rigid_apply(r.permute(1, 2, 0), t.T, x)
        posed.index_add_(0, verts, y * w)
    posed = posed + translation
    return s.view(nv, 3, n), posed


# ---- loss terms (problem::loss, surface_terms) ---------------------------------------


def sum_squares(x):
    """Σ x² without a temporary (a dot product of the flattened tensor with itself)."""
    x = x.reshape(-1)
    return torch.dot(x, x)


def cross(u, w):
    """Per-point u × w of `[M, 3, N]` points (one product per coordinate plane)."""
    u0, u1, u2 = u.unbind(1)
    w0, w1, w2 = w.unbind(1)
    return torch.stack([u1 * w2 - u2 * w1, u2 * w0 - u0 * w2, u0 * w1 - u1 * w0], 1)


def triangle_normals(x, corners, n_triangles):
    """Doubled vector areas c_t = (b − a) × (c − a) of fan triangles, `[T, 3, N]`, from
    points `x [M, 3, N]` and the corner indices [a..., b..., c...]."""
    a, b, c = x.index_select(0, corners).split(n_triangles, 0)
    return cross(b - a, c - a)


def normal_misfit(p, x):
    """Σ_v ‖n_v(x) − n̄_v‖², n_v = s_v / √(‖s_v‖² + ε), s_v = Σ_{t ∋ v} c_t."""
    c = triangle_normals(x, p.tri_corners, p.n_triangles)
    s = torch.zeros(p.ns, 3, p.n, dtype=DTYPE)
    for corner in p.tri_local:
        s.index_add_(0, corner, c)
    n = s / torch.sqrt((s * s).sum(1, keepdim=True) + p.normal_eps)
    return sum_squares(n - p.scan_normals)


def edge_misfit(p, xs):
    """Σ_e (‖x_a − x_b‖² − ℓ²_e)² over the surface's edges (`xs`: surface points)."""
    a, b = xs.index_select(0, p.edge_ends_local).split(p.n_edges, 0)
    d = a - b
    return sum_squares((d * d).sum(1) - p.template_edges_sq)


def laplacian_misfit(p, xs):
    """Σ_v ‖(L x)_v − (L x̄)_v‖² with the surface's uniform Laplacian."""
    lx = torch.sparse.mm(p.surface_laplacian, xs.reshape(p.ns, 3 * p.n))
    return sum_squares(lx.view(p.ns, 3, p.n) - p.template_laplacian)


def degenerate_penalty(p, xs):
    """Σ_t (1 − ‖c_t‖² / m_t)₊², zero unless a triangle shrinks below 10% of its area."""
    c = triangle_normals(xs, p.tri_corners_local, p.n_triangles)
    r = (c * c).sum(1) * p.inv_min_area_sq
    return sum_squares(torch.relu(1.0 - r))


def barrier4(x, lo, hi):
    """Σ (lo − x)₊⁴ + (x − hi)₊⁴."""
    return (torch.relu(lo - x) ** 4 + torch.relu(x - hi) ** 4).sum()


def loss(p, params):
    """Every weighted term of `problem::loss` and their total (Φ learned)."""
    basis, identity, expression, pose, _ = params
    s, posed = forward(p, params)
    raw = {}
    d = posed - p.scans
    raw["vertex"] = sum_squares(d) if p.all_data else (d * d * p.data_rows).sum()
    raw["normal"] = normal_misfit(p, posed)
    raw["expression_barrier"] = barrier4(expression, 0.0, 1.0)
    raw["pose_barrier"] = barrier4(pose, p.pose_lo, p.pose_hi)
    raw["identity_l2"] = sum_squares(identity)
    raw["basis_l2"] = sum_squares(basis)
    # (L ⊗ I₃) Φ: Φ `[3V, K]` seen as `[V, 3K]` (point v's xyz of every column in a row).
    raw["smoothness"] = sum_squares(torch.sparse.mm(p.laplacian, basis.view(p.nv, 3 * p.k)))
    ss = s.index_select(0, p.surface_vertices)  # [V_s, 3, N]
    raw["edge_length"] = edge_misfit(p, ss)
    raw["curvature"] = laplacian_misfit(p, ss)
    raw["degenerate"] = degenerate_penalty(p, ss)
    terms = {name: raw[name] * p.scales[name] for name in TERMS if p.scales[name] != 0.0}
    total = None
    for v in terms.values():
        total = v if total is None else total + v
    return total, terms


def make_optimizer(p, params, impl):
    """Adam with the recipe's β₁, β₂, ε and base learning rate per group (no schedule)."""
    cfg, lr = p.meta["adam"], p.meta["learning_rates"]
    groups = [{"params": [x], "lr": lr[g]} for g, x in zip(GROUPS, params)]
    kw = {"betas": (cfg["beta1"], cfg["beta2"]), "eps": cfg["eps"]}
    if impl == "fused":
        kw["fused"] = True
    else:
        kw["foreach"] = impl == "foreach"
    return torch.optim.Adam(groups, **kw)


def step(loss_fn, params, opt):
    """One training step; returns (loss total, forward s, backward s, Adam s, CPU s)."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    total, _ = loss_fn(params)
    value = total.item()
    t1 = time.perf_counter()
    total.backward()
    t2 = time.perf_counter()
    opt.step()
    opt.zero_grad(set_to_none=True)
    t3 = time.perf_counter()
    return value, t1 - t0, t2 - t1, t3 - t2, time.process_time() - c0


# ---- the check against facefit -------------------------------------------------------


def fail(message):
    print(f"CHECK FAILED: {message}", file=sys.stderr)
    sys.exit(1)


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


def check_point(loss_fn, params, ref, label):
    """Loss total and terms to 1e-9 relative, gradient norms to 1e-6 relative, sampled
    gradient entries to 1e-6 of their group's norm. Returns the worst errors seen."""
    total, terms = loss_fn(params)
    total.backward()
    worst = {"loss": 0.0, "grad": 0.0}
    print(f"check at {label}:")
    expected = ref["loss"]["terms"]
    if set(expected) != set(terms):
        fail(f"{label}: terms {sorted(terms)} here, {sorted(expected)} in reference.json")
    rows = [("total", total.item(), ref["loss"]["total"])]
    rows += [(name, terms[name].item(), expected[name]) for name in terms]
    for name, got, want in rows:
        # A term that is exactly zero in facefit (an inactive barrier) must be zero here.
        r = rel(got, want) if want != 0.0 else abs(got)
        worst["loss"] = max(worst["loss"], r)
        print(f"  loss {name:<19} {got:24.17e}  facefit {want:24.17e}  rel {r:.1e}")
        if r > 1e-9:
            fail(f"{label}: loss {name} = {got!r}, facefit {want!r} (rel {r:.2e} > 1e-9)")
    for g, x in zip(GROUPS, params):
        want = ref["grad"][g]
        got = torch.linalg.vector_norm(x.grad).item()
        r = rel(got, want["norm"])
        worst["grad"] = max(worst["grad"], r)
        print(f"  grad {g:<19} |g| {got:20.13e}  facefit {want['norm']:20.13e}  rel {r:.1e}")
        if r > 1e-6:
            fail(f"{label}: |d/d{g}| = {got!r}, facefit {want['norm']!r} (rel {r:.2e})")
        for i, j, v in want["samples"]:
            e = abs(x.grad[i, j].item() - v) / want["norm"]
            worst["grad"] = max(worst["grad"], e)
            if e > 1e-6:
                fail(f"{label}: d/d{g}[{i}, {j}] = {x.grad[i, j].item()!r}, facefit {v!r}")
        x.grad = None
    return worst


def check(p, loss_fn, folder, adam_impl):
    with open(os.path.join(folder, "reference.json")) as f:
        ref = json.load(f)
    worst = []
    for label, prefix in [("ground_truth", ""), ("perturbed", "perturbed_")]:
        worst.append(check_point(loss_fn, p.params(folder, prefix), ref[label], label))
    # Two Adam steps from the ground truth: each group's change and the loss after them.
    params = p.params(folder)
    start = [x.detach().clone() for x in params]
    opt = make_optimizer(p, params, adam_impl)
    for _ in range(ref["adam"]["steps"]):
        step(loss_fn, params, opt)
    print(f"check of {ref['adam']['steps']} Adam steps ({adam_impl}):")
    for g, x, x0 in zip(GROUPS, params, start):
        got = torch.linalg.vector_norm(x.detach() - x0).item()
        want = ref["adam"]["change_norm"][g]
        r = rel(got, want)
        worst[-1]["grad"] = max(worst[-1]["grad"], r)
        print(f"  change {g:<17} {got:20.13e}  facefit {want:20.13e}  rel {r:.1e}")
        if r > 1e-6:
            fail(f"Adam: |change of {g}| = {got!r}, facefit {want!r} (rel {r:.2e} > 1e-6)")
    with torch.no_grad():
        after = loss_fn(params)[0].item()
    want = ref["adam"]["loss_total_after"]
    r = rel(after, want)
    worst[-1]["loss"] = max(worst[-1]["loss"], r)
    print(f"  loss after  {after:24.17e}  facefit {want:24.17e}  rel {r:.1e}")
    if r > 1e-9:
        fail(f"Adam: loss after the steps {after!r}, facefit {want!r} (rel {r:.2e})")
    loss_w = max(w["loss"] for w in worst)
    grad_w = max(w["grad"] for w in worst)
    print(f"check passed: losses agree to {loss_w:.1e} relative (limit 1e-9), gradients "
          f"and Adam updates to {grad_w:.1e} (limit 1e-6)")


# ---- timing --------------------------------------------------------------------------


def rss_mb(peak):
    if peak:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def time_steps(p, loss_fn, folder, threads, warmup, steps, adam_impl):
    """Median wall-clock ms per step and per phase, from the ground truth on."""
    torch.set_num_threads(threads)
    params = p.params(folder)
    opt = make_optimizer(p, params, adam_impl)
    for _ in range(warmup):
        step(loss_fn, params, opt)
    rec = [step(loss_fn, params, opt) for _ in range(steps)]

    def ms(i):
        return 1e3 * statistics.median(r[i] for r in rec)

    walls = [r[1] + r[2] + r[3] for r in rec]
    print(f"threads = {threads}: {1e3 * statistics.median(walls):.1f} ms per step "
          f"(median of {steps} after {warmup} warm-up; fastest {1e3 * min(walls):.1f}; "
          f"CPU time {ms(4):.1f} ms)")
    print(f"  forward (every loss term)  {ms(1):8.1f} ms")
    print(f"  backward                   {ms(2):8.1f} ms")
    print(f"  {'Adam (' + adam_impl + ', 5 groups)':<26} {ms(3):8.1f} ms")
    print(f"  peak RSS of the process    {rss_mb(True):8.0f} MB")


# ---- allocator -----------------------------------------------------------------------

# Large tensors are allocated and freed several times per step. With glibc's malloc each
# one is a fresh mmap whose pages fault in again on every step, which costs more than the
# arithmetic of most element-wise ops here; jemalloc (or tcmalloc) keeps the pages, as
# facefit's own bench does with its block cache. The script re-executes itself under the
# chosen allocator (LD_PRELOAD must be set before the process starts).
ALLOCATORS = {
    "jemalloc": ("libjemalloc.so.2", {"MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1"}),
    "tcmalloc": ("libtcmalloc_minimal.so.4", {}),
}
LIB_DIRS = ["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib"]
REEXEC_MARK = "FACEFIT_PEER_ALLOCATOR"


def use_allocator(name):
    """Re-executes under `name` unless already done; returns what is in use."""
    if os.environ.get(REEXEC_MARK):
        return os.environ[REEXEC_MARK]
    if name == "system":
        return "system malloc"
    lib, env = ALLOCATORS[name]
    path = next((os.path.join(d, lib) for d in LIB_DIRS if os.path.exists(os.path.join(d, lib))),
                None)
    if path is None:
        print(f"note: {lib} not found (apt-get install "
              f"{'libjemalloc2' if name == 'jemalloc' else 'libtcmalloc-minimal4'}); "
              "using the system malloc", file=sys.stderr)
        return "system malloc"
    new_env = dict(os.environ, **env)
    new_env["LD_PRELOAD"] = ":".join(x for x in [path, os.environ.get("LD_PRELOAD")] if x)
    new_env[REEXEC_MARK] = f"{name} ({path})"
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable] + sys.argv, new_env)
    return name  # not reached


def main():
    ap = argparse.ArgumentParser(
        description="Check a PyTorch CPU implementation of facefit's reference training "
        "step against facefit's own loss and gradients, then time it (forward + backward "
        "+ Adam per step).",
        epilog="The folder is written by: cd crates/fit && cargo run --release "
        "--example export_step_problem -- FOLDER",
    )
    ap.add_argument("folder", help="folder written by the export_step_problem example")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], metavar="T",
                    help="thread counts to time, each via torch.set_num_threads "
                    "(default: 1 2)")
    ap.add_argument("--steps", type=int, default=7,
                    help="timed steps per thread count (default: 7)")
    ap.add_argument("--warmup", type=int, default=2,
                    help="untimed steps before them (default: 2)")
    ap.add_argument("--adam", choices=["fused", "foreach", "loop"], default="fused",
                    help="torch.optim.Adam implementation (default: fused)")
    ap.add_argument("--malloc", choices=["jemalloc", "tcmalloc", "system"],
                    default="jemalloc",
                    help="allocator to run under (default: jemalloc, if installed)")
    ap.add_argument("--compile", action="store_true",
                    help="run the loss through torch.compile (inductor; needs a C++ "
                    "compiler; compiling takes about a minute)")
    ap.add_argument("--skip-check", action="store_true",
                    help="time without checking against reference.json first")
    ap.add_argument("--check-only", action="store_true", help="check, do not time")
    args = ap.parse_args()
    allocator = use_allocator(args.malloc)
    warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")

    torch.set_num_threads(max(args.threads))
    t0 = time.perf_counter()
    p = StepProblem(args.folder)
    print(f"torch {torch.__version__}, numpy {np.__version__}, {allocator}, "
          f"{'torch.compile' if args.compile else 'eager'}, float64 on CPU "
          f"({os.cpu_count()} cores)")
    print(f"problem: N = {p.n}, V = {p.nv}, K = {p.k}, E = {p.e}, V_s = {p.ns}, "
          f"T = {p.n_triangles}, edges = {p.n_edges}; loaded in "
          f"{time.perf_counter() - t0:.1f} s, RSS {rss_mb(False):.0f} MB")

    def loss_fn(params):
        return loss(p, params)

    if args.compile:
        loss_fn = torch.compile(loss_fn)
        t0 = time.perf_counter()
        x = p.params(args.folder)
        loss_fn(x)[0].backward()
        print(f"torch.compile: first forward and backward {time.perf_counter() - t0:.1f} s")
    if not args.skip_check:
        check(p, loss_fn, args.folder, args.adam)
    if args.check_only:
        return
    for t in args.threads:
        time_steps(p, loss_fn, args.folder, t, args.warmup, args.steps, args.adam)


if __name__ == "__main__":
    main()
