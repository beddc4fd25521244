//! The road: a reference line with a lane layout that changes along it.
//!
//! Positions are in the road frame (s, d): `s` is the arc length along the
//! reference line, `d` the lateral offset, positive to the left. Lanes sit at
//! fixed lateral slots (`center`) and exist over an interval of `s`, so a lane
//! that starts (on-ramp) or ends (lane drop, off-ramp) never shifts its
//! neighbours sideways. World (x, y) is derived from (s, d) for output only.
//!
//! Everything here is immutable after [`crate::scenario`] builds it. The
//! queries are linear scans over a handful of lanes, spans and pieces; for
//! the per-vehicle, per-step hot loop, [`RoadSections`] answers those that
//! depend on `s` alone once per stretch of road where they cannot change.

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
    /// The pieces laid from the origin, heading along +x.
    pub fn new(pieces: &[Piece]) -> Self {
        Self::starting_at(Pose { x: 0.0, y: 0.0, heading: 0.0 }, pieces)
    }

    /// The pieces laid from `start` (a road in another map's coordinates,
    /// e.g. one fitted to recorded tracks).
    pub fn starting_at(start: Pose, pieces: &[Piece]) -> Self {
        let (mut s0, mut x0, mut y0, mut heading0) = (0.0, start.x, start.y, start.heading);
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
            return Pose {
                x: first.x0 + s * first.heading0.cos(),
                y: first.y0 + s * first.heading0.sin(),
                heading: first.heading0,
            };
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

    /// The road-frame point (s, d) of the world position (x, y): the
    /// inverse of [`Self::to_world`] for points nearer the reference line
    /// than the radius of any arc. Each piece offers the foot of the
    /// perpendicular from the point, clamped to the piece (the first and
    /// last pieces extend straight beyond the ends, as `pose_at` does); the
    /// piece whose foot needed the least clamping wins, then the one nearer
    /// the point (the inside of a bend is covered by two pieces).
    pub fn to_road(&self, x: f64, y: f64) -> (f64, f64) {
        let last = self.pieces.len() - 1;
        let mut best = (f64::INFINITY, f64::INFINITY, 0.0, 0.0);
        for (i, p) in self.pieces.iter().enumerate() {
            let ds = p.foot(x, y);
            let low = if i == 0 { f64::NEG_INFINITY } else { 0.0 };
            let high = if i == last { f64::INFINITY } else { p.length };
            let clamped = ds.clamp(low, high);
            let s = p.s0 + clamped;
            let pose = self.pose_at(s);
            let (sin, cos) = pose.heading.sin_cos();
            let d = -(x - pose.x) * sin + (y - pose.y) * cos;
            let candidate = ((ds - clamped).abs(), d.abs(), s, d);
            if (candidate.0, candidate.1) < (best.0, best.1) {
                best = candidate;
            }
        }
        (best.2, best.3)
    }
}

impl PlacedPiece {
    /// Arc length from the piece's start to the foot of the perpendicular
    /// from (x, y), unclamped (an arc's within half a turn of its middle).
    fn foot(&self, x: f64, y: f64) -> f64 {
        let (sin, cos) = self.heading0.sin_cos();
        if self.curvature.abs() < 1e-12 {
            return (x - self.x0) * cos + (y - self.y0) * sin;
        }
        // The arc's centre, 1/k to the left of its start; the point's
        // heading around it gives the arc length.
        let k = self.curvature;
        let (cx, cy) = (self.x0 - sin / k, self.y0 + cos / k);
        let turn = k.signum();
        let heading = (turn * (x - cx)).atan2(-turn * (y - cy));
        let middle = self.heading0 + k * self.length / 2.0;
        let unwrapped = middle + crate::kinematics::wrap_angle(heading - middle);
        (unwrapped - self.heading0) / k
    }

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
        may_cross(self.line_at(left, s))
    }
}

/// May a driver who obeys the markings cross this line (`None`: no line)?
pub fn may_cross(line: Option<&LineSpan>) -> bool {
    matches!(line.map(|l| l.style), Some(LineStyle::Dashed | LineStyle::None) | None)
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
    pub const ALL: [SignClass; 4] =
        [SignClass::Warning, SignClass::Prohibition, SignClass::Directional, SignClass::Guide];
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
    pub const ALL: [RoadType; 5] =
        [RoadType::Main, RoadType::Merge, RoadType::Diverge, RoadType::Ramp, RoadType::SignalApproach];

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

/// The conditional-imitation command (seed 000 §3.1.1: prior knowledge of
/// the road type and the traffic signs ahead, design §4): which policy
/// branch drives a vehicle. One table, the first row that holds wins:
///
/// | branch | command | holds when |
/// |---:|---|---|
/// | 4 | `merge_zone` | in a marked merge zone |
/// | 5 | `diverge_zone` | in a marked diverge zone |
/// | 7 | `signal_approach` | a signal's stop line within [`LOOKAHEAD_M`] ahead |
/// | 6 | `ramp` | on an acceleration or exit lane |
/// | 1 | `warning_ahead` | a warning sign within [`LOOKAHEAD_M`] ahead |
/// | 2 | `prohibition_ahead` | a prohibition sign (speed limit, no shoulder) ahead |
/// | 3 | `guidance_ahead` | a directional or guide sign ahead |
/// | 0 | `main_road` | none of the above |
///
/// Road type first (the first four rows are [`RoadType`] itself), then the
/// sign classes by urgency. The discriminants are the branch indices and
/// are part of the data format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Command {
    MainRoad = 0,
    WarningAhead = 1,
    ProhibitionAhead = 2,
    GuidanceAhead = 3,
    MergeZone = 4,
    DivergeZone = 5,
    Ramp = 6,
    SignalApproach = 7,
}

impl Command {
    pub const COUNT: usize = 8;
    pub const ALL: [Command; 8] = [
        Command::MainRoad,
        Command::WarningAhead,
        Command::ProhibitionAhead,
        Command::GuidanceAhead,
        Command::MergeZone,
        Command::DivergeZone,
        Command::Ramp,
        Command::SignalApproach,
    ];

    /// The command of a road type with `signs_ahead` ([`Road::signs_ahead`],
    /// in [`SignClass`] order).
    pub fn of(road_type: RoadType, signs_ahead: [bool; 4]) -> Command {
        match road_type {
            RoadType::Merge => Command::MergeZone,
            RoadType::Diverge => Command::DivergeZone,
            RoadType::SignalApproach => Command::SignalApproach,
            RoadType::Ramp => Command::Ramp,
            RoadType::Main => match signs_ahead {
                [true, _, _, _] => Command::WarningAhead,
                [_, true, _, _] => Command::ProhibitionAhead,
                [_, _, true, _] | [_, _, _, true] => Command::GuidanceAhead,
                _ => Command::MainRoad,
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Command::MainRoad => "main_road",
            Command::WarningAhead => "warning_ahead",
            Command::ProhibitionAhead => "prohibition_ahead",
            Command::GuidanceAhead => "guidance_ahead",
            Command::MergeZone => "merge_zone",
            Command::DivergeZone => "diverge_zone",
            Command::Ramp => "ramp",
            Command::SignalApproach => "signal_approach",
        }
    }

    /// The name of branch `index`, or "branch N" outside the table.
    pub fn name_of(index: u32) -> String {
        Command::ALL.get(index as usize).map_or_else(|| format!("branch {index}"), |c| c.name().to_string())
    }
}

/// Where the test that a sign or signal at `at` lies ahead within
/// [`LOOKAHEAD_M`] (`at >= s && at - s <= LOOKAHEAD_M`) turns true and false
/// again as `s` grows: the least `s` with `at - s <= LOOKAHEAD_M` as floating
/// point rounds it, and the first `s` past `at`. Empty for a non-finite `at`,
/// where the test never changes.
fn lookahead_cuts(at: f64) -> Vec<f64> {
    if !at.is_finite() {
        return Vec::new();
    }
    // `at - s` only falls as `s` grows, so the test is false below some `s`
    // and true from it on: bisect for it down to neighbouring doubles.
    let within = |s: f64| at - s <= LOOKAHEAD_M;
    let (mut below, mut from) = (at - 2.0 * LOOKAHEAD_M, at);
    assert!(!within(below) && within(from), "a sign or signal at s = {at} lies too far out to place its lookahead");
    loop {
        let middle = below + (from - below) / 2.0;
        if middle == below || middle == from {
            return vec![from, at.next_up()];
        }
        if within(middle) {
            from = middle;
        } else {
            below = middle;
        }
    }
}

/// The first of the drivable `areas` that contains `d`.
fn first_containing(mut areas: impl Iterator<Item = (f64, f64)>, d: f64) -> Option<(f64, f64)> {
    areas.find(|&(lo, hi)| lo <= d && d <= hi)
}

/// Capacity limits that keep per-step queries allocation-free.
pub const MAX_LANES: usize = 12;

/// How far a footprint may reach over the drivable area's edge (wheels over
/// the edge line) before it is off the road.
pub const OFF_ROAD_TOLERANCE_M: f64 = 0.5;

/// Whether a footprint centred at `d`, reaching `half` across the road, lies
/// outside `interval`, the drivable area holding `d` (None: none holds it).
pub fn footprint_outside(interval: Option<(f64, f64)>, d: f64, half: f64) -> bool {
    match interval {
        None => true,
        Some((lo, hi)) => d - half < lo - OFF_ROAD_TOLERANCE_M || d + half > hi + OFF_ROAD_TOLERANCE_M,
    }
}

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

    /// The lanes at `s` that traffic may use (all but restricted ones), right to left.
    pub fn open_lanes(&self, s: f64) -> impl Iterator<Item = &Lane> {
        self.lanes.iter().filter(move |l| l.exists_at(s) && l.kind != LaneKind::Restricted)
    }

    /// Index of the lane that holds the point (s, d), if any.
    pub fn lane_at(&self, s: f64, d: f64) -> Option<usize> {
        self.lanes.iter().position(|l| l.exists_at(s) && l.contains_d(d))
    }

    pub fn speed_limit(&self, lane: usize, s: f64) -> f64 {
        if let Some(limit) = self.lanes[lane].speed_limit {
            return limit;
        }
        self.speed_limits.iter().find(|(from, to, _)| s >= *from && s < *to).map_or(self.default_speed_limit, |p| p.2)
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
        first_containing(self.drivable_areas(s), d)
    }

    /// The drivable areas at `s`, right to left, as (right edge, left edge):
    /// runs of lanes that touch.
    fn drivable_areas(&self, s: f64) -> impl Iterator<Item = (f64, f64)> + '_ {
        const TOUCH_M: f64 = 0.05;
        // Lanes are sorted by center and cannot overlap where they coexist, so
        // one pass in order merges touching lanes without allocating.
        let mut lanes = self
            .lanes
            .iter()
            .filter(move |l| l.exists_at(s))
            .map(|l| (l.center - 0.5 * l.width, l.center + 0.5 * l.width))
            .peekable();
        std::iter::from_fn(move || {
            let (lo, mut hi) = lanes.next()?;
            while let Some(&(a, b)) = lanes.peek()
                && a <= hi + TOUCH_M
            {
                hi = hi.max(b);
                lanes.next();
            }
            Some((lo, hi))
        })
    }

    /// Whether a footprint centred at (`s`, `d`) and reaching `half` across
    /// the road has left the drivable area (beyond [`OFF_ROAD_TOLERANCE_M`]),
    /// as the simulation's off-road departures judge it.
    pub fn footprint_off_road(&self, s: f64, d: f64, half: f64) -> bool {
        footprint_outside(self.drivable_interval(s, d), d, half)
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

    /// The CIL command at a position ([`Command`]).
    pub fn command(&self, lane: Option<usize>, s: f64) -> Command {
        Command::of(self.road_type(lane, s), self.signs_ahead(s))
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

/// The road cut at every `s` where a lane, a lane line, a speed-limit piece,
/// a zone or a piece of the reference line begins or ends, and where a sign
/// or a signal comes within [`LOOKAHEAD_M`] or is passed. Between two cuts,
/// the [`Road`] queries that depend on `s` alone (which lanes exist, their
/// neighbours, lines, speed limits and road types, the curvature, the
/// drivable areas, the signs and signal ahead) cannot change, so each section
/// holds their answers, computed by those very queries at the section's
/// start: the same values, bit for bit, for an index instead of scans over
/// lanes, spans, pieces and signs in the per-vehicle hot loop.
#[derive(Clone, Debug)]
pub struct RoadSections {
    /// Where each section starts, ascending; the first is −∞, so that every
    /// position but NaN lies in one.
    starts: Vec<f64>,
    /// One per start, then one with the answers for a NaN position.
    sections: Vec<Section>,
}

/// The answers of the [`Road`] queries over one section of road.
#[derive(Clone, Debug)]
pub struct Section {
    /// [`ReferenceLine::curvature_at`].
    pub curvature: f64,
    /// Per lane, in the road's lane order.
    pub lanes: Vec<SectionLane>,
    /// The lanes that exist here, in order.
    pub existing_lanes: Vec<usize>,
    /// [`Road::drivable_interval`]'s areas, right to left.
    drivable_areas: Vec<(f64, f64)>,
    /// [`Road::signs_ahead`].
    pub signs_ahead: [bool; 4],
    /// [`Road::signal_ahead`] within [`LOOKAHEAD_M`], as an index into [`Road::signals`].
    pub signal_ahead: Option<usize>,
    /// [`Road::road_type`] off every lane.
    pub road_type_off_lanes: RoadType,
    /// How many [`Road::open_lanes`] there are.
    pub open_lanes: usize,
}

/// One lane over a [`Section`].
#[derive(Clone, Debug)]
pub struct SectionLane {
    /// [`Lane::exists_at`].
    pub exists: bool,
    /// [`Road::speed_limit`].
    pub speed_limit: f64,
    /// [`Road::neighbour`] on the right (`[0]`) and on the left (`[1]`).
    pub neighbours: [Option<usize>; 2],
    /// [`Lane::line_at`] on the right (`[0]`) and on the left (`[1]`).
    pub lines: [Option<LineSpan>; 2],
    /// [`Road::road_type`] on this lane.
    pub road_type: RoadType,
    /// How many [`Road::open_lanes`] lie to the right of this lane.
    pub open_lanes_to_the_right: usize,
}

impl RoadSections {
    /// The sections of `road`, which must not change afterwards.
    pub fn new(road: &Road) -> Self {
        let piece_starts = road.reference.pieces.iter().map(|p| p.s0);
        let spans =
            road.lanes.iter().flat_map(|l| l.left_line.iter().chain(&l.right_line)).flat_map(|l| [l.from, l.to]);
        let mut starts: Vec<f64> = [f64::NEG_INFINITY, 0.0, road.length()]
            .into_iter()
            .chain(piece_starts)
            .chain(road.lanes.iter().flat_map(|l| [l.from, l.to]))
            .chain(spans)
            .chain(road.speed_limits.iter().flat_map(|&(from, to, _)| [from, to]))
            .chain(road.zones.iter().flat_map(|z| [z.from, z.to]))
            .chain(road.signs.iter().map(|g| g.s).chain(road.signals.iter().map(|g| g.s)).flat_map(lookahead_cuts))
            .filter(|s| !s.is_nan())
            .collect();
        starts.sort_by(f64::total_cmp);
        starts.dedup_by(|a, b| a == b);
        let sections = starts.iter().chain([&f64::NAN]).map(|&s| Section::at(road, s)).collect();
        Self { starts, sections }
    }

    /// Index of the section that holds `s`.
    pub fn locate(&self, s: f64) -> usize {
        if s.is_nan() { self.sections.len() - 1 } else { self.starts.partition_point(|&start| start <= s) - 1 }
    }

    /// [`Self::locate`] by a walk from section `near`: cheaper for a
    /// position that moved a little, which rarely leaves its section.
    pub fn locate_from(&self, s: f64, near: usize) -> usize {
        if s.is_nan() {
            return self.sections.len() - 1;
        }
        let mut at = near.min(self.starts.len() - 1);
        while at + 1 < self.starts.len() && self.starts[at + 1] <= s {
            at += 1;
        }
        // The first start is −∞, so this stops there at the latest.
        while self.starts[at] > s {
            at -= 1;
        }
        at
    }

    /// The section at `index`, from [`Self::locate`].
    pub fn section(&self, index: usize) -> &Section {
        &self.sections[index]
    }
}

impl Section {
    fn at(road: &Road, s: f64) -> Self {
        let lanes = (0..road.lanes.len())
            .map(|l| {
                let lane = &road.lanes[l];
                SectionLane {
                    exists: lane.exists_at(s),
                    speed_limit: road.speed_limit(l, s),
                    neighbours: [road.neighbour(l, false, s), road.neighbour(l, true, s)],
                    lines: [lane.line_at(false, s).cloned(), lane.line_at(true, s).cloned()],
                    road_type: road.road_type(Some(l), s),
                    open_lanes_to_the_right: road.open_lanes(s).filter(|o| o.center < lane.center).count(),
                }
            })
            .collect();
        Self {
            curvature: road.reference.curvature_at(s),
            existing_lanes: (0..road.lanes.len()).filter(|&l| road.lanes[l].exists_at(s)).collect(),
            lanes,
            drivable_areas: road.drivable_areas(s).collect(),
            signs_ahead: road.signs_ahead(s),
            signal_ahead: road
                .signal_ahead(s, LOOKAHEAD_M)
                .map(|g| road.signals.iter().position(|o| std::ptr::eq(o, g)).unwrap()),
            road_type_off_lanes: road.road_type(None, s),
            open_lanes: road.open_lanes(s).count(),
        }
    }

    /// [`Road::drivable_interval`] at a position in this section.
    pub fn drivable_interval(&self, d: f64) -> Option<(f64, f64)> {
        first_containing(self.drivable_areas.iter().copied(), d)
    }

    /// [`Road::lane_at`] at a position in this section.
    pub fn lane_at(&self, road: &Road, d: f64) -> Option<usize> {
        self.existing_lanes.iter().copied().find(|&l| road.lanes[l].contains_d(d))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    #[test]
    fn world_positions_map_back_onto_the_road_frame() {
        for name in ["merge", "interchange", "offramp", "arterial"] {
            let road = Scenario::load(name).unwrap().road;
            for i in 0..=600 {
                let s = -50.0 + i as f64 * (road.length() + 100.0) / 600.0;
                for d in [-12.0, -3.7, 0.0, 1.875, 9.4, 15.0] {
                    let (x, y) = road.reference.to_world(s, d);
                    let (s2, d2) = road.reference.to_road(x, y);
                    assert!(
                        (s2 - s).abs() < 1e-6 && (d2 - d).abs() < 1e-6,
                        "{name}: ({s}, {d}) came back as ({s2}, {d2})"
                    );
                }
            }
        }
    }

    /// Every section answer equals the direct query, at the cuts, one ulp to
    /// either side of them, in between, off both ends and at NaN.
    #[test]
    fn sections_answer_as_the_queries_do() {
        for name in ["merge", "offramp"] {
            let road = Scenario::load(name).unwrap().road;
            let sections = RoadSections::new(&road);
            let mut probes = vec![f64::NEG_INFINITY, -1.0, f64::NAN, f64::INFINITY, road.length() + 1.0];
            for &start in sections.starts.iter().filter(|s| s.is_finite()) {
                probes.extend([start, start.next_down(), start.next_up()]);
            }
            probes.extend((0..=4000).map(|i| i as f64 * road.length() / 4000.0));
            for s in probes {
                let at = sections.locate(s);
                for near in 0..sections.sections.len() {
                    assert_eq!(sections.locate_from(s, near), at, "{name} s={s} from {near}");
                }
                let here = sections.section(at);
                let same = |a: f64, b: f64| a.to_bits() == b.to_bits();
                assert!(same(here.curvature, road.reference.curvature_at(s)), "{name} s={s}");
                for (l, lane) in road.lanes.iter().enumerate() {
                    let answers = &here.lanes[l];
                    assert_eq!(answers.exists, lane.exists_at(s), "{name} s={s} lane {l}");
                    assert!(same(answers.speed_limit, road.speed_limit(l, s)), "{name} s={s} lane {l}");
                    assert_eq!(answers.neighbours, [road.neighbour(l, false, s), road.neighbour(l, true, s)]);
                    assert_eq!(answers.lines, [lane.line_at(false, s).cloned(), lane.line_at(true, s).cloned()]);
                    assert_eq!(answers.road_type, road.road_type(Some(l), s), "{name} s={s} lane {l}");
                    let to_the_right = road.open_lanes(s).filter(|o| o.center < lane.center).count();
                    assert_eq!(answers.open_lanes_to_the_right, to_the_right, "{name} s={s} lane {l}");
                }
                assert_eq!(here.signs_ahead, road.signs_ahead(s), "{name} s={s}");
                assert_eq!(
                    here.signal_ahead.map(|g| road.signals[g].s),
                    road.signal_ahead(s, LOOKAHEAD_M).map(|g| g.s)
                );
                assert_eq!(here.road_type_off_lanes, road.road_type(None, s), "{name} s={s}");
                assert_eq!(here.open_lanes, road.open_lanes(s).count(), "{name} s={s}");
                for d in (-80..=80).map(|i| i as f64 * 0.25) {
                    assert_eq!(here.drivable_interval(d), road.drivable_interval(s, d), "{name} s={s} d={d}");
                    assert_eq!(here.lane_at(&road, d), road.lane_at(s, d), "{name} s={s} d={d}");
                }
            }
        }
    }
}
