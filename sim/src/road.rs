//! The road: a reference line with a lane layout that changes along it.
//!
//! Positions are in the road frame (s, d): `s` is the arc length along the
//! reference line, `d` the lateral offset, positive to the left. Lanes sit at
//! fixed lateral slots (`center`) and exist over an interval of `s`, so a lane
//! that starts (on-ramp) or ends (lane drop, off-ramp) never shifts its
//! neighbours sideways. World (x, y) is derived from (s, d) for output only.
//!
//! Everything here is immutable after [`crate::scenario`] builds it; queries
//! are cheap enough for the per-vehicle, per-step hot loop (a handful of lanes
//! and pieces, linear scans).

/// One piece of the reference line: a straight (`curvature == 0`) or an arc of
/// constant curvature (1/m, positive turning left).
#[derive(Clone, Debug, PartialEq)]
pub struct Piece {
    pub length: f64,
    pub curvature: f64,
}

#[derive(Clone, Debug)]
struct PlacedPiece {
    s0: f64,
    length: f64,
    curvature: f64,
    x0: f64,
    y0: f64,
    heading0: f64,
}

/// The reference line built from pieces laid end to end from the origin,
/// heading along +x. Beyond either end it continues straight.
#[derive(Clone, Debug)]
pub struct ReferenceLine {
    pieces: Vec<PlacedPiece>,
    length: f64,
}

/// A point of the reference line: world position and tangent heading (rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

impl ReferenceLine {
    pub fn new(pieces: &[Piece]) -> Self {
        let (mut s0, mut x0, mut y0, mut heading0) = (0.0, 0.0, 0.0, 0.0);
        let mut placed = Vec::with_capacity(pieces.len());
        for piece in pieces {
            let p = PlacedPiece { s0, length: piece.length, curvature: piece.curvature, x0, y0, heading0 };
            let end = p.pose(piece.length);
            (x0, y0, heading0) = (end.x, end.y, end.heading);
            s0 += piece.length;
            placed.push(p);
        }
        Self { pieces: placed, length: s0 }
    }

    pub fn length(&self) -> f64 {
        self.length
    }

    fn piece_at(&self, s: f64) -> &PlacedPiece {
        let i = self.pieces.partition_point(|p| p.s0 <= s).saturating_sub(1);
        &self.pieces[i]
    }

    /// Curvature at `s` (0 beyond the ends).
    pub fn curvature_at(&self, s: f64) -> f64 {
        if s < 0.0 || s >= self.length { 0.0 } else { self.piece_at(s).curvature }
    }

    /// Pose of the reference line at `s`, extended straight beyond the ends.
    pub fn pose_at(&self, s: f64) -> Pose {
        if s >= self.length {
            let last = self.pieces.last().expect("a reference line has pieces");
            let end = last.pose(last.length);
            let ds = s - self.length;
            return Pose { x: end.x + ds * end.heading.cos(), y: end.y + ds * end.heading.sin(), heading: end.heading };
        }
        if s < 0.0 {
            let first = &self.pieces[0];
            return Pose { x: first.x0 + s * first.heading0.cos(), y: first.y0 + s * first.heading0.sin(), heading: first.heading0 };
        }
        let p = self.piece_at(s);
        p.pose(s - p.s0)
    }

    /// World position of the road-frame point (s, d).
    pub fn to_world(&self, s: f64, d: f64) -> (f64, f64) {
        let pose = self.pose_at(s);
        let (sin, cos) = pose.heading.sin_cos();
        (pose.x - d * sin, pose.y + d * cos)
    }
}

impl PlacedPiece {
    fn pose(&self, ds: f64) -> Pose {
        let heading = self.heading0 + self.curvature * ds;
        if self.curvature.abs() < 1e-12 {
            let (sin, cos) = self.heading0.sin_cos();
            Pose { x: self.x0 + ds * cos, y: self.y0 + ds * sin, heading }
        } else {
            let k = self.curvature;
            Pose {
                x: self.x0 + (heading.sin() - self.heading0.sin()) / k,
                y: self.y0 - (heading.cos() - self.heading0.cos()) / k,
                heading,
            }
        }
    }
}

/// What a lane is for; decides who may use it and what happens at its end.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LaneKind {
    /// An ordinary through lane (it may still end: a lane drop).
    Driving,
    /// An on-ramp acceleration lane: it ends, its vehicles must merge.
    Acceleration,
    /// An off-ramp lane: vehicles that reach its end leave the road.
    Exit,
    /// Shoulder, emergency lane or hatched gore: drivable but forbidden.
    Restricted,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineStyle {
    Solid,
    Dashed,
    DoubleSolid,
    None,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineColour {
    White,
    Yellow,
}

/// A lane line over an interval of `s`.
#[derive(Clone, Debug, PartialEq)]
pub struct LineSpan {
    pub from: f64,
    pub to: f64,
    pub style: LineStyle,
    pub colour: LineColour,
}

#[derive(Clone, Debug)]
pub struct Lane {
    pub id: String,
    pub kind: LaneKind,
    pub center: f64,
    pub width: f64,
    pub from: f64,
    pub to: f64,
    /// Overrides the road's speed limit on this lane.
    pub speed_limit: Option<f64>,
    pub left_line: Vec<LineSpan>,
    pub right_line: Vec<LineSpan>,
}

impl Lane {
    pub fn exists_at(&self, s: f64) -> bool {
        s >= self.from && s < self.to
    }

    pub fn contains_d(&self, d: f64) -> bool {
        (d - self.center).abs() <= 0.5 * self.width
    }

    /// Style of the left (`left = true`) or right line at `s`; `None` outside
    /// every span.
    pub fn line_at(&self, left: bool, s: f64) -> Option<&LineSpan> {
        let spans = if left { &self.left_line } else { &self.right_line };
        spans.iter().find(|l| s >= l.from && s < l.to)
    }

    /// May a driver who obeys the markings cross this lane's line on that side at `s`?
    pub fn may_cross(&self, left: bool, s: f64) -> bool {
        matches!(self.line_at(left, s).map(|l| l.style), Some(LineStyle::Dashed | LineStyle::None) | None)
    }
}

/// The four sign classes of the Cus-GAIL paper (seed 000 §3.1.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SignClass {
    Warning,
    Prohibition,
    Directional,
    Guide,
}

impl SignClass {
    pub const ALL: [SignClass; 4] = [SignClass::Warning, SignClass::Prohibition, SignClass::Directional, SignClass::Guide];
}

#[derive(Clone, Debug)]
pub struct Sign {
    pub s: f64,
    pub class: SignClass,
    /// What it says, e.g. "merge_ahead", "no_overtaking"; for people and files.
    pub name: String,
}

/// Signal aspect shown to approaching traffic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SignalState {
    Green,
    Yellow,
    Red,
}

/// A fixed-time traffic signal with a stop line across all lanes at `s`.
#[derive(Clone, Debug)]
pub struct Signal {
    pub s: f64,
    pub green: f64,
    pub yellow: f64,
    pub red: f64,
    pub offset: f64,
}

impl Signal {
    pub fn state_at(&self, time: f64) -> SignalState {
        let cycle = self.green + self.yellow + self.red;
        let phase = (time + self.offset).rem_euclid(cycle);
        if phase < self.green {
            SignalState::Green
        } else if phase < self.green + self.yellow {
            SignalState::Yellow
        } else {
            SignalState::Red
        }
    }
}

/// Kinds of road section a scenario marks explicitly.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZoneKind {
    Merge,
    Diverge,
}

#[derive(Clone, Debug)]
pub struct Zone {
    pub kind: ZoneKind,
    pub from: f64,
    pub to: f64,
}

/// Road type at a vehicle's position: the conditional-imitation command that
/// selects one policy branch (design §4). The discriminants are the branch
/// indices and are part of the data format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum RoadType {
    Main = 0,
    Merge = 1,
    Diverge = 2,
    Ramp = 3,
    SignalApproach = 4,
}

impl RoadType {
    pub const COUNT: usize = 5;
    pub const ALL: [RoadType; 5] = [RoadType::Main, RoadType::Merge, RoadType::Diverge, RoadType::Ramp, RoadType::SignalApproach];

    pub fn name(self) -> &'static str {
        match self {
            RoadType::Main => "main",
            RoadType::Merge => "merge",
            RoadType::Diverge => "diverge",
            RoadType::Ramp => "ramp",
            RoadType::SignalApproach => "signal_approach",
        }
    }
}

/// Capacity limits that keep per-step queries allocation-free.
pub const MAX_LANES: usize = 12;

/// How far ahead signs and signals count as "ahead" for drivers and features.
pub const LOOKAHEAD_M: f64 = 150.0;

/// A validated road. Lanes are sorted by `center`, right to left.
#[derive(Clone, Debug)]
pub struct Road {
    pub reference: ReferenceLine,
    pub lanes: Vec<Lane>,
    pub default_speed_limit: f64,
    /// Road-wide speed limit pieces (from, to, limit), applied where no lane override.
    pub speed_limits: Vec<(f64, f64, f64)>,
    pub signs: Vec<Sign>,
    pub signals: Vec<Signal>,
    pub zones: Vec<Zone>,
}

impl Road {
    pub fn length(&self) -> f64 {
        self.reference.length()
    }

    /// Index of the lane that holds the point (s, d), if any.
    pub fn lane_at(&self, s: f64, d: f64) -> Option<usize> {
        self.lanes.iter().position(|l| l.exists_at(s) && l.contains_d(d))
    }

    pub fn speed_limit(&self, lane: usize, s: f64) -> f64 {
        if let Some(limit) = self.lanes[lane].speed_limit {
            return limit;
        }
        self.speed_limits
            .iter()
            .find(|(from, to, _)| s >= *from && s < *to)
            .map_or(self.default_speed_limit, |p| p.2)
    }

    /// Lateral neighbour of `lane` that exists at `s`: the next slot to the
    /// left (`left = true`) or right whose lane touches this one.
    pub fn neighbour(&self, lane: usize, left: bool, s: f64) -> Option<usize> {
        let me = &self.lanes[lane];
        let touching = |other: &Lane| {
            other.exists_at(s) && ((other.center - me.center).abs() - 0.5 * (other.width + me.width)).abs() < 0.05
        };
        if left {
            (lane + 1..self.lanes.len()).find(|&i| self.lanes[i].center > me.center && touching(&self.lanes[i]))
        } else {
            (0..lane).rev().find(|&i| self.lanes[i].center < me.center && touching(&self.lanes[i]))
        }
    }

    /// Right and left edges (d) of the drivable area that contains `d` at
    /// `s`, joining lanes that touch; `None` if `d` is off-road.
    pub fn drivable_interval(&self, s: f64, d: f64) -> Option<(f64, f64)> {
        const TOUCH_M: f64 = 0.05;
        // Lanes are sorted by center and cannot overlap where they coexist, so
        // one pass in order merges touching lanes without allocating.
        let mut current: Option<(f64, f64)> = None;
        for lane in self.lanes.iter().filter(|l| l.exists_at(s)) {
            let (a, b) = (lane.center - 0.5 * lane.width, lane.center + 0.5 * lane.width);
            current = match current {
                Some((lo, hi)) if a <= hi + TOUCH_M => Some((lo, hi.max(b))),
                Some((lo, hi)) if lo <= d && d <= hi => return Some((lo, hi)),
                _ => Some((a, b)),
            };
        }
        current.filter(|&(lo, hi)| lo <= d && d <= hi)
    }

    /// The nearest signal whose stop line is ahead of `s` within `range`.
    pub fn signal_ahead(&self, s: f64, range: f64) -> Option<&Signal> {
        self.signals.iter().filter(|g| g.s >= s && g.s - s <= range).min_by(|a, b| a.s.total_cmp(&b.s))
    }

    /// The conditional-imitation command at a position (design §4): a marked
    /// merge or diverge zone wins, then a signal ahead, then ramp lanes.
    pub fn road_type(&self, lane: Option<usize>, s: f64) -> RoadType {
        if let Some(zone) = self.zones.iter().find(|z| s >= z.from && s < z.to) {
            return match zone.kind {
                ZoneKind::Merge => RoadType::Merge,
                ZoneKind::Diverge => RoadType::Diverge,
            };
        }
        if self.signal_ahead(s, LOOKAHEAD_M).is_some() {
            return RoadType::SignalApproach;
        }
        match lane.map(|i| self.lanes[i].kind) {
            Some(LaneKind::Acceleration | LaneKind::Exit) => RoadType::Ramp,
            _ => RoadType::Main,
        }
    }

    /// Which sign classes stand ahead within [`LOOKAHEAD_M`].
    pub fn signs_ahead(&self, s: f64) -> [bool; 4] {
        let mut seen = [false; 4];
        for sign in self.signs.iter().filter(|g| g.s >= s && g.s - s <= LOOKAHEAD_M) {
            seen[sign.class as usize] = true;
        }
        seen
    }
}
