//! Expert drivers: IDM car following and MOBIL lane changing with three
//! parameter sets (conservative, normal, aggressive), per-vehicle variation,
//! and the rare behaviours of seed 000 §3.1.3 as ground-truth labels.
//!
//! IDM (Treiber et al. 2000):
//! `a = a_max·[1 − (v/v0)^4 − (s*/s)^2]`, `s* = s0 + max(0, v·T + v·Δv / (2·√(a_max·b)))`.
//! MOBIL (Kesting et al. 2007): change when
//! `ã_c − a_c + p·(ã_n − a_n + ã_o − a_o) > Δa_th ± a_bias` and the new
//! follower's braking `ã_n ≥ −b_safe`.
//!
//! This file holds the styles, parameters, IDM and labels; `decisions.rs`
//! applies them to the scene of a [`crate::traffic::Simulation`] each step.

pub(crate) mod decisions;

use crate::rng::Rng;

/// Driver style, the ground truth the driver classifier is checked against.
/// The discriminants are the Cus-GAIL discriminator labels (0 is "fake").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Style {
    Conservative = 1,
    Normal = 2,
    Aggressive = 3,
}

impl Style {
    pub const ALL: [Style; 3] = [Style::Conservative, Style::Normal, Style::Aggressive];

    pub fn name(self) -> &'static str {
        match self {
            Style::Conservative => "conservative",
            Style::Normal => "normal",
            Style::Aggressive => "aggressive",
        }
    }

    /// How much likelier than a normal driver this style is to carry a rare
    /// behaviour (seed 000 §3.1.2: aggressive drivers overtake, cut in and
    /// break rules; conservative ones rarely do).
    pub fn rare_behaviour_weight(self) -> f64 {
        match self {
            Style::Conservative => 0.2,
            Style::Normal => 1.0,
            Style::Aggressive => 3.0,
        }
    }
}

/// Parameters of one driver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverParams {
    /// Desired speed as a multiple of the speed limit.
    pub speed_factor: f64,
    /// IDM desired time gap T, s.
    pub time_gap: f64,
    /// IDM jam distance s0, m.
    pub min_gap: f64,
    /// IDM maximum acceleration a_max, m/s².
    pub max_accel: f64,
    /// IDM comfortable deceleration b, m/s².
    pub comfort_decel: f64,
    /// MOBIL politeness p.
    pub politeness: f64,
    /// MOBIL switching threshold Δa_th, m/s².
    pub change_threshold: f64,
    /// MOBIL safe deceleration b_safe imposed on the new follower, m/s².
    pub safe_decel: f64,
    /// Time to move one lane sideways, s.
    pub lane_change_time: f64,
}

impl DriverParams {
    /// The style's central parameter set.
    pub fn of_style(style: Style) -> Self {
        match style {
            Style::Conservative => Self {
                speed_factor: 0.92,
                time_gap: 1.9,
                min_gap: 2.5,
                max_accel: 1.0,
                comfort_decel: 1.5,
                politeness: 0.6,
                change_threshold: 0.35,
                safe_decel: 2.0,
                lane_change_time: 5.0,
            },
            Style::Normal => Self {
                speed_factor: 1.0,
                time_gap: 1.4,
                min_gap: 2.0,
                max_accel: 1.5,
                comfort_decel: 2.0,
                politeness: 0.3,
                change_threshold: 0.2,
                safe_decel: 3.0,
                lane_change_time: 4.0,
            },
            Style::Aggressive => Self {
                speed_factor: 1.12,
                time_gap: 0.9,
                min_gap: 1.5,
                max_accel: 2.2,
                comfort_decel: 3.0,
                politeness: 0.1,
                change_threshold: 0.1,
                safe_decel: 4.5,
                lane_change_time: 2.8,
            },
        }
    }

    /// The style's parameters, each scaled by its own log-normal factor
    /// `exp(variation·z)`, z ~ N(0, 1).
    pub fn sample(style: Style, variation: f64, rng: &mut Rng) -> Self {
        let mut p = Self::of_style(style);
        for field in [
            &mut p.speed_factor,
            &mut p.time_gap,
            &mut p.min_gap,
            &mut p.max_accel,
            &mut p.comfort_decel,
            &mut p.politeness,
            &mut p.change_threshold,
            &mut p.safe_decel,
            &mut p.lane_change_time,
        ] {
            *field *= (variation * rng.normal()).exp();
        }
        p
    }

    /// IDM acceleration at speed `v` toward desired speed `v0` behind a
    /// leader at bumper gap `gap` closing at `closing = v − v_leader`
    /// (pass `gap = f64::INFINITY` on a free road).
    #[inline]
    pub fn idm(&self, v: f64, v0: f64, gap: f64, closing: f64) -> f64 {
        let free = 1.0 - (v / v0.max(0.1)).powi(4);
        if gap == f64::INFINITY {
            return self.max_accel * free;
        }
        let desired_gap = self.min_gap
            + (v * self.time_gap + v * closing / (2.0 * (self.max_accel * self.comfort_decel).sqrt())).max(0.0);
        let ratio = desired_gap / gap.max(0.1);
        self.max_accel * (free - ratio * ratio)
    }
}

/// Rare behaviours a vehicle is disposed to (a small bit set, stored in data files).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct RareBehaviours(pub u8);

impl RareBehaviours {
    pub const OVERTAKING: u8 = 1 << 0;
    pub const CUTTING_IN: u8 = 1 << 1;
    pub const RESTRICTED_AREA: u8 = 1 << 2;
    pub const RED_LIGHT: u8 = 1 << 3;
    pub const WRONG_WAY: u8 = 1 << 4;
    /// (bit, name) for every behaviour, in bit order.
    pub const NAMES: [(u8, &'static str); 5] = [
        (Self::OVERTAKING, "overtaking"),
        (Self::CUTTING_IN, "cutting_in"),
        (Self::RESTRICTED_AREA, "restricted_area"),
        (Self::RED_LIGHT, "red_light"),
        (Self::WRONG_WAY, "wrong_way"),
    ];

    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// What a vehicle is doing in a frame: the per-frame behaviour label.
/// Discriminants are part of the data format.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Manoeuvre {
    #[default]
    LaneKeeping = 0,
    LaneChangeLeft = 1,
    LaneChangeRight = 2,
    CuttingIn = 3,
    Overtaking = 4,
    RestrictedArea = 5,
    RunningRedLight = 6,
    WrongWay = 7,
}

impl Manoeuvre {
    pub const ALL: [Manoeuvre; 8] = [
        Manoeuvre::LaneKeeping,
        Manoeuvre::LaneChangeLeft,
        Manoeuvre::LaneChangeRight,
        Manoeuvre::CuttingIn,
        Manoeuvre::Overtaking,
        Manoeuvre::RestrictedArea,
        Manoeuvre::RunningRedLight,
        Manoeuvre::WrongWay,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Manoeuvre::LaneKeeping => "lane_keeping",
            Manoeuvre::LaneChangeLeft => "lane_change_left",
            Manoeuvre::LaneChangeRight => "lane_change_right",
            Manoeuvre::CuttingIn => "cutting_in",
            Manoeuvre::Overtaking => "overtaking",
            Manoeuvre::RestrictedArea => "restricted_area",
            Manoeuvre::RunningRedLight => "running_red_light",
            Manoeuvre::WrongWay => "wrong_way",
        }
    }

    pub fn from_u8(value: u8) -> Option<Self> {
        Self::ALL.get(value as usize).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_limits() {
        let p = DriverParams::of_style(Style::Normal);
        // Free road at rest: full acceleration; at the desired speed: zero.
        assert!((p.idm(0.0, 30.0, f64::INFINITY, 0.0) - p.max_accel).abs() < 1e-12);
        assert!(p.idm(30.0, 30.0, f64::INFINITY, 0.0).abs() < 1e-12);
        // Equilibrium gap at 20 m/s behind an equally fast leader: s0 + v·T = 30 m,
        // a = 1.5·(1 − (20/30)^4 − 1) = −1.5·0.1975… = −0.2963
        assert!((p.idm(20.0, 30.0, 30.0, 0.0) + 1.5 * (20.0f64 / 30.0).powi(4)).abs() < 1e-12);
        // Closing fast on a near leader brakes hard.
        assert!(p.idm(20.0, 30.0, 10.0, 10.0) < -8.0);
    }

    #[test]
    fn styles_are_ordered_and_samples_vary() {
        let [c, n, a] = Style::ALL.map(DriverParams::of_style);
        assert!(c.time_gap > n.time_gap && n.time_gap > a.time_gap);
        assert!(c.speed_factor < n.speed_factor && n.speed_factor < a.speed_factor);
        let mut rng = Rng::new(3);
        let x = DriverParams::sample(Style::Normal, 0.1, &mut rng);
        let y = DriverParams::sample(Style::Normal, 0.1, &mut rng);
        assert_ne!(x, y);
        assert!((x.time_gap / n.time_gap).ln().abs() < 0.5);
        assert_eq!(DriverParams::sample(Style::Normal, 0.0, &mut rng), n);
    }

    #[test]
    fn manoeuvre_codes_round_trip() {
        for m in Manoeuvre::ALL {
            assert_eq!(Manoeuvre::from_u8(m as u8), Some(m));
        }
        assert_eq!(Manoeuvre::from_u8(8), None);
    }
}
