//! Polylines with arc length: road centrelines, lanes, connectors and routes.

use crate::geom::{Vec2, segment_distance};

/// A polyline with cumulative arc length, so that positions along it are named by `s` (metres).
#[derive(Clone, Debug, Default)]
pub struct Polyline {
    pub points: Vec<Vec2>,
    pub cum: Vec<f32>,
}

/// Where a point projects onto a polyline.
#[derive(Clone, Copy, Debug)]
pub struct Projection {
    /// Arc length of the nearest point.
    pub s: f32,
    /// Signed distance, positive to the left of the direction of travel.
    pub lateral: f32,
    /// Index of the segment holding the nearest point.
    pub segment: usize,
}

impl Polyline {
    pub fn new(points: Vec<Vec2>) -> Self {
        let mut pts: Vec<Vec2> = Vec::with_capacity(points.len());
        for p in points {
            if pts.last().is_none_or(|q: &Vec2| q.distance(p) > 1e-4) {
                pts.push(p);
            }
        }
        let mut cum = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        for (i, p) in pts.iter().enumerate() {
            if i > 0 {
                acc += p.distance(pts[i - 1]);
            }
            cum.push(acc);
        }
        Self { points: pts, cum }
    }

    pub fn length(&self) -> f32 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    fn segment_at(&self, s: f32) -> usize {
        let n = self.points.len();
        if n < 2 {
            return 0;
        }
        match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        }
    }

    pub fn point_at(&self, s: f32) -> Vec2 {
        if self.points.len() < 2 {
            return self.points.first().copied().unwrap_or_default();
        }
        let s = s.clamp(0.0, self.length());
        let i = self.segment_at(s);
        let len = self.cum[i + 1] - self.cum[i];
        let t = if len > 0.0 {
            (s - self.cum[i]) / len
        } else {
            0.0
        };
        self.points[i].lerp(self.points[i + 1], t)
    }

    /// Unit direction of travel at `s`.
    pub fn tangent_at(&self, s: f32) -> Vec2 {
        if self.points.len() < 2 {
            return Vec2::new(1.0, 0.0);
        }
        let i = self.segment_at(s.clamp(0.0, self.length()));
        (self.points[i + 1] - self.points[i]).normalized()
    }

    /// Nearest point over the segments whose arc length overlaps `[s_lo, s_hi]`.
    pub fn project_window(&self, p: Vec2, s_lo: f32, s_hi: f32) -> Projection {
        let n = self.points.len();
        if n < 2 {
            return Projection {
                s: 0.0,
                lateral: 0.0,
                segment: 0,
            };
        }
        let (first, last) = (
            self.segment_at(s_lo.max(0.0)),
            self.segment_at(s_hi.min(self.length())),
        );
        let mut best = (f32::INFINITY, 0.0, first);
        for i in first..=last {
            let (a, b) = (self.points[i], self.points[i + 1]);
            let (d, t) = segment_distance(p, a, b);
            if d < best.0 {
                best = (d, self.cum[i] + t * (self.cum[i + 1] - self.cum[i]), i);
            }
        }
        let (a, b) = (self.points[best.2], self.points[best.2 + 1]);
        let side = (b - a).cross(p - a).signum();
        Projection {
            s: best.1,
            lateral: side * best.0,
            segment: best.2,
        }
    }

    pub fn project(&self, p: Vec2) -> Projection {
        self.project_window(p, 0.0, self.length())
    }

    /// The polyline moved sideways by `offset` metres (positive to the left), vertex by vertex
    /// along the averaged normal, which keeps sampled arcs concentric.
    pub fn offset(&self, offset: f32) -> Polyline {
        let n = self.points.len();
        let pts = (0..n)
            .map(|i| {
                let prev = self.points[i.saturating_sub(1)];
                let next = self.points[(i + 1).min(n - 1)];
                self.points[i] + (next - prev).normalized().perp() * offset
            })
            .collect();
        Polyline::new(pts)
    }

    pub fn reversed(&self) -> Polyline {
        Polyline::new(self.points.iter().rev().copied().collect())
    }

    /// Appends `other`, skipping its first point when it repeats our last one.
    pub fn extend(&mut self, other: &Polyline) {
        let mut pts = std::mem::take(&mut self.points);
        pts.extend_from_slice(&other.points);
        *self = Polyline::new(pts);
    }

    /// The part of the polyline between arc lengths `a` and `b`.
    pub fn slice(&self, a: f32, b: f32) -> Polyline {
        let (a, b) = (a.clamp(0.0, self.length()), b.clamp(0.0, self.length()));
        let mut pts = vec![self.point_at(a)];
        for (p, &c) in self.points.iter().zip(&self.cum) {
            if c > a && c < b {
                pts.push(*p);
            }
        }
        pts.push(self.point_at(b));
        Polyline::new(pts)
    }

    /// Total absolute heading change between arc lengths `a` and `b` (radians).
    pub fn turning(&self, a: f32, b: f32) -> f32 {
        let mut total = 0.0;
        let mut prev: Option<f32> = None;
        for i in 0..self.points.len().saturating_sub(1) {
            if self.cum[i + 1] <= a || self.cum[i] >= b {
                continue;
            }
            let h = (self.points[i + 1] - self.points[i]).angle();
            if let Some(p) = prev {
                total += crate::geom::wrap_angle(h - p).abs();
            }
            prev = Some(h);
        }
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn length_point_and_projection() {
        let pl = Polyline::new(vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 5.0),
        ]);
        assert_eq!(pl.length(), 15.0);
        let p = pl.point_at(12.0);
        assert!((p.x - 10.0).abs() < 1e-5 && (p.y - 2.0).abs() < 1e-5);
        let pr = pl.project(Vec2::new(4.0, 1.0));
        assert!((pr.s - 4.0).abs() < 1e-5 && (pr.lateral - 1.0).abs() < 1e-5);
        let pr = pl.project(Vec2::new(4.0, -2.0));
        assert!((pr.lateral + 2.0).abs() < 1e-5);
    }

    #[test]
    fn offset_slice_and_turning() {
        let pl = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0)]);
        let right = pl.offset(-1.5);
        assert!((right.points[0].y + 1.5).abs() < 1e-6);
        let s = pl.slice(2.0, 7.0);
        assert!((s.length() - 5.0).abs() < 1e-5);
        let l = Polyline::new(vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 10.0),
        ]);
        assert!((l.turning(0.0, 20.0) - std::f32::consts::FRAC_PI_2).abs() < 1e-5);
    }
}
