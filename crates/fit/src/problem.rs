//! The lifted training problem: constants built once from the base model and the scans,
//! the parameters `Φ, α, β, γ, τ`, the forward pass `F(θ, Φ)` written on the autodiff
//! [`Graph`], and the loss `Σ_k ℓ(V^k, F(θ^k, Φ))` over all scans at once (one column per
//! scan).
//!
//! Forward, per scan column: `S = V̄0 + Φα` (identity mesh), joints `t = J S`,
//! `X = S + Ψβ`, rotations `R_j = Rx·Ry·Rz(γ_j)`, chain `G_j = G_parent ∘ (R_j about t_j)`,
//! `V = Σ_i w_vi G_i X_v + τ` with the static base frame as influence 0. The loss forms
//! the joints as `J V̄0 + (J Φ) α`, the same values from the basis's `K` columns rather
//! than the meshes' `N`.
//!
//! Loss terms (each multiplied by its weight in [`crate::Weights`]):
//! - vertex: `100·Σ‖V − V^k‖² / (N·V)` (mm², on the data vertices);
//! - normal: `Σ‖n(V) − n(V^k)‖² / (N·V_s)` with `n` the area-weighted unit vertex normal
//!   over the fan triangles of the surface region's faces;
//! - barriers: `Σ (−β)₊⁴ + (β−1)₊⁴` and `Σ (lo−γ)₊⁴ + (γ−hi)₊⁴`, per scan;
//! - `Σα² / (N·K)` and `100·Σφ² / (V·K)`;
//! - smoothness `100·Σ‖L φ_k‖² / (V·K)`, `L` the uniform Laplacian;
//! - edge length `10⁴·Σ(‖e(S)‖² − ‖e(V̄0)‖²)² / (N·E)` on the surface edges;
//! - curvature `100·Σ‖L_s S − L_s V̄0‖² / (N·V_s)`;
//! - degenerate faces `Σ (1 − ‖c(S)‖² / (0.01‖c(V̄0)‖²))₊² / (N·T)`, `c` a fan triangle's
//!   doubled vector area: zero unless a triangle shrinks below 10% of its template area.
//!
//! The surface region (normals and mesh quality) is the config's `surface_region`
//! (`face` by default: 9,409 of ICT's 26,719 vertices): it is what is seen. The vertex,
//! normal and mesh-quality terms are fused ops ([`crate::surface_terms`]): one pass per
//! scan column each, with no `[3V, N]` temporaries on the tape. Skinning and the two data
//! terms are one op ([`surface_terms::posed_loss`]), so the loss never stores the posed
//! meshes whole; [`forward`] still gives them. The data terms, the mesh terms and the
//! basis penalties each enter the loss as one op's weighted sum, whose gradient is
//! computed in the same pass as its value (its adjoint is its weight); the terms' own
//! values are reported from that op's parts.

use std::sync::Arc;

use crate::surface_terms::{self, PosedTargets, SurfaceIndex};
use crate::{FitError, Products, Weights};
use facefit_autodiff::ops::dense::PendingAffine;
use facefit_autodiff::ops::rigid::SkinKernel;
use facefit_autodiff::{BlockRows, Graph, SparseMatrix, Tensor};
use facefit_model::FaceModel;
use facefit_model::skeleton::{JOINT_PARENTS, N_INFLUENCES, N_JOINTS};
use rayon::prelude::*;

/// Number of pose angles per scan, `3J`.
pub const N_POSE: usize = 3 * N_JOINTS;

/// The per-scan parameters and the basis, as dense tensors (columns = scans).
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// `Φ`, `[3V, K]` (cm per unit coefficient).
    pub basis: Tensor,
    /// `α`, `[K, N]`.
    pub identity: Tensor,
    /// `β`, `[E, N]`.
    pub expression: Tensor,
    /// `γ`, `[3J, N]` Euler angles (radians), row `3j + axis`.
    pub pose: Tensor,
    /// `τ`, `[3, N]` (cm).
    pub translation: Tensor,
}

impl Params {
    /// The tensors in group order `[Φ, α, β, γ, τ]`.
    pub fn groups(&self) -> [&Tensor; 5] {
        [
            &self.basis,
            &self.identity,
            &self.expression,
            &self.pose,
            &self.translation,
        ]
    }
    /// Mutable tensors in group order.
    pub fn groups_mut(&mut self) -> [&mut Tensor; 5] {
        [
            &mut self.basis,
            &mut self.identity,
            &mut self.expression,
            &mut self.pose,
            &mut self.translation,
        ]
    }
    /// Number of scans `N`.
    pub fn n_scans(&self) -> usize {
        self.identity.cols()
    }
}

/// Group names, in the order of [`Params::groups`].
pub const GROUP_NAMES: [&str; 5] = ["basis", "identity", "expression", "pose", "translation"];

/// Everything constant during training.
#[derive(Clone, Debug)]
pub struct Problem {
    /// The base model (template, expressions, rig).
    pub model: FaceModel,
    /// `V̄0`, `[3V, 1]`.
    pub template: Tensor,
    /// `Ψ`, `[3V, E]`.
    pub expression_basis: Tensor,
    /// The rows of `Ψ` that hold non-zeros, as sorted ranges (gaps of zero rows shorter
    /// than [`MIN_ZERO_GAP`] are kept inside): `Ψβ` skips the rest (ICT's eyeballs and
    /// most of its teeth, a fifth of the rows).
    pub expression_rows: Arc<[std::ops::Range<usize>]>,
    /// `Ψ` by blocks of rows, each with the expressions that move it by more than the
    /// floor ([`Problem::set_expression_floor`]; zero unless set, which keeps every
    /// non-zero): the training loss's `f64` product `Ψβ` and its gradient run on these.
    pub expression_blocks: Arc<BlockRows>,
    /// Joint regressor `J`, `[J, V]`.
    pub regressor: SparseMatrix,
    /// Skin weights `[V, 5]` over `[base, neck, jaw, eye_l, eye_r]`.
    pub skin: SparseMatrix,
    /// Uniform Laplacian of the whole mesh, `[V, V]`.
    pub laplacian: SparseMatrix,
    /// The scans `V^k`, `[3V, N]` (cm).
    pub scans: Tensor,
    /// Per-row weight of the vertex term (1 on data vertices, 0 elsewhere), `[3V]`.
    pub data_rows: Arc<[f64]>,
    /// Number of data vertices.
    pub n_data_vertices: usize,
    /// Normal and mesh-quality region (connectivity and template constants).
    pub surface: Arc<SurfaceIndex>,
    /// Unit vertex normals of the scans on the surface, `[3V_s, N]`.
    pub scan_normals: Tensor,
    /// Skinning by [`Problem::skin`], its spans found once.
    pub skin_kernel: Arc<SkinKernel>,
    /// The scans, row weights and scan normals as the fused data terms take them
    /// ([`surface_terms::posed_loss`]).
    pub posed_targets: Arc<PosedTargets>,
    /// Arithmetic of the dense products in [`forward`] (`f64` unless set).
    pub products: Products,
}

/// Shortest run of zero rows of `Ψ` that the expression product skips (shorter runs are
/// not worth a separate product).
pub const MIN_ZERO_GAP: usize = 192;

/// The rows of `m` with a non-zero entry, as sorted disjoint ranges, with zero gaps
/// shorter than `min_gap` merged into their neighbours.
pub fn nonzero_row_ranges(m: &Tensor, min_gap: usize) -> Vec<std::ops::Range<usize>> {
    let nonzero: Vec<bool> = (0..m.rows())
        .into_par_iter()
        .map(|i| (0..m.cols()).any(|j| m.get(i, j) != 0.0))
        .collect();
    let mut ranges: Vec<std::ops::Range<usize>> = Vec::new();
    for (i, _) in nonzero.iter().enumerate().filter(|(_, nz)| **nz) {
        match ranges.last_mut() {
            Some(r) if i - r.end < min_gap => r.end = i + 1,
            _ => ranges.push(i..i + 1),
        }
    }
    ranges
}

/// The base frame's transform `[R | t] = [I | 0]`, per scan.
fn base_frame(n: usize) -> Tensor {
    let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    Tensor::from_fn(12, n, |r, _| id[r])
}

/// Whether `model` has a region `name` (an error listing the regions it has, if not): what
/// [`Problem::new`] requires of its data and surface regions, for a caller to check first.
pub fn check_region(model: &FaceModel, name: &str) -> Result<(), FitError> {
    region_range(model, name).map(|_| ())
}

fn region_range(model: &FaceModel, name: &str) -> Result<std::ops::RangeInclusive<u32>, FitError> {
    model
        .regions
        .iter()
        .find(|r| r.name == name)
        .map(|r| r.first..=r.last)
        .ok_or_else(|| {
            FitError::Input(format!(
                "region {name:?} is not in the model (it has {:?})",
                model.regions.iter().map(|r| &r.name).collect::<Vec<_>>()
            ))
        })
}

impl Problem {
    /// Builds the constants. `scans` are `[N]` meshes of `[V]` points in the model's
    /// topology; `data_region` restricts the vertex term (None = every vertex);
    /// `surface_region` names the region of the normal and mesh-quality terms.
    pub fn new(
        model: &FaceModel,
        scans: &[Vec<[f64; 3]>],
        data_region: Option<&str>,
        surface_region: &str,
    ) -> Result<Self, FitError> {
        let nv = model.n_vertices();
        let n = scans.len();
        if n == 0 {
            return Err(FitError::Input("no scans".into()));
        }
        if let Some(i) = scans.iter().position(|s| s.len() != nv) {
            return Err(FitError::Input(format!(
                "scan {i} has {} vertices, the model has {nv}",
                scans[i].len()
            )));
        }
        let template = Tensor::from_vec(
            3 * nv,
            1,
            model.template.iter().flatten().copied().collect(),
        );
        let expression_basis = Tensor::from_mat(model.expression_basis.as_ref());
        let expression_rows = nonzero_row_ranges(&expression_basis, MIN_ZERO_GAP).into();
        let mut trip = Vec::new();
        for (j, row) in model.skeleton.regressor.iter().enumerate() {
            let mut r: Vec<(usize, usize, f64)> =
                row.iter().map(|&(v, w)| (j, v as usize, w)).collect();
            r.sort_by_key(|t| t.1);
            trip.extend(r);
        }
        let regressor = SparseMatrix::from_triplets(N_JOINTS, nv, &trip)
            .map_err(|e| FitError::Input(e.to_string()))?;
        let mut trip = Vec::new();
        for (v, w) in model.skin_weights.iter().enumerate() {
            for (i, &x) in w.iter().enumerate() {
                if x != 0.0 {
                    trip.push((v, i, x));
                }
            }
        }
        let skin = SparseMatrix::from_triplets(nv, N_INFLUENCES, &trip)
            .map_err(|e| FitError::Input(e.to_string()))?;
        let laplacian =
            SparseMatrix::from_faer(facefit_mesh::uniform_laplacian(nv, &model.topology).as_ref());
        let scans_t = Tensor::from_fn(3 * nv, n, |r, c| scans[c][r / 3][r % 3]);
        let (data_rows, n_data_vertices) = match data_region {
            None => (vec![1.0; 3 * nv], nv),
            Some(name) => {
                let range = region_range(model, name)?;
                let rows: Vec<f64> = (0..3 * nv)
                    .map(|r| f64::from(range.contains(&((r / 3) as u32))))
                    .collect();
                let count = range.count();
                (rows, count)
            }
        };
        let data_rows: Arc<[f64]> = data_rows.into();
        let surface = Arc::new(SurfaceIndex::new(
            &model.template,
            &region_faces(model, surface_region)?,
        ));
        let skin_kernel = Arc::new(SkinKernel::new(&skin));
        let mut problem = Problem {
            model: model.clone(),
            template,
            expression_blocks: Arc::new(BlockRows::new(&expression_basis, 0.0)),
            expression_basis,
            expression_rows,
            regressor,
            skin,
            laplacian,
            scans: scans_t,
            data_rows,
            n_data_vertices,
            surface: Arc::clone(&surface),
            scan_normals: Tensor::zeros(0, 0),
            skin_kernel,
            posed_targets: Arc::new(PosedTargets {
                scans: Tensor::zeros(0, 0),
                row_weights: Vec::new().into(),
                unit_weights: true,
                surface: Arc::clone(&surface),
                normals: Vec::new(),
            }),
            products: Products::F64,
        };
        let ns = problem.surface.vertices.len();
        let normals: Vec<f64> = (0..n)
            .into_par_iter()
            .flat_map_iter(|j| problem.surface.unit_normals(problem.scans.col(j)))
            .collect();
        problem.scan_normals = Tensor::from_vec(3 * ns, n, normals);
        problem.posed_targets = Arc::new(PosedTargets::new(
            &problem.scans,
            &problem.data_rows,
            &problem.surface,
            &problem.scan_normals,
        ));
        Ok(problem)
    }

    /// Cuts `Ψ`'s blocks for the training loss's `f64` expression product with `floor`
    /// (cm, `≥ 0`): in each block of 256 rows an expression whose entries there are all
    /// at most `floor` in magnitude is left out of `Ψβ` and its gradient
    /// ([`BlockRows`]), so no entry of `Ψ` moves by more than `floor`. Zero keeps every
    /// non-zero entry (exact).
    ///
    /// # Panics
    /// If `floor` is negative or not finite (the recipe's validation rejects both).
    pub fn set_expression_floor(&mut self, floor: f64) {
        if floor != self.expression_blocks.floor() {
            self.expression_blocks = Arc::new(BlockRows::new(&self.expression_basis, floor));
        }
    }

    /// Number of vertices `V`.
    pub fn n_vertices(&self) -> usize {
        self.template.rows() / 3
    }

    /// Number of scans `N`.
    pub fn n_scans(&self) -> usize {
        self.scans.cols()
    }
}

/// The faces of the surface region `name` (global vertex indices).
fn region_faces<'m>(model: &'m FaceModel, name: &str) -> Result<Vec<&'m [u32]>, FitError> {
    let range = region_range(model, name)?;
    Ok(model
        .topology
        .faces()
        .filter(|f| f.iter().all(|v| range.contains(v)))
        .collect())
}

/// Graph handles of the five parameter groups.
#[derive(Clone, Debug)]
pub struct Vars<V> {
    /// `Φ`.
    pub basis: V,
    /// `α`.
    pub identity: V,
    /// `β`.
    pub expression: V,
    /// `γ`.
    pub pose: V,
    /// `τ`.
    pub translation: V,
}

/// Which groups carry gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Basis {
    /// `Φ` is learned (training).
    Learned,
    /// `Φ` is fixed (per-scan fitting).
    Frozen,
}

impl<V> Vars<V> {
    /// The handles in group order `[Φ, α, β, γ, τ]` (as [`Params::groups`]).
    pub fn groups(&self) -> [&V; 5] {
        [
            &self.basis,
            &self.identity,
            &self.expression,
            &self.pose,
            &self.translation,
        ]
    }
}

impl<V: Clone> Vars<V> {
    /// Puts the parameters on a graph; `Φ` is a constant when `basis` is
    /// [`Basis::Frozen`].
    pub fn on<G: Graph<Var = V>>(g: &mut G, p: &Params, basis: Basis) -> Self {
        Vars {
            basis: match basis {
                Basis::Learned => g.param(p.basis.clone()),
                Basis::Frozen => g.constant(p.basis.clone()),
            },
            identity: g.param(p.identity.clone()),
            expression: g.param(p.expression.clone()),
            pose: g.param(p.pose.clone()),
            translation: g.param(p.translation.clone()),
        }
    }
}

/// Outputs of the forward pass.
pub struct Forward<V> {
    /// Identity meshes `S = V̄0 + Φα`, `[3V, N]`.
    pub identity: V,
    /// Posed meshes `F(θ, Φ)`, `[3V, N]`.
    pub posed: V,
}

/// The identity meshes `S = V̄0 + Φα`, `[3V, N]`.
pub fn identity_meshes<G: Graph>(g: &mut G, p: &Problem, v: &Vars<G::Var>) -> G::Var {
    let template = g.constant(p.template.clone());
    affine(g, p, &v.basis, &v.identity, &template)
}

/// `D + A·B` in the problem's arithmetic ([`Problem::products`]).
fn affine<G: Graph>(g: &mut G, p: &Problem, a: &G::Var, b: &G::Var, d: &G::Var) -> G::Var {
    match p.products {
        Products::F64 => g.matmul_add(a, b, d),
        Products::F32 => g.matmul_add_f32(a, b, d),
    }
}

/// The posed meshes from the identity meshes `S`: joints `t = J S`, `X = S + Ψβ`, the
/// rotation chain and skinning with the translation.
pub fn pose<G: Graph>(g: &mut G, p: &Problem, v: &Vars<G::Var>, identity: &G::Var) -> G::Var {
    let joints = g.sparse_matmul_vec3(&p.regressor, identity);
    let (rest, frames) = rest_and_frames(g, p, v, identity, &joints, None);
    g.skin_translate(&frames, &rest, &p.skin, &v.translation)
}

/// What skinning takes, from the identity meshes `S` and their joints `t = J S`
/// (`[3J, N]`): the rest points `X = S + Ψβ` (`[3V, N]`) and the frames
/// `[base, chain(γ, t)]` (`[12(J + 1), N]`). `X` is recorded from `pending` when the
/// caller computed it with `S` ([`identity_and_rest`]).
fn rest_and_frames<G: Graph>(
    g: &mut G,
    p: &Problem,
    v: &Vars<G::Var>,
    identity: &G::Var,
    joints: &G::Var,
    pending: Option<PendingAffine<G::Var>>,
) -> (G::Var, G::Var) {
    let n = g.shape(&v.identity).1;
    let rest = match (pending, p.products) {
        (Some(x), _) => g.record_pending(x),
        (None, Products::F64) => {
            let psi = g.constant(p.expression_basis.clone());
            g.matmul_add_rows(&psi, &v.expression, identity, &p.expression_rows)
        }
        (None, Products::F32) => {
            let psi = g.constant(p.expression_basis.clone());
            g.matmul_add_rows_f32(&psi, &v.expression, identity, &p.expression_rows)
        }
    };
    let rot = g.euler_to_rotation(&v.pose);
    let chain = g.rigid_chain(&rot, joints, &JOINT_PARENTS);
    let base = g.constant(base_frame(n));
    let frames = g.concat_rows(&[&base, &chain]);
    (rest, frames)
}

/// The joints of the identity meshes, `t = J S = J V̄0 + (J Φ) α` (`[3J, N]`), from the
/// basis rather than from `S`: the regressor's vertices (2,057 of ICT's) are then read,
/// and in backward written, in the `K` columns of `Φ` instead of the `N` columns of `S`.
fn joints_of_basis<G: Graph>(g: &mut G, p: &Problem, v: &Vars<G::Var>) -> G::Var {
    let template = g.constant(p.template.clone());
    let rest = g.sparse_matmul_vec3(&p.regressor, &template);
    let basis = g.sparse_matmul_vec3(&p.regressor, &v.basis);
    g.matmul_add(&basis, &v.identity, &rest)
}

/// The identity meshes `S` (recorded) and the rest points `X = S + Ψβ`, computed in the
/// same pass over row blocks and left pending, to be recorded after the terms on `S`
/// ([`Graph::matmul_add_pair`], [`Graph::matmul_add_pair_f32`]).
fn identity_and_rest<G: Graph>(
    g: &mut G,
    p: &Problem,
    v: &Vars<G::Var>,
) -> (G::Var, PendingAffine<G::Var>) {
    let template = g.constant(p.template.clone());
    let psi = g.constant(p.expression_basis.clone());
    let (s, x) = ([&v.basis, &v.identity, &template], [&psi, &v.expression]);
    match p.products {
        Products::F64 => g.matmul_add_pair_blocks(s, &p.expression_blocks, &v.expression),
        Products::F32 => g.matmul_add_pair_f32(s, x, &p.expression_rows),
    }
}

/// The forward pass `F(θ, Φ)` for every scan column.
pub fn forward<G: Graph>(g: &mut G, p: &Problem, v: &Vars<G::Var>) -> Forward<G::Var> {
    let identity = identity_meshes(g, p, v);
    let posed = pose(g, p, v, &identity);
    Forward { identity, posed }
}

/// The loss: its total and each weighted term's graph value, named.
pub struct Loss<V> {
    /// Weighted sum of the terms, `[1, 1]`.
    pub total: V,
    /// `(name, weighted term)`. Terms that one op weighs and sums (the data terms, the
    /// mesh terms, the basis penalties) are constants here, that op's parts: their
    /// gradient flows through `total` only.
    pub terms: Vec<(&'static str, V)>,
    /// The identity meshes `S = V̄0 + Φα`, `[3V, N]` (the posed meshes are not kept:
    /// see [`surface_terms::posed_loss`]).
    pub identity: V,
}

/// The loss terms in the order they are reported and summed.
pub const TERM_ORDER: [&str; 10] = [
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
];

/// The loss's terms as they are recorded: each weighted term by name, and the ops that
/// weigh and sum several terms themselves (their terms' names and their sum).
struct Terms<V> {
    named: Vec<(&'static str, V)>,
    joint: Vec<(&'static [&'static str], Option<V>)>,
}

impl<V> Default for Terms<V> {
    fn default() -> Self {
        Self {
            named: Vec::new(),
            joint: Vec::new(),
        }
    }
}

impl<V> Terms<V> {
    /// Term `name` as `scale·x` (nothing if `scale` is zero).
    fn push<G: Graph<Var = V>>(&mut self, g: &mut G, name: &'static str, x: V, scale: f64) {
        if scale != 0.0 {
            let y = g.scale(&x, scale);
            self.named.push((name, y));
        }
    }

    /// An op's weighted sum `sum` of the terms `names`: their `parts` are reported by
    /// name (weighted by `scales`, as constants), and the sum enters the total once.
    fn push_joint<G: Graph<Var = V>>(
        &mut self,
        g: &mut G,
        names: &'static [&'static str],
        parts: &[f64],
        scales: &[f64],
        sum: V,
    ) {
        for ((name, part), scale) in names.iter().zip(parts).zip(scales) {
            let x = g.constant(Tensor::scalar(*part));
            self.push(g, name, x, *scale);
        }
        self.joint.push((names, Some(sum)));
    }
}

/// Builds every term of the loss on `g` (see the module docs for the formulas).
pub fn loss<G: Graph>(
    g: &mut G,
    p: &Problem,
    v: &Vars<G::Var>,
    w: &Weights,
    basis: Basis,
) -> Loss<G::Var> {
    let n = p.n_scans() as f64;
    let nv = p.n_vertices() as f64;
    let k = g.shape(&v.basis).1.max(1) as f64;
    let s = &p.surface;
    let ns = s.vertices.len() as f64;
    let mut t = Terms::default();
    // The terms on the identity meshes are recorded before the pose, so that backward
    // reaches them after `X = S + Ψβ`: `∂L/∂S` then starts as `∂L/∂X` itself (no zeroed
    // `[3V, N]` buffer, no extra pass adding the two) and these terms add into it.
    let (identity, rest) = identity_and_rest(g, p, v);
    let scales = [
        w.edge_length * 1e4 / (n * s.edges.len().max(1) as f64),
        w.curvature * 100.0 / (n * ns),
        w.degenerate / (n * s.triangles.len().max(1) as f64),
    ];
    if scales.iter().any(|s| *s != 0.0) {
        // The three in one pass over the interleaved points, their weighted sum; the
        // edge and curvature gradient is computed in the same pass.
        let (mesh, parts) = surface_terms::mesh_loss(g, s, &identity, scales);
        let names = &["edge_length", "curvature", "degenerate"];
        t.push_joint(g, names, &parts, &scales, mesh);
    }
    let joints = joints_of_basis(g, p, v);
    let (rest, frames) = rest_and_frames(g, p, v, &identity, &joints, Some(rest));
    let scales = [
        w.vertex * 100.0 / (n * p.n_data_vertices as f64),
        w.normal / (n * ns),
    ];
    if scales.iter().any(|s| *s != 0.0) {
        // Skinning and the two data terms in one op, their weighted sum: the posed
        // meshes are not kept, and the op computes its gradient in the same pass. The
        // two terms are reported from its parts.
        let (kernel, targets) = (&p.skin_kernel, &p.posed_targets);
        let (e, parts) =
            surface_terms::posed_loss(g, kernel, &frames, &rest, &v.translation, targets, scales);
        t.push_joint(g, &["vertex", "normal"], &parts, &scales, e);
    }
    if w.expression_barrier != 0.0 {
        let b = g.barrier4(&v.expression, 0.0, 1.0);
        let e = g.sum(&b);
        t.push(g, "expression_barrier", e, w.expression_barrier / n);
    }
    if w.pose_barrier != 0.0 {
        let mut parts = Vec::new();
        for j in 0..N_JOINTS {
            for a in 0..3 {
                let [lo, hi] = p.model.skeleton.limits[j][a];
                let row = g.rows(&v.pose, 3 * j + a, 1);
                let b = g.barrier4(&row, lo, hi);
                parts.push(g.sum(&b));
            }
        }
        let mut e = parts[0].clone();
        for x in &parts[1..] {
            e = g.add(&e, x);
        }
        t.push(g, "pose_barrier", e, w.pose_barrier / n);
    }
    if w.identity_l2 != 0.0 {
        let e = g.sum_squares(&v.identity);
        t.push(g, "identity_l2", e, w.identity_l2 / (n * k));
    }
    if basis == Basis::Learned {
        let (l2, smooth) = (
            w.basis_l2 * 100.0 / (nv * k),
            w.smoothness * 100.0 / (nv * k),
        );
        if l2 != 0.0 && smooth != 0.0 {
            // Both penalties on Φ in one op, their weighted sum, with the gradient
            // computed in the same pass over Φ. Recorded last, its backward is the first
            // to reach Φ and hands over `∂L/∂Φ` fresh; the basis product then adds into
            // it.
            let (e, parts) = g.sparse_energy_and_l2_loss(&p.laplacian, &v.basis, [smooth, l2]);
            t.push_joint(g, &["smoothness", "basis_l2"], &parts, &[smooth, l2], e);
        } else if l2 != 0.0 {
            let e = g.sum_squares(&v.basis);
            t.push(g, "basis_l2", e, l2);
        } else if smooth != 0.0 {
            let e = g.sparse_sum_squares_vec3(&p.laplacian, &v.basis, None);
            t.push(g, "smoothness", e, smooth);
        }
    }
    // Report and sum the terms in their fixed order, whatever order they were recorded in.
    let mut terms: Vec<(&'static str, G::Var)> = TERM_ORDER
        .iter()
        .filter_map(|name| t.named.iter().find(|(n, _)| n == name).cloned())
        .collect();
    if terms.is_empty() {
        let z = g.constant(Tensor::scalar(0.0));
        terms.push(("none", z));
    }
    // Terms that one op weighs and sums enter the total once, as that op's output,
    // where the first of them is.
    let mut summands = Vec::with_capacity(terms.len());
    for (name, x) in &terms {
        match t.joint.iter_mut().find(|(names, _)| names.contains(name)) {
            Some((_, sum)) => summands.extend(sum.take()),
            None => summands.push(x.clone()),
        }
    }
    let mut total = summands[0].clone();
    for x in &summands[1..] {
        total = g.add(&total, x);
    }
    Loss {
        total,
        terms,
        identity,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nonzero_row_ranges_merge_short_gaps_only() {
        // Non-zero rows: 0–2, 5, 20–21 (one entry each), in a [25, 2] matrix.
        let nz = [0, 1, 2, 5, 20, 21];
        let m = Tensor::from_fn(25, 2, |i, j| {
            if nz.contains(&i) && j == i % 2 {
                1.0
            } else {
                0.0
            }
        });
        assert_eq!(nonzero_row_ranges(&m, 1), vec![0..3, 5..6, 20..22]);
        assert_eq!(nonzero_row_ranges(&m, 3), vec![0..6, 20..22]);
        assert_eq!(nonzero_row_ranges(&m, 100), vec![0..22]);
        assert!(nonzero_row_ranges(&Tensor::zeros(4, 3), 1).is_empty());
    }
}
