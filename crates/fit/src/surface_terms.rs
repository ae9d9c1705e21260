//! The mesh terms of the loss as fused ops: each is one pass over the points of every scan
//! column, with a hand-written backward, instead of a chain of a dozen whole-array ops.
//!
//! Points are `[3V, N]` (point `p`'s xyz at rows `3p..3p + 3`, one column per scan) and
//! every op returns the `[1, 1]` sum over columns:
//! - [`weighted_misfit`]: `Σ_r w_r (x_r − t_r)²`;
//! - [`normal_misfit`]: `Σ_v ‖n_v(x) − n̄_v‖²`, `n_v` the unit area-weighted normal of the
//!   surface vertex `v` over its fan triangles, `n_v = s_v / √(‖s_v‖² + ε)`,
//!   `s_v = Σ_{t ∋ v} c_t`, `c_t = (b − a) × (c − a)`;
//! - [`edge_misfit`]: `Σ_e (‖x_a − x_b‖² − ℓ²_e)²`;
//! - [`laplacian_misfit`]: `Σ_v ‖(L x)_v − (L x̄)_v‖²` with the surface's uniform Laplacian;
//! - [`degenerate_penalty`]: `Σ_t (1 − ‖c_t‖² / m_t)₊²`, `m_t` a tenth of the template
//!   triangle's squared doubled area;
//! - [`mesh_terms`]: the last three at once, `[3, 1]`, sharing one pass over the points
//!   (the three functions above are its rows).
//!
//! What the loss uses are their weighted sums, each with the gradient computed in the
//! same pass as the value where the graph records: a loss term's adjoint is its weight,
//! known before backward, so the pass that has a group of columns in cache forms the
//! gradient there, and backward only scales it by the adjoint (1 in a loss):
//! - [`mesh_loss`]: `w · mesh_terms`, `[1, 1]`, and the three parts;
//! - [`posed_loss`]: skinning and the first two terms at once, `[1, 1]`, from the rest
//!   points and frames, without storing the posed points, and the two parts.
//!
//! The composite versions (gathers, `cross3`, `scatter_add_vec3`, `normalize3`, …) stay the
//! reference: tests hold each fused op to them and to finite differences. The normal and
//! mesh terms work on groups of four columns interleaved point by point
//! ([`facefit_autodiff::lanes`]): the surface's points of a group (0.9 MB for ICT's face)
//! stay in cache, one gather serves four scans and the arithmetic is 4-wide. Groups run in
//! parallel and their sums are added in group order, so results do not depend on the
//! thread count. The passes that run every training step write into buffers each thread
//! keeps from one group to the next (blocks fresh from the allocator are often ones the
//! other thread has just freed, their lines still in its cache), and form the mesh
//! terms' gradient by gathering each point's terms rather than scattering them.

use std::sync::Arc;

use facefit_autodiff::lanes::{self, LANES, Lane, Lanes3};
#[cfg(target_arch = "x86_64")]
use facefit_autodiff::ops::rigid::deinterleave4_avx2;
use facefit_autodiff::ops::rigid::{
    NoRestGrad, Points4, PosedGrad, PosedSink, SkinKernel, deinterleave4,
};
use facefit_autodiff::with_avx2_build;
use facefit_autodiff::{Graph, SparseMatrix, Tensor};
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::__m256d;

/// Connectivity of the surface region in global vertex indices, shared by the fused ops'
/// backward rules.
#[derive(Debug)]
pub struct SurfaceIndex {
    /// Global index of each surface vertex, `[V_s]`.
    pub vertices: Vec<u32>,
    /// The global vertices `[first, last + 1)` that hold every surface vertex (what the
    /// lane-interleaved kernels copy per group of columns).
    pub span: std::ops::Range<usize>,
    /// Fan triangles `(a, b, c)` as local surface indices, `[T][3]`.
    pub triangles_local: Vec<[u32; 3]>,
    /// The same triangles in global indices, `[T][3]`.
    pub triangles: Vec<[u32; 3]>,
    /// Unique edges in global indices, `[E][2]`.
    pub edges: Vec<[u32; 2]>,
    /// Template squared edge lengths `ℓ²_e` (cm²), `[E]`.
    pub template_edges_sq: Vec<f64>,
    /// Uniform Laplacian rows over local indices: `(row start, entries)` in CSR form,
    /// `row_ptr: [V_s + 1]`.
    pub lap_row_ptr: Vec<usize>,
    /// Laplacian entries `(local column, weight)`.
    pub lap_entries: Vec<(u32, f64)>,
    /// The same Laplacian with global columns, `[V_s, V]`, as a sparse matrix for
    /// [`laplacian_misfit`]'s product on whole point columns.
    pub laplacian: SparseMatrix,
    /// `(L x̄)_v` of the template, `[3V_s]` (cm).
    pub template_laplacian: Vec<f64>,
    /// `1 / m_t`, `m_t = 0.01‖c_t(V̄0)‖²` (cm⁻⁴), `[T]`.
    pub inv_min_area_sq: Vec<f64>,
    /// Per point of `span` (entry `u` is global vertex `span.start + u`), the edges at
    /// it, for the mesh terms' gradient gathered point by point: `(row start, entries)`
    /// in CSR form, `edge_row_ptr: [span + 1]`.
    pub edge_row_ptr: Vec<usize>,
    /// The edges' other ends (span index) and template squared lengths `ℓ²_e` (cm²).
    pub edge_entries: Vec<(u32, f64)>,
    /// `Lᵀ` per point of `span`: the surface vertices `v` (local index) whose Laplacian
    /// row holds the point, and `L_vu`, in CSR form, `lap_t_row_ptr: [span + 1]`.
    pub lap_t_row_ptr: Vec<usize>,
    /// `Lᵀ`'s entries `(local row v, weight)`.
    pub lap_t_entries: Vec<(u32, f64)>,
}

impl SurfaceIndex {
    /// Builds the index of the surface made of `faces` (global vertex indices into
    /// `template`, any polygon sizes, fan-triangulated from their first corner).
    ///
    /// # Panics
    /// If a face refers to a vertex outside `template`.
    pub fn new(template: &[[f64; 3]], faces: &[&[u32]]) -> Self {
        let mut vertices: Vec<u32> = faces.iter().flat_map(|f| f.iter().copied()).collect();
        vertices.sort_unstable();
        vertices.dedup();
        let mut local = vec![u32::MAX; template.len()];
        for (i, &v) in vertices.iter().enumerate() {
            local[v as usize] = i as u32;
        }
        let local_faces: Vec<Vec<u32>> = faces
            .iter()
            .map(|f| f.iter().map(|&v| local[v as usize]).collect())
            .collect();
        let mut triangles_local = Vec::new();
        for f in &local_faces {
            for w in f[1..].windows(2) {
                triangles_local.push([f[0], w[0], w[1]]);
            }
        }
        let global = |l: u32| vertices[l as usize];
        let triangles: Vec<[u32; 3]> = triangles_local.iter().map(|t| t.map(global)).collect();
        let topo = facefit_mesh::Topology::from_polygons(&local_faces);
        let edges: Vec<[u32; 2]> = facefit_mesh::Edges::new(&topo)
            .edges
            .iter()
            .map(|e| e.map(global))
            .collect();
        let pts: Vec<[f64; 3]> = vertices.iter().map(|&v| template[v as usize]).collect();
        let lap = facefit_mesh::uniform_laplacian(vertices.len(), &topo);
        let mut lap_row_ptr = vec![0];
        let mut lap_entries = Vec::new();
        for i in 0..vertices.len() {
            let l = lap.as_ref();
            for (c, &v) in l.col_idx_of_row(i).zip(l.val_of_row(i)) {
                lap_entries.push((c as u32, v));
            }
            lap_row_ptr.push(lap_entries.len());
        }
        let global_entries: Vec<(usize, usize, f64)> = (0..vertices.len())
            .flat_map(|v| {
                lap_entries[lap_row_ptr[v]..lap_row_ptr[v + 1]]
                    .iter()
                    .map(move |&(u, w)| (v, u, w))
            })
            .map(|(v, u, w)| (v, vertices[u as usize] as usize, w))
            .collect();
        let laplacian =
            SparseMatrix::from_triplets(vertices.len(), template.len(), &global_entries)
                .expect("surface vertices index the template");
        let template_laplacian = facefit_mesh::apply_laplacian(&lap, &pts)
            .into_iter()
            .flatten()
            .collect();
        let at = |p: u32| template[p as usize];
        let template_edges_sq = edges
            .iter()
            .map(|&[a, b]| {
                let d = sub(at(a), at(b));
                dot(d, d)
            })
            .collect();
        let inv_min_area_sq = triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(at);
                let n = cross(sub(b, a), sub(c, a));
                1.0 / (0.01 * dot(n, n)).max(1e-12)
            })
            .collect();
        let span = match (vertices.first(), vertices.last()) {
            (Some(&a), Some(&b)) => a as usize..b as usize + 1,
            _ => 0..0,
        };
        // Both transposed structures in CSR form over the span, entries in the order
        // their sources list them.
        let csr = |pairs: Vec<(usize, (u32, f64))>| {
            let mut ptr = vec![0; span.len() + 1];
            for &(u, _) in &pairs {
                ptr[u + 1] += 1;
            }
            for i in 0..span.len() {
                ptr[i + 1] += ptr[i];
            }
            let mut next = ptr.clone();
            let mut entries = vec![(0, 0.0); pairs.len()];
            for (u, e) in pairs {
                entries[next[u]] = e;
                next[u] += 1;
            }
            (ptr, entries)
        };
        let at_span = |v: u32| v - span.start as u32;
        let (edge_row_ptr, edge_entries) = csr(edges
            .iter()
            .zip(&template_edges_sq)
            .flat_map(|(&[a, b], &l0)| {
                [
                    (at_span(a) as usize, (at_span(b), l0)),
                    (at_span(b) as usize, (at_span(a), l0)),
                ]
            })
            .collect());
        let (lap_t_row_ptr, lap_t_entries) = csr(global_entries
            .iter()
            .map(|&(v, c, w)| (c - span.start, (v as u32, w)))
            .collect());
        Self {
            vertices,
            span,
            triangles_local,
            triangles,
            edges,
            template_edges_sq,
            lap_row_ptr,
            lap_entries,
            laplacian,
            template_laplacian,
            inv_min_area_sq,
            edge_row_ptr,
            edge_entries,
            lap_t_row_ptr,
            lap_t_entries,
        }
    }
}

impl SurfaceIndex {
    /// Unit area-weighted vertex normals `n_v` of one point column `[3V]`, in surface order
    /// (`[3V_s]`).
    pub fn unit_normals(&self, x: &[f64]) -> Vec<f64> {
        let mut s = normal_sums(self, x);
        for v in s.chunks_mut(3) {
            let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + NORMAL_EPS).sqrt();
            v.iter_mut().for_each(|q| *q /= r);
        }
        s
    }
}

/// Normalisation floor `ε` of the vertex normals (cm⁴).
pub const NORMAL_EPS: f64 = 1e-20;

#[inline(always)]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `k·v`.
#[inline(always)]
fn scale3(v: [f64; 3], k: f64) -> [f64; 3] {
    [k * v[0], k * v[1], k * v[2]]
}

/// The corner points of triangle `t` in the point column `x` (written out rather than
/// `t.map(..)`, which the optimiser does not always inline in these hot loops).
#[inline(always)]
fn corners(x: &[f64], t: &[u32; 3]) -> [[f64; 3]; 3] {
    [point(x, t[0]), point(x, t[1]), point(x, t[2])]
}

#[inline(always)]
fn point(x: &[f64], p: u32) -> [f64; 3] {
    let i = 3 * p as usize;
    [x[i], x[i + 1], x[i + 2]]
}

#[inline(always)]
fn add_to(x: &mut [f64], p: u32, v: [f64; 3], scale: f64) {
    let i = 3 * p as usize;
    x[i] += scale * v[0];
    x[i + 1] += scale * v[1];
    x[i + 2] += scale * v[2];
}

/// Backward of a fan triangle's doubled area vector `n = (b − a) × (c − a)` for
/// `g = ∂L/∂n`: `∂u = w × g`, `∂w = g × u` with `u = b − a`, `w = c − a`, added into the
/// points `tg = [a, b, c]` of the gradient column `d`.
#[inline(always)]
fn add_cross_backward(d: &mut [f64], tg: &[u32; 3], u: [f64; 3], w: [f64; 3], g: [f64; 3]) {
    let gu = cross(w, g);
    let gw = cross(g, u);
    add_to(d, tg[1], gu, 1.0);
    add_to(d, tg[2], gw, 1.0);
    add_to(
        d,
        tg[0],
        [gu[0] + gw[0], gu[1] + gw[1], gu[2] + gw[2]],
        -1.0,
    );
}

/// Runs `f(column)` for every column in parallel and adds the results in column order.
fn sum_columns(x: &Tensor, f: impl Fn(&[f64], usize) -> f64 + Sync) -> f64 {
    let rows = x.rows();
    let per: Vec<f64> = (0..x.cols())
        .into_par_iter()
        .map(|j| f(&x.as_slice()[j * rows..(j + 1) * rows], j))
        .collect();
    per.iter().sum()
}

fn check_points(op: &str, x: &Tensor, s: &SurfaceIndex) {
    let top = s
        .vertices
        .iter()
        .copied()
        .max()
        .map_or(0, |v| v as usize + 1);
    assert!(
        x.rows().is_multiple_of(3) && x.rows() / 3 >= top,
        "{op}: [{}, {}] does not hold the surface's {top} points",
        x.rows(),
        x.cols()
    );
}

/// `Σ_r w_r (x_r − t_r)²` over every column: `x, t: [R, N]`, `w: [R]`.
///
/// # Panics
/// If the shapes disagree.
pub fn weighted_misfit<G: Graph>(g: &mut G, x: &G::Var, t: &Tensor, w: &Arc<[f64]>) -> G::Var {
    let xv = g.value(x);
    assert_eq!(xv.shape(), t.shape(), "weighted_misfit: x and t differ");
    assert_eq!(w.len(), xv.rows(), "weighted_misfit: one weight per row");
    let value = sum_columns(xv, |c, j| {
        c.iter()
            .zip(t.col(j))
            .zip(w.iter())
            .map(|((x, t), w)| w * (x - t) * (x - t))
            .sum()
    });
    let (t, w) = (t.clone(), Arc::clone(w));
    g.record(Tensor::scalar(value), &[x], move |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let gbar = ctx.grad_output().item();
            let xv = ctx.value(x);
            // A fresh gradient written in one pass (no zero fill) when this term is the
            // first to reach `x` in backward, as the loss arranges.
            let g = Tensor::from_par_columns(xv.rows(), xv.cols(), |j| {
                xv.col(j)
                    .iter()
                    .zip(t.col(j))
                    .zip(w.iter())
                    .map(move |((x, t), w)| 2.0 * gbar * w * (x - t))
            });
            ctx.accumulate(x, g);
        })
    })
}

/// Area-weighted normal sums `s_v` of one column (local order, `[3V_s]`).
fn normal_sums(s: &SurfaceIndex, x: &[f64]) -> Vec<f64> {
    let mut sums = vec![0.0; 3 * s.vertices.len()];
    normal_sums_into(s, x, &mut sums);
    sums
}

/// [`normal_sums`] into a zeroed `sums: [3V_s]`.
fn normal_sums_into(s: &SurfaceIndex, x: &[f64], sums: &mut [f64]) {
    for (tg, tl) in s.triangles.iter().zip(&s.triangles_local) {
        let [a, b, c] = corners(x, tg);
        let n = cross(sub(b, a), sub(c, a));
        for &l in tl {
            add_to(sums, l, n, 1.0);
        }
    }
}

/// Normal sums `s_v` of one group of interleaved columns (`p`: the points of
/// `s.span`), in surface order.
#[inline(always)]
fn normal_sums_lanes(s: &SurfaceIndex, p: &[Lanes3]) -> Vec<Lanes3> {
    let mut sums = vec![lanes::ZERO3; s.vertices.len()];
    add_normal_sums(s, p, &mut sums);
    sums
}

/// Each fan triangle's doubled area vector `c_t` added into the sums of its three
/// corners (`sums`: surface order; `p`: the points of `s.span`).
#[inline(always)]
fn add_normal_sums(s: &SurfaceIndex, p: &[Lanes3], sums: &mut [Lanes3]) {
    let first = s.span.start;
    for (tg, tl) in s.triangles.iter().zip(&s.triangles_local) {
        let a = &p[tg[0] as usize - first];
        let n = lanes::cross3(
            &lanes::sub3(&p[tg[1] as usize - first], a),
            &lanes::sub3(&p[tg[2] as usize - first], a),
        );
        for &l in tl {
            lanes::add_assign3(&mut sums[l as usize], &n);
        }
    }
}

/// Backward of [`add_normal_sums`]: `∂L/∂p` added into `dp` (the points of `s.span`)
/// from `gs = ∂L/∂s_v` (surface order), through each triangle's `c_t = u × w`
/// (`∂u = w × g`, `∂w = g × u`, `g` the sum of its corners' `gs`).
#[inline(always)]
fn add_normal_sums_backward(s: &SurfaceIndex, p: &[Lanes3], gs: &[Lanes3], dp: &mut [Lanes3]) {
    let first = s.span.start;
    for (tg, tl) in s.triangles.iter().zip(&s.triangles_local) {
        let [ia, ib, ic] = tg.map(|v| v as usize - first);
        let u = lanes::sub3(&p[ib], &p[ia]);
        let w = lanes::sub3(&p[ic], &p[ia]);
        let mut gn = gs[tl[0] as usize];
        lanes::add_assign3(&mut gn, &gs[tl[1] as usize]);
        lanes::add_assign3(&mut gn, &gs[tl[2] as usize]);
        let gu = lanes::cross3(&w, &gn);
        let gw = lanes::cross3(&gn, &u);
        lanes::add_assign3(&mut dp[ib], &gu);
        lanes::add_assign3(&mut dp[ic], &gw);
        lanes::sub_assign3(&mut dp[ia], &lanes::add3(&gu, &gw));
    }
}

/// `1 / √(‖s‖² + ε)` per lane.
#[inline(always)]
fn inv_norm(sv: &Lanes3) -> Lane {
    lanes::map(lanes::dot3(sv, sv), |q| 1.0 / (q + NORMAL_EPS).sqrt())
}

/// The point columns of group `grp` of `x` (up to [`LANES`] columns).
fn group_cols(x: &Tensor, grp: usize) -> Vec<&[f64]> {
    (grp * LANES..(grp * LANES + LANES).min(x.cols()))
        .map(|j| x.col(j))
        .collect()
}

/// A surface vertex's unit normal in each lane, `y_v = k_v s_v`, with its scale
/// `k_v = 1/√(‖s_v‖² + ε)`.
type Unit = (Lanes3, Lane);

with_avx2_build! {
    /// The normal term's forward for one group ([`normal_group_forward_body`]).
    fn normal_group_forward, normal_group_forward_avx2(
        s: &SurfaceIndex,
        p: &[Lanes3],
        t: &[Lanes3]
    ) -> (Vec<Unit>, Lane) = normal_group_forward_body
}

with_avx2_build! {
    /// The normal term's backward for one group ([`normal_group_backward_body`]).
    fn normal_group_backward, normal_group_backward_avx2(
        s: &SurfaceIndex,
        p: &[Lanes3],
        unit: &[Unit],
        t: &[Lanes3],
        gbar: f64
    ) -> Vec<Lanes3> = normal_group_backward_body
}

/// The normal term on one group of interleaved columns: points `p` (those of
/// `s.span`), target normals `t` (surface order); returns the unit normals (kept for
/// backward) and each lane's misfit `Σ_v ‖y_v − n̄_v‖²`.
#[inline(always)]
fn normal_group_forward_body(s: &SurfaceIndex, p: &[Lanes3], t: &[Lanes3]) -> (Vec<Unit>, Lane) {
    let sums = normal_sums_lanes(s, p);
    let mut e = [0.0; LANES];
    // Loops rather than iterator adapters here and below: a `collect` compiles to a
    // function of its own, outside the AVX2 build.
    let mut unit = Vec::with_capacity(sums.len());
    for (sv, tv) in sums.iter().zip(t) {
        let k = inv_norm(sv);
        let y = lanes::scale3(sv, k);
        let d = lanes::sub3(&y, tv);
        e = lanes::add(e, lanes::dot3(&d, &d));
        unit.push((y, k));
    }
    (unit, e)
}

/// Backward of [`normal_group_forward`] for `ḡ = ∂L/∂(misfit)`: `∂L/∂p` over the
/// points of `s.span` (entry `i` is point `s.span.start + i`).
#[inline(always)]
fn normal_group_backward_body(
    s: &SurfaceIndex,
    p: &[Lanes3],
    unit: &[Unit],
    t: &[Lanes3],
    gbar: f64,
) -> Vec<Lanes3> {
    // ∂L/∂s_v: ∂/∂y of ‖y − n̄‖² = 2ḡ(y − n̄), through y = s·k (k = 1/‖s‖) as
    // k (g − y (y·g)).
    let mut gs: Vec<Lanes3> = Vec::with_capacity(unit.len());
    for ((y, k), tv) in unit.iter().zip(t) {
        let gy = lanes::scale3(&lanes::sub3(y, tv), [2.0 * gbar; LANES]);
        let yg = lanes::dot3(y, &gy);
        gs.push(lanes::scale3(&lanes::sub3(&gy, &lanes::scale3(y, yg)), *k));
    }
    let mut dp = vec![lanes::ZERO3; p.len()];
    add_normal_sums_backward(s, p, &gs, &mut dp);
    dp
}

with_avx2_build! {
    /// The normal term's value and gradient for one group at once
    /// ([`normal_group_grad_body`]).
    fn normal_group_grad, normal_group_grad_avx2(
        s: &SurfaceIndex,
        p: &[Lanes3],
        t: &[Lanes3],
        gbar: f64,
        bufs: &mut NormalBuffers
    ) -> Lane = normal_group_grad_body::<AVX2>
}

/// The buffers of [`normal_group_grad`], kept by each thread from one group to the
/// next (so that they are in cache, not fetched and zeroed afresh): the normal sums
/// `s_v`, overwritten by their gradient `∂L/∂s_v`, and the gradient at the points.
#[derive(Default)]
struct NormalBuffers {
    /// `[V_s]`, surface order.
    sums: Vec<Lanes3>,
    /// `[span]`, the gradient at the points of `s.span`.
    dp: Vec<Lanes3>,
}

thread_local! {
    /// Each thread's [`NormalBuffers`] and span points for [`posed_pass`].
    static POSED_SCRATCH: std::cell::RefCell<(NormalBuffers, Vec<Lanes3>)> =
        std::cell::RefCell::new((NormalBuffers::default(), Vec::new()));
}

/// [`normal_group_forward_body`] then [`normal_group_backward_body`] for `ḡ = gbar`,
/// without the unit normals in between: the same operations in the same order, so the
/// same bits, with `∂L/∂s_v` formed where `y_v` is. Returns each lane's misfit; the
/// gradient at the points of `s.span` is left in `bufs.dp`.
/// `AVX2`: the caller is compiled for AVX2 (the step from `s_v` to `∂L/∂s_v` then runs
/// in intrinsics, [`unit_grad_avx2`]).
#[inline(always)]
fn normal_group_grad_body<const AVX2: bool>(
    s: &SurfaceIndex,
    p: &[Lanes3],
    t: &[Lanes3],
    gbar: f64,
    bufs: &mut NormalBuffers,
) -> Lane {
    let sums = &mut bufs.sums;
    sums.clear();
    sums.resize(s.vertices.len(), lanes::ZERO3);
    add_normal_sums(s, p, sums);
    #[cfg(target_arch = "x86_64")]
    let e = if AVX2 {
        #[allow(unsafe_code, reason = "the caller's build has AVX2")]
        // SAFETY: `AVX2` is set only in builds for CPUs with AVX2 (`normal_group_grad_avx2`).
        unsafe {
            unit_grad_avx2(sums, t, gbar)
        }
    } else {
        unit_grad(sums, t, gbar)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let e = unit_grad(sums, t, gbar);
    let (gs, dp) = (&bufs.sums, &mut bufs.dp);
    dp.clear();
    dp.resize(p.len(), lanes::ZERO3);
    add_normal_sums_backward(s, p, gs, dp);
    e
}

/// Each normal sum `s_v` replaced by `∂L/∂s_v` for `L = ḡ Σ_v ‖y_v − n̄_v‖²`,
/// `y_v = k_v s_v`, `k_v = 1/√(‖s_v‖² + ε)`: `∂L/∂s_v = k_v (g − y_v (y_v·g))` with
/// `g = 2ḡ(y_v − n̄_v)`, targets `t` in surface order; returns each lane's misfit
/// `Σ_v ‖y_v − n̄_v‖²` (the operations of [`normal_group_forward_body`] and
/// [`normal_group_backward_body`], in their order).
#[inline(always)]
fn unit_grad(sums: &mut [Lanes3], t: &[Lanes3], gbar: f64) -> Lane {
    let mut e = [0.0; LANES];
    for (sv, tv) in sums.iter_mut().zip(t) {
        let k = inv_norm(sv);
        let y = lanes::scale3(sv, k);
        let d = lanes::sub3(&y, tv);
        e = lanes::add(e, lanes::dot3(&d, &d));
        let gy = lanes::scale3(&d, [2.0 * gbar; LANES]);
        let yg = lanes::dot3(&y, &gy);
        *sv = lanes::scale3(&lanes::sub3(&gy, &lanes::scale3(&y, yg)), k);
    }
    e
}

/// [`unit_grad`] in AVX2 vectors: the same operations in the same order (square root
/// and division are exact in both), so the same bits. Written with plain lane arrays,
/// the optimiser split the step into two-lane and scalar pieces.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads and stores of aligned points")]
unsafe fn unit_grad_avx2(sums: &mut [Lanes3], t: &[Lanes3], gbar: f64) -> Lane {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_div_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_set1_pd,
        _mm256_setzero_pd, _mm256_sqrt_pd, _mm256_store_pd, _mm256_storeu_pd, _mm256_sub_pd,
    };
    let (m, a, sb) = (_mm256_mul_pd, _mm256_add_pd, _mm256_sub_pd);
    let dot =
        |p: &[__m256d; 3], q: &[__m256d; 3]| a(a(m(p[0], q[0]), m(p[1], q[1])), m(p[2], q[2]));
    let (eps, one, g2) = (
        _mm256_set1_pd(NORMAL_EPS),
        _mm256_set1_pd(1.0),
        _mm256_set1_pd(2.0 * gbar),
    );
    let mut e = _mm256_setzero_pd();
    for (sv, tv) in sums.iter_mut().zip(t) {
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        let sp: [__m256d; 3] = std::array::from_fn(|c| unsafe { _mm256_load_pd(sv[c].as_ptr()) });
        let tp: [__m256d; 3] = std::array::from_fn(|c| unsafe { _mm256_load_pd(tv[c].as_ptr()) });
        let k = _mm256_div_pd(one, _mm256_sqrt_pd(a(dot(&sp, &sp), eps)));
        let y: [__m256d; 3] = std::array::from_fn(|c| m(sp[c], k));
        let d: [__m256d; 3] = std::array::from_fn(|c| sb(y[c], tp[c]));
        e = a(e, dot(&d, &d));
        let gy: [__m256d; 3] = std::array::from_fn(|c| m(d[c], g2));
        let yg = dot(&y, &gy);
        for c in 0..3 {
            let g = m(sb(gy[c], m(y[c], yg)), k);
            // SAFETY: as the loads.
            unsafe { _mm256_store_pd(sv[c].as_mut_ptr(), g) };
        }
    }
    let mut out = [0.0; LANES];
    // SAFETY: `out` is four values, the store's width.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), e) };
    out
}

/// `Σ_v ‖n_v(x) − n̄_v‖²` over every column: points `x: [3V, N]`, target unit normals
/// `n̄: [3V_s, N]` (surface order). Columns run in groups of [`LANES`], interleaved
/// ([`facefit_autodiff::lanes`]), so each triangle's cross product and scatter serve four
/// columns at once.
///
/// # Panics
/// If the shapes disagree with the surface.
pub fn normal_misfit<G: Graph>(
    g: &mut G,
    s: &Arc<SurfaceIndex>,
    x: &G::Var,
    target: &Tensor,
) -> G::Var {
    let xv = g.value(x);
    check_points("normal_misfit", xv, s);
    let ns = s.vertices.len();
    assert_eq!(
        target.shape(),
        (3 * ns, xv.cols()),
        "normal_misfit: target normals are not [3V_s, N]"
    );
    // Per group: the unit normals and their scales (kept for backward) and the misfit.
    let groups: Vec<(Vec<Unit>, f64)> = (0..xv.cols().div_ceil(LANES))
        .into_par_iter()
        .map(|grp| {
            let xs = group_cols(xv, grp);
            let p = lanes::interleave(&xs, s.span.clone());
            let t = lanes::interleave(&group_cols(target, grp), 0..ns);
            let (unit, e) = normal_group_forward(s, &p, &t);
            (unit, lanes::sum_lanes(e, xs.len()))
        })
        .collect();
    let value = groups.iter().map(|(_, e)| e).sum();
    let (s, target) = (Arc::clone(s), target.clone());
    g.record(Tensor::scalar(value), &[x], move |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let gbar = ctx.grad_output().item();
            let xv = ctx.value(x);
            let rows = xv.rows();
            let (dx, _) = ctx.grad_mut(x);
            if rows == 0 || s.vertices.is_empty() {
                return;
            }
            let first = s.span.start;
            dx.as_mut_slice()
                .par_chunks_mut(LANES * rows)
                .zip(&groups)
                .enumerate()
                .for_each(|(grp, (d, (unit, _)))| {
                    let p = lanes::interleave(&group_cols(xv, grp), s.span.clone());
                    let t = lanes::interleave(&group_cols(&target, grp), 0..unit.len());
                    let dp = normal_group_backward(&s, &p, unit, &t, gbar);
                    let mut outs: Vec<&mut [f64]> = d.chunks_mut(rows).collect();
                    lanes::add_deinterleaved(&dp, first, &mut outs);
                });
        })
    })
}

/// The constant targets of [`posed_loss`], built once per problem.
#[derive(Debug)]
pub struct PosedTargets {
    /// The scans `t`, `[3V, N]`.
    pub scans: Tensor,
    /// Per-row weights `w` of the vertex term, `[3V]`.
    pub row_weights: Arc<[f64]>,
    /// Whether every row weight is 1 (the whole mesh is data): the passes then skip
    /// the weights, with the same bits (`1·d` is `d`). Derived from `row_weights` by
    /// [`PosedTargets::new`], so not settable outside this crate.
    pub(crate) unit_weights: bool,
    /// The surface of the normal term.
    pub surface: Arc<SurfaceIndex>,
    /// The scans' unit normals `n̄` per group of [`LANES`] columns, interleaved
    /// (surface order): they do not change, so they are interleaved once here rather
    /// than on every pass.
    pub normals: Vec<Vec<Lanes3>>,
}

impl PosedTargets {
    /// The row weights the passes read: `None` when they are all 1.
    fn weights(&self) -> Option<&[f64]> {
        (!self.unit_weights).then_some(&self.row_weights[..])
    }

    /// The targets for scans `[3V, N]`, row weights `[3V]`, and scan normals `[3V_s, N]`
    /// on `surface`.
    ///
    /// # Panics
    /// If the shapes disagree.
    pub fn new(
        scans: &Tensor,
        row_weights: &Arc<[f64]>,
        surface: &Arc<SurfaceIndex>,
        normals: &Tensor,
    ) -> Self {
        let ns = surface.vertices.len();
        assert_eq!(
            row_weights.len(),
            scans.rows(),
            "posed_loss: one weight per row"
        );
        assert_eq!(
            normals.shape(),
            (3 * ns, scans.cols()),
            "posed_loss: target normals are not [3V_s, N]"
        );
        check_points("posed_loss", scans, surface);
        Self {
            scans: scans.clone(),
            row_weights: Arc::clone(row_weights),
            unit_weights: row_weights.iter().all(|&w| w == 1.0),
            surface: Arc::clone(surface),
            normals: (0..scans.cols().div_ceil(LANES))
                .into_par_iter()
                .map(|grp| lanes::interleave(&group_cols(normals, grp), 0..ns))
                .collect(),
        }
    }
}

/// What [`posed_loss`]' forward without a gradient does with each posed point `y_v` of a
/// column: the vertex term's weighted squares `w (y − t)²` summed, and the surface's
/// points written into the group's interleaved array (normal term).
struct ForwardSink<'a> {
    scan: &'a [f64],
    /// The row weights, `None` when all are 1.
    w: Option<&'a [f64]>,
    /// Whether the vertex term is on.
    vertex: bool,
    /// `Σ w r²` per coordinate, two accumulators (even and odd vertices) so that the
    /// sum is not one long chain of dependent additions.
    e: [[f64; 3]; 2],
    points: Option<(&'a mut [Lanes3], usize)>,
    span: std::ops::Range<usize>,
}

impl PosedSink for ForwardSink<'_> {
    #[inline(always)]
    fn put(&mut self, v: usize, y: [f64; 3]) {
        if self.vertex {
            let t = &self.scan[3 * v..3 * v + 3];
            let d = [y[0] - t[0], y[1] - t[1], y[2] - t[2]];
            let e = &mut self.e[v & 1];
            match self.w {
                Some(w) => {
                    let w = &w[3 * v..3 * v + 3];
                    for i in 0..3 {
                        e[i] += w[i] * d[i] * d[i];
                    }
                }
                None => {
                    for i in 0..3 {
                        e[i] += d[i] * d[i];
                    }
                }
            }
        }
        if let Some((points, lane)) = self.points.as_mut()
            && self.span.contains(&v)
        {
            let p = &mut points[v - self.span.start];
            for (i, y) in y.iter().enumerate() {
                p[i][*lane] = *y;
            }
        }
    }
}

/// A column's vertex misfit from its even and odd per-coordinate sums.
#[inline(always)]
fn sum_misfit(e: [[f64; 3]; 2]) -> f64 {
    (e[0][0] + e[0][1] + e[0][2]) + (e[1][0] + e[1][1] + e[1][2])
}

/// Per group of [`LANES`] columns, its blocks of the transforms' gradient `[12J, N]` and
/// of the offsets' `[3, N]`.
fn group_blocks<'a>(
    d_t: &'a mut [f64],
    d_tau: &'a mut [f64],
    nj: usize,
) -> Vec<(&'a mut [f64], &'a mut [f64])> {
    d_t.chunks_mut(12 * nj * LANES)
        .zip(d_tau.chunks_mut(3 * LANES))
        .collect()
}

/// The shape checks of the posed terms: transforms `[12J, N]`, rest points `[3V, N]`
/// like the scans, offsets `[3, N]`.
fn check_posed(
    kernel: &SkinKernel,
    tv: &Tensor,
    xv: &Tensor,
    tau: &Tensor,
    targets: &PosedTargets,
) {
    let (nv, n) = (kernel.weights().nrows(), xv.cols());
    assert_eq!(
        xv.shape(),
        targets.scans.shape(),
        "posed_loss: rest points and scans differ"
    );
    assert_eq!(
        xv.rows(),
        3 * nv,
        "posed_loss: rest points do not fit the skin"
    );
    assert_eq!(
        tv.shape(),
        (12 * kernel.weights().ncols(), n),
        "posed_loss: transforms do not fit the skin"
    );
    assert_eq!(tau.shape(), (3, n), "posed_loss: offsets are not [3, N]");
}

/// The gradients of [`posed_loss`]'s value: `∂/∂frames` `[12J, N]`, `∂/∂rest` `[3V, N]`
/// (when wanted) and `∂/∂translation` `[3, N]`.
struct PosedGrads {
    frames: Tensor,
    rest: Option<Tensor>,
    translation: Tensor,
}

/// The surface's posed points of one column written into its lane of the group's
/// interleaved array (the fused pass's first sweep, over `span` only).
struct SpanPoints<'a> {
    points: &'a mut [Lanes3],
    lane: usize,
    first: usize,
}

impl PosedSink for SpanPoints<'_> {
    #[inline(always)]
    fn put(&mut self, v: usize, y: [f64; 3]) {
        let p = &mut self.points[v - self.first];
        for (i, y) in y.iter().enumerate() {
            p[i][self.lane] = *y;
        }
    }
}

/// `∂L/∂y_v` of both data terms from the posed point `y_v` that the skinning backward
/// computes (the fused pass's second sweep): the vertex term's `k w (y − t)` (its misfit
/// summed on the way, in vertex order, as [`ForwardSink`] sums it) and the normal term's
/// surface gradient.
struct FusedGrad<'a> {
    scan: &'a [f64],
    /// The row weights, `None` when all are 1.
    w: Option<&'a [f64]>,
    /// `2 w_vertex`, or `None` without the vertex term.
    vertex: Option<f64>,
    /// `Σ w r²` per coordinate, even and odd vertices apart.
    e: [[f64; 3]; 2],
    /// The same sums of the vertices taken four at a time ([`PosedGrad::grad4`]), per
    /// coordinate and lane.
    e4: Points4,
    /// The normal term's `∂L/∂p` of the group and this column's lane.
    normal: Option<(&'a [Lanes3], usize)>,
    span: std::ops::Range<usize>,
}

impl PosedGrad for FusedGrad<'_> {
    const NEEDS_POINT: bool = true;
    #[inline(always)]
    fn grad(&mut self, v: usize, y: [f64; 3]) -> [f64; 3] {
        let mut g = [0.0; 3];
        if let Some(k) = self.vertex {
            let t = &self.scan[3 * v..3 * v + 3];
            let d = [y[0] - t[0], y[1] - t[1], y[2] - t[2]];
            let e = &mut self.e[v & 1];
            match self.w {
                Some(w) => {
                    let w = &w[3 * v..3 * v + 3];
                    for i in 0..3 {
                        e[i] += w[i] * d[i] * d[i];
                        g[i] = k * w[i] * d[i];
                    }
                }
                None => {
                    for i in 0..3 {
                        e[i] += d[i] * d[i];
                        g[i] = k * d[i];
                    }
                }
            }
        }
        if let Some((dp, lane)) = self.normal
            && self.span.contains(&v)
        {
            let d = &dp[v - self.span.start];
            g = [g[0] + d[0][lane], g[1] + d[1][lane], g[2] + d[2][lane]];
        }
        g
    }

    /// [`FusedGrad::grad`] for four vertices, coordinate by coordinate (the misfit
    /// summed in lanes of its own, [`FusedGrad::e4`]).
    #[inline(always)]
    fn grad4(&mut self, v: usize, y: Points4) -> Points4 {
        let mut g = [[0.0; 4]; 3];
        if let Some(k) = self.vertex {
            let t = deinterleave4(&self.scan[3 * v..3 * v + 12]);
            match self.w {
                Some(w) => {
                    let w = deinterleave4(&w[3 * v..3 * v + 12]);
                    for c in 0..3 {
                        for i in 0..4 {
                            let d = y[c][i] - t[c][i];
                            self.e4[c][i] += w[c][i] * d * d;
                            g[c][i] = k * w[c][i] * d;
                        }
                    }
                }
                None => {
                    for c in 0..3 {
                        for i in 0..4 {
                            let d = y[c][i] - t[c][i];
                            self.e4[c][i] += d * d;
                            g[c][i] = k * d;
                        }
                    }
                }
            }
        }
        if let Some(s) = self.surface4(v) {
            for c in 0..3 {
                for i in 0..4 {
                    g[c][i] += s[c][i];
                }
            }
        }
        g
    }

    /// [`FusedGrad::grad4`] in AVX2 vectors: the same operations in the same order.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    #[allow(unsafe_code, reason = "the skinning kernel's AVX2 build")]
    unsafe fn grad4_avx2(&mut self, v: usize, y: [__m256d; 3]) -> [__m256d; 3] {
        use std::arch::x86_64::{
            _mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
            _mm256_storeu_pd, _mm256_sub_pd,
        };
        // SAFETY (every intrinsic here): the caller's contract, that the CPU has AVX2.
        unsafe {
            let mut g = [_mm256_setzero_pd(); 3];
            if let Some(k) = self.vertex {
                let t = deinterleave4_avx2(&self.scan[3 * v..3 * v + 12]);
                let w = self.w.map(|w| deinterleave4_avx2(&w[3 * v..3 * v + 12]));
                let k = _mm256_set1_pd(k);
                for c in 0..3 {
                    let d = _mm256_sub_pd(y[c], t[c]);
                    // `w·d`, or `d` itself when every weight is 1.
                    let wd = match &w {
                        Some(w) => _mm256_mul_pd(w[c], d),
                        None => d,
                    };
                    // `e4` is four values per coordinate, the width of the load and store.
                    let e = _mm256_loadu_pd(self.e4[c].as_ptr());
                    let e = _mm256_add_pd(e, _mm256_mul_pd(wd, d));
                    _mm256_storeu_pd(self.e4[c].as_mut_ptr(), e);
                    g[c] = match &w {
                        Some(w) => _mm256_mul_pd(_mm256_mul_pd(k, w[c]), d),
                        None => _mm256_mul_pd(k, d),
                    };
                }
            }
            if let Some(s) = self.surface4(v) {
                for c in 0..3 {
                    g[c] = _mm256_add_pd(g[c], _mm256_loadu_pd(s[c].as_ptr()));
                }
            }
            g
        }
    }
}

impl FusedGrad<'_> {
    /// The normal term's surface gradient of the vertices `v..v + 4`, coordinate by
    /// coordinate, zero off the surface's span; `None` when none of them is on it (or
    /// the term is off).
    #[inline(always)]
    fn surface4(&self, v: usize) -> Option<Points4> {
        let (dp, lane) = self.normal?;
        let span = &self.span;
        if v + 4 <= span.start || v >= span.end {
            return None;
        }
        let mut s = [[0.0; 4]; 3];
        for i in 0..4 {
            if span.contains(&(v + i)) {
                let d = &dp[v + i - span.start];
                for c in 0..3 {
                    s[c][i] = d[c][lane];
                }
            }
        }
        Some(s)
    }
}

/// The two posed terms `[vertex, normal]` and, when `wants` any of `[frames, rest,
/// translation]`, the gradient of `w_vertex·vertex + w_normal·normal` in the same pass
/// (see [`posed_loss`]). Per group of [`LANES`] columns: with a gradient, the surface's
/// span skinned, the normal term's value and gradient on it (one pass, [`normal_group_grad`],
/// in the thread's buffers), then each column's
/// skinning backward, which poses every vertex again for the vertex term; without one,
/// a forward sweep per column and the normal term's forward.
fn posed_pass(
    kernel: &SkinKernel,
    tv: &Tensor,
    xv: &Tensor,
    tau: &Tensor,
    targets: &PosedTargets,
    weights: [f64; 2],
    wants: [bool; 3],
) -> ([f64; 2], Option<PosedGrads>) {
    check_posed(kernel, tv, xv, tau, targets);
    // Which of the two terms are on.
    let which = (weights[0] != 0.0, weights[1] != 0.0);
    let grad = wants.iter().any(|w| *w);
    let (nv, nj, n) = (
        kernel.weights().nrows(),
        kernel.weights().ncols(),
        xv.cols(),
    );
    let s = &targets.surface;
    let span = s.span.clone();
    let offset = |c: usize| [tau.get(0, c), tau.get(1, c), tau.get(2, c)];
    let n_groups = n.div_ceil(LANES);
    let mut misfit = vec![[0.0; LANES]; n_groups];
    let mut normal = vec![0.0; n_groups];
    let (mut d_t, mut d_tau) = if grad {
        (vec![0.0; 12 * nj * n], vec![0.0; 3 * n])
    } else {
        (Vec::new(), Vec::new())
    };
    let blocks: Vec<(&mut [f64], &mut [f64])> = if grad {
        group_blocks(&mut d_t, &mut d_tau, nj)
    } else {
        (0..n_groups).map(|_| (&mut [][..], &mut [][..])).collect()
    };
    let items: Vec<_> = misfit.iter_mut().zip(&mut normal).zip(blocks).collect();
    let dx_rows = if wants[1] { 3 * nv } else { 0 };
    let dx = Tensor::from_par_column_groups_push(dx_rows, n, LANES, items, |grp, item, ws| {
        let ((misfit, normal), (dt, dtau)) = item;
        let cols = grp * LANES..(grp * LANES + LANES).min(n);
        if !grad {
            let mut points = if which.1 {
                vec![lanes::ZERO3; span.len()]
            } else {
                Vec::new()
            };
            // Forward only: one sweep for the vertex misfit and the surface's points.
            for (lane, c) in cols.clone().enumerate() {
                let mut sink = ForwardSink {
                    scan: targets.scans.col(c),
                    w: targets.weights(),
                    vertex: which.0,
                    e: [[0.0; 3]; 2],
                    points: which.1.then_some((&mut points[..], lane)),
                    span: span.clone(),
                };
                kernel.forward(tv.col(c), xv.col(c), offset(c), &mut sink);
                misfit[lane] = sum_misfit(sink.e);
            }
            if which.1 {
                let (_, e) = normal_group_forward(s, &points, &targets.normals[grp]);
                *normal = lanes::sum_lanes(e, cols.len());
            }
            return;
        }
        // The surface's points first, skinning only its span; then the normal term and
        // its gradient there, in the thread's buffers.
        let mut scratch = POSED_SCRATCH.with(|c| c.take());
        let (bufs, points) = &mut scratch;
        if which.1 {
            points.clear();
            points.resize(span.len(), lanes::ZERO3);
            for (lane, c) in cols.clone().enumerate() {
                let mut sink = SpanPoints {
                    points,
                    lane,
                    first: span.start,
                };
                kernel.forward_range(span.clone(), tv.col(c), xv.col(c), offset(c), &mut sink);
            }
            let e = normal_group_grad(s, points, &targets.normals[grp], weights[1], bufs);
            *normal = lanes::sum_lanes(e, cols.len());
        }
        let dp = &bufs.dp;
        // Then one sweep per column: the skinning backward poses each vertex again, and
        // the vertex term and its gradient are formed from that point on the way.
        for (lane, c) in cols.enumerate() {
            let gy = &mut FusedGrad {
                scan: targets.scans.col(c),
                w: targets.weights(),
                vertex: which.0.then_some(2.0 * weights[0]),
                e: [[0.0; 3]; 2],
                e4: [[0.0; 4]; 3],
                normal: which.1.then_some((&dp[..], lane)),
                span: span.clone(),
            };
            let dt = &mut dt[12 * nj * lane..12 * nj * (lane + 1)];
            let (t, x, o) = (tv.col(c), xv.col(c), offset(c));
            let sum = if wants[1] {
                kernel.backward(t, x, o, gy, dt, &mut ws[lane])
            } else {
                kernel.backward(t, x, o, gy, dt, &mut NoRestGrad)
            };
            misfit[lane] = sum_misfit(gy.e) + gy.e4.iter().flatten().sum::<f64>();
            dtau[3 * lane..3 * lane + 3].copy_from_slice(&sum);
        }
        POSED_SCRATCH.with(|c| c.replace(scratch));
    });
    // Sums in column order (vertex) and group order (normal), as the separate terms.
    let terms = [misfit.iter().flatten().take(n).sum(), normal.iter().sum()];
    let grads = grad.then(|| PosedGrads {
        frames: Tensor::from_vec(12 * nj, n, d_t),
        rest: wants[1].then_some(dx),
        translation: Tensor::from_vec(3, n, d_tau),
    });
    (terms, grads)
}

/// The weighted data terms on the posed meshes, with the skinning that makes them:
/// `w_vertex Σ_r w_r (y_r − t_r)² + w_normal Σ_v ‖n_v(y) − n̄_v‖²` (`[1, 1]`), and the
/// two sums apart, unweighted (each summed over columns), for
/// `y = skin(frames, rest) + τ` with `frames: [12J, N]`, `rest: [3V, N]`,
/// `translation: [3, N]` and the targets of [`PosedTargets`]. A weight of zero turns its
/// term off. The value equals [`weighted_misfit`] and [`normal_misfit`] of
/// [`Graph::skin_translate`], weighted (up to the order of the vertex term's sum).
///
/// The posed points are never stored. Where the graph records and an input wants a
/// gradient, it is computed in this forward pass, group by group of [`LANES`] columns
/// (`posed_pass`): the surface's span is skinned first, the normal term and its
/// surface gradient formed on it, then one skinning backward per column poses every
/// vertex again and takes `∂L/∂y_v` from that point (the vertex term) and the surface
/// gradient, while the group's columns are in cache. Nothing of `[3V, N]` size is kept
/// but `∂L/∂rest` itself; backward only scales the stored gradients by the adjoint `ḡ`
/// (nothing to do when `ḡ = 1`). A second backward over the same tape computes them
/// again. Without a gradient, one skinning sweep per column gives both terms' values.
///
/// # Panics
/// If the shapes disagree with each other or with the targets.
pub fn posed_loss<G: Graph>(
    g: &mut G,
    kernel: &Arc<SkinKernel>,
    frames: &G::Var,
    rest: &G::Var,
    translation: &G::Var,
    targets: &Arc<PosedTargets>,
    weights: [f64; 2],
) -> (G::Var, [f64; 2]) {
    let wants = [frames, rest, translation].map(|v| g.wants_grad(v));
    let (tv, xv, tau) = (g.value(frames), g.value(rest), g.value(translation));
    let (terms, grads) = posed_pass(kernel, tv, xv, tau, targets, weights, wants);
    let value = weights[0] * terms[0] + weights[1] * terms[1];
    let stored = std::sync::Mutex::new(grads);
    let (kernel, targets) = (Arc::clone(kernel), Arc::clone(targets));
    let var = g.record(
        Tensor::scalar(value),
        &[frames, rest, translation],
        move |v| {
            let (frames, rest, translation) = (v[0], v[1], v[2]);
            Box::new(move |ctx| {
                let k = ctx.grad_output().item();
                let wants = [frames, rest, translation].map(|v| ctx.wants(v));
                let taken = stored
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .take();
                let grads = taken
                    .or_else(|| {
                        let (tv, xv, tau) =
                            (ctx.value(frames), ctx.value(rest), ctx.value(translation));
                        posed_pass(&kernel, tv, xv, tau, &targets, weights, wants).1
                    })
                    .expect("backward runs only when an input wants a gradient");
                if wants[0] {
                    ctx.accumulate(frames, grads.frames.scaled(k));
                }
                if let Some(dx) = grads.rest {
                    ctx.accumulate(rest, dx.scaled(k));
                }
                if wants[2] {
                    ctx.accumulate(translation, grads.translation.scaled(k));
                }
            })
        },
    );
    (var, terms)
}

/// Which of the identity-mesh terms [`mesh_terms`] computes (the others are zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MeshTerms {
    /// `Σ_e (‖x_a − x_b‖² − ℓ²_e)²`.
    pub edge: bool,
    /// `Σ_v ‖(L x)_v − (L x̄)_v‖²`.
    pub curvature: bool,
    /// `Σ_t (1 − ‖c_t‖² / m_t)₊²`.
    pub degenerate: bool,
}

impl MeshTerms {
    /// All three.
    pub const ALL: Self = Self {
        edge: true,
        curvature: true,
        degenerate: true,
    };
}

/// Per group of columns: the three energies, the curvature residuals (kept for
/// backward) and each column's active triangles.
struct MeshGroup {
    edge: f64,
    curvature: f64,
    degenerate: f64,
    /// The group's interleaved points (the edge term's backward reads them).
    points: Vec<Lanes3>,
    residuals: Vec<Lanes3>,
    active: Vec<Vec<u32>>,
}

with_avx2_build! {
    /// One group's forward of the identity-mesh terms ([`mesh_group_body`]).
    fn mesh_group, mesh_group_avx2(
        s: &SurfaceIndex,
        xv: &Tensor,
        grp: usize,
        which: MeshTerms
    ) -> MeshGroup = mesh_group_body::<AVX2>
}

/// One group's forward of the identity-mesh terms: the points of columns
/// `grp·LANES..` interleaved once, the three energies, and what backward needs.
/// `AVX2`: the caller is compiled for AVX2 (the edge sum, the Laplacian's gather and the
/// shrink test then run in intrinsics).
#[inline(always)]
fn mesh_group_body<const AVX2: bool>(
    s: &SurfaceIndex,
    xv: &Tensor,
    grp: usize,
    which: MeshTerms,
) -> MeshGroup {
    let first = s.span.start;
    let xs = group_cols(xv, grp);
    let lanes_used = xs.len();
    // The thread's buffers from its last group where it has them (see `MESH_SCRATCH`).
    let (mut p, mut residuals) = MESH_SCRATCH.with(|c| c.take());
    p.resize(s.span.len(), lanes::ZERO3);
    lanes::interleave_into(&xs, first, &mut p);
    let edge = if which.edge {
        #[cfg(target_arch = "x86_64")]
        let sum = if AVX2 {
            #[allow(unsafe_code, reason = "the caller's build has AVX2")]
            // SAFETY: `AVX2` is set only in builds for CPUs with AVX2 (`mesh_group_avx2`).
            unsafe {
                edge_energy_avx2(s, &p)
            }
        } else {
            edge_energy(s, &p)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let sum = edge_energy(s, &p);
        lanes::sum_lanes(sum, lanes_used)
    } else {
        0.0
    };
    // Filled in place by a plain loop: `map(..).collect()` runs in the iterator's `fold`,
    // which is not inlined into the AVX2 build, and around a push's growth path (a call)
    // the optimiser kept the running sum on the stack.
    let mut e = [0.0; LANES];
    residuals.clear();
    if which.curvature {
        residuals.resize(s.vertices.len(), lanes::ZERO3);
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            #[allow(unsafe_code, reason = "the caller's build has AVX2")]
            // SAFETY: `AVX2` is set only in builds for CPUs with AVX2 (`mesh_group_avx2`).
            unsafe {
                e = laplacian_residuals_avx2(s, &p, lanes_used, &mut residuals);
            }
        }
        if !AVX2 {
            for (i, r) in residuals.iter_mut().enumerate() {
                let y = laplacian_residual::<false>(s, &p, first, i, lanes_used);
                e = lanes::add(e, lanes::dot3(&y, &y));
                *r = y;
            }
        }
    }
    let curvature = lanes::sum_lanes(e, lanes_used);
    let mut e = [0.0; LANES];
    let mut active: Vec<Vec<u32>> = vec![Vec::new(); lanes_used];
    let used_mask = (1u32 << lanes_used) - 1;
    if which.degenerate {
        for (t, (tg, &inv)) in s.triangles.iter().zip(&s.inv_min_area_sq).enumerate() {
            let [a, b, c] = tg.map(|v| &p[v as usize - first]);
            #[cfg(target_arch = "x86_64")]
            let (r, below) = if AVX2 {
                #[allow(unsafe_code, reason = "the caller's build has AVX2")]
                // SAFETY: `AVX2` is set only in builds for CPUs with AVX2.
                unsafe {
                    shrink_ratio_avx2(a, b, c, inv)
                }
            } else {
                shrink_ratio(a, b, c, inv)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let (r, below) = shrink_ratio(a, b, c, inv);
            // One test for the group; the penalty is rarely active.
            if below & used_mask != 0 {
                for (l, act) in active.iter_mut().enumerate() {
                    let pen = shrink_penalty(r[l]).0;
                    if pen > 0.0 {
                        e[l] += pen;
                        act.push(t as u32);
                    }
                }
            }
        }
    }
    MeshGroup {
        edge,
        curvature,
        degenerate: lanes::sum_lanes(e, lanes_used),
        points: p,
        residuals,
        active,
    }
}

/// The identity-mesh terms of every column of `x: [3V, N]` as one `[3, 1]` value
/// `[edge, curvature, degenerate]` (see the module docs), in one pass per group of
/// [`LANES`] columns: the points are interleaved once for all three terms, and backward
/// adds all three gradients into one interleaved buffer that is written back once.
/// Terms not in `which` are zero and cost nothing.
///
/// # Panics
/// If `x` does not hold the surface's points.
pub fn mesh_terms<G: Graph>(
    g: &mut G,
    s: &Arc<SurfaceIndex>,
    x: &G::Var,
    which: MeshTerms,
) -> G::Var {
    let xv = g.value(x);
    check_points("mesh_terms", xv, s);
    let first = s.span.start;
    let groups: Vec<MeshGroup> = (0..xv.cols().div_ceil(LANES))
        .into_par_iter()
        .map(|grp| mesh_group(s, xv, grp, which))
        .collect();
    let total = |f: fn(&MeshGroup) -> f64| groups.iter().map(f).sum::<f64>();
    let value = Tensor::from_vec(
        3,
        1,
        vec![
            total(|m| m.edge),
            total(|m| m.curvature),
            total(|m| m.degenerate),
        ],
    );
    let s = Arc::clone(s);
    g.record(value, &[x], move |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let gbar = ctx.grad_output();
            let (g_edge, g_curv, g_deg) = (gbar.get(0, 0), gbar.get(1, 0), gbar.get(2, 0));
            let xv = ctx.value(x);
            let rows = xv.rows();
            let (dx, _) = ctx.grad_mut(x);
            if rows == 0 {
                return;
            }
            dx.as_mut_slice()
                .par_chunks_mut(LANES * rows)
                .zip(&groups)
                .enumerate()
                .for_each(|(grp, (d, m))| {
                    let mut outs: Vec<&mut [f64]> = d.chunks_mut(rows).collect();
                    let (ge, gc) = (
                        if which.edge { g_edge } else { 0.0 },
                        if which.curvature { g_curv } else { 0.0 },
                    );
                    if ge != 0.0 || gc != 0.0 {
                        let dp = mesh_group_backward(&s, m, ge, gc);
                        lanes::add_deinterleaved(&dp, first, &mut outs);
                    }
                    if which.degenerate && g_deg != 0.0 {
                        add_degenerate_grad(&s, xv, grp, &m.active, g_deg, &mut outs);
                    }
                });
        })
    })
}

/// The degenerate-face term's gradient (`g_deg = ∂L/∂degenerate`) of group `grp`'s
/// columns, on their `active` triangles only, added into the columns `outs`.
fn add_degenerate_grad(
    s: &SurfaceIndex,
    xv: &Tensor,
    grp: usize,
    active: &[Vec<u32>],
    g_deg: f64,
    outs: &mut [&mut [f64]],
) {
    for (l, (d, act)) in outs.iter_mut().zip(active).enumerate() {
        let c = xv.col(grp * LANES + l);
        for &t in act {
            let (tg, inv) = (&s.triangles[t as usize], s.inv_min_area_sq[t as usize]);
            let [a, b, cc] = corners(c, tg);
            let (u, w) = (sub(b, a), sub(cc, a));
            let n = cross(u, w);
            let dp = shrink_penalty(dot(n, n) * inv).1;
            let gn = scale3(n, g_deg * dp * inv * 2.0);
            add_cross_backward(d, tg, u, w, gn);
        }
    }
}

/// One group of [`mesh_loss`]: the three energies, the triangles the degenerate term is
/// active on per column, and (with a gradient) the edge and curvature terms' weighted
/// gradient at the group's interleaved points.
type MeshPart = ([f64; 3], Vec<Vec<u32>>, Vec<Lanes3>);

/// [`mesh_loss`]'s pass over the groups of columns of `xv`.
fn mesh_pass(
    s: &SurfaceIndex,
    xv: &Tensor,
    which: MeshTerms,
    weights: [f64; 3],
    grad: bool,
) -> Vec<MeshPart> {
    (0..xv.cols().div_ceil(LANES))
        .into_par_iter()
        .map(|grp| {
            let m = mesh_group(s, xv, grp, which);
            let dp = if grad && (which.edge || which.curvature) {
                mesh_group_backward(s, &m, weights[0], weights[1])
            } else {
                Vec::new()
            };
            MESH_SCRATCH.with(|c| c.replace((m.points, m.residuals)));
            ([m.edge, m.curvature, m.degenerate], m.active, dp)
        })
        .collect()
}

thread_local! {
    /// Each thread's interleaved points and curvature residuals of [`mesh_group`], handed
    /// back by [`mesh_pass`] once a group's gradient is formed, so that the next group
    /// on the same thread writes into lines already in its cache instead of a block
    /// another thread freed (which on two threads made the pass about 40% slower).
    static MESH_SCRATCH: std::cell::RefCell<(Vec<Lanes3>, Vec<Lanes3>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// The identity-mesh terms weighted and summed as the loss takes them:
/// `w_edge·edge + w_curvature·curvature + w_degenerate·degenerate` (`[1, 1]`), and the
/// three apart, unweighted, for `x: [3V, N]` (see [`mesh_terms`]; a weight of zero turns
/// its term off). Where `x` wants a gradient, the edge and curvature terms' gradient is
/// computed in the forward pass, group by group while the interleaved points are in
/// cache, and kept interleaved (`[V_s]` points per group) instead of the points and
/// residuals that backward would read; backward adds it into `∂L/∂x`, scaled by the
/// adjoint. The degenerate term, active on few triangles if any, is differentiated in
/// backward as in [`mesh_terms`]. A second backward over the same tape computes the
/// gradient again.
///
/// # Panics
/// If `x` does not hold the surface's points.
pub fn mesh_loss<G: Graph>(
    g: &mut G,
    s: &Arc<SurfaceIndex>,
    x: &G::Var,
    weights: [f64; 3],
) -> (G::Var, [f64; 3]) {
    let which = MeshTerms {
        edge: weights[0] != 0.0,
        curvature: weights[1] != 0.0,
        degenerate: weights[2] != 0.0,
    };
    let xv = g.value(x);
    check_points("mesh_loss", xv, s);
    let grad = g.wants_grad(x);
    let groups = mesh_pass(s, xv, which, weights, grad);
    let part = |i: usize| groups.iter().map(|(e, _, _)| e[i]).sum::<f64>();
    let parts = [part(0), part(1), part(2)];
    let value = weights[0] * parts[0] + weights[1] * parts[1] + weights[2] * parts[2];
    let stored = std::sync::Mutex::new(grad.then_some(groups));
    let s = Arc::clone(s);
    let var = g.record(Tensor::scalar(value), &[x], move |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let k = ctx.grad_output().item();
            let xv = ctx.value(x);
            let rows = xv.rows();
            let groups = stored
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .take()
                .unwrap_or_else(|| mesh_pass(&s, xv, which, weights, true));
            let (dx, _) = ctx.grad_mut(x);
            if rows == 0 {
                return;
            }
            let first = s.span.start;
            dx.as_mut_slice()
                .par_chunks_mut(LANES * rows)
                .zip(groups)
                .enumerate()
                .for_each(|(grp, (d, (_, active, mut dp)))| {
                    let mut outs: Vec<&mut [f64]> = d.chunks_mut(rows).collect();
                    if !dp.is_empty() {
                        if k != 1.0 {
                            dp.iter_mut()
                                .for_each(|p| *p = lanes::scale3(p, [k; LANES]));
                        }
                        lanes::add_deinterleaved(&dp, first, &mut outs);
                    }
                    if which.degenerate {
                        add_degenerate_grad(&s, xv, grp, &active, k * weights[2], &mut outs);
                    }
                });
        })
    });
    (var, parts)
}

with_avx2_build! {
    /// One group's gradient of the edge (`ge = ∂L/∂edge`) and curvature (`gc`) terms at
    /// the interleaved points of `s.span` ([`mesh_group_backward_body`]).
    fn mesh_group_backward, mesh_group_backward_avx2(
        s: &SurfaceIndex,
        m: &MeshGroup,
        ge: f64,
        gc: f64
    ) -> Vec<Lanes3> = mesh_group_backward_body::<AVX2>
}

/// The body of [`mesh_group_backward`]: gathered point by point (the edges at the point,
/// then the Laplacian rows that hold it), so that each point's gradient is summed in
/// registers and written once, with no scatter that waits on the last one. `AVX2`: the caller is compiled for AVX2 (the point's sum then runs in
/// intrinsics, [`mesh_point_grad_avx2`]; the same bits).
#[inline(always)]
fn mesh_group_backward_body<const AVX2: bool>(
    s: &SurfaceIndex,
    m: &MeshGroup,
    ge: f64,
    gc: f64,
) -> Vec<Lanes3> {
    // Filled in place rather than pushed: the push's growth path is a call, and around
    // it the optimiser kept the point's sum on the stack.
    let mut dp = vec![lanes::ZERO3; s.span.len()];
    for (u, out) in dp.iter_mut().enumerate() {
        let edges = if ge != 0.0 {
            &s.edge_entries[s.edge_row_ptr[u]..s.edge_row_ptr[u + 1]]
        } else {
            &[]
        };
        let rows = if gc != 0.0 {
            &s.lap_t_entries[s.lap_t_row_ptr[u]..s.lap_t_row_ptr[u + 1]]
        } else {
            &[]
        };
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            #[allow(unsafe_code, reason = "the caller's build has AVX2")]
            // SAFETY: `AVX2` is set only in builds for CPUs with AVX2
            // (`mesh_group_backward_avx2`).
            unsafe {
                *out = mesh_point_grad_avx2(m, u, edges, rows, ge, gc);
            }
            continue;
        }
        *out = mesh_point_grad(m, u, edges, rows, ge, gc);
    }
    dp
}

/// The edge (`ge = ∂L/∂edge`) and curvature (`gc`) terms' gradient at point `u` of the
/// group's span, from the `edges` at it (`(other end, ℓ²)`) and the Laplacian `rows` that
/// hold it (`(v, L_vu)`): `Σ_e 4 ge q_e (x_u − x_o)` with `q_e = ‖x_u − x_o‖² − ℓ²_e`,
/// then `Σ_v L_vu (2 gc y_v)` with `y_v` the curvature residual.
#[inline(always)]
fn mesh_point_grad(
    m: &MeshGroup,
    u: usize,
    edges: &[(u32, f64)],
    rows: &[(u32, f64)],
    ge: f64,
    gc: f64,
) -> Lanes3 {
    let p = &m.points;
    let mut acc = lanes::ZERO3;
    for &(o, l0) in edges {
        let d = lanes::sub3(&p[u], &p[o as usize]);
        let q = lanes::map(lanes::dot3(&d, &d), |q| q - l0);
        lanes::add_assign3(
            &mut acc,
            &lanes::scale3(&d, lanes::map(q, |q| 4.0 * ge * q)),
        );
    }
    for &(v, w) in rows {
        let gy = lanes::scale3(&m.residuals[v as usize], [2.0 * gc; LANES]);
        lanes::add_assign3(&mut acc, &lanes::scale3(&gy, [w; LANES]));
    }
    acc
}

/// [`mesh_point_grad`] in AVX2 vectors, the sum in three registers: the same operations
/// in the same order, so the same bits. (Written with plain lane arrays, the sum lived on
/// the stack and each term waited on the last one's store.)
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads of aligned points")]
unsafe fn mesh_point_grad_avx2(
    m: &MeshGroup,
    u: usize,
    edges: &[(u32, f64)],
    rows: &[(u32, f64)],
    ge: f64,
    gc: f64,
) -> Lanes3 {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_store_pd, _mm256_sub_pd,
    };
    let (mul, add) = (_mm256_mul_pd, _mm256_add_pd);
    // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
    let ld = |q: &Lanes3, c: usize| unsafe { _mm256_load_pd(q[c].as_ptr()) };
    // The sum in three named registers (kept in an array, it lived on the stack).
    let (mut a0, mut a1, mut a2) = (
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
    );
    if !edges.is_empty() {
        let pu = &m.points[u];
        let (u0, u1, u2) = (ld(pu, 0), ld(pu, 1), ld(pu, 2));
        let k = _mm256_set1_pd(4.0 * ge);
        for &(o, l0) in edges {
            let po = &m.points[o as usize];
            let d0 = _mm256_sub_pd(u0, ld(po, 0));
            let d1 = _mm256_sub_pd(u1, ld(po, 1));
            let d2 = _mm256_sub_pd(u2, ld(po, 2));
            let q = add(add(mul(d0, d0), mul(d1, d1)), mul(d2, d2));
            let q = mul(k, _mm256_sub_pd(q, _mm256_set1_pd(l0)));
            a0 = add(a0, mul(d0, q));
            a1 = add(a1, mul(d1, q));
            a2 = add(a2, mul(d2, q));
        }
    }
    let g2 = _mm256_set1_pd(2.0 * gc);
    for &(v, w) in rows {
        let y = &m.residuals[v as usize];
        let w = _mm256_set1_pd(w);
        a0 = add(a0, mul(mul(ld(y, 0), g2), w));
        a1 = add(a1, mul(mul(ld(y, 1), g2), w));
        a2 = add(a2, mul(mul(ld(y, 2), g2), w));
    }
    let mut out = lanes::ZERO3;
    // SAFETY: as the loads.
    unsafe {
        _mm256_store_pd(out[0].as_mut_ptr(), a0);
        _mm256_store_pd(out[1].as_mut_ptr(), a1);
        _mm256_store_pd(out[2].as_mut_ptr(), a2);
    }
    out
}

/// A fan triangle's `r = ‖(b − a) × (c − a)‖² / m` per lane (`inv` = `1/m`), and the
/// mask of the lanes where `r < 1` (bit `l` for lane `l`).
#[inline(always)]
fn shrink_ratio(a: &Lanes3, b: &Lanes3, c: &Lanes3, inv: f64) -> (Lane, u32) {
    let n = lanes::cross3(&lanes::sub3(b, a), &lanes::sub3(c, a));
    let r = lanes::map(lanes::dot3(&n, &n), |q| q * inv);
    let below = (0..LANES).fold(0, |m, l| m | (u32::from(r[l] < 1.0) << l));
    (r, below)
}

/// [`shrink_ratio`] in AVX2 vectors: the same operations in the same order, so the same
/// bits, and the mask from one compare.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads of aligned points")]
unsafe fn shrink_ratio_avx2(a: &Lanes3, b: &Lanes3, c: &Lanes3, inv: f64) -> (Lane, u32) {
    use std::arch::x86_64::{
        _CMP_LT_OQ, _mm256_add_pd, _mm256_cmp_pd, _mm256_load_pd, _mm256_movemask_pd,
        _mm256_mul_pd, _mm256_set1_pd, _mm256_storeu_pd, _mm256_sub_pd,
    };
    // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
    let ld = |p: &Lanes3, k: usize| unsafe { _mm256_load_pd(p[k].as_ptr()) };
    let u: [__m256d; 3] = std::array::from_fn(|k| _mm256_sub_pd(ld(b, k), ld(a, k)));
    let v: [__m256d; 3] = std::array::from_fn(|k| _mm256_sub_pd(ld(c, k), ld(a, k)));
    let m = _mm256_mul_pd;
    let n = [
        _mm256_sub_pd(m(u[1], v[2]), m(u[2], v[1])),
        _mm256_sub_pd(m(u[2], v[0]), m(u[0], v[2])),
        _mm256_sub_pd(m(u[0], v[1]), m(u[1], v[0])),
    ];
    let q = _mm256_add_pd(_mm256_add_pd(m(n[0], n[0]), m(n[1], n[1])), m(n[2], n[2]));
    let r = m(q, _mm256_set1_pd(inv));
    let below = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(r, _mm256_set1_pd(1.0))) as u32;
    let mut out = [0.0; LANES];
    // SAFETY: `out` is four values, the store's width.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), r) };
    (out, below)
}

/// `Σ_e q_e²` per lane over the surface's edges, `q_e = ‖x_a − x_b‖² − ℓ_e²` (`p`: the
/// interleaved points of the surface's span).
#[inline(always)]
fn edge_energy(s: &SurfaceIndex, p: &[Lanes3]) -> Lane {
    let mut e = [0.0; LANES];
    for (&ab, &l0) in s.edges.iter().zip(&s.template_edges_sq) {
        let q = edge_residual(p, s.span.start, ab, l0).1;
        e = lanes::add(e, lanes::mul(q, q));
    }
    e
}

/// [`edge_energy`] in AVX2 vectors: the operations of [`edge_residual`] and the sum in
/// the same order, so the same bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads of aligned points")]
unsafe fn edge_energy_avx2(s: &SurfaceIndex, p: &[Lanes3]) -> Lane {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_storeu_pd, _mm256_sub_pd,
    };
    let first = s.span.start;
    let mut e = _mm256_setzero_pd();
    for (&[a, b], &l0) in s.edges.iter().zip(&s.template_edges_sq) {
        let (pa, pb) = (&p[a as usize - first], &p[b as usize - first]);
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        let d: [__m256d; 3] = std::array::from_fn(|k| unsafe {
            _mm256_sub_pd(
                _mm256_load_pd(pa[k].as_ptr()),
                _mm256_load_pd(pb[k].as_ptr()),
            )
        });
        let q = _mm256_add_pd(
            _mm256_add_pd(_mm256_mul_pd(d[0], d[0]), _mm256_mul_pd(d[1], d[1])),
            _mm256_mul_pd(d[2], d[2]),
        );
        let q = _mm256_sub_pd(q, _mm256_set1_pd(l0));
        e = _mm256_add_pd(e, _mm256_mul_pd(q, q));
    }
    let mut out = [0.0; LANES];
    // SAFETY: `out` is four values, the store's width.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), e) };
    out
}

/// Edge `(a, b)`'s difference `x_a − x_b` and `q = ‖x_a − x_b‖² − ℓ²` per lane (`p`: the
/// interleaved points from global vertex `first`).
#[inline(always)]
fn edge_residual(p: &[Lanes3], first: usize, [a, b]: [u32; 2], l0: f64) -> (Lanes3, Lane) {
    let d = lanes::sub3(&p[a as usize - first], &p[b as usize - first]);
    (d, lanes::map(lanes::dot3(&d, &d), |q| q - l0))
}

/// `(L x)_v − (L x̄)_v` for surface vertex `v` per lane; lanes past `used` are zero.
/// `AVX2`: the caller is compiled for AVX2 (the same bits either way).
#[inline(always)]
fn laplacian_residual<const AVX2: bool>(
    s: &SurfaceIndex,
    p: &[Lanes3],
    first: usize,
    v: usize,
    used: usize,
) -> Lanes3 {
    let (cols, ws) = s.laplacian.row(v);
    let terms = cols.iter().zip(ws).map(|(&c, &w)| (c - first, w));
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        #[allow(unsafe_code, reason = "the caller's build has AVX2")]
        // SAFETY: `AVX2` is set only in builds for CPUs with AVX2 (`mesh_group_avx2`).
        return unsafe {
            laplacian_residual_avx2(p, terms, &s.template_laplacian[3 * v..3 * v + 3], used)
        };
    }
    let mut y = lanes::weighted_gather(p, terms);
    for (d, yd) in y.iter_mut().enumerate() {
        let c = s.template_laplacian[3 * v + d];
        for (l, y) in yd.iter_mut().enumerate() {
            *y = if l < used { *y - c } else { 0.0 };
        }
    }
    y
}

/// [`laplacian_residual`] in AVX2 vectors (`c`: the template's `(L x̄)_v`): the
/// same operations, so the same bits, with the unused lanes cleared by a mask.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 intrinsics and an aligned store")]
unsafe fn laplacian_residual_avx2(
    p: &[Lanes3],
    terms: impl Iterator<Item = (usize, f64)>,
    c: &[f64],
    used: usize,
) -> Lanes3 {
    use std::arch::x86_64::{
        _mm256_and_pd, _mm256_castsi256_pd, _mm256_set_epi64x, _mm256_set1_pd, _mm256_store_pd,
        _mm256_sub_pd,
    };
    // SAFETY: the caller's contract.
    let acc = unsafe { lanes::weighted_gather_avx2(p, terms) };
    let on = |l: usize| if l < used { -1 } else { 0 };
    let keep = _mm256_castsi256_pd(_mm256_set_epi64x(on(3), on(2), on(1), on(0)));
    let mut y = lanes::ZERO3;
    for (d, (yd, a)) in y.iter_mut().zip(acc).enumerate() {
        let r = _mm256_and_pd(_mm256_sub_pd(a, _mm256_set1_pd(c[d])), keep);
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        unsafe { _mm256_store_pd(yd.as_mut_ptr(), r) };
    }
    y
}

/// Every surface vertex's [`laplacian_residual`] into `residuals` (`[V_s]`) and each
/// lane's `Σ_v ‖y_v‖²`, in AVX2 vectors with the sum in a register: the same operations
/// in the same order as the portable loop, so the same bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads and stores of aligned points")]
unsafe fn laplacian_residuals_avx2(
    s: &SurfaceIndex,
    p: &[Lanes3],
    used: usize,
    residuals: &mut [Lanes3],
) -> Lane {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_setzero_pd, _mm256_storeu_pd,
    };
    let first = s.span.start;
    let mut e = _mm256_setzero_pd();
    for (v, r) in residuals.iter_mut().enumerate() {
        // `true`: this build has AVX2 (the caller's contract).
        *r = laplacian_residual::<true>(s, p, first, v, used);
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        let y: [__m256d; 3] = std::array::from_fn(|c| unsafe { _mm256_load_pd(r[c].as_ptr()) });
        let q = _mm256_add_pd(
            _mm256_add_pd(_mm256_mul_pd(y[0], y[0]), _mm256_mul_pd(y[1], y[1])),
            _mm256_mul_pd(y[2], y[2]),
        );
        e = _mm256_add_pd(e, q);
    }
    let mut out = [0.0; LANES];
    // SAFETY: `out` is four values, the store's width.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), e) };
    out
}

/// One of [`mesh_terms`], `[1, 1]`.
fn one_mesh_term<G: Graph>(
    g: &mut G,
    s: &Arc<SurfaceIndex>,
    x: &G::Var,
    which: MeshTerms,
    row: usize,
) -> G::Var {
    let all = mesh_terms(g, s, x, which);
    g.rows(&all, row, 1)
}

/// `Σ_e (‖x_a − x_b‖² − ℓ²_e)²` over the surface's edges and every column of `x: [3V, N]`
/// (the first of [`mesh_terms`]).
///
/// # Panics
/// If `x` does not hold the surface's points.
pub fn edge_misfit<G: Graph>(g: &mut G, s: &Arc<SurfaceIndex>, x: &G::Var) -> G::Var {
    let which = MeshTerms {
        edge: true,
        curvature: false,
        degenerate: false,
    };
    one_mesh_term(g, s, x, which, 0)
}

/// `Σ_v ‖(L x)_v − (L x̄)_v‖²` over the surface and every column of `x: [3V, N]`, with
/// the surface's uniform Laplacian (the second of [`mesh_terms`]).
///
/// # Panics
/// If `x` does not hold the surface's points.
pub fn laplacian_misfit<G: Graph>(g: &mut G, s: &Arc<SurfaceIndex>, x: &G::Var) -> G::Var {
    let which = MeshTerms {
        edge: false,
        curvature: true,
        degenerate: false,
    };
    one_mesh_term(g, s, x, which, 1)
}

#[inline(always)]
fn shrink_penalty(r: f64) -> (f64, f64) {
    if r < 1.0 {
        ((1.0 - r) * (1.0 - r), -2.0 * (1.0 - r))
    } else {
        (0.0, 0.0)
    }
}

/// `Σ_t (1 − ‖c_t‖² / m_t)₊²` over the surface's fan triangles and every column of
/// `x: [3V, N]` (the third of [`mesh_terms`]; backward visits only the triangles where
/// the penalty is active, usually none).
///
/// # Panics
/// If `x` does not hold the surface's points.
pub fn degenerate_penalty<G: Graph>(g: &mut G, s: &Arc<SurfaceIndex>, x: &G::Var) -> G::Var {
    let which = MeshTerms {
        edge: false,
        curvature: false,
        degenerate: true,
    };
    one_mesh_term(g, s, x, which, 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use facefit_autodiff::gradcheck::{GradCheck, check_gradients_with, random_tensor};
    use facefit_autodiff::{NoTape, Tape, Var};

    /// A 4×3 grid of quads with one quad split in two triangles, its vertices offset by
    /// two unused points (so global and local indices differ), and 3 columns of jittered
    /// copies of the template.
    fn fixture() -> (Arc<SurfaceIndex>, Vec<[f64; 3]>, Tensor) {
        let (nx, ny) = (5u32, 4u32);
        let mut template = vec![[9.0, 9.0, 9.0], [-9.0, 9.0, 9.0]];
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = (f64::from(i), f64::from(j));
                template.push([x, y, 0.2 * (x * y).sin()]);
            }
        }
        let v = |i: u32, j: u32| 2 + j * nx + i;
        let mut faces: Vec<Vec<u32>> = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                if (i, j) == (1, 1) {
                    faces.push(vec![v(i, j), v(i + 1, j), v(i + 1, j + 1)]);
                    faces.push(vec![v(i, j), v(i + 1, j + 1), v(i, j + 1)]);
                } else {
                    faces.push(vec![v(i, j), v(i + 1, j), v(i + 1, j + 1), v(i, j + 1)]);
                }
            }
        }
        let refs: Vec<&[u32]> = faces.iter().map(Vec::as_slice).collect();
        let s = Arc::new(SurfaceIndex::new(&template, &refs));
        let flat: Vec<f64> = template.iter().flatten().copied().collect();
        // Six columns: one whole group of four for the lane-interleaved kernels and a
        // partial one.
        let noise = random_tensor(flat.len(), 6, 7);
        let x = Tensor::from_fn(flat.len(), 6, |r, c| flat[r] + 0.3 * noise.get(r, c));
        (s, template, x)
    }

    /// The composite reference: `[3V_s, N]` local points gathered from `x`.
    fn local<G: Graph>(g: &mut G, s: &SurfaceIndex, x: &G::Var) -> G::Var {
        g.gather_vec3(x, &s.vertices)
    }

    fn corners(s: &SurfaceIndex, k: usize) -> Vec<u32> {
        s.triangles_local.iter().map(|t| t[k]).collect()
    }

    fn composite_triangle_normals<G: Graph>(g: &mut G, s: &SurfaceIndex, l: &G::Var) -> G::Var {
        let [a, b, c] = [0, 1, 2].map(|k| g.gather_vec3(l, &corners(s, k)));
        let u = g.sub(&b, &a);
        let w = g.sub(&c, &a);
        g.cross3(&u, &w)
    }

    fn composite_normals<G: Graph>(g: &mut G, s: &SurfaceIndex, x: &G::Var) -> G::Var {
        let l = local(g, s, x);
        let c = composite_triangle_normals(g, s, &l);
        let ns = s.vertices.len();
        let parts: Vec<G::Var> = (0..3)
            .map(|k| g.scatter_add_vec3(&c, &corners(s, k), ns))
            .collect();
        let sum = g.add(&parts[0], &parts[1]);
        let sum = g.add(&sum, &parts[2]);
        g.normalize3(&sum, NORMAL_EPS)
    }

    /// Each fused op and its composite twin, as functions of the points.
    type Op = fn(&mut Tape, &Arc<SurfaceIndex>, &Var, &Tensor) -> (Var, Var);

    fn ops() -> Vec<(&'static str, Op)> {
        vec![
            ("normal_misfit", |g, s, x, target| {
                let fused = normal_misfit(g, s, x, target);
                let n = composite_normals(g, s, x);
                let t = g.constant(target.clone());
                let d = g.sub(&n, &t);
                (fused, g.sum_squares(&d))
            }),
            ("edge_misfit", |g, s, x, _| {
                let fused = edge_misfit(g, s, x);
                let ends: [Vec<u32>; 2] = [0, 1].map(|k| s.edges.iter().map(|e| e[k]).collect());
                let a = g.gather_vec3(x, &ends[0]);
                let b = g.gather_vec3(x, &ends[1]);
                let d = g.sub(&a, &b);
                let q = g.norm_sq3(&d);
                let l0 = g.constant(Tensor::from_vec(
                    s.edges.len(),
                    1,
                    s.template_edges_sq.iter().map(|l| -l).collect(),
                ));
                let r = g.add_col(&q, &l0);
                (fused, g.sum_squares(&r))
            }),
            ("laplacian_misfit", |g, s, x, _| {
                let fused = laplacian_misfit(g, s, x);
                let n = s.vertices.len();
                let mut t = Vec::new();
                for v in 0..n {
                    for &(u, w) in &s.lap_entries[s.lap_row_ptr[v]..s.lap_row_ptr[v + 1]] {
                        t.push((v, u as usize, w));
                    }
                }
                let lap = facefit_autodiff::SparseMatrix::from_triplets(n, n, &t).unwrap();
                let l = local(g, s, x);
                let y = g.sparse_matmul_vec3(&lap, &l);
                let neg = g.constant(Tensor::from_vec(
                    3 * n,
                    1,
                    s.template_laplacian.iter().map(|v| -v).collect(),
                ));
                let r = g.add_col(&y, &neg);
                (fused, g.sum_squares(&r))
            }),
            ("degenerate_penalty", |g, s, x, _| {
                let fused = degenerate_penalty(g, s, x);
                let l = local(g, s, x);
                let c = composite_triangle_normals(g, s, &l);
                let q = g.norm_sq3(&c);
                let n = g.shape(x).1;
                let inv = g.constant(Tensor::from_fn(s.triangles.len(), n, |r, _| {
                    s.inv_min_area_sq[r]
                }));
                let r = g.mul(&q, &inv);
                let pen = g.map(&r, |x| shrink_penalty(x).0, |x| shrink_penalty(x).1);
                (fused, g.sum(&pen))
            }),
        ]
    }

    #[test]
    fn fused_terms_equal_their_composite_versions_in_value_and_gradient() {
        let (s, _, x) = fixture();
        // Shrink one column so that some triangles fall below 10% of their template area
        // and the degenerate penalty is active.
        let x = Tensor::from_fn(x.rows(), x.cols(), |r, c| {
            if c == 2 && r % 3 != 2 {
                0.2 * x.get(r, c)
            } else {
                x.get(r, c)
            }
        });
        let target = composite_normals(&mut NoTape, &s, &random_tensor(x.rows(), x.cols(), 11));
        for (name, op) in ops() {
            let mut g = Tape::new();
            let xv = g.param(x.clone());
            let (fused, composite) = op(&mut g, &s, &xv, &target);
            let (f, c) = (g.value(&fused).item(), g.value(&composite).item());
            assert!(
                c.abs() > 1e-6,
                "{name}: the test point must make the term active"
            );
            assert!(
                (f - c).abs() <= 1e-12 * c.abs().max(1.0),
                "{name}: {f} vs {c}"
            );
            let gf = g.backward(fused).wrt(xv).unwrap().clone();
            let gc = g.backward(composite).wrt(xv).unwrap().clone();
            let scale = gc.max_abs().max(1e-12);
            for (a, b) in gf.as_slice().iter().zip(gc.as_slice()) {
                assert!(
                    (a - b).abs() <= 1e-10 * scale,
                    "{name}: gradient {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn fused_terms_pass_finite_differences() {
        let (s, _, x) = fixture();
        let target = composite_normals(&mut NoTape, &s, &random_tensor(x.rows(), x.cols(), 13));
        let w: Arc<[f64]> = (0..x.rows()).map(|r| (r % 4) as f64 * 0.5).collect();
        let t = random_tensor(x.rows(), x.cols(), 17);
        let cfg = GradCheck {
            rtol: 1e-5,
            ..GradCheck::default()
        };
        check_gradients_with(
            |g, v| weighted_misfit(g, &v[0], &t, &w),
            std::slice::from_ref(&x),
            cfg,
        )
        .unwrap();
        for (name, op) in ops() {
            check_gradients_with(
                |g, v| op(g, &s, &v[0], &target).0,
                std::slice::from_ref(&x),
                cfg,
            )
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        // The degenerate penalty where it is active: a shrunken copy.
        let small = Tensor::from_fn(x.rows(), x.cols(), |r, c| 0.25 * x.get(r, c));
        check_gradients_with(|g, v| degenerate_penalty(g, &s, &v[0]), &[small], cfg).unwrap();
    }

    /// Skinning weights `[V, 3]` with rigid runs and vertices of two and three
    /// influences, transforms `[36, N]`, offsets `[3, N]`, and the data targets.
    fn posed_fixture(
        s: &Arc<SurfaceIndex>,
        x: &Tensor,
    ) -> (SparseMatrix, Tensor, Tensor, Arc<PosedTargets>) {
        let (nv, n) = (x.rows() / 3, x.cols());
        let mut trip = Vec::new();
        // Runs of 6 rigid and 7 blended vertices on the same two joints (the kernel's
        // four-vertex steps and the vertices left over), a vertex of three influences
        // and two rigid ones on another joint, repeated.
        for v in 0..nv {
            match v % 16 {
                0..6 => trip.push((v, 0, 1.0)),
                6..13 => {
                    let w = 0.2 + 0.09 * (v % 16) as f64;
                    trip.extend([(v, 0, w), (v, 2, 1.0 - w)])
                }
                13 => trip.extend([(v, 0, 0.2), (v, 1, 0.5), (v, 2, 0.3)]),
                _ => trip.push((v, 2, 1.0)),
            }
        }
        let weights = SparseMatrix::from_triplets(nv, 3, &trip).unwrap();
        let frames = random_tensor(36, n, 21);
        let tau = random_tensor(3, n, 22);
        let scans = random_tensor(x.rows(), n, 23);
        let row_weights: Arc<[f64]> = (0..x.rows()).map(|r| (r % 4) as f64 * 0.5).collect();
        let normals = composite_normals(&mut NoTape, s, &random_tensor(x.rows(), n, 24));
        let targets = Arc::new(PosedTargets::new(&scans, &row_weights, s, &normals));
        (weights, frames, tau, targets)
    }

    /// `posed_loss` against skinning then the two terms apart, weighted: the value and
    /// the parts (with a tape and without), and the gradients for an adjoint of 1 (as in
    /// a loss) and another, and again from a second backward over the same tape.
    #[test]
    fn posed_loss_equals_skinning_then_the_two_terms_apart() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, targets) = posed_fixture(&s, &x);
        let kernel = Arc::new(SkinKernel::new(&weights));
        let normals = scan_normals(&targets, x.cols());
        let all = [[0.7, -1.3], [0.7, 0.0], [0.0, -1.3]];
        // `rest`: a param reached first by this op, a param with an earlier gradient
        // (another term recorded after it), and a constant.
        let cases = all
            .into_iter()
            .flat_map(|w| [0, 1, 2].map(|r| (w, r)))
            .flat_map(|(w, r)| [1.0, 0.6].map(|k| (w, r, k)));
        for (w, rest_kind, k) in cases {
            let run = |fused: bool| {
                let mut g = Tape::new();
                let (t, tr) = (g.param(frames.clone()), g.param(tau.clone()));
                let xv = if rest_kind == 2 {
                    g.constant(x.clone())
                } else {
                    g.param(x.clone())
                };
                let (e, parts) = if fused {
                    posed_loss(&mut g, &kernel, &t, &xv, &tr, &targets, w)
                } else {
                    let y = g.skin_translate(&t, &xv, &weights, &tr);
                    let a = weighted_misfit(&mut g, &y, &targets.scans, &targets.row_weights);
                    let b = normal_misfit(&mut g, &s, &y, &normals);
                    let parts = [g.value(&a).item(), g.value(&b).item()];
                    let (a, b) = (g.scale(&a, w[0]), g.scale(&b, w[1]));
                    (g.add(&a, &b), parts)
                };
                let e = if rest_kind == 1 {
                    let q = g.sum_squares(&xv);
                    g.add(&e, &q)
                } else {
                    e
                };
                let value = g.value(&e).item();
                let e = g.scale(&e, k);
                let grads = [g.backward(e), g.backward(e)];
                let get = |i: usize, v: Var| grads[i].wrt(v).cloned();
                let first = [get(0, t), get(0, xv), get(0, tr)];
                let second = [get(1, t), get(1, xv), get(1, tr)];
                assert_eq!(first, second, "a second backward gives the same gradients");
                (value, parts, first)
            };
            let ((vf, pf, gf), (vc, pc, gc)) = (run(true), run(false));
            let case = format!("weights {w:?}, rest {rest_kind}, adjoint {k}");
            assert!(vc.abs() > 1e-3, "{case}: the terms must be active");
            assert!((vf - vc).abs() <= 1e-12 * vc.abs(), "{case}: {vf} vs {vc}");
            let (_, none) = posed_loss(&mut NoTape, &kernel, &frames, &x, &tau, &targets, w);
            for (i, ((a, b), c)) in pf.iter().zip(&pc).zip(&none).enumerate() {
                if w[i] != 0.0 {
                    assert!(
                        (a - c).abs() <= 1e-12 * c.abs(),
                        "{case}: part {i} {a} vs {c}"
                    );
                    assert!(
                        (a - b).abs() <= 1e-12 * b.abs(),
                        "{case}: part {i} {a} vs {b}"
                    );
                }
            }
            // One scale for all inputs: the normal term's gradient of the offset is zero
            // but for rounding.
            let scale = gc
                .iter()
                .flatten()
                .map(Tensor::max_abs)
                .fold(1e-12, f64::max);
            for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
                assert_eq!(a.is_some(), b.is_some(), "{case}: input {i}");
                let (Some(a), Some(b)) = (a, b) else { continue };
                for (p, q) in a.as_slice().iter().zip(b.as_slice()) {
                    assert!(
                        (p - q).abs() <= 1e-11 * scale,
                        "{case}: input {i}: {p} vs {q}"
                    );
                }
            }
        }
    }

    /// `posed_loss` with the skinning kernel's AVX2 build and its portable one: the same
    /// value, parts and gradients, bit for bit.
    #[test]
    fn posed_loss_is_the_same_in_both_kernel_builds() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, targets) = posed_fixture(&s, &x);
        let run = |avx2: bool| {
            let kernel = Arc::new(SkinKernel::new(&weights).with_avx2(avx2));
            let mut g = Tape::new();
            let vars = [&frames, &x, &tau].map(|t| g.param(t.clone()));
            let (e, parts) = posed_loss(
                &mut g,
                &kernel,
                &vars[0],
                &vars[1],
                &vars[2],
                &targets,
                [0.7, -1.3],
            );
            let value = g.value(&e).item();
            let grads = g.backward(e);
            let grads = vars.map(|v| grads.wrt(v).cloned());
            (value, parts, grads)
        };
        assert_eq!(run(true), run(false));
    }

    /// With every row weight 1, `posed_loss` skips the weights: the same value, parts
    /// and gradients, bit for bit, as reading the ones, in both kernel builds, and the
    /// same values without a tape.
    #[test]
    fn unit_row_weights_give_the_bits_of_reading_them() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, fixture_targets) = posed_fixture(&s, &x);
        let normals = scan_normals(&fixture_targets, x.cols());
        let ones: Arc<[f64]> = vec![1.0; x.rows()].into();
        let skipped = PosedTargets::new(&fixture_targets.scans, &ones, &s, &normals);
        assert!(skipped.unit_weights);
        let read = PosedTargets {
            unit_weights: false,
            ..PosedTargets::new(&fixture_targets.scans, &ones, &s, &normals)
        };
        let [skipped, read] = [skipped, read].map(Arc::new);
        for avx2 in [true, false] {
            let kernel = Arc::new(SkinKernel::new(&weights).with_avx2(avx2));
            let run = |targets: &Arc<PosedTargets>| {
                let w = [0.7, -1.3];
                let mut g = Tape::new();
                let vars = [&frames, &x, &tau].map(|t| g.param(t.clone()));
                let (e, parts) =
                    posed_loss(&mut g, &kernel, &vars[0], &vars[1], &vars[2], targets, w);
                let value = g.value(&e).item();
                let grads = g.backward(e);
                let grads = vars.map(|v| grads.wrt(v).cloned());
                let (_, none) = posed_loss(&mut NoTape, &kernel, &frames, &x, &tau, targets, w);
                (value, parts, none, grads)
            };
            let (a, b) = (run(&skipped), run(&read));
            assert!(a.0.abs() > 1e-3, "the terms must be active");
            assert_eq!(a, b, "AVX2 build {avx2}");
        }
    }

    /// The scan normals of `targets` back as a `[3V_s, N]` tensor.
    fn scan_normals(targets: &PosedTargets, n: usize) -> Tensor {
        let ns = targets.surface.vertices.len();
        Tensor::from_fn(3 * ns, n, |r, c| {
            targets.normals[c / LANES][r / 3][r % 3][c % LANES]
        })
    }

    #[test]
    fn posed_loss_passes_finite_differences() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, targets) = posed_fixture(&s, &x);
        let kernel = Arc::new(SkinKernel::new(&weights));
        let cfg = GradCheck {
            rtol: 1e-5,
            ..GradCheck::default()
        };
        check_gradients_with(
            |g, v| posed_loss(g, &kernel, &v[0], &v[1], &v[2], &targets, [0.7, -1.3]).0,
            &[frames, x, tau],
            cfg,
        )
        .unwrap();
    }

    /// `mesh_loss` against `mesh_terms` weighted: value and parts (with a tape and
    /// without), the gradient for adjoints 1 and another, and a second backward; with
    /// all three terms (the degenerate one active) and with one off.
    #[test]
    fn mesh_loss_equals_the_weighted_mesh_terms() {
        let (s, _, x) = fixture();
        let x = Tensor::from_fn(x.rows(), x.cols(), |r, c| {
            (0.3 + 0.2 * c as f64) * x.get(r, c)
        });
        for (w, k) in [[0.7, -1.3, 2.1], [0.7, 0.0, 2.1], [0.0, -1.3, 0.0]]
            .into_iter()
            .flat_map(|w| [1.0, -0.6].map(|k| (w, k)))
        {
            let case = format!("weights {w:?}, adjoint {k}");
            let mut g = Tape::new();
            let xv = g.param(x.clone());
            let all = mesh_terms(&mut g, &s, &xv, MeshTerms::ALL);
            let want: Vec<f64> = (0..3).map(|r| g.value(&all).get(r, 0)).collect();
            let seed = Tensor::from_vec(3, 1, w.iter().map(|w| k * w).collect());
            let grad_want = g.backward_with(all, seed).wrt(xv).unwrap().clone();
            let (e, parts) = mesh_loss(&mut g, &s, &xv, w);
            let (_, none) = mesh_loss(&mut NoTape, &s, &x, w);
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-300);
            for i in 0..3 {
                if w[i] != 0.0 {
                    assert!(want[i] > 0.0, "{case}: term {i} must be active");
                    assert!(
                        close(parts[i], want[i]) && close(none[i], want[i]),
                        "{case}: {i}"
                    );
                }
            }
            let value: f64 = (0..3).map(|i| w[i] * want[i]).sum();
            assert!(close(g.value(&e).item(), value), "{case}: value");
            let e = g.scale(&e, k);
            let grad = g.backward(e).wrt(xv).unwrap().clone();
            let scale = grad_want.max_abs();
            for (a, b) in grad.as_slice().iter().zip(grad_want.as_slice()) {
                assert!(
                    (a - b).abs() <= 1e-12 * scale,
                    "{case}: gradient {a} vs {b}"
                );
            }
            assert_eq!(
                g.backward(e).wrt(xv).unwrap(),
                &grad,
                "{case}: second backward"
            );
        }
    }

    #[test]
    fn mesh_loss_passes_finite_differences() {
        let (s, _, x) = fixture();
        let small = Tensor::from_fn(x.rows(), x.cols(), |r, c| {
            (0.3 + 0.2 * c as f64) * x.get(r, c)
        });
        let cfg = GradCheck {
            rtol: 1e-5,
            ..GradCheck::default()
        };
        check_gradients_with(
            |g, v| mesh_loss(g, &s, &v[0], [0.7, -1.3, 2.1]).0,
            &[small],
            cfg,
        )
        .unwrap();
    }

    #[test]
    fn mesh_terms_together_equal_the_three_apart() {
        // A shrunken copy, so that the degenerate penalty is active too.
        let (s, _, x) = fixture();
        let x = Tensor::from_fn(x.rows(), x.cols(), |r, c| {
            (0.3 + 0.2 * c as f64) * x.get(r, c)
        });
        let seed = Tensor::from_vec(3, 1, vec![0.7, -1.3, 2.1]);
        let mut g = Tape::new();
        let xv = g.param(x.clone());
        let all = mesh_terms(&mut g, &s, &xv, MeshTerms::ALL);
        let grad_all = g.backward_with(all, seed.clone()).wrt(xv).unwrap().clone();
        let apart = [edge_misfit, laplacian_misfit, degenerate_penalty];
        let mut want = Tensor::zeros(x.rows(), x.cols());
        for (row, f) in apart.iter().enumerate() {
            let mut g1 = Tape::new();
            let x1 = g1.param(x.clone());
            let e = f(&mut g1, &s, &x1);
            let (got, one) = (g.value(&all).get(row, 0), g1.value(&e).item());
            assert!(one > 0.0, "term {row} must be active at the test point");
            assert!(
                (got - one).abs() <= 1e-12 * one,
                "term {row}: {got} vs {one}"
            );
            let scaled = Tensor::scalar(seed.get(row, 0));
            want.add_assign(g1.backward_with(e, scaled).wrt(x1).unwrap());
        }
        let scale = want.max_abs();
        for (a, b) in grad_all.as_slice().iter().zip(want.as_slice()) {
            assert!((a - b).abs() <= 1e-12 * scale, "gradient {a} vs {b}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_group_kernels_give_the_portable_bits() {
        if !facefit_autodiff::ops::avx2_fma_detected() {
            return;
        }
        let (s, _, x) = fixture();
        let p = lanes::interleave(&group_cols(&x, 0), s.span.clone());
        let ns = s.vertices.len();
        let t = lanes::interleave(&group_cols(&random_tensor(3 * ns, 4, 3), 0), 0..ns);
        #[allow(
            unsafe_code,
            reason = "the AVX2 builds, on a CPU that has AVX2 and FMA"
        )]
        // SAFETY: `avx2_fma_detected` found both features.
        let ((unit, e), (unit_p, e_p)) = unsafe {
            (
                normal_group_forward_avx2(&s, &p, &t),
                normal_group_forward_body(&s, &p, &t),
            )
        };
        assert_eq!(e, e_p);
        assert_eq!(unit, unit_p);
        #[allow(unsafe_code, reason = "the AVX2 build, on a CPU that has AVX2 and FMA")]
        // SAFETY: `avx2_fma_detected` found both features.
        let dp = unsafe { normal_group_backward_avx2(&s, &p, &unit, &t, 0.7) };
        assert_eq!(dp, normal_group_backward_body(&s, &p, &unit, &t, 0.7));
        // The fused value and gradient, in both builds, give the bits of the two apart
        // (in buffers that hold an earlier group's values).
        let bits = |d: &[Lanes3]| -> Vec<u64> {
            d.iter()
                .flat_map(|q| q.as_flattened().iter().map(|v| v.to_bits()))
                .collect()
        };
        let stale = || NormalBuffers {
            sums: vec![Lanes3([[1.5; LANES]; 3]); ns + 3],
            dp: vec![Lanes3([[-2.5; LANES]; 3]); 7],
        };
        let (mut fused, mut fused_p) = (stale(), stale());
        #[allow(unsafe_code, reason = "the AVX2 build, on a CPU that has AVX2 and FMA")]
        // SAFETY: `avx2_fma_detected` found both features.
        let e_f = unsafe { normal_group_grad_avx2(&s, &p, &t, 0.7, &mut fused) };
        let e_fp = normal_group_grad_body::<false>(&s, &p, &t, 0.7, &mut fused_p);
        assert_eq!(e_f.map(f64::to_bits), e_p.map(f64::to_bits));
        assert_eq!(e_fp.map(f64::to_bits), e_p.map(f64::to_bits));
        assert_eq!(bits(&fused.dp), bits(&dp));
        assert_eq!(bits(&fused_p.dp), bits(&dp));
        // The mesh terms' backward, from a group's points and some curvature residuals.
        let m = MeshGroup {
            edge: 0.0,
            curvature: 0.0,
            degenerate: 0.0,
            points: p.clone(),
            residuals: t.clone(),
            active: Vec::new(),
        };
        #[allow(unsafe_code, reason = "the AVX2 build, on a CPU that has AVX2 and FMA")]
        // SAFETY: `avx2_fma_detected` found both features.
        let dp = unsafe { mesh_group_backward_avx2(&s, &m, 0.3, -1.1) };
        assert_eq!(dp, mesh_group_backward_body::<false>(&s, &m, 0.3, -1.1));
        // And their forward, every term on.
        let all = MeshTerms {
            edge: true,
            curvature: true,
            degenerate: true,
        };
        // Both groups: four columns and a partial group of two (the lanes past it masked),
        // the columns shrunk as in `mesh_loss_equals_the_weighted_mesh_terms` so that the
        // degenerate term is active.
        let x = Tensor::from_fn(x.rows(), x.cols(), |r, c| {
            (0.3 + 0.2 * c as f64) * x.get(r, c)
        });
        let mut active = 0;
        for grp in 0..2 {
            #[allow(unsafe_code, reason = "the AVX2 build, on a CPU that has AVX2 and FMA")]
            // SAFETY: `avx2_fma_detected` found both features.
            let m = unsafe { mesh_group_avx2(&s, &x, grp, all) };
            let m_p = mesh_group_body::<false>(&s, &x, grp, all);
            let bits = |m: &MeshGroup| [m.edge, m.curvature, m.degenerate].map(f64::to_bits);
            assert_eq!(bits(&m), bits(&m_p), "group {grp}");
            assert_eq!((&m.points, &m.residuals), (&m_p.points, &m_p.residuals));
            assert_eq!(m.active, m_p.active, "group {grp}");
            active += m.active.iter().map(Vec::len).sum::<usize>();
        }
        assert!(active > 0, "the degenerate term must be active somewhere");
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let (s, _, x) = fixture();
        let wide = Tensor::from_fn(x.rows(), 64, |r, c| x.get(r, c % 6) + 1e-3 * c as f64);
        let target = composite_normals(&mut NoTape, &s, &wide);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let mut g = Tape::new();
                    let xv = g.param(wide.clone());
                    let e = normal_misfit(
                        &mut g,
                        &s,
                        &xv,
                        &Tensor::from_fn(target.rows(), target.cols(), |r, c| {
                            target.get(r, c) * 0.5
                        }),
                    );
                    (g.value(&e).item(), g.backward(e).wrt(xv).unwrap().clone())
                })
        };
        assert_eq!(run(1), run(2));
    }
}
