//! FOMP (view and modality weights for omnidirectional multisensory place recognition, Eq. 4 of
//! the FOMP paper): learn how much each view of an omnidirectional image and each sensor modality
//! contributes to recognising the places, from a least-squares fit with two structured penalties,
//!
//!   min_W  J(W) = ||X^T W - Y||_F^2 + lambda1 ||W||_C + lambda2 ||W||_M.
//!
//! X (p x n) holds the n training samples as columns and Y (n x c) is the one-hot class
//! indicator. Scaling: the lambdas multiply the penalties exactly as written (there is no 0.5 in
//! front of the data term), as in [`super::sral`].
//!
//! Feature layout ([`FompLayout`]): modality-major. There are m modalities, each observed in the
//! same number `a` of views; modality j has length d_j per view, so p = a * sum_j d_j. Modality j
//! occupies one contiguous row block, inside which its views follow one another, so the block of
//! (modality j, view i) is a contiguous row range of length d_j. The caller has already rotated
//! (circularly shifted) the samples so that their views align (the paper's R); the solver only
//! sees aligned samples.
//!
//! The penalties (this module's reading of the paper):
//! - M-norm: ||W||_M = sum_j ||W^j||_F over the row block of modality j (all its views and all c
//!   columns). The paper writes it per class column (sum over classes and modalities of the l2
//!   norm of a column block); like [`super::sral`] we share it across the classes, which keeps one
//!   reweighted linear system per step instead of one per class, and makes a modality's weight a
//!   property of the modality rather than of a class.
//! - Cone norm ||W||_C = sum_v w(v) over the nodes of a cone ([`FompCone`]) over the circle of
//!   views. The leaves (level 0) are the a views, a view's rows being the union over the
//!   modalities of that view's blocks. Level l (1 <= l < L, while 2^l < a) has one node of 2^l
//!   consecutive views starting at every view, wrapping around the circle, whose children are
//!   its two halves on level l - 1; the root (level L) covers all views and has every node of
//!   level L - 1 as a child. The normalised height of a node is h_v = level / L. A leaf weighs
//!   w(v) = sum_r ||w^r||_2 over the view's rows (the leaf's "l1", read as row sparsity shared by
//!   the classes, like the l2,1 norm of SRAL). An internal node with children C(v) weighs
//!   w(v) = ((1 - h_v) ||W_v||_F + h_v sum_{u in C(v)} ||W_u||_F) / k_l, with W_v the node's
//!   rows and k_l the number of nodes of level l (2^l below the root, 1 at the root) that cover
//!   each view (for the children's terms, the children's cover: 2^l, and 2^(L-1) at the root).
//!   The division keeps the mass of a level what a tiling of the circle by its nodes would have
//!   (each view covered once per level), so lambda1 keeps the scale of the paper's cone.
//!   The paper's text says that low nodes should promote grouping (an l2 norm over the whole
//!   node) and high nodes sparsity among the grouped views (an l1 sum over the children's norms);
//!   its typeset formula (as converted) puts the two weights the other way round, which would
//!   contradict that text, so we follow the text: at the bottom the node's own Frobenius norm
//!   dominates, at the root (h = 1) only the sum of the children's norms is left.
//!   Why a node at every start rather than a tiling by pairs: a panorama's views form a circle
//!   with no first view, so the penalty must not prefer any of them. With every start, each view
//!   lies in exactly 2^l nodes of level l and the norm is unchanged by a circular shift of the
//!   views. A tiling by consecutive pairs (18 -> 9 -> 5 -> 3 -> 2 -> 1) is not: when a is not a
//!   power of two, the node carried up alone makes the views at the end weigh differently
//!   (measured on one synthetic problem of 18 equal views: views 16 and 17 at about 0.10 against
//!   0.11 to 0.20 when the carried node's term repeats, 3.3 times the others when it is dropped), so
//!   the weights would say more about the view numbering than about the place.
//!
//! Every term of both penalties is thus a nonnegative coefficient times the Frobenius norm of a
//! set of rows. The penalty is represented generically as a list of such weighted row groups
//! ([`RowGroup`], built by [`fomp_row_groups`]; groups with the same rows and penalty are merged
//! by adding their coefficients), and the solvers only see groups:
//! lambda1 ||W||_C + lambda2 ||W||_M = sum_g lambda_g coef_g ||W_g||_F.
//! The groups overlap without nesting (a view cuts across the modality blocks), so unlike SRAL's
//! penalty there is no closed-form proximal map; the independent check
//! ([`super::fomp_reference`]) uses ADMM on a per-group split instead.
//!
//! Solver ([`solve_fomp`]): the paper's Algorithm 1, iteratively reweighted least squares, with
//! the per-group weights of the generic penalty. Start from the (near) minimum-norm least-squares
//! fit (a relative ridge eps * max_k ||x_k||^2), then repeat: D = diag(D_rr) with
//! D_rr = sum_{g containing r} lambda_g coef_g / (2 ||W_g||_F + e), e = eps times the largest
//! group norm (scale-free smoothing that keeps D finite as groups vanish), and
//! W = (X X^T + D)^-1 X Y. When p > n the p x p system is never formed: the step is
//! W = D^-1 X (X^T D^-1 X + I)^-1 Y, one n x n Cholesky factorisation (the linear algebra is that
//! of [`super::sral`]). Stop when J decreases by at most `tol` relative to its value, or after
//! `max_iter` steps. Each step minimises a quadratic majoriser of J, so J does not increase (up to
//! the tiny smoothing). Groups that should vanish decay geometrically towards zero and are not
//! set exactly to zero; W = 0 is returned exactly only when a sufficient zero condition holds at
//! the start (that of SRAL on the row and modality groups alone, see
//! [`super::sral::sral_lambda2_max`]; the cone's other groups only enlarge the subdifferential).
//!
//! Outputs: W, the objective history, the iteration count and whether the stopping rule was met;
//! the view weights w_A(i) = sum_j ||W^{j,i}||_F and the modality weights w_M(j) = ||W^j||_F that
//! the scorer combines as s = sum_i sum_j w_A(i) w_M(j) s^{j,i} (Eq. 5).

use std::collections::HashMap;
use std::ops::Range;

use faer::{Mat, MatRef};
use serde::{Deserialize, Serialize};

use super::sral::{check_params, norm, Factor, Problem, SralError, SralParams, System};

pub use super::fomp_reference::solve_fomp_admm;

/// Errors of the FOMP solvers, of the layout and of the weights.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FompError {
    /// Samples, labels, W or parameters that the validation shared with SRAL refuses (no
    /// samples or classes, mismatched sizes, a label out of range, non-finite values, a bad
    /// lambda or parameter).
    #[error(transparent)]
    Input(SralError),
    /// The layout lists no modality.
    #[error("the layout has no modality")]
    NoModalities,
    /// The layout has zero views, so there is no cone and no view weight.
    #[error("the layout has zero views")]
    NoViews,
    /// A modality of length 0 per view has no rows, so its weight would be meaningless.
    #[error("modality {index} has length 0")]
    EmptyModality { index: usize },
    /// views * sum of the modality lengths overflows.
    #[error("the layout's feature count overflows")]
    LayoutTooLarge,
    /// The layout must partition the p features: views * sum_j d_j = p.
    #[error("the layout covers {sum} features, but the samples have p = {p}")]
    LayoutSum { sum: usize, p: usize },
    /// W is zero (the lambdas are large enough), so the normalised weights 0 / 0 are undefined;
    /// the caller should fall back (e.g. to equal weights).
    #[error("W is zero, so there are no normalised view or modality weights")]
    AllWeightsVanished,
    /// A factorisation or iteration produced non-finite numbers.
    #[error("numerical failure: {0}")]
    Numerical(&'static str),
}

impl From<SralError> for FompError {
    /// The shared validation and linear algebra report SRAL's errors; the modality blocks handed
    /// to them are FOMP's (views * d_j rows each), so a wrong block sum is a wrong layout.
    fn from(error: SralError) -> FompError {
        match error {
            SralError::EmptyModality { index } => FompError::EmptyModality { index },
            SralError::ModalitySum { sum, d } => FompError::LayoutSum { sum, p: d },
            SralError::AllWeightsVanished => FompError::AllWeightsVanished,
            SralError::Numerical(what) => FompError::Numerical(what),
            other => FompError::Input(other),
        }
    }
}

/// Solver parameters.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct FompParams {
    /// Weight of the cone norm ||W||_C (>= 0), on the paper's scaling (see the module doc).
    pub lambda1: f64,
    /// Weight of the modality norm ||W||_M (>= 0), on the paper's scaling.
    pub lambda2: f64,
    /// Algorithm 1: reweighting steps. ADMM reference: ADMM iterations.
    pub max_iter: usize,
    /// Algorithm 1: stop when the objective decreases by at most `tol` relative to its value.
    /// ADMM reference: stop when the primal and dual residuals are at most `tol` relative to the
    /// size of W and of the dual variables.
    pub tol: f64,
    /// Relative smoothing, > 0 and < 1: the reweighting uses 1 / (2 ||W_g|| + eps * largest group
    /// norm), and the start point uses the ridge eps * max_k ||x_k||^2 so that the singular
    /// least-squares system (p > n) has the near minimum-norm solution.
    pub eps: f64,
}

impl Default for FompParams {
    /// lambda1 = 0.1 and lambda2 = 0.05, the paper's starting points: mild penalties for samples
    /// whose (modality, view) blocks are normalised to unit length, where the gradient of the data
    /// term at W = 0 grows with the number of samples per class. tol 1e-8 stops once further steps
    /// change the objective (and so the weights) negligibly; eps 1e-10 smooths without visibly
    /// biasing J.
    fn default() -> Self {
        FompParams {
            lambda1: 0.1,
            lambda2: 0.05,
            max_iter: 200,
            tol: 1e-8,
            eps: 1e-10,
        }
    }
}

impl FompParams {
    /// The same numbers as SRAL parameters, for the shared validation.
    fn as_sral(&self) -> SralParams {
        SralParams {
            lambda1: self.lambda1,
            lambda2: self.lambda2,
            max_iter: self.max_iter,
            tol: self.tol,
            eps: self.eps,
        }
    }
}

pub(super) fn check_fomp_params(params: &FompParams) -> Result<(), FompError> {
    Ok(check_params(&params.as_sral())?)
}

// ---------------------------------------------------------------------------------------------
// Layout, cone and row groups.

/// One node of the cone: a run of consecutive views around the circle and, for internal nodes,
/// its children as indices into the level below.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConeNode {
    /// The views the node covers, taken modulo a: `16..20` of 18 views is 16, 17, 0, 1.
    pub views: Range<usize>,
    /// Indices of the children in the previous level (empty for a leaf).
    pub children: Vec<usize>,
}

/// The cone over `a` views (see the module doc): level 0 holds the a leaves, the last level the
/// root.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FompCone {
    levels: Vec<Vec<ConeNode>>,
}

impl FompCone {
    /// Builds the circular cone bottom-up: level l < L has a node of 2^l consecutive views
    /// starting at every view, whose children are the two halves; the root covers every view and
    /// has every node of the level below as a child. Fails on zero views.
    pub fn new(views: usize) -> Result<FompCone, FompError> {
        if views == 0 {
            return Err(FompError::NoViews);
        }
        let leaves: Vec<ConeNode> = (0..views)
            .map(|i| ConeNode {
                views: i..i + 1,
                children: Vec::new(),
            })
            .collect();
        let mut levels = vec![leaves];
        let mut width = 2;
        while width < views {
            let half = width / 2;
            levels.push(
                (0..views)
                    .map(|start| ConeNode {
                        views: start..start + width,
                        children: vec![start, (start + half) % views],
                    })
                    .collect(),
            );
            width *= 2;
        }
        if views > 1 {
            levels.push(vec![ConeNode {
                views: 0..views,
                children: (0..views).collect(),
            }]);
        }
        Ok(FompCone { levels })
    }

    /// The levels, leaves first.
    pub fn levels(&self) -> &[Vec<ConeNode>] {
        &self.levels
    }

    /// The number of nodes on every level, leaves first (18 views: 18, 18, 18, 18, 18, 1).
    pub fn level_sizes(&self) -> Vec<usize> {
        self.levels.iter().map(Vec::len).collect()
    }

    /// L, the level of the root (0 when the cone is a single leaf).
    pub fn height(&self) -> usize {
        self.levels.len().saturating_sub(1)
    }

    /// h = level / L (0 for the single-leaf cone).
    pub fn normalised_height(&self, level: usize) -> f64 {
        let height = self.height();
        if height == 0 {
            0.0
        } else {
            level as f64 / height as f64
        }
    }
}

/// The validated feature layout: `modality_lens[j]` = d_j features per view, `views` = a.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "LayoutSpec", into = "LayoutSpec")]
pub struct FompLayout {
    modality_lens: Vec<usize>,
    views: usize,
    p: usize,
    cone: FompCone,
}

/// The serialised form of [`FompLayout`] (validated when read back).
#[derive(Serialize, Deserialize)]
struct LayoutSpec {
    modality_lens: Vec<usize>,
    views: usize,
}

impl TryFrom<LayoutSpec> for FompLayout {
    type Error = FompError;

    fn try_from(spec: LayoutSpec) -> Result<FompLayout, FompError> {
        FompLayout::new(&spec.modality_lens, spec.views)
    }
}

impl From<FompLayout> for LayoutSpec {
    fn from(layout: FompLayout) -> LayoutSpec {
        LayoutSpec {
            modality_lens: layout.modality_lens,
            views: layout.views,
        }
    }
}

impl FompLayout {
    /// Fails on no modality, a zero-length modality, zero views or an overflowing p.
    pub fn new(modality_lens: &[usize], views: usize) -> Result<FompLayout, FompError> {
        if modality_lens.is_empty() {
            return Err(FompError::NoModalities);
        }
        if let Some(index) = modality_lens.iter().position(|&len| len == 0) {
            return Err(FompError::EmptyModality { index });
        }
        let cone = FompCone::new(views)?;
        let p = modality_lens
            .iter()
            .try_fold(0usize, |acc, &len| acc.checked_add(len))
            .and_then(|sum| sum.checked_mul(views))
            .ok_or(FompError::LayoutTooLarge)?;
        Ok(FompLayout {
            modality_lens: modality_lens.to_vec(),
            views,
            p,
            cone,
        })
    }

    /// d_j for every modality.
    pub fn modality_lens(&self) -> &[usize] {
        &self.modality_lens
    }

    /// m, the number of modalities.
    pub fn modalities(&self) -> usize {
        self.modality_lens.len()
    }

    /// a, the number of views.
    pub fn views(&self) -> usize {
        self.views
    }

    /// p = a * sum_j d_j.
    pub fn p(&self) -> usize {
        self.p
    }

    /// The cone over the views.
    pub fn cone(&self) -> &FompCone {
        &self.cone
    }

    /// The rows of modality j (all its views). Panics if j >= m.
    pub fn modality_rows(&self, modality: usize) -> Range<usize> {
        let start: usize = self.modality_lens[..modality]
            .iter()
            .map(|len| len * self.views)
            .sum();
        start..start + self.modality_lens[modality] * self.views
    }

    /// The rows of (modality j, view i). Panics if j >= m.
    pub fn block_rows(&self, modality: usize, view: usize) -> Range<usize> {
        let len = self.modality_lens[modality];
        let start = self.modality_rows(modality).start + view * len;
        start..start + len
    }

    /// The rows of a run of views taken modulo a (a node that wraps past the last view): one
    /// range per modality and piece of the run, in order.
    pub fn view_rows(&self, views: Range<usize>) -> Vec<Range<usize>> {
        let a = self.views;
        let start = views.start % a.max(1);
        let count = views.len().min(a);
        let pieces: Vec<Range<usize>> = if start + count <= a {
            std::iter::once(start..start + count).collect()
        } else {
            vec![start..a, 0..start + count - a]
        };
        let mut rows = Vec::with_capacity(self.modalities() * pieces.len());
        for j in 0..self.modalities() {
            let len = self.modality_lens[j];
            let base = self.modality_rows(j).start;
            for piece in &pieces {
                rows.push(base + piece.start * len..base + piece.end * len);
            }
        }
        rows
    }

    /// The modality blocks' lengths views * d_j (the blocks of the shared SRAL problem).
    fn modality_block_lens(&self) -> Vec<usize> {
        self.modality_lens
            .iter()
            .map(|len| len * self.views)
            .collect()
    }
}

/// Which penalty (and so which lambda) a row group belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Penalty {
    /// A term of ||W||_C, multiplied by lambda1.
    Cone,
    /// A term of ||W||_M, multiplied by lambda2.
    Modality,
}

/// One penalty term: `coef * ||W_rows||_F`, times the lambda of `penalty`.
#[derive(Clone, Debug, PartialEq)]
pub struct RowGroup {
    /// Disjoint row ranges, increasing.
    pub rows: Vec<Range<usize>>,
    /// The nonnegative coefficient (> 0: zero terms are left out).
    pub coef: f64,
    pub penalty: Penalty,
}

impl RowGroup {
    /// ||W_g||_F.
    pub fn norm(&self, w: MatRef<'_, f64>) -> f64 {
        self.rows
            .iter()
            .map(|r| w.subrows(r.start, r.len()).squared_norm_l2())
            .sum::<f64>()
            .sqrt()
    }

    /// The rows one by one.
    pub fn row_indices(&self) -> impl Iterator<Item = usize> + '_ {
        self.rows.iter().flat_map(Clone::clone)
    }

    /// lambda1 * coef or lambda2 * coef.
    pub fn weight(&self, lambda1: f64, lambda2: f64) -> f64 {
        match self.penalty {
            Penalty::Cone => lambda1 * self.coef,
            Penalty::Modality => lambda2 * self.coef,
        }
    }
}

/// The penalty of Eq. 4 as weighted row groups (see the module doc): every row alone (the
/// leaves' l2,1 terms, coefficient 1), every internal node's rows (1 - h_v), every child's rows
/// under its parent v (h_v), and every modality block (coefficient 1, [`Penalty::Modality`]).
/// Terms with a zero coefficient are left out, and terms with the same rows and penalty merged.
pub fn fomp_row_groups(layout: &FompLayout) -> Vec<RowGroup> {
    let mut groups: Vec<RowGroup> = Vec::new();
    let mut index: HashMap<(Penalty, Vec<Range<usize>>), usize> = HashMap::new();
    let mut add = |rows: Vec<Range<usize>>, coef: f64, penalty: Penalty| {
        if coef <= 0.0 {
            return;
        }
        match index.get(&(penalty, rows.clone())) {
            Some(&k) => groups[k].coef += coef,
            None => {
                index.insert((penalty, rows.clone()), groups.len());
                groups.push(RowGroup {
                    rows,
                    coef,
                    penalty,
                });
            }
        }
    };
    for r in 0..layout.p() {
        add(std::iter::once(r..r + 1).collect(), 1.0, Penalty::Cone);
    }
    let cone = layout.cone();
    let views = layout.views() as f64;
    for (level, nodes) in cone.levels().iter().enumerate().skip(1) {
        let h = cone.normalised_height(level);
        let below = &cone.levels()[level - 1];
        // How many of this level's nodes (and of their children) cover each view: dividing by it
        // gives every view a total weight of 1 per level, as a tiling of the circle would.
        let own_cover = nodes.iter().map(|n| n.views.len()).sum::<usize>() as f64 / views;
        let child_cover = nodes
            .iter()
            .flat_map(|n| n.children.iter().map(|&c| below[c].views.len()))
            .sum::<usize>() as f64
            / views;
        for node in nodes {
            add(
                layout.view_rows(node.views.clone()),
                (1.0 - h) / own_cover,
                Penalty::Cone,
            );
            for &child in &node.children {
                add(
                    layout.view_rows(below[child].views.clone()),
                    h / child_cover,
                    Penalty::Cone,
                );
            }
        }
    }
    for j in 0..layout.modalities() {
        add(
            std::iter::once(layout.modality_rows(j)).collect(),
            1.0,
            Penalty::Modality,
        );
    }
    groups
}

// ---------------------------------------------------------------------------------------------
// The assembled problem.

/// X, Y (the shared SRAL problem with the modality blocks as its blocks), the layout and the
/// penalty groups.
pub(super) struct FompProblem {
    pub(super) base: Problem,
    pub(super) layout: FompLayout,
    pub(super) groups: Vec<RowGroup>,
}

impl FompProblem {
    pub(super) fn new(
        columns: &[&[f32]],
        layout: &FompLayout,
        labels: &[usize],
        classes: usize,
    ) -> Result<FompProblem, FompError> {
        let base = Problem::new(columns, &layout.modality_block_lens(), labels, classes)?;
        Ok(FompProblem {
            base,
            layout: layout.clone(),
            groups: fomp_row_groups(layout),
        })
    }

    pub(super) fn p(&self) -> usize {
        self.base.d()
    }

    pub(super) fn c(&self) -> usize {
        self.base.c()
    }

    /// lambda_g coef_g for every group.
    pub(super) fn weights(&self, lambda1: f64, lambda2: f64) -> Vec<f64> {
        self.groups
            .iter()
            .map(|g| g.weight(lambda1, lambda2))
            .collect()
    }

    pub(super) fn group_norms(&self, w: MatRef<'_, f64>) -> Vec<f64> {
        self.groups.iter().map(|g| g.norm(w)).collect()
    }

    pub(super) fn objective(&self, w: MatRef<'_, f64>, lambda1: f64, lambda2: f64) -> f64 {
        let data = self.base.residual_matrix(w).squared_norm_l2();
        let penalty: f64 = self
            .groups
            .iter()
            .map(|g| {
                let weight = g.weight(lambda1, lambda2);
                if weight > 0.0 {
                    weight * g.norm(w)
                } else {
                    0.0
                }
            })
            .sum();
        data + penalty
    }

    pub(super) fn checked_w(&self, w: &[f64]) -> Result<Mat<f64>, FompError> {
        Ok(self.base.checked_w(w)?)
    }

    /// See [`fomp_optimality_residual`].
    fn residual(&self, w: MatRef<'_, f64>, lambda1: f64, lambda2: f64, zero_tol: f64) -> f64 {
        let (p, c) = (self.p(), self.c());
        let g = self.base.gradient(w);
        let weights = self.weights(lambda1, lambda2);
        let norms = self.group_norms(w);
        // Per row: the stationarity vector over the nonzero groups, and the capacity of the
        // zero groups containing the row.
        let mut stationarity = g.clone();
        let mut capacity = vec![0.0; p];
        for ((group, &weight), &group_norm) in self.groups.iter().zip(&weights).zip(&norms) {
            if weight == 0.0 {
                continue;
            }
            for r in group.row_indices() {
                if group_norm > zero_tol {
                    for j in 0..c {
                        stationarity[(r, j)] += weight * w[(r, j)] / group_norm;
                    }
                } else {
                    capacity[r] += weight;
                }
            }
        }
        let worst = (0..p)
            .map(|r| {
                if capacity[r] == 0.0 {
                    stationarity.row(r).norm_l2()
                } else {
                    stationarity.row(r).norm_l2() - capacity[r]
                }
            })
            .fold(0.0, f64::max);
        let xy_scale = self
            .base
            .blocks
            .iter()
            .map(|b| 2.0 * self.base.xy.subrows(b.start, b.len()).norm_l2())
            .fold(0.0, f64::max);
        worst / (lambda1 + lambda2).max(xy_scale).max(f64::MIN_POSITIVE)
    }

    /// Flattens W (p x c) row-major into a solution.
    pub(super) fn solution(
        &self,
        w: &Mat<f64>,
        objective: Vec<f64>,
        iterations: usize,
        converged: bool,
    ) -> FompSolution {
        let (p, c) = (self.p(), self.c());
        let mut flat = vec![0.0; p * c];
        for i in 0..p {
            for j in 0..c {
                flat[i * c + j] = w[(i, j)];
            }
        }
        FompSolution {
            w: flat,
            classes: c,
            layout: self.layout.clone(),
            objective,
            iterations,
            converged,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The solution and the public entry points.

/// A solved FOMP problem.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FompSolution {
    /// W, p x c, row-major (row r holds the weights of feature r for the c classes).
    pub w: Vec<f64>,
    /// Number of classes c.
    pub classes: usize,
    /// The feature layout (p = `layout.p()`).
    pub layout: FompLayout,
    /// Objective at the start point and after every iteration (never empty).
    pub objective: Vec<f64>,
    /// Iterations performed.
    pub iterations: usize,
    /// Whether the stopping rule was met before `max_iter`.
    pub converged: bool,
}

impl FompSolution {
    /// The objective at the returned W.
    pub fn final_objective(&self) -> f64 {
        self.objective.last().copied().unwrap_or(f64::NAN)
    }

    /// ||W^{j,i}||_F of the block of (modality j, view i), indexed [j][i].
    pub fn block_norms(&self) -> Vec<Vec<f64>> {
        let c = self.classes;
        (0..self.layout.modalities())
            .map(|j| {
                (0..self.layout.views())
                    .map(|i| {
                        let rows = self.layout.block_rows(j, i);
                        norm(self.w.get(rows.start * c..rows.end * c).unwrap_or(&[]))
                    })
                    .collect()
            })
            .collect()
    }

    /// w_A(i) = sum_j ||W^{j,i}||_F for every view i.
    pub fn view_weights(&self) -> Vec<f64> {
        let blocks = self.block_norms();
        (0..self.layout.views())
            .map(|i| blocks.iter().map(|row| row[i]).sum())
            .collect()
    }

    /// w_M(j) = ||W^j||_F for every modality j.
    pub fn modality_weights(&self) -> Vec<f64> {
        self.block_norms()
            .iter()
            .map(|row| row.iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect()
    }

    /// The view weights divided by their sum. Fails with [`FompError::AllWeightsVanished`] when
    /// W is zero.
    pub fn normalised_view_weights(&self) -> Result<Vec<f64>, FompError> {
        normalised(self.view_weights())
    }

    /// The modality weights divided by their sum. Fails with [`FompError::AllWeightsVanished`]
    /// when W is zero.
    pub fn normalised_modality_weights(&self) -> Result<Vec<f64>, FompError> {
        normalised(self.modality_weights())
    }
}

fn normalised(values: Vec<f64>) -> Result<Vec<f64>, FompError> {
    Ok(super::sral::normalised(values, "weights")?)
}

/// Solves Eq. 4 by Algorithm 1 (see the module doc). `columns` are the n aligned samples (length
/// p = `layout.p()` each), `labels[k] < classes` the class of sample k.
pub fn solve_fomp(
    columns: &[&[f32]],
    layout: &FompLayout,
    labels: &[usize],
    classes: usize,
    params: &FompParams,
) -> Result<FompSolution, FompError> {
    check_fomp_params(params)?;
    let problem = FompProblem::new(columns, layout, labels, classes)?;
    let system = if problem.p() <= problem.base.n() {
        System::Primal
    } else {
        System::Dual
    };
    solve_with(&problem, params, system)
}

/// J(W) for W given p x c row-major.
pub fn fomp_objective(
    columns: &[&[f32]],
    layout: &FompLayout,
    labels: &[usize],
    classes: usize,
    w: &[f64],
    lambda1: f64,
    lambda2: f64,
) -> Result<f64, FompError> {
    let (problem, w) = problem_at(columns, layout, labels, classes, w, lambda1, lambda2)?;
    Ok(problem.objective(w.as_ref(), lambda1, lambda2))
}

/// The checked problem and W (p x c row-major) for evaluating J or its optimality.
#[allow(clippy::too_many_arguments)]
fn problem_at(
    columns: &[&[f32]],
    layout: &FompLayout,
    labels: &[usize],
    classes: usize,
    w: &[f64],
    lambda1: f64,
    lambda2: f64,
) -> Result<(FompProblem, Mat<f64>), FompError> {
    check_fomp_params(&FompParams {
        lambda1,
        lambda2,
        ..FompParams::default()
    })?;
    let problem = FompProblem::new(columns, layout, labels, classes)?;
    let w = problem.checked_w(w)?;
    Ok((problem, w))
}

/// Relative violation of the optimality conditions at W (p x c row-major), with G = 2 X (X^T W - Y)
/// and g_r its rows. A group is zero when ||W_g||_F <= zero_tol (absolute). For a row r all of
/// whose groups are nonzero, the stationarity residual ||g_r + sum_g lambda_g coef_g w^r / ||W_g||||;
/// for a row in some zero group (so w^r is zero too), the necessary condition's excess
/// max(0, ||g_r + (nonzero groups' terms)|| - sum_{zero g containing r} lambda_g coef_g). The
/// largest over the rows, divided by max(lambda1 + lambda2, max_j ||2 (X Y)^j||_F) (the size of
/// the gradient at W = 0), so the value is scale-free; 0 at an exact optimum. Only necessary for
/// zero groups: a zero group can pass row by row yet fail jointly.
#[allow(clippy::too_many_arguments)]
pub fn fomp_optimality_residual(
    columns: &[&[f32]],
    layout: &FompLayout,
    labels: &[usize],
    classes: usize,
    w: &[f64],
    lambda1: f64,
    lambda2: f64,
    zero_tol: f64,
) -> Result<f64, FompError> {
    let (problem, w) = problem_at(columns, layout, labels, classes, w, lambda1, lambda2)?;
    Ok(problem.residual(w.as_ref(), lambda1, lambda2, zero_tol))
}

// ---------------------------------------------------------------------------------------------
// Algorithm 1.

pub(super) fn solve_with(
    problem: &FompProblem,
    params: &FompParams,
    system: System,
) -> Result<FompSolution, FompError> {
    let (p, c) = (problem.p(), problem.c());
    let (l1, l2) = (params.lambda1, params.lambda2);
    // W = 0 is optimal when it is for the row and modality groups alone (SRAL's condition); the
    // cone's other groups only add to the subdifferential at 0. This also covers X Y = 0.
    if problem.base.lambda2_max(l1) <= l2 {
        let w = Mat::<f64>::zeros(p, c);
        let value = problem.objective(w.as_ref(), l1, l2);
        return Ok(problem.solution(&w, vec![value], 0, true));
    }
    let factor = Factor::new(&problem.base, system);
    let active = vec![true; p];
    // Start: the ridge solution with a relative eps ridge, i.e. (near) minimum-norm least
    // squares. With no penalty this is also the answer.
    let ridge = params.eps * problem.base.max_sample_sq();
    let mut w = factor.solve(&problem.base, &vec![ridge; p], &active)?;
    let mut history = vec![problem.objective(w.as_ref(), l1, l2)];
    if l1 == 0.0 && l2 == 0.0 {
        return Ok(problem.solution(&w, history, 0, true));
    }
    let weights = problem.weights(l1, l2);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < params.max_iter {
        // W = 0 (everything underflowed) is a fixed point; the reweighting is undefined there.
        if (0..p).all(|i| (0..c).all(|j| w[(i, j)] == 0.0)) {
            converged = true;
            break;
        }
        let shift = reweighting(problem, w.as_ref(), &weights, params.eps);
        w = factor.solve(&problem.base, &shift, &active)?;
        iterations += 1;
        let previous = history[history.len() - 1];
        let current = problem.objective(w.as_ref(), l1, l2);
        if !current.is_finite() {
            return Err(FompError::Numerical("Algorithm 1 objective"));
        }
        history.push(current);
        if previous - current <= params.tol * previous.abs() {
            converged = true;
            break;
        }
    }
    Ok(problem.solution(&w, history, iterations, converged))
}

/// The diagonal of Algorithm 1 at W: D_rr = sum_{g containing r} weight_g / (2 ||W_g|| + e).
/// Every row lies in its own row group and in its modality block, so D > 0 unless both lambdas
/// are 0.
fn reweighting(problem: &FompProblem, w: MatRef<'_, f64>, weights: &[f64], eps: f64) -> Vec<f64> {
    let norms = problem.group_norms(w);
    let e = eps * norms.iter().copied().fold(0.0, f64::max);
    let mut shift = vec![0.0; problem.p()];
    for ((group, &weight), &group_norm) in problem.groups.iter().zip(weights).zip(&norms) {
        if weight > 0.0 {
            let term = weight / (2.0 * group_norm + e);
            for r in group.row_indices() {
                shift[r] += term;
            }
        }
    }
    shift
}

#[cfg(test)]
#[path = "fomp_tests.rs"]
mod tests;
