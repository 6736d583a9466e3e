//! Planar models of a template frame in a query frame, and their least-squares fits.
//!
//! A homography is fitted by the normalised direct linear transform: both point sets are moved to
//! their centroid and scaled to a mean distance of sqrt(2) (so that the algebraic error weighs
//! every coordinate alike), the 9 entries are the unit vector minimising the algebraic error
//! `||A h||` (the eigenvector of `AᵀA` with the smallest eigenvalue), and the normalisation is
//! undone. An affine map is the ordinary least-squares solution of its 6 unknowns.

use faer::{Mat, Side};

/// Which model a verification found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    Homography,
    Affine,
}

impl ModelKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ModelKind::Homography => "homography",
            ModelKind::Affine => "affine",
        }
    }
}

/// `matrix` (row-major 3x3) maps template pixels `(x, y, 1)` to query pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarModel {
    pub kind: ModelKind,
    pub matrix: [f64; 9],
}

/// A point pair: template pixel, query pixel.
pub type Pair = ((f64, f64), (f64, f64));

/// Translation and scale that move `points` to their centroid at mean distance sqrt(2), as a
/// 3x3 row-major matrix; `None` when the points coincide.
fn normaliser(points: impl Iterator<Item = (f64, f64)> + Clone) -> Option<[f64; 9]> {
    let n = points.clone().count() as f64;
    let (sx, sy) = points
        .clone()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    let (cx, cy) = (sx / n, sy / n);
    let spread = points.map(|(x, y)| (x - cx).hypot(y - cy)).sum::<f64>() / n;
    if !(spread > 1e-9 && spread.is_finite()) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / spread;
    Some([s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0])
}

fn multiply(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            out[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    out
}

fn apply_matrix(m: &[f64; 9], (x, y): (f64, f64)) -> (f64, f64, f64) {
    (
        m[0] * x + m[1] * y + m[2],
        m[3] * x + m[4] * y + m[5],
        m[6] * x + m[7] * y + m[8],
    )
}

/// Inverse of a normaliser (a scale and a translation).
fn denormaliser(t: &[f64; 9]) -> [f64; 9] {
    let s = t[0];
    [
        1.0 / s,
        0.0,
        -t[2] / s,
        0.0,
        1.0 / s,
        -t[5] / s,
        0.0,
        0.0,
        1.0,
    ]
}

/// The 9x9 `AᵀA` of the DLT for `pairs` (template `p` to query `q`, already normalised).
pub fn dlt_normal_matrix(pairs: &[Pair]) -> [[f64; 9]; 9] {
    let mut ata = [[0.0; 9]; 9];
    for &((x, y), (u, v)) in pairs {
        let rows = [
            [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
            [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
        ];
        for row in &rows {
            for i in 0..9 {
                for j in 0..9 {
                    ata[i][j] += row[i] * row[j];
                }
            }
        }
    }
    ata
}

/// The unit vector `h` minimising the algebraic error `||A h||` of `pairs` (no normalisation):
/// the eigenvector of `AᵀA` with the smallest eigenvalue.
pub fn dlt_unit_vector(pairs: &[Pair]) -> Option<[f64; 9]> {
    let ata = dlt_normal_matrix(pairs);
    let gram = Mat::<f64>::from_fn(9, 9, |i, j| ata[i][j]);
    let eigen = gram.self_adjoint_eigen(Side::Lower).ok()?;
    // Eigenvalues come in increasing order: the first vector minimises ||A h||.
    let vectors = eigen.U();
    let h: [f64; 9] = std::array::from_fn(|i| vectors[(i, 0)]);
    h.iter().all(|v| v.is_finite()).then_some(h)
}

impl PlanarModel {
    /// Maps a template pixel into the query; `None` for a point the model sends to infinity.
    pub fn apply(&self, point: (f64, f64)) -> Option<(f64, f64)> {
        let (x, y, w) = apply_matrix(&self.matrix, point);
        (w.abs() > 1e-12).then(|| (x / w, y / w))
    }

    /// Distance in query pixels between where the model sends `pair.0` and `pair.1`.
    pub fn error(&self, pair: &Pair) -> f64 {
        self.apply(pair.0)
            .map_or(f64::INFINITY, |(x, y)| (x - pair.1 .0).hypot(y - pair.1 .1))
    }

    /// The normalised DLT homography of at least 4 pairs (`None` if degenerate).
    pub fn fit_homography(pairs: &[Pair]) -> Option<Self> {
        if pairs.len() < 4 {
            return None;
        }
        let from = normaliser(pairs.iter().map(|p| p.0))?;
        let to = normaliser(pairs.iter().map(|p| p.1))?;
        let normalised: Vec<Pair> = pairs
            .iter()
            .map(|&(p, q)| {
                let (px, py, _) = apply_matrix(&from, p);
                let (qx, qy, _) = apply_matrix(&to, q);
                ((px, py), (qx, qy))
            })
            .collect();
        let h = dlt_unit_vector(&normalised)?;
        let matrix = multiply(&multiply(&denormaliser(&to), &h), &from);
        Self::scaled(ModelKind::Homography, matrix)
    }

    /// The corners of the rectangle `(x, y, width, height)` (template pixels), clockwise from its
    /// top-left, mapped into the query frame; `None` when one maps to infinity (the rectangle
    /// crosses the horizon of the model).
    pub fn map_rectangle(
        &self,
        x: f64,
        y: f64,
        width: f64,
        height: f64,
    ) -> Option<[(f64, f64); 4]> {
        let corners = [
            (x, y),
            (x + width, y),
            (x + width, y + height),
            (x, y + height),
        ];
        let mapped = [
            self.apply(corners[0])?,
            self.apply(corners[1])?,
            self.apply(corners[2])?,
            self.apply(corners[3])?,
        ];
        // A corner behind the camera flips the sign of the homogeneous coordinate on the way:
        // the quadrilateral then is not the region's image.
        let sign = |c| apply_matrix(&self.matrix, c).2.signum();
        corners
            .iter()
            .all(|&c| sign(c) == sign(corners[0]))
            .then_some(mapped)
    }

    /// The homography through exactly 4 pairs, with `h33 = 1`: the 8x8 linear system solved by
    /// Gaussian elimination with partial pivoting. RANSAC's minimal samples take this path: a
    /// tenth of the time of the eigen-solve in [`PlanarModel::fit_homography`], and the same
    /// answer on exact pairs (a sample's model is only a candidate; the refit uses the DLT).
    pub fn fit_homography_through_4(pairs: &[Pair]) -> Option<Self> {
        let [p0, p1, p2, p3] = pairs else {
            return None;
        };
        let mut a = [[0.0f64; 9]; 8];
        for (i, &((x, y), (u, v))) in [p0, p1, p2, p3].into_iter().enumerate() {
            a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
            a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
        }
        let scale = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        for col in 0..8 {
            let pivot = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
            if !scale.is_finite() || a[pivot][col].abs() <= scale * 1e-12 {
                return None;
            }
            a.swap(col, pivot);
            let pivot_row = a[col];
            for (row, entries) in a.iter_mut().enumerate() {
                if row != col {
                    let f = entries[col] / pivot_row[col];
                    for (entry, p) in entries.iter_mut().zip(pivot_row) {
                        *entry -= f * p;
                    }
                }
            }
        }
        let mut matrix = [1.0f64; 9];
        for (i, row) in a.iter().enumerate() {
            matrix[i] = row[8] / row[i];
        }
        Self::scaled(ModelKind::Homography, matrix)
    }

    /// The least-squares affine map of at least 3 pairs (`None` if degenerate).
    pub fn fit_affine(pairs: &[Pair]) -> Option<Self> {
        if pairs.len() < 3 {
            return None;
        }
        // Normal equations of [x y 1] -> u and -> v: one 3x3 system, two right-hand sides.
        let mut m = [[0.0; 3]; 3];
        let mut bu = [0.0; 3];
        let mut bv = [0.0; 3];
        for &((x, y), (u, v)) in pairs {
            let row = [x, y, 1.0];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += row[i] * row[j];
                }
                bu[i] += row[i] * u;
                bv[i] += row[i] * v;
            }
        }
        let a = solve3(m, bu)?;
        let b = solve3(m, bv)?;
        Some(Self {
            kind: ModelKind::Affine,
            matrix: [a[0], a[1], a[2], b[0], b[1], b[2], 0.0, 0.0, 1.0],
        })
    }

    fn scaled(kind: ModelKind, matrix: [f64; 9]) -> Option<Self> {
        let scale = if matrix[8].abs() > 1e-12 {
            matrix[8]
        } else {
            matrix.iter().map(|v| v * v).sum::<f64>().sqrt()
        };
        let matrix = matrix.map(|v| v / scale);
        matrix
            .iter()
            .all(|v| v.is_finite())
            .then_some(Self { kind, matrix })
    }

    /// Whether the model sends a `width` x `height` template frame to a plausible view of it: a
    /// convex quadrilateral of the same orientation (no mirror, no fold, not through infinity)
    /// whose area is between 1/16 and 16 times the frame's.
    pub fn is_plausible(&self, width: f64, height: f64) -> bool {
        let corners = [(0.0, 0.0), (width, 0.0), (width, height), (0.0, height)];
        // The homogeneous coordinate must keep one sign over the frame, or the frame crosses
        // the line at infinity.
        let w: Vec<f64> = corners
            .iter()
            .map(|&c| apply_matrix(&self.matrix, c).2)
            .collect();
        if !(w.iter().all(|&w| w > 1e-9) || w.iter().all(|&w| w < -1e-9)) {
            return false;
        }
        let Some(quad) = corners
            .iter()
            .map(|&c| self.apply(c))
            .collect::<Option<Vec<_>>>()
        else {
            return false;
        };
        let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
            (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
        };
        let turns: Vec<f64> = (0..4)
            .map(|i| cross(quad[i], quad[(i + 1) % 4], quad[(i + 2) % 4]))
            .collect();
        if !turns.iter().all(|&t| t > 0.0) {
            return false;
        }
        let area = 0.5
            * (0..4)
                .map(|i| quad[i].0 * quad[(i + 1) % 4].1 - quad[(i + 1) % 4].0 * quad[i].1)
                .sum::<f64>();
        let ratio = area / (width * height);
        (1.0 / 16.0..=16.0).contains(&ratio)
    }
}

/// Solves a 3x3 system by Gaussian elimination with partial pivoting; `None` if singular.
fn solve3(mut m: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    let scale = m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for col in 0..3 {
        let pivot = (col..3).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[pivot][col].abs() <= scale * 1e-12 {
            return None;
        }
        m.swap(col, pivot);
        b.swap(col, pivot);
        let pivot_row = m[col];
        for row in col + 1..3 {
            let f = m[row][col] / pivot_row[col];
            for (entry, &p) in m[row].iter_mut().zip(&pivot_row).skip(col) {
                *entry -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..3).rev() {
        let rest: f64 = (row + 1..3).map(|k| m[row][k] * x[k]).sum();
        x[row] = (b[row] - rest) / m[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}
