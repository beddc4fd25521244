//! Scenarios are data: a TOML file describes the road, the demand, the mix of
//! driver styles and the rates of rare behaviours. This module parses it,
//! validates it and builds the [`Road`] and [`Demand`] the simulation runs.
//!
//! Every error names the file, the key and the problem, e.g.
//! `scenario "my.toml": lanes[2] ("ramp").to: must be greater than from (900 >= 300)`.
//! Four scenarios are built in: `merge` and `interchange` (the training
//! segments: an on-ramp merge; an off-ramp diverge and a signal), `offramp`
//! (the test segment) and `arterial` (the validation segment, which shares
//! the test segment's kinds of hazard but not its layout); see
//! `sim/scenarios/`. A road's reference line is laid from the origin along
//! +x unless a `[start]` table (x, y, heading in degrees from +x) puts it
//! elsewhere in its map, as the roads fitted to SUMO FCD do.

use crate::road::{
    Lane, LaneKind, LineColour, LineSpan, LineStyle, MAX_LANES, Piece, Pose, ReferenceLine, Road, Sign, SignClass,
    Signal, Zone, ZoneKind,
};
use serde::Deserialize;
use std::path::Path;

/// The built-in scenarios: (name, TOML source).
pub const BUILTIN: [(&str, &str); 4] = [
    ("merge", include_str!("../scenarios/merge.toml")),
    ("interchange", include_str!("../scenarios/interchange.toml")),
    ("offramp", include_str!("../scenarios/offramp.toml")),
    ("arterial", include_str!("../scenarios/arterial.toml")),
];

#[derive(Debug, thiserror::Error)]
#[error("scenario {origin}: {message}")]
pub struct ScenarioError {
    /// The file or built-in name the problem is in.
    pub origin: String,
    pub message: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    #[serde(default)]
    description: String,
    speed_limit: f64,
    /// Where the reference line begins; the origin, heading along +x, if absent.
    #[serde(default)]
    start: Option<StartSpec>,
    reference: Vec<PieceSpec>,
    lanes: Vec<LaneSpec>,
    #[serde(default)]
    speed_limits: Vec<SpeedLimitSpec>,
    #[serde(default)]
    signs: Vec<SignSpec>,
    #[serde(default)]
    signals: Vec<SignalSpec>,
    #[serde(default)]
    zones: Vec<ZoneSpec>,
    entries: Vec<EntrySpec>,
    #[serde(default)]
    styles: StyleMix,
    #[serde(default)]
    behaviours: BehaviourRates,
    #[serde(default)]
    vehicles: VehicleSizes,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StartSpec {
    x: f64,
    y: f64,
    /// Degrees, counterclockwise from +x.
    heading: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PieceSpec {
    length: f64,
    /// Arc radius in metres, positive turning left; absent for a straight.
    radius: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LaneSpec {
    id: String,
    kind: LaneKind,
    center: f64,
    #[serde(default = "default_lane_width")]
    width: f64,
    #[serde(default)]
    from: f64,
    to: Option<f64>,
    speed_limit: Option<f64>,
    #[serde(default)]
    left_line: Vec<LineSpec>,
    #[serde(default)]
    right_line: Vec<LineSpec>,
}

fn default_lane_width() -> f64 {
    3.75
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LineSpec {
    from: Option<f64>,
    to: Option<f64>,
    style: LineStyle,
    #[serde(default = "default_colour")]
    colour: LineColour,
}

fn default_colour() -> LineColour {
    LineColour::White
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SpeedLimitSpec {
    from: f64,
    to: f64,
    limit: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SignSpec {
    s: f64,
    class: SignClass,
    name: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SignalSpec {
    s: f64,
    green: f64,
    yellow: f64,
    red: f64,
    #[serde(default)]
    offset: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ZoneSpec {
    kind: ZoneKind,
    from: f64,
    to: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EntrySpec {
    lane: String,
    /// Vehicles per hour, Poisson arrivals.
    flow: f64,
    /// Share of this entry's vehicles that leave by `exit_lane`.
    #[serde(default)]
    exit_share: f64,
    exit_lane: Option<String>,
}

/// Shares of the three driver styles and the per-vehicle parameter spread.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StyleMix {
    pub conservative: f64,
    pub normal: f64,
    pub aggressive: f64,
    /// Log-normal spread of each driver parameter around its style's value.
    pub variation: f64,
}

impl Default for StyleMix {
    fn default() -> Self {
        Self { conservative: 0.25, normal: 0.55, aggressive: 0.20, variation: 0.08 }
    }
}

/// Probability that a new vehicle carries each rare behaviour. The overall
/// rate is as given; within it aggressive drivers are the likeliest (see
/// `driver::rare_behaviour_weight`).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BehaviourRates {
    pub overtaking: f64,
    pub cutting_in: f64,
    pub restricted_area: f64,
    pub red_light: f64,
    /// Vehicles that enter at the far end of a restricted lane (a shoulder),
    /// driving against the traffic.
    pub wrong_way: f64,
}

impl Default for BehaviourRates {
    fn default() -> Self {
        Self { overtaking: 0.03, cutting_in: 0.04, restricted_area: 0.015, red_light: 0.0, wrong_way: 0.0 }
    }
}

/// Uniform ranges of vehicle length and width (m).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleSizes {
    pub length: [f64; 2],
    pub width: [f64; 2],
}

impl Default for VehicleSizes {
    fn default() -> Self {
        Self { length: [4.0, 5.2], width: [1.7, 2.0] }
    }
}

/// One traffic entry: arrivals into a lane at the lane's start.
#[derive(Clone, Debug)]
pub struct Entry {
    pub lane: usize,
    /// Arrival rate in vehicles per second.
    pub rate: f64,
    pub exit_lane: Option<usize>,
    pub exit_share: f64,
}

/// Everything that decides who enters the road and how they drive.
#[derive(Clone, Debug)]
pub struct Demand {
    pub entries: Vec<Entry>,
    pub styles: StyleMix,
    pub behaviours: BehaviourRates,
    pub vehicles: VehicleSizes,
    /// Restricted lanes where wrong-way vehicles enter (at their far end).
    pub wrong_way_lanes: Vec<usize>,
}

/// A validated scenario.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub road: Road,
    pub demand: Demand,
    /// The TOML it was built from, kept so data files can carry it.
    pub source: String,
}

impl Scenario {
    /// A built-in scenario by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::from_toml(text, &format!("built-in \"{name}\""));
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError {
            origin: format!("{:?}", path.display().to_string()),
            message: format!(
                "cannot read it ({e}); built-in scenarios are: {}",
                BUILTIN.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            ),
        })?;
        Self::from_toml(&text, &format!("{:?}", path.display().to_string()))
    }

    /// Parses and validates TOML; `origin` names the source in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let fail = |message: String| ScenarioError { origin: origin.to_string(), message };
        let file: ScenarioFile = toml::from_str(text).map_err(|e| fail(e.to_string().trim_end().to_string()))?;
        build(file, text).map_err(fail)
    }

    /// Stable 64-bit FNV-1a hash of the scenario source, for data provenance.
    pub fn source_hash(&self) -> u64 {
        self.source.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
    }
}

fn check(ok: bool, key: impl FnOnce() -> String, problem: impl FnOnce() -> String) -> Result<(), String> {
    if ok { Ok(()) } else { Err(format!("{}: {}", key(), problem())) }
}

/// Longest road a scenario may describe (a recorded motorway section is a
/// few km): what is built and drawn along it grows with its length.
pub const MAX_ROAD_LENGTH_M: f64 = 100_000.0;

fn finite_positive(value: f64, key: &str) -> Result<(), String> {
    check(value.is_finite() && value > 0.0, || key.to_string(), || format!("must be a positive number, got {value}"))
}

fn share(value: f64, key: &str) -> Result<(), String> {
    check((0.0..=1.0).contains(&value), || key.to_string(), || format!("must be between 0 and 1, got {value}"))
}

/// Validates `file` and builds its scenario; the first problem found is the error.
fn build(file: ScenarioFile, source: &str) -> Result<Scenario, String> {
    check(!file.name.trim().is_empty(), || "name".into(), || "must not be empty".into())?;
    let road = build_road(&file)?;
    let entries = build_entries(&file.entries, &road.lanes)?;
    check_styles(&file.styles)?;
    check_behaviours(&file.behaviours)?;
    let wrong_way_lanes = wrong_way_lanes(&file.behaviours, &road.lanes)?;
    check_vehicle_sizes(&file.vehicles)?;
    Ok(Scenario {
        name: file.name,
        description: file.description,
        road,
        demand: Demand {
            entries,
            styles: file.styles,
            behaviours: file.behaviours,
            vehicles: file.vehicles,
            wrong_way_lanes,
        },
        source: source.to_string(),
    })
}

/// Whether `s` lies on a road of `length`.
fn on_road(s: f64, length: f64) -> bool {
    s.is_finite() && (0.0..=length).contains(&s)
}

/// The road: reference line, lanes, speed limits, signs, signals and zones.
fn build_road(file: &ScenarioFile) -> Result<Road, String> {
    finite_positive(file.speed_limit, "speed_limit")?;
    let reference = build_reference(file.start.as_ref(), &file.reference)?;
    let length = reference.length();
    let lanes = build_lanes(&file.lanes, length)?;
    let speed_limits = build_speed_limits(&file.speed_limits, length)?;
    let signs = build_signs(&file.signs, length)?;
    let signals = build_signals(&file.signals, length)?;
    let zones = build_zones(&file.zones, length)?;
    Ok(Road { reference, lanes, default_speed_limit: file.speed_limit, speed_limits, signs, signals, zones })
}

fn build_reference(start: Option<&StartSpec>, specs: &[PieceSpec]) -> Result<ReferenceLine, String> {
    check(!specs.is_empty(), || "reference".into(), || "needs at least one piece".into())?;
    let start = match start {
        None => Pose { x: 0.0, y: 0.0, heading: 0.0 },
        Some(&StartSpec { x, y, heading }) => {
            for (value, key) in [(x, "start.x"), (y, "start.y")] {
                check(value.is_finite(), || key.into(), || format!("must be a finite number, got {value}"))?;
            }
            check(
                heading.is_finite() && heading.abs() <= 360.0,
                || "start.heading".into(),
                || format!("must be in -360..=360 degrees (counterclockwise from +x), got {heading}"),
            )?;
            Pose { x, y, heading: heading.to_radians() }
        }
    };
    let mut pieces = Vec::with_capacity(specs.len());
    for (i, p) in specs.iter().enumerate() {
        finite_positive(p.length, &format!("reference[{i}].length"))?;
        let curvature = match p.radius {
            None => 0.0,
            Some(r) => {
                check(
                    r.is_finite() && r.abs() >= 10.0,
                    || format!("reference[{i}].radius"),
                    || format!("must be at least 10 m in magnitude (positive turns left), got {r}"),
                )?;
                1.0 / r
            }
        };
        pieces.push(Piece { length: p.length, curvature });
    }
    let length: f64 = pieces.iter().map(|p| p.length).sum();
    check(
        length <= MAX_ROAD_LENGTH_M,
        || "reference".into(),
        || format!("the pieces add up to {length} m; a road is at most {MAX_ROAD_LENGTH_M} m long"),
    )?;
    Ok(ReferenceLine::starting_at(start, &pieces))
}

/// The lanes of a road of `length`, sorted by centre (right to left); no
/// two may overlap.
fn build_lanes(specs: &[LaneSpec], length: f64) -> Result<Vec<Lane>, String> {
    check(!specs.is_empty(), || "lanes".into(), || "needs at least one lane".into())?;
    check(specs.len() <= MAX_LANES, || "lanes".into(), || format!("at most {MAX_LANES} lanes are supported"))?;
    let mut lanes = Vec::with_capacity(specs.len());
    for (i, l) in specs.iter().enumerate() {
        lanes.push(build_lane(i, l, &specs[..i], length)?);
    }
    check_lanes_disjoint(&lanes)?;
    lanes.sort_by(|a, b| a.center.total_cmp(&b.center));
    Ok(lanes)
}

/// Lane `i` of the file, `l`, listed after the lanes `earlier`.
fn build_lane(i: usize, l: &LaneSpec, earlier: &[LaneSpec], length: f64) -> Result<Lane, String> {
    let key = |field: &str| format!("lanes[{i}] ({:?}).{field}", l.id);
    check(!l.id.is_empty(), || format!("lanes[{i}].id"), || "must not be empty".into())?;
    check(earlier.iter().all(|o| o.id != l.id), || key("id"), || "is used by an earlier lane".into())?;
    check(l.center.is_finite(), || key("center"), || "must be a number".into())?;
    finite_positive(l.width, &key("width"))?;
    let to = l.to.unwrap_or(length);
    check(on_road(l.from, length), || key("from"), || format!("must lie on the road, 0..={length}, got {}", l.from))?;
    check(on_road(to, length), || key("to"), || format!("must lie on the road, 0..={length}, got {to}"))?;
    check(to > l.from, || key("to"), || format!("must be greater than from ({to} <= {})", l.from))?;
    if let Some(v) = l.speed_limit {
        finite_positive(v, &key("speed_limit"))?;
    }
    let spans = |specs: &[LineSpec], side: &str| -> Result<Vec<LineSpan>, String> {
        specs
            .iter()
            .enumerate()
            .map(|(j, sp)| {
                let (a, b) = (sp.from.unwrap_or(l.from), sp.to.unwrap_or(to));
                check(b > a, || key(&format!("{side}[{j}]")), || format!("to must be greater than from ({b} <= {a})"))?;
                Ok(LineSpan { from: a, to: b, style: sp.style, colour: sp.colour })
            })
            .collect()
    };
    Ok(Lane {
        id: l.id.clone(),
        kind: l.kind,
        center: l.center,
        width: l.width,
        from: l.from,
        to,
        speed_limit: l.speed_limit,
        left_line: spans(&l.left_line, "left_line")?,
        right_line: spans(&l.right_line, "right_line")?,
    })
}

/// Refuses two lanes that share a stretch of road and overlap across it.
fn check_lanes_disjoint(lanes: &[Lane]) -> Result<(), String> {
    for (i, a) in lanes.iter().enumerate() {
        for b in &lanes[i + 1..] {
            let overlap_s = a.from < b.to && b.from < a.to;
            let overlap_d = (a.center - b.center).abs() < 0.5 * (a.width + b.width) - 0.01;
            check(
                !(overlap_s && overlap_d),
                || format!("lanes ({:?}, {:?})", a.id, b.id),
                || "overlap on the road: give them different centers or disjoint from..to".into(),
            )?;
        }
    }
    Ok(())
}

/// (from, to, limit) of each speed limit.
fn build_speed_limits(specs: &[SpeedLimitSpec], length: f64) -> Result<Vec<(f64, f64, f64)>, String> {
    let mut speed_limits = Vec::new();
    for (i, p) in specs.iter().enumerate() {
        finite_positive(p.limit, &format!("speed_limits[{i}].limit"))?;
        check(
            on_road(p.from, length) && on_road(p.to, length) && p.to > p.from,
            || format!("speed_limits[{i}]"),
            || format!("from..to must be an interval on the road 0..={length}, got {}..{}", p.from, p.to),
        )?;
        speed_limits.push((p.from, p.to, p.limit));
    }
    Ok(speed_limits)
}

fn build_signs(specs: &[SignSpec], length: f64) -> Result<Vec<Sign>, String> {
    let mut signs = Vec::new();
    for (i, g) in specs.iter().enumerate() {
        check(
            on_road(g.s, length),
            || format!("signs[{i}].s"),
            || format!("must lie on the road, 0..={length}, got {}", g.s),
        )?;
        signs.push(Sign { s: g.s, class: g.class, name: g.name.clone() });
    }
    Ok(signs)
}

fn build_signals(specs: &[SignalSpec], length: f64) -> Result<Vec<Signal>, String> {
    let mut signals = Vec::new();
    for (i, g) in specs.iter().enumerate() {
        check(
            on_road(g.s, length),
            || format!("signals[{i}].s"),
            || format!("must lie on the road, 0..={length}, got {}", g.s),
        )?;
        for (field, v) in [("green", g.green), ("yellow", g.yellow), ("red", g.red)] {
            finite_positive(v, &format!("signals[{i}].{field}"))?;
        }
        check(g.offset.is_finite(), || format!("signals[{i}].offset"), || "must be a number".into())?;
        signals.push(Signal { s: g.s, green: g.green, yellow: g.yellow, red: g.red, offset: g.offset });
    }
    Ok(signals)
}

fn build_zones(specs: &[ZoneSpec], length: f64) -> Result<Vec<Zone>, String> {
    let mut zones = Vec::new();
    for (i, z) in specs.iter().enumerate() {
        check(
            on_road(z.from, length) && on_road(z.to, length) && z.to > z.from,
            || format!("zones[{i}]"),
            || format!("from..to must be an interval on the road 0..={length}, got {}..{}", z.from, z.to),
        )?;
        zones.push(Zone { kind: z.kind, from: z.from, to: z.to });
    }
    Ok(zones)
}

/// The index in `lanes` of the lane `id`, which the file names at `key`.
fn lane_index(lanes: &[Lane], id: &str, key: String) -> Result<usize, String> {
    lanes.iter().position(|l| l.id == id).ok_or_else(|| {
        format!(
            "{key}: no lane {id:?}; lanes are {}",
            lanes.iter().map(|l| l.id.as_str()).collect::<Vec<_>>().join(", ")
        )
    })
}

/// The traffic entries, on the (sorted) `lanes`.
fn build_entries(specs: &[EntrySpec], lanes: &[Lane]) -> Result<Vec<Entry>, String> {
    check(!specs.is_empty(), || "entries".into(), || "needs at least one traffic entry".into())?;
    let mut entries = Vec::new();
    for (i, e) in specs.iter().enumerate() {
        entries.push(build_entry(i, e, lanes)?);
    }
    Ok(entries)
}

/// Entry `i` of the file, `e`.
fn build_entry(i: usize, e: &EntrySpec, lanes: &[Lane]) -> Result<Entry, String> {
    let lane = lane_index(lanes, &e.lane, format!("entries[{i}].lane"))?;
    check(
        lanes[lane].kind != LaneKind::Restricted,
        || format!("entries[{i}].lane"),
        || "traffic cannot enter on a restricted lane".into(),
    )?;
    check(
        e.flow.is_finite() && e.flow >= 0.0 && e.flow <= 3600.0,
        || format!("entries[{i}].flow"),
        || format!("must be vehicles per hour in 0..=3600 for one lane, got {}", e.flow),
    )?;
    share(e.exit_share, &format!("entries[{i}].exit_share"))?;
    let exit_lane = match &e.exit_lane {
        Some(id) => {
            let x = lane_index(lanes, id, format!("entries[{i}].exit_lane"))?;
            check(
                lanes[x].kind == LaneKind::Exit,
                || format!("entries[{i}].exit_lane"),
                || format!("lane {id:?} is not of kind \"exit\""),
            )?;
            Some(x)
        }
        None => {
            check(e.exit_share == 0.0, || format!("entries[{i}].exit_share"), || "needs an exit_lane".into())?;
            None
        }
    };
    Ok(Entry { lane, rate: e.flow / 3600.0, exit_lane, exit_share: e.exit_share })
}

fn check_styles(st: &StyleMix) -> Result<(), String> {
    for (field, v) in [("conservative", st.conservative), ("normal", st.normal), ("aggressive", st.aggressive)] {
        share(v, &format!("styles.{field}"))?;
    }
    let total = st.conservative + st.normal + st.aggressive;
    check(
        (total - 1.0).abs() < 1e-6,
        || "styles".into(),
        || format!("conservative + normal + aggressive must be 1, got {total}"),
    )?;
    check(
        (0.0..=0.5).contains(&st.variation),
        || "styles.variation".into(),
        || format!("must be between 0 and 0.5, got {}", st.variation),
    )
}

fn check_behaviours(b: &BehaviourRates) -> Result<(), String> {
    for (field, v) in [
        ("overtaking", b.overtaking),
        ("cutting_in", b.cutting_in),
        ("restricted_area", b.restricted_area),
        ("red_light", b.red_light),
        ("wrong_way", b.wrong_way),
    ] {
        check(
            (0.0..=0.5).contains(&v),
            || format!("behaviours.{field}"),
            || format!("rare behaviours are rates between 0 and 0.5, got {v}"),
        )?;
    }
    Ok(())
}

/// The restricted lanes, where wrong-way vehicles enter; there must be one
/// if any vehicle drives the wrong way.
fn wrong_way_lanes(b: &BehaviourRates, lanes: &[Lane]) -> Result<Vec<usize>, String> {
    let wrong_way_lanes: Vec<usize> = (0..lanes.len()).filter(|&i| lanes[i].kind == LaneKind::Restricted).collect();
    check(
        b.wrong_way == 0.0 || !wrong_way_lanes.is_empty(),
        || "behaviours.wrong_way".into(),
        || "needs a lane of kind \"restricted\" (a shoulder) where wrong-way vehicles can enter".into(),
    )?;
    Ok(wrong_way_lanes)
}

fn check_vehicle_sizes(v: &VehicleSizes) -> Result<(), String> {
    for (field, [lo, hi]) in [("length", v.length), ("width", v.width)] {
        check(
            lo.is_finite() && lo > 0.5 && hi >= lo && hi < 30.0,
            || format!("vehicles.{field}"),
            || format!("must be [min, max] metres with 0.5 < min <= max < 30, got [{lo}, {hi}]"),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_load_and_differ() {
        let merge = Scenario::load("merge").unwrap();
        let offramp = Scenario::load("offramp").unwrap();
        assert!((merge.road.length() - 2000.0).abs() < 1e-9);
        assert!(merge.road.lanes.iter().any(|l| l.kind == LaneKind::Acceleration));
        assert!(merge.road.lanes.iter().any(|l| l.kind == LaneKind::Restricted));
        assert!(offramp.road.lanes.iter().any(|l| l.kind == LaneKind::Exit));
        assert!(!offramp.road.signals.is_empty());
        assert_ne!(merge.source_hash(), offramp.source_hash());
        // The validation segment has the test segment's hazards: a lane that
        // ends mid-road, a slower zone, a signal.
        let arterial = Scenario::load("arterial").unwrap();
        assert!((arterial.road.length() - 1500.0).abs() < 1e-9);
        assert!(arterial.road.lanes.iter().any(|l| l.kind == LaneKind::Driving && l.to < arterial.road.length()));
        assert!(arterial.road.speed_limits.iter().any(|&(_, _, limit)| limit < arterial.road.default_speed_limit));
        assert!(!arterial.road.signals.is_empty());
        assert_ne!(arterial.source_hash(), offramp.source_hash());
    }

    /// Every CIL command a road can give, over its lanes every metre.
    fn commands(name: &str) -> std::collections::BTreeSet<&'static str> {
        let road = Scenario::load(name).unwrap().road;
        let mut seen = std::collections::BTreeSet::new();
        for lane in 0..road.lanes.len() {
            for s in (0..road.length() as usize).map(|s| s as f64) {
                if road.lanes[lane].exists_at(s) && road.lanes[lane].kind != LaneKind::Restricted {
                    seen.insert(road.command(Some(lane), s).name());
                }
            }
        }
        seen
    }

    /// CIL trains one branch per command: the training roads together must
    /// give every command that the test and validation roads give.
    #[test]
    fn the_training_segments_cover_every_command_of_the_test_and_validation_segments() {
        let training: std::collections::BTreeSet<_> =
            commands("merge").union(&commands("interchange")).copied().collect();
        assert_eq!(training.len(), crate::road::Command::COUNT, "{training:?}");
        for held_out in ["offramp", "arterial"] {
            let missing: Vec<_> = commands(held_out).difference(&training).copied().collect();
            assert!(missing.is_empty(), "{held_out} gives commands no training road gives: {missing:?}");
        }
        let interchange = Scenario::load("interchange").unwrap();
        assert_ne!(interchange.source_hash(), Scenario::load("offramp").unwrap().source_hash());
    }

    fn error_of(text: &str) -> String {
        Scenario::from_toml(text, "\"t.toml\"").unwrap_err().to_string()
    }

    const MINIMAL: &str = r#"
name = "t"
speed_limit = 30.0
[[reference]]
length = 500.0
[[lanes]]
id = "a"
kind = "driving"
center = 1.875
[[entries]]
lane = "a"
flow = 1000.0
"#;

    #[test]
    fn minimal_scenario_is_valid() {
        let s = Scenario::from_toml(MINIMAL, "t").unwrap();
        assert_eq!(s.road.lanes[0].to, 500.0);
        assert_eq!(s.demand.entries[0].rate, 1000.0 / 3600.0);
    }

    #[test]
    fn errors_name_the_file_key_and_problem() {
        let e = error_of(&MINIMAL.replace("flow = 1000.0", "flow = 1000.0\nspeed = 3"));
        assert!(e.contains("t.toml") && e.contains("unknown field `speed`"), "{e}");
        let e = error_of(&MINIMAL.replace("lane = \"a\"", "lane = \"b\""));
        assert!(e.contains("entries[0].lane: no lane \"b\"; lanes are a"), "{e}");
        let e = error_of(&MINIMAL.replace("center = 1.875", "center = 1.875\nfrom = 400.0\nto = 100.0"));
        assert!(e.contains("lanes[0] (\"a\").to: must be greater than from"), "{e}");
        let e = error_of(&MINIMAL.replace("length = 500.0", "length = -5.0"));
        assert!(e.contains("reference[0].length: must be a positive number, got -5"), "{e}");
        let e = error_of(&MINIMAL.replace("length = 500.0", "length = 1e12"));
        assert!(e.contains("reference: the pieces add up to 1000000000000 m; a road is at most 100000 m long"), "{e}");
        let e = error_of(&format!("{MINIMAL}\n[styles]\nconservative = 0.9\n"));
        assert!(e.contains("styles: conservative + normal + aggressive must be 1"), "{e}");
        let e = error_of(&format!("{MINIMAL}\n[behaviours]\nwrong_way = 0.01\n"));
        assert!(e.contains("behaviours.wrong_way: needs a lane of kind \"restricted\""), "{e}");
        let e = error_of(&MINIMAL.replace("kind = \"driving\"", "kind = \"bus\""));
        assert!(e.contains("unknown variant `bus`"), "{e}");
        let e = error_of("name = ");
        assert!(e.contains("t.toml"), "{e}");
    }

    #[test]
    fn a_road_may_start_anywhere_in_its_map() {
        let moved = Scenario::from_toml(
            &MINIMAL.replace("[[reference]]", "[start]\nx = 100.0\ny = -50.0\nheading = 90.0\n[[reference]]"),
            "t",
        )
        .unwrap();
        let (x, y) = moved.road.reference.to_world(10.0, 1.0);
        assert!((x - 99.0).abs() < 1e-9 && (y + 40.0).abs() < 1e-9, "({x}, {y})");
        let (s, d) = moved.road.reference.to_road(x, y);
        assert!((s - 10.0).abs() < 1e-9 && (d - 1.0).abs() < 1e-9, "({s}, {d})");
        let e =
            error_of(&MINIMAL.replace("[[reference]]", "[start]\nx = 0.0\ny = 0.0\nheading = 400.0\n[[reference]]"));
        assert!(e.contains("start.heading: must be in -360..=360 degrees"), "{e}");
    }

    #[test]
    fn overlapping_lanes_are_refused() {
        let text =
            MINIMAL.replace("[[entries]]", "[[lanes]]\nid = \"b\"\nkind = \"driving\"\ncenter = 3.0\n[[entries]]");
        assert!(error_of(&text).contains("lanes (\"a\", \"b\"): overlap"));
    }

    #[test]
    fn missing_file_lists_builtins() {
        let e = Scenario::load("/nonexistent/x.toml").unwrap_err().to_string();
        assert!(e.contains("cannot read it") && e.contains("merge, interchange, offramp, arterial"), "{e}");
    }
}
