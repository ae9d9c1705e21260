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
//!   (what the loss uses; the three functions above are its rows);
//! - [`posed_terms`]: skinning and the first two at once, `[2, 1]`, from the rest points
//!   and frames, without storing the posed points (what the loss uses).
//!
//! The composite versions (gathers, `cross3`, `scatter_add_vec3`, `normalize3`, …) stay the
//! reference: tests hold each fused op to them and to finite differences. The normal and
//! mesh terms work on groups of four columns interleaved point by point
//! ([`facefit_autodiff::lanes`]): the surface's points of a group (0.9 MB for ICT's face)
//! stay in cache, one gather serves four scans and the arithmetic is 4-wide. Groups run in
//! parallel and their sums are added in group order, so results do not depend on the
//! thread count.

use std::sync::Arc;

use facefit_autodiff::ColumnWriter;
use facefit_autodiff::lanes::{self, LANES, Lane, Lanes3};
use facefit_autodiff::ops::rigid::{AddRestGrad, NoRestGrad, PosedGrad, PosedSink, SkinKernel};
use facefit_autodiff::with_avx2_build;
use facefit_autodiff::{Graph, SparseMatrix, Tensor};
use rayon::prelude::*;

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
    let first = s.span.start;
    let mut sums = vec![lanes::ZERO3; s.vertices.len()];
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
    sums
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
    let first = s.span.start;
    // ∂L/∂s_v: ∂/∂y of ‖y − n̄‖² = 2ḡ(y − n̄), through y = s·k (k = 1/‖s‖) as
    // k (g − y (y·g)).
    let mut gs: Vec<Lanes3> = Vec::with_capacity(unit.len());
    for ((y, k), tv) in unit.iter().zip(t) {
        let gy = lanes::scale3(&lanes::sub3(y, tv), [2.0 * gbar; LANES]);
        let yg = lanes::dot3(y, &gy);
        gs.push(lanes::scale3(&lanes::sub3(&gy, &lanes::scale3(y, yg)), *k));
    }
    let mut dp = vec![lanes::ZERO3; p.len()];
    for (tg, tl) in s.triangles.iter().zip(&s.triangles_local) {
        let [ia, ib, ic] = tg.map(|v| v as usize - first);
        let u = lanes::sub3(&p[ib], &p[ia]);
        let w = lanes::sub3(&p[ic], &p[ia]);
        let mut gn = gs[tl[0] as usize];
        lanes::add_assign3(&mut gn, &gs[tl[1] as usize]);
        lanes::add_assign3(&mut gn, &gs[tl[2] as usize]);
        // n = u × w: ∂u = w × g, ∂w = g × u.
        let gu = lanes::cross3(&w, &gn);
        let gw = lanes::cross3(&gn, &u);
        lanes::add_assign3(&mut dp[ib], &gu);
        lanes::add_assign3(&mut dp[ic], &gw);
        lanes::sub_assign3(&mut dp[ia], &lanes::add3(&gu, &gw));
    }
    dp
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

/// The constant targets of [`posed_terms`], built once per problem.
#[derive(Debug)]
pub struct PosedTargets {
    /// The scans `t`, `[3V, N]`.
    pub scans: Tensor,
    /// Per-row weights `w` of the vertex term, `[3V]`.
    pub row_weights: Arc<[f64]>,
    /// The surface of the normal term.
    pub surface: Arc<SurfaceIndex>,
    /// The scans' unit normals `n̄` per group of [`LANES`] columns, interleaved
    /// (surface order): they do not change, so they are interleaved once here rather
    /// than on every pass.
    pub normals: Vec<Vec<Lanes3>>,
}

impl PosedTargets {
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
            "posed_terms: one weight per row"
        );
        assert_eq!(
            normals.shape(),
            (3 * ns, scans.cols()),
            "posed_terms: target normals are not [3V_s, N]"
        );
        check_points("posed_terms", scans, surface);
        Self {
            scans: scans.clone(),
            row_weights: Arc::clone(row_weights),
            surface: Arc::clone(surface),
            normals: (0..scans.cols().div_ceil(LANES))
                .into_par_iter()
                .map(|grp| lanes::interleave(&group_cols(normals, grp), 0..ns))
                .collect(),
        }
    }
}

/// Which of the two data terms [`posed_terms`] computes (the other is zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PosedTerms {
    /// `Σ_r w_r (y_r − t_r)²`.
    pub vertex: bool,
    /// `Σ_v ‖n_v(y) − n̄_v‖²`.
    pub normal: bool,
}

/// One group's forward state kept for backward: the surface's posed points (interleaved)
/// and unit normals.
#[derive(Default)]
struct PosedGroup {
    points: Vec<Lanes3>,
    unit: Vec<Unit>,
}

/// What [`posed_terms`]' forward does with each posed point `y_v` of a column: the
/// residual `r = y − t` pushed and its weighted squares summed (vertex term), and the
/// surface's points written into the group's interleaved array (normal term).
struct ForwardSink<'a, 'w> {
    scan: &'a [f64],
    w: &'a [f64],
    residual: Option<&'a mut ColumnWriter<'w>>,
    /// `Σ w r²` per coordinate, two accumulators (even and odd vertices) so that the
    /// sum is not one long chain of dependent additions.
    e: [[f64; 3]; 2],
    points: Option<(&'a mut [Lanes3], usize)>,
    span: std::ops::Range<usize>,
}

impl PosedSink for ForwardSink<'_, '_> {
    #[inline(always)]
    fn put(&mut self, v: usize, y: [f64; 3]) {
        if let Some(r) = self.residual.as_deref_mut() {
            let (t, w) = (&self.scan[3 * v..3 * v + 3], &self.w[3 * v..3 * v + 3]);
            let d = [y[0] - t[0], y[1] - t[1], y[2] - t[2]];
            r.push3(d);
            let e = &mut self.e[v & 1];
            for i in 0..3 {
                e[i] += w[i] * d[i] * d[i];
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

/// `∂L/∂y_v` of the two data terms: the vertex term's `2ḡ_vertex w r` from the residual
/// `r = y − t` kept by forward, then the normal term's from its surface gradient `dp`.
struct DataGrad<'a> {
    /// `2ḡ_vertex`, or `None` without the vertex term.
    vertex: Option<f64>,
    residual: &'a [f64],
    w: &'a [f64],
    /// The normal term's `∂L/∂p` of the group and this column's lane.
    normal: Option<(&'a [Lanes3], usize)>,
    span: std::ops::Range<usize>,
}

impl PosedGrad for DataGrad<'_> {
    const NEEDS_POINT: bool = false;
    #[inline(always)]
    fn grad(&mut self, v: usize, _: [f64; 3]) -> [f64; 3] {
        let mut g = [0.0; 3];
        if let Some(k) = self.vertex {
            let (w, r) = (&self.w[3 * v..3 * v + 3], &self.residual[3 * v..3 * v + 3]);
            g = [k * w[0] * r[0], k * w[1] * r[1], k * w[2] * r[2]];
        }
        if let Some((dp, lane)) = self.normal
            && self.span.contains(&v)
        {
            let d = &dp[v - self.span.start];
            g = [g[0] + d[0][lane], g[1] + d[1][lane], g[2] + d[2][lane]];
        }
        g
    }
}

/// One column's skinning backward inside a group, `(lane, ∂L/∂y, dt) -> ∂L/∂τ`, with
/// `∂L/∂x` going where the caller chose.
type ColumnBackward<'a> = dyn FnMut(usize, &mut DataGrad<'_>, &mut [f64]) -> [f64; 3] + 'a;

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

/// The data terms on the posed meshes together with the skinning that makes them:
/// `[Σ_r w_r (y_r − t_r)², Σ_v ‖n_v(y) − n̄_v‖²]` (`[2, 1]`, each summed over columns)
/// for `y = skin(frames, rest) + τ`, with `frames: [12J, N]`, `rest: [3V, N]`,
/// `translation: [3, N]` and the targets of [`PosedTargets`].
///
/// The value equals [`weighted_misfit`] and [`normal_misfit`] of
/// [`Graph::skin_translate`] (up to the order of the vertex term's sum), but the posed
/// points are not stored: forward keeps the residual `r = y − t` (`[3V, N]`) and the
/// surface's points, interleaved per group of [`LANES`] columns for the normal term, and
/// backward takes `∂L/∂y_v` inside the skinning backward, vertex by vertex, from `r` and
/// the normal term's surface gradient. Against the three ops apart that saves a `[3V, N]`
/// read in forward and, in backward, the posed points' read and their gradient's write
/// and read.
///
/// # Panics
/// If the shapes disagree with each other or with the targets.
pub fn posed_terms<G: Graph>(
    g: &mut G,
    kernel: &Arc<SkinKernel>,
    frames: &G::Var,
    rest: &G::Var,
    translation: &G::Var,
    targets: &Arc<PosedTargets>,
    which: PosedTerms,
) -> G::Var {
    let (tv, xv, tau) = (g.value(frames), g.value(rest), g.value(translation));
    let (nv, n) = (kernel.weights().nrows(), xv.cols());
    assert_eq!(
        xv.shape(),
        targets.scans.shape(),
        "posed_terms: rest points and scans differ"
    );
    assert_eq!(
        xv.rows(),
        3 * nv,
        "posed_terms: rest points do not fit the skin"
    );
    assert_eq!(
        tv.shape(),
        (12 * kernel.weights().ncols(), n),
        "posed_terms: transforms do not fit the skin"
    );
    assert_eq!(tau.shape(), (3, n), "posed_terms: offsets are not [3, N]");
    let s = &targets.surface;
    let span = s.span.clone();
    let offset = |c: usize| [tau.get(0, c), tau.get(1, c), tau.get(2, c)];
    // Per group: skin each column, pushing its residual and summing its vertex misfit,
    // and writing the surface's points into the group's interleaved array; then the
    // normal term on that array.
    let n_groups = n.div_ceil(LANES);
    let mut state: Vec<PosedGroup> = (0..n_groups).map(|_| PosedGroup::default()).collect();
    let mut misfit = vec![[0.0; LANES]; n_groups];
    let mut normal = vec![0.0; n_groups];
    let items: Vec<_> = state.iter_mut().zip(&mut misfit).zip(&mut normal).collect();
    let residual_rows = if which.vertex { 3 * nv } else { 0 };
    let residual =
        Tensor::from_par_column_groups_push(residual_rows, n, LANES, items, |grp, item, ws| {
            let ((st, misfit), normal) = item;
            if which.normal {
                st.points = vec![lanes::ZERO3; span.len()];
            }
            for (lane, r) in ws.iter_mut().enumerate() {
                let c = grp * LANES + lane;
                let mut sink = ForwardSink {
                    scan: targets.scans.col(c),
                    w: &targets.row_weights,
                    residual: which.vertex.then_some(&mut *r),
                    e: [[0.0; 3]; 2],
                    points: which.normal.then_some((&mut st.points[..], lane)),
                    span: span.clone(),
                };
                kernel.forward(tv.col(c), xv.col(c), offset(c), &mut sink);
                let e = sink.e;
                misfit[lane] = (e[0][0] + e[0][1] + e[0][2]) + (e[1][0] + e[1][1] + e[1][2]);
            }
            if which.normal {
                let (unit, e) = normal_group_forward(s, &st.points, &targets.normals[grp]);
                st.unit = unit;
                *normal = lanes::sum_lanes(e, ws.len());
            }
        });
    // Sums in column order (vertex) and group order (normal), as the separate terms.
    let vertex: f64 = misfit.iter().flatten().take(n).sum();
    let normal: f64 = normal.iter().sum();
    let (kernel, targets) = (Arc::clone(kernel), Arc::clone(targets));
    g.record(
        Tensor::from_vec(2, 1, vec![vertex, normal]),
        &[frames, rest, translation],
        move |v| {
            let (frames, rest, translation) = (v[0], v[1], v[2]);
            Box::new(move |ctx| {
                let gbar = ctx.grad_output();
                let (gv, gn) = (gbar.get(0, 0), gbar.get(1, 0));
                let (tv, xv) = (ctx.value(frames), ctx.value(rest));
                let (nv, nj, n) = (
                    kernel.weights().nrows(),
                    kernel.weights().ncols(),
                    xv.cols(),
                );
                let s = &targets.surface;
                let mut d_t = vec![0.0; 12 * nj * n];
                let mut d_tau = vec![0.0; 3 * n];
                // One group: the normal term's surface gradient, then each column's
                // skinning backward, `∂L/∂x` into `dx(lane, ..)`.
                let group = |grp: usize,
                             dt: &mut [f64],
                             dtau: &mut [f64],
                             dx: &mut ColumnBackward<'_>| {
                    let dp = if which.normal {
                        let st = &state[grp];
                        normal_group_backward(s, &st.points, &st.unit, &targets.normals[grp], gn)
                    } else {
                        Vec::new()
                    };
                    let cols = grp * LANES..(grp * LANES + LANES).min(n);
                    for (lane, c) in cols.enumerate() {
                        let gy = &mut DataGrad {
                            vertex: which.vertex.then_some(2.0 * gv),
                            residual: residual.col(c),
                            w: &targets.row_weights,
                            normal: which.normal.then_some((&dp[..], lane)),
                            span: s.span.clone(),
                        };
                        let dt = &mut dt[12 * nj * lane..12 * nj * (lane + 1)];
                        let sum = dx(lane, gy, dt);
                        dtau[3 * lane..3 * lane + 3].copy_from_slice(&sum);
                    }
                };
                // The offset does not change the gradients: passed as zero.
                let at = |c: usize| (tv.col(c), xv.col(c), [0.0; 3]);
                if ctx.wants(rest) && !ctx.has_grad(rest) {
                    let items = group_blocks(&mut d_t, &mut d_tau, nj);
                    let dx = Tensor::from_par_column_groups_push(
                        3 * nv,
                        n,
                        LANES,
                        items,
                        |grp, (dt, dtau), ws| {
                            group(grp, dt, dtau, &mut |lane, gy, dt| {
                                let (t, x, o) = at(grp * LANES + lane);
                                kernel.backward(t, x, o, gy, dt, &mut ws[lane])
                            });
                        },
                    );
                    ctx.accumulate(rest, dx);
                } else {
                    let wants = ctx.wants(rest);
                    let mut none = Tensor::zeros(0, 0);
                    let dx = if wants {
                        ctx.grad_mut(rest).0
                    } else {
                        &mut none
                    };
                    let items = group_blocks(&mut d_t, &mut d_tau, nj);
                    let mut dx_blocks: Vec<&mut [f64]> = if wants {
                        dx.as_mut_slice().chunks_mut(3 * nv * LANES).collect()
                    } else {
                        (0..items.len()).map(|_| &mut [][..]).collect()
                    };
                    items
                        .into_par_iter()
                        .zip(dx_blocks.par_iter_mut())
                        .enumerate()
                        .for_each(|(grp, ((dt, dtau), dx))| {
                            group(grp, dt, dtau, &mut |lane, gy, dt| {
                                let (t, x, o) = at(grp * LANES + lane);
                                if wants {
                                    let d = &mut dx[3 * nv * lane..3 * nv * (lane + 1)];
                                    kernel.backward(t, x, o, gy, dt, &mut AddRestGrad(d))
                                } else {
                                    kernel.backward(t, x, o, gy, dt, &mut NoRestGrad)
                                }
                            });
                        });
                }
                if ctx.wants(frames) {
                    ctx.accumulate(frames, Tensor::from_vec(12 * nj, n, d_t));
                }
                if ctx.wants(translation) {
                    ctx.accumulate(translation, Tensor::from_vec(3, n, d_tau));
                }
            })
        },
    )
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
    /// The group's interleaved points, kept for the edge term's backward (empty
    /// without it).
    points: Vec<Lanes3>,
    residuals: Vec<Lanes3>,
    active: Vec<Vec<u32>>,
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
        .map(|grp| {
            let xs = group_cols(xv, grp);
            let lanes_used = xs.len();
            let p = lanes::interleave(&xs, s.span.clone());
            let mut e = [0.0; LANES];
            if which.edge {
                for (&ab, &l0) in s.edges.iter().zip(&s.template_edges_sq) {
                    let q = edge_residual(&p, first, ab, l0).1;
                    e = lanes::add(e, lanes::mul(q, q));
                }
            }
            let edge = lanes::sum_lanes(e, lanes_used);
            let mut e = [0.0; LANES];
            let residuals: Vec<Lanes3> = if which.curvature {
                (0..s.vertices.len())
                    .map(|i| {
                        let y = laplacian_residual(s, &p, first, i, lanes_used);
                        e = lanes::add(e, lanes::dot3(&y, &y));
                        y
                    })
                    .collect()
            } else {
                Vec::new()
            };
            let curvature = lanes::sum_lanes(e, lanes_used);
            let mut e = [0.0; LANES];
            let mut active: Vec<Vec<u32>> = vec![Vec::new(); lanes_used];
            if which.degenerate {
                for (t, (tg, &inv)) in s.triangles.iter().zip(&s.inv_min_area_sq).enumerate() {
                    let [ia, ib, ic] = tg.map(|v| v as usize - first);
                    let a = &p[ia];
                    let n = lanes::cross3(&lanes::sub3(&p[ib], a), &lanes::sub3(&p[ic], a));
                    let r = lanes::map(lanes::dot3(&n, &n), |q| q * inv);
                    // One test for the group; the penalty is rarely active.
                    if r[..lanes_used].iter().any(|&r| r < 1.0) {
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
                points: if which.edge { p } else { Vec::new() },
                residuals,
                active,
            }
        })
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
                        for (l, (d, act)) in outs.iter_mut().zip(&m.active).enumerate() {
                            let c = xv.col(grp * LANES + l);
                            for &t in act {
                                let (tg, inv) =
                                    (&s.triangles[t as usize], s.inv_min_area_sq[t as usize]);
                                let [a, b, cc] = corners(c, tg);
                                let (u, w) = (sub(b, a), sub(cc, a));
                                let n = cross(u, w);
                                let dp = shrink_penalty(dot(n, n) * inv).1;
                                let gn = scale3(n, g_deg * dp * inv * 2.0);
                                add_cross_backward(d, tg, u, w, gn);
                            }
                        }
                    }
                });
        })
    })
}

with_avx2_build! {
    /// One group's gradient of the edge (`ge = ∂L/∂edge`) and curvature (`gc`) terms at
    /// the interleaved points of `s.span` ([`mesh_group_backward_body`]).
    fn mesh_group_backward, mesh_group_backward_avx2(
        s: &SurfaceIndex,
        m: &MeshGroup,
        ge: f64,
        gc: f64
    ) -> Vec<Lanes3> = mesh_group_backward_body
}

/// The body of [`mesh_group_backward`].
#[inline(always)]
fn mesh_group_backward_body(s: &SurfaceIndex, m: &MeshGroup, ge: f64, gc: f64) -> Vec<Lanes3> {
    let (first, p) = (s.span.start, &m.points);
    let mut dp = vec![lanes::ZERO3; s.span.len()];
    if ge != 0.0 {
        for (&ab, &l0) in s.edges.iter().zip(&s.template_edges_sq) {
            let (e, q) = edge_residual(p, first, ab, l0);
            let g = lanes::scale3(&e, lanes::map(q, |q| 4.0 * ge * q));
            lanes::add_assign3(&mut dp[ab[0] as usize - first], &g);
            lanes::sub_assign3(&mut dp[ab[1] as usize - first], &g);
        }
    }
    if gc != 0.0 {
        // ∂/∂x_u of Σ‖y_v‖² with y_v = Σ_u L_vu x_u − c_v: 2 L_vu y_v.
        for (i, y) in m.residuals.iter().enumerate() {
            let gy = lanes::scale3(y, [2.0 * gc; LANES]);
            let (cols, ws) = s.laplacian.row(i);
            for (&c, &w) in cols.iter().zip(ws) {
                lanes::add_assign3(&mut dp[c - first], &lanes::scale3(&gy, [w; LANES]));
            }
        }
    }
    dp
}

/// Edge `(a, b)`'s difference `x_a − x_b` and `q = ‖x_a − x_b‖² − ℓ²` per lane (`p`: the
/// interleaved points from global vertex `first`).
#[inline(always)]
fn edge_residual(p: &[Lanes3], first: usize, [a, b]: [u32; 2], l0: f64) -> (Lanes3, Lane) {
    let d = lanes::sub3(&p[a as usize - first], &p[b as usize - first]);
    (d, lanes::map(lanes::dot3(&d, &d), |q| q - l0))
}

/// `(L x)_v − (L x̄)_v` for surface vertex `v` per lane; lanes past `used` are zero.
#[inline(always)]
fn laplacian_residual(
    s: &SurfaceIndex,
    p: &[Lanes3],
    first: usize,
    v: usize,
    used: usize,
) -> Lanes3 {
    let (cols, ws) = s.laplacian.row(v);
    let mut y = lanes::weighted_gather(p, cols.iter().zip(ws).map(|(&c, &w)| (c - first, w)));
    for (d, yd) in y.iter_mut().enumerate() {
        let c = s.template_laplacian[3 * v + d];
        for (l, y) in yd.iter_mut().enumerate() {
            *y = if l < used { *y - c } else { 0.0 };
        }
    }
    y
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
        for v in 0..nv {
            match v % 5 {
                0 | 1 => trip.push((v, v % 2, 1.0)),
                2 => trip.extend([(v, 0, 0.3), (v, 2, 0.7)]),
                3 => trip.extend([(v, 0, 0.2), (v, 1, 0.5), (v, 2, 0.3)]),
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

    #[test]
    fn posed_terms_equal_skinning_then_the_two_terms_apart() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, targets) = posed_fixture(&s, &x);
        let kernel = Arc::new(SkinKernel::new(&weights));
        let seed = [0.7, -1.3];
        let all = [(true, true), (true, false), (false, true)];
        // `rest`: a param reached first by this op, a param with an earlier gradient
        // (another term recorded after it), and a constant.
        for ((vertex, normal), rest_kind) in all.into_iter().flat_map(|w| [(w, 0), (w, 1), (w, 2)])
        {
            let which = PosedTerms { vertex, normal };
            let run = |fused: bool| {
                let mut g = Tape::new();
                let (t, tr) = (g.param(frames.clone()), g.param(tau.clone()));
                let xv = if rest_kind == 2 {
                    g.constant(x.clone())
                } else {
                    g.param(x.clone())
                };
                let e = if fused {
                    let e = posed_terms(&mut g, &kernel, &t, &xv, &tr, &targets, which);
                    let (a, b) = (g.rows(&e, 0, 1), g.rows(&e, 1, 1));
                    let (a, b) = (g.scale(&a, seed[0]), g.scale(&b, seed[1]));
                    g.add(&a, &b)
                } else {
                    let y = g.skin_translate(&t, &xv, &weights, &tr);
                    let a = weighted_misfit(&mut g, &y, &targets.scans, &targets.row_weights);
                    let b = normal_misfit(&mut g, &s, &y, &scan_normals(&targets, x.cols()));
                    let a = g.scale(&a, if vertex { seed[0] } else { 0.0 });
                    let b = g.scale(&b, if normal { seed[1] } else { 0.0 });
                    g.add(&a, &b)
                };
                let e = if rest_kind == 1 {
                    let q = g.sum_squares(&xv);
                    g.add(&e, &q)
                } else {
                    e
                };
                let value = g.value(&e).item();
                let grads = g.backward(e);
                let get = |v: Var| grads.wrt(v).cloned();
                (value, [get(t), get(xv), get(tr)])
            };
            let ((vf, gf), (vc, gc)) = (run(true), run(false));
            let case = format!("vertex {vertex}, normal {normal}, rest {rest_kind}");
            assert!(vc.abs() > 1e-3, "{case}: the terms must be active");
            assert!((vf - vc).abs() <= 1e-12 * vc.abs(), "{case}: {vf} vs {vc}");
            for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
                assert_eq!(a.is_some(), b.is_some(), "{case}: input {i}");
                let (Some(a), Some(b)) = (a, b) else { continue };
                let scale = b.max_abs().max(1e-12);
                for (p, q) in a.as_slice().iter().zip(b.as_slice()) {
                    assert!(
                        (p - q).abs() <= 1e-11 * scale,
                        "{case}: input {i}: {p} vs {q}"
                    );
                }
            }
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
    fn posed_terms_pass_finite_differences() {
        let (s, _, x) = fixture();
        let (weights, frames, tau, targets) = posed_fixture(&s, &x);
        let kernel = Arc::new(SkinKernel::new(&weights));
        let which = PosedTerms {
            vertex: true,
            normal: true,
        };
        let cfg = GradCheck {
            rtol: 1e-5,
            ..GradCheck::default()
        };
        check_gradients_with(
            |g, v| posed_terms(g, &kernel, &v[0], &v[1], &v[2], &targets, which),
            &[frames, x, tau],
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
        assert_eq!(dp, mesh_group_backward_body(&s, &m, 0.3, -1.1));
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
