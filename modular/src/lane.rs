//! The lane ahead, from the road's edges in the view from above.
//!
//! Each row of the view (a distance ahead) is scanned from the lane's centre in the row before
//! it, to the right and to the left, until the road ends. Our roads are two lanes wide and the
//! car keeps right, so the lane's centre is a quarter of the road's width in from its right
//! edge. A row whose road runs on [`OPENING_M`] past where its edge should be crosses another road: a
//! junction, which the planner needs to place its turns. The centres are then fitted with a
//! parabola in x, which bends with the road's curves.

use crate::birdseye::{BirdsEye, CELL_M, Cell};

/// Road running on this far past where a plain road's edge would be is a crossing road, m.
pub const OPENING_M: f32 = 1.5;
/// The rows the lane is fitted on: nearer, the camera sees too little of the road's width;
/// farther, a row of pixels spans metres.
pub const NEAR_M: f32 = 4.0;
pub const FAR_M: f32 = 18.0;
/// Rows this close to a junction's opening are left out of the fit too, m: the corners'
/// curbs round off there.
const JUNCTION_MARGIN_M: f32 = 1.5;
/// Road widths a row may show and still be a plain road, m (two lanes of 3 to 4 m).
const WIDTH_M: (f32, f32) = (5.0, 9.0);

/// Where an edge of one row's road is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Edge {
    At(f32),
    /// The road runs on past [`OPENING_M`].
    Open,
    /// The view ends, or something stands in it, before the road does.
    Unknown,
}

/// One row's road.
#[derive(Clone, Copy, Debug, PartialEq)]
struct RowRoad {
    x: f32,
    right: Edge,
    left: Edge,
}

/// A stretch of rows where a crossing road opens to one side: from `near` to `far` m ahead.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Opening {
    pub near: f32,
    pub far: f32,
}

/// The lane as estimated from one view, in the car's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaneEstimate {
    /// The lane's centre y at x: `c0 + c1 x + c2 x²`, m (y to the left).
    pub coefficients: [f32; 3],
    /// The road's width, measured on plain rows (the last known width if none).
    pub road_width_m: f32,
    /// Rows the fit used, and the stretch ahead they span, m.
    pub rows: usize,
    pub span: (f32, f32),
    /// A crossing road opening to the right and to the left, the nearest of each.
    pub right_opening: Option<Opening>,
    pub left_opening: Option<Opening>,
    /// Where the road ends ahead, m, if it does in view: a bend's outer edge, or the far
    /// side of a T-junction.
    pub road_ends_m: Option<f32>,
}

impl LaneEstimate {
    /// The lane's centre y at x, m.
    pub fn centre(&self, x: f32) -> f32 {
        let [c0, c1, c2] = self.coefficients;
        c0 + c1 * x + c2 * x * x
    }

    /// The car's offset from the lane's centre, m, positive to the left (as
    /// [`sim::Measurements::lane_offset_m`]): the centre's y beside the car, negated, across the
    /// lane's direction.
    pub fn offset_m(&self) -> f32 {
        let [c0, c1, _] = self.coefficients;
        -c0 / (1.0 + c1 * c1).sqrt()
    }
}

/// The lane in `view`, or None where too few rows show a road with an edge.
/// `road_width_m` is the width last measured, used on rows where only one edge is seen.
pub fn estimate(view: &BirdsEye, road_width_m: f32) -> Option<LaneEstimate> {
    let (rows, road_ends_m) = scan(view, road_width_m);
    let widths: Vec<f32> = rows
        .iter()
        .filter_map(|r| match (r.right, r.left) {
            (Edge::At(a), Edge::At(b)) if (WIDTH_M.0..=WIDTH_M.1).contains(&(b - a)) => Some(b - a),
            _ => None,
        })
        .collect();
    let width = if widths.len() >= 3 {
        widths.iter().sum::<f32>() / widths.len() as f32
    } else {
        road_width_m
    };
    let (right_opening, left_opening) = (opening(&rows, |r| r.right), opening(&rows, |r| r.left));
    // Inside a junction, the one edge a row shows may be a corner of the crossing road.
    let inside = |x: f32| {
        [right_opening, left_opening]
            .iter()
            .flatten()
            .any(|o| (o.near - JUNCTION_MARGIN_M..=o.far + JUNCTION_MARGIN_M).contains(&x))
    };
    let centres: Vec<(f32, f32)> = rows
        .iter()
        .filter(|r| !inside(r.x))
        .filter_map(|r| centre_of(r, width).map(|y| (r.x, y)))
        .collect();
    let coefficients = fit(&centres)?;
    Some(LaneEstimate {
        coefficients,
        road_width_m: width,
        rows: centres.len(),
        span: (centres[0].0, centres[centres.len() - 1].0),
        right_opening,
        left_opening,
        road_ends_m,
    })
}

/// The lane's centre in one row, from what it shows of the road's edges.
fn centre_of(r: &RowRoad, width: f32) -> Option<f32> {
    match (r.right, r.left) {
        (Edge::At(a), Edge::At(b)) if (WIDTH_M.0..=WIDTH_M.1).contains(&(b - a)) => {
            Some(a + (b - a) / 4.0)
        }
        (Edge::At(a), Edge::Unknown) => Some(a + width / 4.0),
        (Edge::Unknown, Edge::At(b)) => Some(b - 3.0 * width / 4.0),
        _ => None,
    }
}

/// Every row from [`NEAR_M`] to the farthest that sees road, each scanned from the previous
/// row's lane centre (from the car's own line until a row shows one).
/// Also where the road ends ahead of the line scanned, if it does in view.
fn scan(view: &BirdsEye, road_width_m: f32) -> (Vec<RowRoad>, Option<f32>) {
    let mut from = 0.0;
    let mut found = false;
    let mut out = Vec::new();
    let first = (NEAR_M / CELL_M) as usize;
    let last = ((FAR_M / CELL_M) as usize).min(BirdsEye::ROWS);
    for i in first..last {
        let (x, _) = BirdsEye::centre(i, 0);
        match view.at(x, from) {
            Cell::Road => {}
            // The road has bent away from the line scanned, or ends: nothing further ahead
            // can be told apart from another road.
            Cell::Off => return (out, Some(x)),
            Cell::Unseen | Cell::Obstacle => return (out, None),
        }
        // A plain road's edges lie a quarter of its width to the right of the lane's centre
        // and three quarters to the left. The car's own line may be anywhere on the road
        // (it drifts, or has crossed into the other lane), so until a row shows the centre
        // either edge may be a whole road's width away.
        let (right, left) = match found {
            true => (road_width_m / 4.0, 0.75 * road_width_m),
            false => (road_width_m, road_width_m),
        };
        let r = RowRoad {
            x,
            right: edge(view, x, from, -1.0, right + OPENING_M),
            left: edge(view, x, from, 1.0, left + OPENING_M),
        };
        if let Some(c) = centre_of(&r, road_width_m) {
            from = c;
            found = true;
        }
        out.push(r);
    }
    (out, None)
}

/// The road's edge in row x, walking from y = `from` towards `side` (+1 left, -1 right) as far
/// as `reach`.
fn edge(view: &BirdsEye, x: f32, from: f32, side: f32, reach: f32) -> Edge {
    let steps = (reach / CELL_M) as usize;
    for k in 1..=steps {
        let y = from + side * k as f32 * CELL_M;
        match view.at(x, y) {
            Cell::Road => {}
            Cell::Off => return Edge::At(y - side * CELL_M / 2.0),
            Cell::Unseen | Cell::Obstacle => return Edge::Unknown,
        }
    }
    Edge::Open
}

/// The nearest stretch of rows whose edge (picked by `side`) is open.
fn opening(rows: &[RowRoad], side: impl Fn(&RowRoad) -> Edge) -> Option<Opening> {
    let mut near = None;
    let mut far = 0.0;
    for r in rows {
        match (side(r), near) {
            (Edge::Open, None) => {
                near = Some(r.x);
                far = r.x;
            }
            (Edge::Open, Some(_)) => far = r.x,
            (_, Some(n)) => return Some(Opening { near: n, far }),
            _ => {}
        }
    }
    near.map(|n| Opening { near: n, far })
}

/// The least-squares line through `points`, or a parabola where they span enough road for a
/// curve to be told from noise and a line leaves it unexplained; None where they are too few.
/// A parabola fitted on a short stretch swings wildly outside it, as a line does not.
fn fit(points: &[(f32, f32)]) -> Option<[f32; 3]> {
    if points.len() < 4 {
        return None;
    }
    let line = polyfit(points, 1)?;
    let span = points.last()?.0 - points.first()?.0;
    if span < CURVE_SPAN_M || rms(points, &line) < CURVE_RMS_M {
        return Some(line);
    }
    polyfit(points, 2)
}

/// A parabola is fitted only on rows spanning this much road, m, where a line misses the
/// centres by this much (root mean square), m.
const CURVE_SPAN_M: f32 = 10.0;
const CURVE_RMS_M: f32 = 0.2;

fn rms(points: &[(f32, f32)], c: &[f32; 3]) -> f32 {
    let sq: f32 = points
        .iter()
        .map(|&(x, y)| (y - (c[0] + c[1] * x + c[2] * x * x)).powi(2))
        .sum();
    (sq / points.len() as f32).sqrt()
}

/// The least-squares polynomial of `degree` (1 or 2) through `points`.
fn polyfit(points: &[(f32, f32)], degree: usize) -> Option<[f32; 3]> {
    // The normal equations in f64, x centred for conditioning.
    let mx = points.iter().map(|p| p.0 as f64).sum::<f64>() / points.len() as f64;
    let n = degree + 1;
    let mut a = [[0.0f64; 4]; 3];
    for &(x, y) in points {
        let t = x as f64 - mx;
        let pw = [1.0, t, t * t];
        for r in 0..n {
            for c in 0..n {
                a[r][c] += pw[r] * pw[c];
            }
            a[r][n] += pw[r] * y as f64;
        }
    }
    let k = solve(&mut a, n)?;
    let (k0, k1, k2) = (k[0], k[1], if n == 3 { k[2] } else { 0.0 });
    // Back from t = x - mx to x.
    Some([
        (k0 - k1 * mx + k2 * mx * mx) as f32,
        (k1 - 2.0 * k2 * mx) as f32,
        k2 as f32,
    ])
}

/// Gauss-Jordan elimination on the n x (n + 1) system in `a` (the right-hand side in column
/// n).
fn solve(a: &mut [[f64; 4]; 3], n: usize) -> Option<[f64; 3]> {
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-9 {
            return None;
        }
        a.swap(c, p);
        let pivot = a[c];
        for (r, row) in a.iter_mut().enumerate().take(n) {
            if r != c {
                let f = row[c] / pivot[c];
                for (x, p) in row[c..=n].iter_mut().zip(&pivot[c..=n]) {
                    *x -= f * p;
                }
            }
        }
    }
    let mut x = [0.0; 3];
    for (i, xi) in x.iter_mut().enumerate().take(n) {
        *xi = a[i][n] / a[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_recovers_a_parabola_and_a_line() {
        let pts: Vec<(f32, f32)> = (0..30)
            .map(|i| {
                let x = 4.0 + i as f32 * 0.5;
                (x, 0.5 - 0.1 * x + 0.02 * x * x)
            })
            .collect();
        let c = fit(&pts).unwrap();
        assert!((c[0] - 0.5).abs() < 1e-3 && (c[1] + 0.1).abs() < 1e-3);
        assert!((c[2] - 0.02).abs() < 1e-4);
        let short: Vec<(f32, f32)> = pts[..12].iter().map(|&(x, _)| (x, 1.0 + 0.2 * x)).collect();
        let c = fit(&short).unwrap();
        assert!((c[0] - 1.0).abs() < 1e-4 && (c[1] - 0.2).abs() < 1e-4 && c[2] == 0.0);
        assert!(fit(&pts[..3]).is_none());
    }
}
