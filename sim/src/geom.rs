//! Plane geometry in metres: points, poses and the oriented boxes that car footprints are.

use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::ops::{Add, Mul, Sub};

/// A point or vector on the ground plane (x east, y north, metres).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec2 {
    pub x: f32,
    pub y: f32,
}

impl Vec2 {
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }
    pub fn from_angle(a: f32) -> Self {
        Self::new(a.cos(), a.sin())
    }
    pub fn dot(self, o: Self) -> f32 {
        self.x * o.x + self.y * o.y
    }
    /// z component of the 3D cross product: positive when `o` is to the left of `self`.
    pub fn cross(self, o: Self) -> f32 {
        self.x * o.y - self.y * o.x
    }
    pub fn length(self) -> f32 {
        self.dot(self).sqrt()
    }
    pub fn distance(self, o: Self) -> f32 {
        (self - o).length()
    }
    pub fn normalized(self) -> Self {
        let l = self.length();
        if l > 0.0 { self * (1.0 / l) } else { self }
    }
    /// The vector turned 90 degrees counter-clockwise (to the left).
    pub fn perp(self) -> Self {
        Self::new(-self.y, self.x)
    }
    pub fn angle(self) -> f32 {
        self.y.atan2(self.x)
    }
    pub fn lerp(self, o: Self, t: f32) -> Self {
        self + (o - self) * t
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    fn add(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x + o.x, self.y + o.y)
    }
}
impl Sub for Vec2 {
    type Output = Vec2;
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x - o.x, self.y - o.y)
    }
}
impl Mul<f32> for Vec2 {
    type Output = Vec2;
    fn mul(self, k: f32) -> Vec2 {
        Vec2::new(self.x * k, self.y * k)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    // The remainder is a call to fmod, and the identity for the angles met most.
    let mut a = if a.abs() < 2.0 * PI {
        a
    } else {
        a % (2.0 * PI)
    };
    if a > PI {
        a -= 2.0 * PI
    } else if a <= -PI {
        a += 2.0 * PI
    }
    a
}

/// A position and a heading (radians, counter-clockwise from east).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vec2,
    pub yaw: f32,
}

impl Pose {
    pub fn forward(&self) -> Vec2 {
        Vec2::from_angle(self.yaw)
    }
    /// Maps a point given in this pose's frame (x forward, y left) to the world.
    pub fn to_world(&self, local: Vec2) -> Vec2 {
        let f = self.forward();
        self.position + f * local.x + f.perp() * local.y
    }
    /// Maps a world point into this pose's frame (x forward, y left).
    pub fn to_local(&self, world: Vec2) -> Vec2 {
        let f = self.forward();
        let d = world - self.position;
        Vec2::new(d.dot(f), d.dot(f.perp()))
    }
}

/// A rectangle of `length` x `width` centred on a pose: a car's footprint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientedBox {
    pub pose: Pose,
    pub length: f32,
    pub width: f32,
}

impl OrientedBox {
    pub fn corners(&self) -> [Vec2; 4] {
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        [
            self.pose.to_world(Vec2::new(hl, hw)),
            self.pose.to_world(Vec2::new(-hl, hw)),
            self.pose.to_world(Vec2::new(-hl, -hw)),
            self.pose.to_world(Vec2::new(hl, -hw)),
        ]
    }

    pub fn contains(&self, p: Vec2) -> bool {
        let l = self.pose.to_local(p);
        l.x.abs() <= self.length / 2.0 && l.y.abs() <= self.width / 2.0
    }

    /// Separating-axis test between two oriented boxes.
    pub fn overlaps(&self, other: &OrientedBox) -> bool {
        let (a, b) = (self.corners(), other.corners());
        let axes = [
            self.pose.forward(),
            self.pose.forward().perp(),
            other.pose.forward(),
            other.pose.forward().perp(),
        ];
        axes.iter().all(|&axis| {
            let project = |pts: &[Vec2; 4]| {
                pts.iter().fold((f32::MAX, f32::MIN), |(lo, hi), p| {
                    let d = p.dot(axis);
                    (lo.min(d), hi.max(d))
                })
            };
            let ((a0, a1), (b0, b1)) = (project(&a), project(&b));
            a1 >= b0 && b1 >= a0
        })
    }

    /// Evenly spaced sample points covering the box (midpoint rule, about `spacing` apart):
    /// area fractions of the footprint are averages over these points.
    pub fn sample_points(&self, spacing: f32, out: &mut Vec<Vec2>) {
        out.clear();
        let nx = (self.length / spacing).ceil().max(1.0) as usize;
        let ny = (self.width / spacing).ceil().max(1.0) as usize;
        for i in 0..nx {
            for j in 0..ny {
                let lx = (i as f32 + 0.5) / nx as f32 * self.length - self.length / 2.0;
                let ly = (j as f32 + 0.5) / ny as f32 * self.width - self.width / 2.0;
                out.push(self.pose.to_world(Vec2::new(lx, ly)));
            }
        }
    }
}

/// An axis-aligned rectangle (buildings, town bounds).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: Vec2,
    pub max: Vec2,
}

impl Aabb {
    pub fn contains(&self, p: Vec2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
    pub fn center(&self) -> Vec2 {
        (self.min + self.max) * 0.5
    }

    /// Entry distance and entry face (0: x faces, 1: y faces) of a ray from `o` along the unit
    /// vector `d`, or None when the ray misses or starts inside.
    pub fn ray_entry(&self, o: Vec2, d: Vec2) -> Option<(f32, u8)> {
        self.ray_entry_inv(o, d, Vec2::new(1.0 / d.x, 1.0 / d.y))
    }

    /// [`Aabb::ray_entry`] given also `inv`, the reciprocals of `d`'s components (for many boxes
    /// against one ray).
    #[inline]
    pub fn ray_entry_inv(&self, o: Vec2, d: Vec2, inv: Vec2) -> Option<(f32, u8)> {
        let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
        let mut face = 0u8;
        for axis in 0..2 {
            let (oc, dc, inv, lo, hi) = if axis == 0 {
                (o.x, d.x, inv.x, self.min.x, self.max.x)
            } else {
                (o.y, d.y, inv.y, self.min.y, self.max.y)
            };
            if dc.abs() < 1e-9 {
                if oc < lo || oc > hi {
                    return None;
                }
                continue;
            }
            let (mut a, mut b) = ((lo - oc) * inv, (hi - oc) * inv);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            if a > t0 {
                t0 = a;
                face = axis as u8;
            }
            t1 = t1.min(b);
            if t0 > t1 {
                return None;
            }
        }
        (t0 > 0.0).then_some((t0, face))
    }
}

/// Distance from `p` to the segment `a`-`b`, and the segment parameter of the nearest point.
pub fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> (f32, f32) {
    let ab = b - a;
    let len2 = ab.dot(ab);
    let t = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p.distance(a + ab * t), t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trip() {
        let pose = Pose {
            position: Vec2::new(3.0, -2.0),
            yaw: 0.7,
        };
        let w = pose.to_world(Vec2::new(1.5, -0.5));
        let l = pose.to_local(w);
        assert!((l.x - 1.5).abs() < 1e-5 && (l.y + 0.5).abs() < 1e-5);
    }

    #[test]
    fn boxes_overlap_only_when_touching() {
        let a = OrientedBox {
            pose: Pose::default(),
            length: 4.0,
            width: 2.0,
        };
        let mut b = a;
        b.pose.position = Vec2::new(3.9, 0.0);
        assert!(a.overlaps(&b));
        b.pose.position = Vec2::new(4.1, 0.0);
        assert!(!a.overlaps(&b));
        b.pose.yaw = std::f32::consts::FRAC_PI_2;
        b.pose.position = Vec2::new(2.9, 0.0);
        assert!(a.overlaps(&b));
    }

    #[test]
    fn ray_hits_box_face() {
        let r = Aabb {
            min: Vec2::new(10.0, -1.0),
            max: Vec2::new(12.0, 1.0),
        };
        let (t, face) = r
            .ray_entry(Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0))
            .unwrap();
        assert!((t - 10.0).abs() < 1e-5 && face == 0);
        assert!(
            r.ray_entry(Vec2::new(0.0, 0.0), Vec2::new(0.0, 1.0))
                .is_none()
        );
    }

    #[test]
    fn angles_wrap() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-6);
    }
}
