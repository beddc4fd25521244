//! Vehicle state, the kinematic model and oriented-box geometry.
//!
//! The model is a kinematic unicycle in the road frame, driven by the action
//! (longitudinal acceleration a, yaw rate ω) — the same two numbers the
//! policy outputs and the inverse kinematics derive from trajectories:
//!
//! ```text
//! v'  = max(0, v + a·dt)
//! ṡ   = v'·cos ψ / (1 − κ(s)·d)      d' = d + v'·sin ψ·dt
//! ψ'  = ψ + (ω − κ(s)·ṡ)·dt          (ψ: heading relative to the reference line)
//! ```
//!
//! so the world heading θ = θ_ref(s) + ψ turns at exactly ω.

/// Stable vehicle identifier within one simulation run.
pub type VehicleId = u32;

/// Control of one vehicle for one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Action {
    /// Longitudinal acceleration, m/s².
    pub acceleration: f64,
    /// World yaw rate, rad/s, positive turning left.
    pub yaw_rate: f64,
}

/// Physical bounds applied to every action before it moves a vehicle.
pub const MAX_ACCELERATION: f64 = 4.0;
pub const MAX_DECELERATION: f64 = 9.0;
pub const MAX_YAW_RATE: f64 = 0.6;

impl Action {
    pub fn clamped(self) -> Self {
        Self {
            acceleration: self.acceleration.clamp(-MAX_DECELERATION, MAX_ACCELERATION),
            yaw_rate: self.yaw_rate.clamp(-MAX_YAW_RATE, MAX_YAW_RATE),
        }
    }
}

/// Where a vehicle is and how it moves, in the road frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Motion {
    pub s: f64,
    pub d: f64,
    /// Heading relative to the reference line, rad.
    pub heading: f64,
    pub speed: f64,
    /// The acceleration and yaw rate applied in the last step.
    pub acceleration: f64,
    pub yaw_rate: f64,
}

impl Motion {
    /// Advances by one step of `dt` under `action` (clamped to the physical
    /// bounds) on a reference line of curvature `curvature` at `s`.
    #[inline]
    pub fn advance(&mut self, action: Action, curvature: f64, dt: f64) {
        self.advance_with_heading_sin_cos(action, curvature, dt, self.heading.sin_cos());
    }

    /// [`Self::advance`] for a caller that already holds `self.heading.sin_cos()`.
    #[inline]
    pub fn advance_with_heading_sin_cos(&mut self, action: Action, curvature: f64, dt: f64, (sin, cos): (f64, f64)) {
        let action = action.clamped();
        let speed = (self.speed + action.acceleration * dt).max(0.0);
        self.acceleration = (speed - self.speed) / dt;
        self.speed = speed;
        self.yaw_rate = action.yaw_rate;
        let s_dot = speed * cos / (1.0 - curvature * self.d);
        self.s += s_dot * dt;
        self.d += speed * sin * dt;
        self.heading += (action.yaw_rate - curvature * s_dot) * dt;
    }

    /// Longitudinal speed along the road, m/s (negative when driving against it).
    #[inline]
    pub fn speed_along(&self) -> f64 {
        self.speed * self.heading.cos()
    }
}

/// An oriented rectangle in the road frame. Collision tests use (s, d)
/// directly: over the few metres between touching vehicles the road's
/// curvature (radius ≥ 10 m, in practice hundreds) bends the frame negligibly.
#[derive(Clone, Copy, Debug)]
pub struct OrientedBox {
    pub s: f64,
    pub d: f64,
    pub heading: f64,
    pub half_length: f64,
    pub half_width: f64,
}

impl OrientedBox {
    /// Half of the box's extent across the road (in d).
    #[inline]
    pub fn lateral_half_extent(&self) -> f64 {
        self.lateral_half_extent_with_heading_sin_cos(self.heading.sin_cos())
    }

    /// [`Self::lateral_half_extent`] for a caller that already holds `self.heading.sin_cos()`.
    #[inline]
    pub fn lateral_half_extent_with_heading_sin_cos(&self, (sin, cos): (f64, f64)) -> f64 {
        (self.half_length * sin).abs() + (self.half_width * cos).abs()
    }

    /// Separating-axis test of two rectangles.
    pub fn overlaps(&self, other: &OrientedBox) -> bool {
        let reach = self.half_length + self.half_width + other.half_length + other.half_width;
        let (ds, dd) = (other.s - self.s, other.d - self.d);
        if ds.abs() > reach || dd.abs() > reach {
            return false;
        }
        let axes = |b: &OrientedBox| {
            let (sin, cos) = b.heading.sin_cos();
            [(cos, sin), (-sin, cos)]
        };
        let (a_axes, b_axes) = (axes(self), axes(other));
        let radius = |b: &OrientedBox, own: &[(f64, f64); 2], axis: (f64, f64)| {
            b.half_length * (own[0].0 * axis.0 + own[0].1 * axis.1).abs()
                + b.half_width * (own[1].0 * axis.0 + own[1].1 * axis.1).abs()
        };
        a_axes.iter().chain(b_axes.iter()).all(|&axis| {
            let distance = (ds * axis.0 + dd * axis.1).abs();
            distance <= radius(self, &a_axes, axis) + radius(other, &b_axes, axis)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_constant_acceleration_matches_closed_form() {
        let mut m = Motion { speed: 10.0, ..Motion::default() };
        for _ in 0..10 {
            m.advance(Action { acceleration: 1.0, yaw_rate: 0.0 }, 0.0, 0.1);
        }
        // Semi-implicit Euler: s = Σ_{k=1..10} (10 + 0.1k)·0.1 = 10 + 0.055·10 = 10.55
        assert!((m.speed - 11.0).abs() < 1e-12);
        assert!((m.s - 10.55).abs() < 1e-12);
        assert_eq!(m.d, 0.0);
    }

    #[test]
    fn following_a_curve_keeps_relative_heading_and_offset() {
        // Yaw rate = κ·v keeps a vehicle on the reference line of curvature κ.
        let (k, v) = (1.0 / 200.0, 20.0);
        let mut m = Motion { speed: v, ..Motion::default() };
        for _ in 0..100 {
            m.advance(Action { acceleration: 0.0, yaw_rate: k * v }, k, 0.1);
        }
        assert!(m.heading.abs() < 1e-12 && m.d.abs() < 1e-12);
        assert!((m.s - 200.0).abs() < 1e-9);
    }

    #[test]
    fn speed_never_goes_negative_and_actions_are_clamped() {
        let mut m = Motion { speed: 0.5, ..Motion::default() };
        m.advance(Action { acceleration: -50.0, yaw_rate: 3.0 }, 0.0, 0.1);
        assert_eq!(m.speed, 0.0);
        assert!((m.acceleration + 5.0).abs() < 1e-12); // 0.5 m/s lost in 0.1 s
        assert_eq!(m.yaw_rate, MAX_YAW_RATE);
    }

    #[test]
    fn oriented_boxes() {
        let car = |s, d, heading| OrientedBox { s, d, heading, half_length: 2.25, half_width: 0.9 };
        assert!(car(0.0, 0.0, 0.0).overlaps(&car(4.0, 0.0, 0.0)));
        assert!(!car(0.0, 0.0, 0.0).overlaps(&car(4.6, 0.0, 0.0)));
        assert!(!car(0.0, 0.0, 0.0).overlaps(&car(0.0, 1.9, 0.0)));
        // Rotated 90°: its long side now spans d ∈ [-2.25, 2.25], so it reaches a car 2.5 m to the side
        // only with its half-width of 0.9 m in s; corners alone decide.
        assert!(car(0.0, 0.0, 0.0).overlaps(&car(0.0, 3.0, std::f64::consts::FRAC_PI_2)));
        assert!(!car(0.0, 0.0, 0.0).overlaps(&car(0.0, 3.2, std::f64::consts::FRAC_PI_2)));
        // A 45° box whose bounding square overlaps but whose body does not (SAT needs its own axes).
        // Axis-aligned bounds overlap (s: 4.0 − 2.23 < 2.25, d: 2.8 − 2.23 < 0.9); its long axis separates them.
        assert!(!car(0.0, 0.0, 0.0).overlaps(&car(4.0, 2.8, std::f64::consts::FRAC_PI_4)));
        assert!(car(0.0, 0.0, 0.0).overlaps(&car(3.5, 2.3, std::f64::consts::FRAC_PI_4)));
        assert!((car(0.0, 0.0, std::f64::consts::FRAC_PI_2).lateral_half_extent() - 2.25).abs() < 1e-12);
    }
}
