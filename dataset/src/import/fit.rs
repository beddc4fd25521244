//! Roads from data: the lanes of a road fitted to where recorded vehicles
//! drove in each recorded lane, and a reference line laid along a recorded
//! path. Each format's parser gives what its files know (NGSIM's Lane_ID on
//! a straight local frame, SUMO's lane ids and angles in world metres); the
//! scenario TOML they write is for a person to read and fix.

use super::Track;
use cusgail_sim::road::{Piece, Pose};
use std::fmt::Write as _;

/// A lane needs this many samples to be fitted.
const MIN_LANE_SAMPLES: usize = 10;
/// A track that starts within this far (m) of a lane's start entered there.
const ENTRY_ZONE_M: f64 = 50.0;
/// A recorded path is cut into pieces about this long (m) before
/// neighbours are joined.
const PIECE_M: f64 = 25.0;
/// Pieces are joined while the joined arc's heading stays this close (rad)
/// to the recorded one at every cut: a lateral error of at most 0.2 m per
/// kilometre of joined arc.
const JOIN_HEADING_RAD: f64 = 2e-4;
/// An arc that turns less than this (rad) over its length is written as a
/// straight (the next piece makes up for the heading it leaves out).
const STRAIGHT_RAD: f64 = 1e-4;

/// A lane of a road written from data (NGSIM's fitted, highD's built).
pub(super) struct FittedLane {
    pub id: String,
    pub kind: &'static str,
    pub centre: f64,
    pub width: f64,
    /// Where it starts and ends, if not with the road.
    pub from: Option<f64>,
    pub to: Option<f64>,
}

/// One lane as the source named it, and its samples' road-frame (s, d).
pub(super) struct RecordedLane {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// A track in the road frame: its (s, d) in time order, and whether it ended
/// before the recording did (one still recorded at the end does not show
/// where it was going).
pub(super) struct RoadTrack {
    pub points: Vec<(f64, f64)>,
    pub ended_early: bool,
}

/// `tracks` with their road-frame `points` (one list per track): a track
/// ended early if its last sample is over a second before the recording's.
pub(super) fn road_tracks(tracks: &[Track], points: Vec<Vec<(f64, f64)>>) -> Vec<RoadTrack> {
    let last = |t: &Track| t.points.last().map_or(f64::NEG_INFINITY, |p| p.time);
    let end = tracks.iter().map(last).fold(f64::NEG_INFINITY, f64::max);
    (tracks.iter().zip(points))
        .map(|(track, points)| RoadTrack { points, ended_early: last(track) < end - 1.0 })
        .collect()
}

/// The lanes fitted to `recorded` on a road of `length` (right to left),
/// and per lane the tracks that entered it near its start (within
/// [`ENTRY_ZONE_M`] of it). Each lane sits at the median
/// lateral position of its samples, as wide as the gap to its neighbours
/// along the same stretch (`lone_width` alone, within 2.5–4.5 m), over the
/// 1st–99th percentile of its samples along the road. A lane that ends
/// before the road does is an exit where more of the vehicles that drove
/// in it leave the recording in its last 10 % than change to another lane,
/// an acceleration lane (on-ramp) where more change; the rest are through
/// lanes.
pub(super) fn fit_lanes(
    recorded: Vec<RecordedLane>,
    tracks: &[RoadTrack],
    length: f64,
    lone_width: f64,
) -> (Vec<FittedLane>, Vec<usize>) {
    let mut sorted: Vec<(f64, RecordedLane)> = (recorded.into_iter())
        .filter(|lane| lane.points.len() >= MIN_LANE_SAMPLES)
        .map(|lane| (median_d(&lane.points), lane))
        .collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    // (centre, from, to) of each lane, right to left.
    let spans: Vec<(f64, f64, f64)> = (sorted.iter())
        .map(|(centre, lane)| {
            let along: Vec<f64> = lane.points.iter().map(|p| p.0).collect();
            (*centre, quantile(along.clone(), 0.01), quantile(along, 0.99))
        })
        .collect();
    let ends = track_ends(tracks, &spans);
    let lanes: Vec<FittedLane> = (sorted.into_iter().enumerate())
        .map(|(i, (centre, lane))| {
            let (_, from, to) = spans[i];
            // The nearest lane on either side that shares a stretch of road.
            let beside = |j: &usize| spans[*j].1 < to && from < spans[*j].2;
            let gap = |j: Option<usize>| j.map(|j| (spans[j].0 - centre).abs());
            let width = match (gap((0..i).rev().find(beside)), gap((i + 1..spans.len()).find(beside))) {
                (Some(a), Some(b)) => a.min(b),
                (Some(a), None) | (None, Some(a)) => a,
                (None, None) => lone_width,
            }
            .clamp(2.5, 4.5);
            let ending = to < length - 0.05 * length;
            let (left, changed) = ends[i];
            let kind = match (ending, left + changed > 0) {
                (true, true) if left > changed => "exit",
                (true, true) => "acceleration",
                _ => "driving",
            };
            FittedLane {
                id: lane.name,
                kind,
                centre,
                width,
                from: (from > 0.05 * length).then_some(from),
                to: ending.then_some(to),
            }
        })
        .collect();
    let entering = (lanes.iter())
        .map(|lane| {
            let from = lane.from.unwrap_or(0.0);
            (tracks.iter().filter_map(|t| t.points.first()))
                .filter(|p| (p.0 - from).abs() < ENTRY_ZONE_M && (p.1 - lane.centre).abs() < lane.width / 2.0)
                .count()
        })
        .collect();
    (lanes, entering)
}

/// Per lane (`spans`: centre, from, to): of the tracks that drove in it, how
/// many left the recording in its last 10 % and how many ended in another
/// lane. A point is in the lane of the nearest centre among those that
/// exist where it is.
fn track_ends(tracks: &[RoadTrack], spans: &[(f64, f64, f64)]) -> Vec<(usize, usize)> {
    let lane_of = |p: &(f64, f64)| {
        (0..spans.len())
            .filter(|&i| (spans[i].1 - 5.0..=spans[i].2 + 5.0).contains(&p.0))
            .min_by(|&a, &b| (spans[a].0 - p.1).abs().total_cmp(&(spans[b].0 - p.1).abs()))
    };
    let mut counts = vec![(0, 0); spans.len()];
    for track in tracks {
        let Some(last) = track.points.last() else { continue };
        let lanes: Vec<Option<usize>> = track.points.iter().map(lane_of).collect();
        let final_lane = lanes[lanes.len() - 1];
        for (i, &(_, from, to)) in spans.iter().enumerate() {
            if !lanes.contains(&Some(i)) {
                continue;
            }
            if final_lane != Some(i) {
                counts[i].1 += 1;
            } else if track.ended_early && last.0 > from + 0.9 * (to - from) {
                counts[i].0 += 1;
            }
        }
    }
    counts
}

/// The median lateral position of road-frame `points`.
pub(super) fn median_d(points: &[(f64, f64)]) -> f64 {
    quantile(points.iter().map(|p| p.1).collect(), 0.5)
}

/// The `q`-quantile of `values` (nearest rank; 0 for none).
pub(super) fn quantile(mut values: Vec<f64>, q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * q).round() as usize]
}

/// A reference line laid along a recorded path: where it starts and its
/// pieces.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct FittedReference {
    pub start: Pose,
    pub pieces: Vec<Piece>,
}

/// The reference line along `path` (world x, y and the road's heading
/// there, rad, in time order): from its first point, turning as the given
/// heading turns — not as the direction between positions, which follows
/// the vehicle's lane changes — so the line stays parallel to the lanes.
/// Cut into [`PIECE_M`] pieces of constant curvature, neighbours joined while the
/// joined arc keeps within [`JOIN_HEADING_RAD`] of the recorded heading;
/// each arc starts from the heading the arcs before it reached, so no error
/// adds up along the road. `None` for a path under one piece long.
pub(super) fn reference_along(path: &[(f64, f64, f64)]) -> Option<FittedReference> {
    let (&(x0, y0, _), rest) = path.split_first()?;
    // Distance along the path (each step projected onto the heading, so a
    // sideways jump adds nothing) and the unwrapped heading at each point.
    let mut along = vec![(0.0, path[0].2)];
    let mut previous = (x0, y0);
    for &(x, y, heading) in rest {
        let (u, last) = *along.last().unwrap();
        let turned = (heading - last + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        let (sin, cos) = (last + turned / 2.0).sin_cos();
        let step = ((x - previous.0) * cos + (y - previous.1) * sin).max(0.0);
        along.push((u + step, last + turned));
        previous = (x, y);
    }
    let total = along.last().unwrap().0;
    if total < PIECE_M {
        return None;
    }
    let heading_at = |u: f64| {
        let i = along.partition_point(|p| p.0 <= u).clamp(1, along.len() - 1);
        let ((u0, h0), (u1, h1)) = (along[i - 1], along[i]);
        if u1 > u0 { h0 + (h1 - h0) * (u - u0) / (u1 - u0) } else { h1 }
    };
    let count = (total / PIECE_M).round() as usize;
    let cuts: Vec<(f64, f64)> =
        (0..=count).map(|k| total * k as f64 / count as f64).map(|u| (u, heading_at(u))).collect();
    let mut pieces = Vec::new();
    let (mut first, mut laid) = (0, cuts[0].1);
    while first + 1 < cuts.len() {
        // The longest run of cuts from `first` one arc from `laid` follows.
        let arc = |last: usize| (cuts[last].1 - laid) / (cuts[last].0 - cuts[first].0);
        let follows = |last: usize| {
            let curvature = arc(last);
            (first..=last)
                .all(|k| (laid + curvature * (cuts[k].0 - cuts[first].0) - cuts[k].1).abs() <= JOIN_HEADING_RAD)
        };
        let mut last = first + 1;
        while last + 1 < cuts.len() && follows(last + 1) {
            last += 1;
        }
        let length = cuts[last].0 - cuts[first].0;
        let mut curvature = arc(last);
        if (curvature * length).abs() < STRAIGHT_RAD || curvature.abs() > 0.1 {
            // Nearly straight (or tighter than a 10 m radius, which a road
            // file refuses): the next arc turns what this one leaves out.
            curvature = if curvature.abs() > 0.1 { 0.1 * curvature.signum() } else { 0.0 };
        }
        laid += curvature * length;
        pieces.push(Piece { length, curvature });
        first = last;
    }
    Some(FittedReference { start: Pose { x: x0, y: y0, heading: path[0].2 }, pieces })
}

/// Side of the square cells (m) in which recorded points are found.
const HEADING_CELL_M: f64 = 10.0;
/// The traffic whose heading is pooled for a point of a path: abreast of
/// it (within this far along its heading, m, where a 500 m radius turns
/// the road by 4 mrad) and within one cell sideways.
const ABREAST_M: f64 = 2.0;

/// Per point of `path` (x, y, heading), the median heading of the points of
/// `traffic` (x, y, heading) abreast of it (within [`ABREAST_M`] along its
/// heading, [`HEADING_CELL_M`] sideways), taken as turns from the point's
/// own heading: one vehicle's heading turns as it changes lanes, the
/// traffic's beside it mostly does not, so the result turns with the road
/// alone. A point with no traffic near keeps its own.
pub(super) fn traffic_headings(path: &[(f64, f64, f64)], traffic: impl Iterator<Item = (f64, f64, f64)>) -> Vec<f64> {
    let cell = |x: f64, y: f64| ((x / HEADING_CELL_M).floor() as i64, (y / HEADING_CELL_M).floor() as i64);
    let around = |(i, j): (i64, i64)| (-1..=1).flat_map(move |di| (-1..=1).map(move |dj| (i + di, j + dj)));
    let wanted: std::collections::HashSet<(i64, i64)> = path.iter().flat_map(|&(x, y, _)| around(cell(x, y))).collect();
    // Traffic points (x, y, heading) by cell.
    type Cells = std::collections::HashMap<(i64, i64), Vec<(f64, f64, f64)>>;
    let mut cells = Cells::new();
    for point in traffic {
        let at = cell(point.0, point.1);
        if wanted.contains(&at) {
            cells.entry(at).or_default().push(point);
        }
    }
    (path.iter())
        .map(|&(x, y, own)| {
            let (sin, cos) = own.sin_cos();
            let turns: Vec<f64> = (around(cell(x, y)).filter_map(|at| cells.get(&at)).flatten())
                .filter(|&&(tx, ty, _)| {
                    let (dx, dy) = (tx - x, ty - y);
                    (dx * cos + dy * sin).abs() <= ABREAST_M && (dy * cos - dx * sin).abs() <= HEADING_CELL_M
                })
                .map(|&(.., heading)| {
                    (heading - own + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
                })
                .collect();
            own + quantile(turns, 0.5)
        })
        .collect()
}

/// The `[start]` table and `[[reference]]` pieces of `reference`.
pub(super) fn write_reference(toml: &mut String, reference: &FittedReference) {
    let Pose { x, y, heading } = reference.start;
    let _ = writeln!(toml, "\n[start]\nx = {x:.3}\ny = {y:.3}\nheading = {:.4}", heading.to_degrees());
    for piece in &reference.pieces {
        let _ = writeln!(toml, "\n[[reference]]\nlength = {:.3}", piece.length);
        if piece.curvature != 0.0 {
            let _ = writeln!(toml, "radius = {:.1}", 1.0 / piece.curvature);
        }
    }
}

/// The `[[lanes]]` tables of `lanes`, given right to left: the outer lines
/// (the right of the first, the left of the last) solid, the others dashed.
pub(super) fn write_lanes(toml: &mut String, lanes: &[FittedLane]) {
    let style = |solid: bool| if solid { "solid" } else { "dashed" };
    for (i, lane) in lanes.iter().enumerate() {
        let FittedLane { id, kind, centre, width, .. } = lane;
        let _ =
            writeln!(toml, "\n[[lanes]]\nid = \"{id}\"\nkind = \"{kind}\"\ncenter = {centre:.3}\nwidth = {width:.3}");
        if let Some(from) = lane.from {
            let _ = writeln!(toml, "from = {from:.1}");
        }
        if let Some(to) = lane.to {
            let _ = writeln!(toml, "to = {to:.1}");
        }
        let _ = writeln!(toml, "left_line = [{{ style = \"{}\" }}]", style(i + 1 == lanes.len()));
        let _ = writeln!(toml, "right_line = [{{ style = \"{}\" }}]", style(i == 0));
    }
}

/// An `[[entries]]` table: `count` vehicles entering `lane` over `seconds`.
pub(super) fn write_entry(toml: &mut String, lane: &str, count: usize, seconds: f64) {
    let _ = writeln!(toml, "\n[[entries]]\nlane = \"{lane}\"\nflow = {:.1}", count as f64 * 3600.0 / seconds);
}

/// The `[vehicles]` table: the range of `tracks`' lengths and widths (a
/// passenger car's 4–5.2 m × 1.7–2 m where they do not span one).
pub(super) fn write_vehicle_sizes(toml: &mut String, tracks: &[Track]) {
    let range = |values: Vec<f64>, fallback: [f64; 2]| -> [f64; 2] {
        let (low, high) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        if low.is_finite() && high > low { [low, high] } else { fallback }
    };
    let lengths = range(tracks.iter().map(|t| t.length).collect(), [4.0, 5.2]);
    let widths = range(tracks.iter().map(|t| t.width).collect(), [1.7, 2.0]);
    let _ = writeln!(
        toml,
        "\n[vehicles]\nlength = [{:.2}, {:.2}]\nwidth = [{:.2}, {:.2}]",
        lengths[0], lengths[1], widths[0], widths[1]
    );
}

/// A road's length reaching past `far_end`: rounded up to 10 m, plus 10 m.
pub(super) fn road_length(far_end: f64) -> f64 {
    (far_end / 10.0).ceil() * 10.0 + 10.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_sim::road::ReferenceLine;

    /// A vehicle's path along a road of a straight, a left arc and a right
    /// arc, one point per metre, jumping one lane (3.5 m) to the left
    /// halfway, as SUMO's vehicles change lanes at once.
    fn recorded_path(road: &ReferenceLine) -> Vec<(f64, f64, f64)> {
        (0..=road.length() as usize)
            .map(|s| {
                let s = s as f64;
                let d = if s < road.length() / 2.0 { 0.0 } else { 3.5 };
                let (x, y) = road.to_world(s, d);
                (x, y, road.pose_at(s).heading)
            })
            .collect()
    }

    #[test]
    fn a_reference_laid_along_a_recorded_path_follows_its_road_through_a_lane_change() {
        let start = Pose { x: 250.0, y: -40.0, heading: 0.6 };
        let road = ReferenceLine::starting_at(
            start,
            &[
                Piece { length: 400.0, curvature: 0.0 },
                Piece { length: 300.0, curvature: 1.0 / 800.0 },
                Piece { length: 500.0, curvature: -1.0 / 1500.0 },
            ],
        );
        let fitted = reference_along(&recorded_path(&road)).unwrap();
        assert_eq!(fitted.start, start);
        let line = ReferenceLine::starting_at(fitted.start, &fitted.pieces);
        assert!((line.length() - road.length()).abs() < 2.0, "{} m", line.length());
        // Every point of the road maps to its own (s, d) within 0.2 m.
        for s in (0..1200).step_by(10).map(f64::from) {
            let (x, y) = road.to_world(s, -1.75);
            let (fs, fd) = line.to_road(x, y);
            assert!((fs - s).abs() < 0.3 && (fd + 1.75).abs() < 0.2, "s {s}: fitted ({fs:.2}, {fd:.2})");
        }
        // Joined into about the road's own pieces, not one per cut.
        assert!(fitted.pieces.len() <= 8, "{:?}", fitted.pieces);
        assert_eq!(fitted.pieces[0].curvature, 0.0, "{:?}", fitted.pieces);
    }

    #[test]
    fn the_traffic_around_a_vehicle_that_changes_lanes_gives_the_road_heading() {
        // Straight traffic along +x every metre in two lanes; one vehicle
        // turned 0.1 rad as it changes lanes at x = 100.
        let traffic = (0..400).flat_map(|i| [(i as f64, 0.0, 0.0), (i as f64, 3.5, 0.0)]);
        let path = [(100.0, 1.75, 0.1), (300.0, 0.0, 0.0), (5000.0, 0.0, 0.3)];
        let headings = traffic_headings(&path, traffic);
        assert!(headings[0].abs() < 1e-12 && headings[1].abs() < 1e-12, "{headings:?}");
        assert_eq!(headings[2], 0.3, "no traffic near: its own");
    }

    #[test]
    fn a_path_shorter_than_a_piece_lays_no_reference() {
        assert!(reference_along(&[(0.0, 0.0, 0.0), (10.0, 0.0, 0.0)]).is_none());
        assert!(reference_along(&[]).is_none());
    }
}
