//! The driver classifier (DC, seed 000 §3.1.2, design §4): k-means over the
//! per-moment style features of every recorded vehicle, clusters ordered
//! into conservative / normal / aggressive, and each vehicle labelled with
//! the majority style of its moments.
//!
//! [`fit`] learns a [`StyleModel`] on one data set (the training data) and
//! labels it; [`StyleModel::classify`] labels any other data set with the
//! same model (validation, test, imported data), and
//! [`StyleModel::distance`] measures how far a moment lies from a style's
//! centre (the DC reward's centre weight). [`write_classification`] stores
//! the result in the data set itself (topic [`crate::topics::STYLES`]), so
//! it travels with the data. The simulator's ground-truth style is read
//! here only by [`StyleReport`], to score the classifier.
//!
//! Missing features (a moment without a leader close ahead implies no
//! time gap) are filled with the median of the vehicle's own moments. A
//! feature a vehicle never shows is left out of its distances (k-means'
//! partial distance): k-means is fitted on the vehicles that show every
//! feature, and the others are labelled by the features they do show.
//! Only a vehicle that shows none is placed by the fitted medians (the
//! model's fill values, which also stand in for an agent's missing
//! features in [`StyleModel::distance`]).

use crate::DatasetError;
use crate::read::Dataset;
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::calibration;
use cusgail_sim::road::Road;
use cusgail_sim::scenario::Scenario;
use cusgail_sim::style::{StyleFeature, StyleFrame, moment_features};
use linfa::prelude::*;
use linfa_clustering::KMeans;
use ndarray::Array2;
use rand_xoshiro::Xoshiro256Plus;
use rand_xoshiro::rand_core::SeedableRng;
use std::collections::BTreeMap;
use std::path::Path;

/// Driver styles in label order (`DriverStyle` 1, 2, 3).
pub const STYLE_NAMES: [&str; 3] = ["conservative", "normal", "aggressive"];

/// How a classifier is fitted.
#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    pub features: Vec<StyleFeature>,
    /// Frames per moment and between moments (10 Hz).
    pub window_frames: usize,
    pub stride_frames: usize,
    /// Seeds k-means' initialisations.
    pub seed: u64,
}

impl Default for FitOptions {
    /// The set that recovered the styles best on the default training data
    /// (EXPERIMENTS.md, "Driver classifier"): IDM's time gap and maximum
    /// acceleration calibrated to moments of 20 s, 1 s apart — as long as
    /// a training episode, so that an agent's distance from its style's
    /// centre is measured on moments like those the centres come from.
    fn default() -> Self {
        Self {
            features: vec![StyleFeature::CalibratedTimeGap, StyleFeature::CalibratedMaxAcceleration],
            window_frames: 200,
            stride_frames: 10,
            seed: 1,
        }
    }
}

/// Which way a feature points: + grows with conservative driving, − with
/// aggressive driving, 0 says nothing about it. Conservative drivers keep
/// longer headways and accelerate, steer and change lanes less (§3.1.2);
/// the clusters are ordered by Σ direction × centre.
fn direction(feature: StyleFeature) -> f64 {
    use StyleFeature::*;
    match feature {
        TimeHeadwayMean | SteadyTimeHeadway | ImpliedTimeGap | CalibratedTimeGap => 1.0,
        LongitudinalAccelerationVariance
        | LateralAccelerationVariance
        | HeadingRate
        | HeadingSpeed
        | SpeedOverLimit
        | LaneChangesPerMinute
        | TimeHeadwayVariance
        | FreeAcceleration
        | ImpliedMaxAcceleration
        | FreeSpeedRatio
        | CalibratedMaxAcceleration
        | CalibratedSpeedFactor => -1.0,
        LongitudinalAccelerationMean | LateralAccelerationMean => 0.0,
    }
}

/// A fitted classifier: standardisation, fill values and the three centres.
#[derive(Clone, Debug, PartialEq)]
pub struct StyleModel {
    features: Vec<StyleFeature>,
    /// Positions of `features` in [`StyleFeature::ALL`].
    columns: Vec<usize>,
    window_frames: usize,
    stride_frames: usize,
    mean: Vec<f64>,
    scale: Vec<f64>,
    fill: Vec<f64>,
    /// Standardised centres, conservative first.
    centres: [Vec<f64>; 3],
    proto: pb::StyleModel,
}

/// One data set's vehicles as style frames, track by track.
fn style_tracks(data: &Dataset, road: &Road) -> BTreeMap<u32, Vec<StyleFrame>> {
    let mut tracks: BTreeMap<u32, Vec<StyleFrame>> = BTreeMap::new();
    let mut speeds: BTreeMap<u32, f64> = BTreeMap::new();
    for frame in &data.frames {
        speeds.clear();
        speeds.extend(frame.vehicle_id.iter().zip(&frame.speed).map(|(&id, &v)| (id, v as f64)));
        for (k, &id) in frame.vehicle_id.iter().enumerate() {
            let lane = usize::try_from(frame.lane[k]).ok().filter(|&l| l < road.lanes.len());
            let leader = speeds.get(&frame.leader_id[k]).map(|&v| (frame.gap[k] as f64, v));
            tracks.entry(id).or_default().push(StyleFrame {
                speed: frame.speed[k] as f64,
                acceleration: frame.acceleration[k] as f64,
                yaw_rate: frame.yaw_rate[k] as f64,
                heading_to_lane: frame.heading_to_lane[k] as f64,
                lane,
                leader: (frame.leader_id[k] != 0).then_some(leader).flatten(),
                speed_limit: lane.map_or(road.default_speed_limit, |l| road.speed_limit(l, frame.s[k])),
            });
        }
    }
    tracks
}

/// The moments of a track: windows of `window` frames ending every `stride`
/// frames; a track shorter than a window is one moment. `calibrate`: with
/// each window's car-following calibration (the calibrated features).
fn moments(track: &[StyleFrame], window: usize, stride: usize, calibrate: bool) -> Vec<[f64; StyleFeature::ALL.len()]> {
    let moment =
        |w: &[StyleFrame]| moment_features(w, calibrate.then(|| calibration::calibrate(w, None)).flatten().as_ref());
    if track.len() <= window {
        return vec![moment(track)];
    }
    (window..=track.len()).step_by(stride).map(|end| moment(&track[end - window..end])).collect()
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 { values[n / 2] } else { 0.5 * (values[n / 2 - 1] + values[n / 2]) }
}

/// Each vehicle's moments restricted to `columns`, gaps filled from the
/// vehicle's own median; a feature the vehicle never shows stays NaN.
struct Moments {
    vehicle: Vec<u32>,
    rows: Vec<Vec<f64>>,
}

fn select(
    data: &Dataset,
    origin: &str,
    columns: &[usize],
    window: usize,
    stride: usize,
) -> Result<Moments, DatasetError> {
    let scenario = Scenario::from_toml(&data.info.scenario_toml, &format!("embedded in {origin}"))
        .map_err(|e| DatasetError::Format { path: origin.into(), message: e.to_string() })?;
    let mut out = Moments { vehicle: Vec::new(), rows: Vec::new() };
    let calibrate = columns.iter().any(|&c| StyleFeature::ALL[c].is_calibrated());
    for (id, track) in style_tracks(data, &scenario.road) {
        let mut rows: Vec<Vec<f64>> = moments(&track, window, stride, calibrate)
            .iter()
            .map(|m| columns.iter().map(|&c| m[c]).collect())
            .collect();
        for j in 0..columns.len() {
            let mut defined: Vec<f64> = rows.iter().map(|r| r[j]).filter(|x| x.is_finite()).collect();
            let own = median(&mut defined);
            rows.iter_mut().filter(|r| !r[j].is_finite()).for_each(|r| r[j] = own);
        }
        out.vehicle.extend(std::iter::repeat_n(id, rows.len()));
        out.rows.extend(rows);
    }
    Ok(out)
}

/// Fits the classifier on `data` (read from `origin`, named in errors) and
/// labels its vehicles.
pub fn fit(data: &Dataset, origin: &str, options: &FitOptions) -> Result<pb::StyleClassification, DatasetError> {
    let bad = |message: String| DatasetError::Unsuitable { path: origin.into(), message };
    if options.features.is_empty() || options.features.iter().all(|&f| direction(f) == 0.0) {
        return Err(bad("the driver classifier needs at least one feature that orders the styles \
                        (a headway, a variance, speed over limit or lane changes)"
            .into()));
    }
    if options.window_frames < 2 || options.stride_frames == 0 {
        return Err(bad("the style window must span at least 2 frames and the stride at least 1".into()));
    }
    let columns: Vec<usize> =
        options.features.iter().map(|f| StyleFeature::ALL.iter().position(|x| x == f).expect("in ALL")).collect();
    let moments = select(data, origin, &columns, options.window_frames, options.stride_frames)?;
    let width = columns.len();
    let (mut mean, mut scale, mut fill) = (vec![0.0; width], vec![1.0; width], vec![0.0; width]);
    for j in 0..width {
        let mut defined: Vec<f64> = moments.rows.iter().map(|r| r[j]).filter(|x| x.is_finite()).collect();
        if defined.is_empty() {
            let hint = if options.features[j].is_calibrated() {
                " (a calibrated feature needs moments of at least 4 s in which a vehicle drives in its lane)"
            } else {
                ""
            };
            return Err(bad(format!(
                "style feature {} is undefined in every moment{hint}",
                options.features[j].name()
            )));
        }
        let n = defined.len() as f64;
        mean[j] = defined.iter().sum::<f64>() / n;
        let variance = defined.iter().map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n;
        scale[j] = if variance > 0.0 { variance.sqrt() } else { 1.0 };
        fill[j] = median(&mut defined);
    }
    // k-means sees only the moments of vehicles that show every feature;
    // the others are labelled by the features they show.
    let complete: Vec<&Vec<f64>> = moments.rows.iter().filter(|r| r.iter().all(|x| x.is_finite())).collect();
    if complete.len() < 3 {
        return Err(bad(format!(
            "{} moments define every style feature: too few to find three driver styles",
            complete.len()
        )));
    }
    let standardised = Array2::from_shape_fn((complete.len(), width), |(i, j)| (complete[i][j] - mean[j]) / scale[j]);
    let kmeans = KMeans::params_with_rng(3, Xoshiro256Plus::seed_from_u64(options.seed))
        .n_runs(10)
        .tolerance(1e-6)
        .max_n_iterations(300)
        .fit(&DatasetBase::from(standardised))
        .map_err(|e| bad(format!("k-means: {e}")))?;
    let centroids = kmeans.centroids();
    let score = |c: usize| (0..width).map(|j| direction(options.features[j]) * centroids[[c, j]]).sum::<f64>();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| score(b).total_cmp(&score(a)));
    let centres = order.map(|c| centroids.row(c).to_vec());
    let proto = pb::StyleModel {
        features: options.features.iter().map(|f| f.name().to_string()).collect(),
        window_frames: options.window_frames as u32,
        stride_frames: options.stride_frames as u32,
        mean: mean.clone(),
        scale: scale.clone(),
        fill: fill.clone(),
        centres: centres.iter().flatten().copied().collect(),
        fitted_on_scenario: data.info.scenario_name.clone(),
        fitted_on_seed: data.info.seed,
        fitted_on_vehicles: data.vehicles.len() as u32,
        inertia: kmeans.inertia(),
    };
    let model = StyleModel::from_proto(&proto).map_err(bad)?;
    model.classify(data, origin)
}

impl StyleModel {
    /// Checks a stored model; the error says what is wrong.
    pub fn from_proto(proto: &pb::StyleModel) -> Result<Self, String> {
        let features = (proto.features.iter())
            .map(|name| StyleFeature::from_name(name).ok_or_else(|| format!("unknown style feature {name:?}")))
            .collect::<Result<Vec<_>, _>>()?;
        let width = features.len();
        let lengths = [proto.mean.len(), proto.scale.len(), proto.fill.len()];
        if width == 0 || lengths.iter().any(|&l| l != width) || proto.centres.len() != 3 * width {
            return Err(format!(
                "style model: {width} features but {} means, {} scales, {} fills and {} centre values (need 3 × features)",
                lengths[0],
                lengths[1],
                lengths[2],
                proto.centres.len()
            ));
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !(finite(&proto.mean) && finite(&proto.fill) && finite(&proto.centres))
            || proto.scale.iter().any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err("style model: non-finite values or a scale that is not positive".into());
        }
        if proto.window_frames < 2 || proto.stride_frames == 0 {
            return Err("style model: window_frames must be >= 2 and stride_frames >= 1".into());
        }
        let centre = |k: usize| proto.centres[k * width..(k + 1) * width].to_vec();
        Ok(Self {
            columns: features.iter().map(|f| StyleFeature::ALL.iter().position(|x| x == f).expect("in ALL")).collect(),
            features,
            window_frames: proto.window_frames as usize,
            stride_frames: proto.stride_frames as usize,
            mean: proto.mean.clone(),
            scale: proto.scale.clone(),
            fill: proto.fill.clone(),
            centres: [centre(0), centre(1), centre(2)],
            proto: proto.clone(),
        })
    }

    pub fn proto(&self) -> &pb::StyleModel {
        &self.proto
    }

    pub fn features(&self) -> &[StyleFeature] {
        &self.features
    }

    /// Frames in one moment.
    pub fn window_frames(&self) -> usize {
        self.window_frames
    }

    /// Frames between one moment's end and the next's.
    pub fn stride_frames(&self) -> usize {
        self.stride_frames
    }

    /// Whether a moment's features must be computed with its car-following
    /// calibration ([`moment_features`]' `calibration`).
    pub fn needs_calibration(&self) -> bool {
        self.features.iter().any(|f| f.is_calibrated())
    }

    /// Feature `j` of a moment, filled if missing, standardised.
    fn standardised(&self, j: usize, x: f64) -> f64 {
        ((if x.is_finite() { x } else { self.fill[j] }) - self.mean[j]) / self.scale[j]
    }

    /// Squared distance over the features `z` defines (partial distance):
    /// a feature the vehicle never shows neither pulls it toward the
    /// median's style nor away from it.
    fn squared_distance(&self, z: &[f64], style: usize) -> f64 {
        z.iter().zip(&self.centres[style]).filter(|(a, _)| a.is_finite()).map(|(a, b)| (a - b).powi(2)).sum()
    }

    /// Distance, in standardised units, of a moment ([`moment_features`]'s
    /// output) from the centre of `style` (1..=3): what the DC reward's
    /// centre weight falls with. Allocation-free: actors call it for every
    /// agent at every step.
    pub fn distance(&self, moment: &[f64; StyleFeature::ALL.len()], style: u32) -> f64 {
        assert!((1..=3).contains(&style), "style {style} is not a driver style");
        let centre = &self.centres[style as usize - 1];
        let squared: f64 =
            (0..self.features.len()).map(|j| (self.standardised(j, moment[self.columns[j]]) - centre[j]).powi(2)).sum();
        squared.sqrt()
    }

    /// The style (1..=3) of the nearest centre to standardised features `z`.
    fn nearest(&self, z: &[f64]) -> usize {
        (0..3).min_by(|&a, &b| self.squared_distance(z, a).total_cmp(&self.squared_distance(z, b))).expect("three")
    }

    /// Labels every moment of every vehicle of `data` and each vehicle with
    /// its moments' majority (a tie goes to the style nearer normal).
    pub fn classify(&self, data: &Dataset, origin: &str) -> Result<pb::StyleClassification, DatasetError> {
        let moments = select(data, origin, &self.columns, self.window_frames, self.stride_frames)?;
        let mut votes: BTreeMap<u32, [u32; 3]> = BTreeMap::new();
        for (id, row) in moments.vehicle.iter().zip(&moments.rows) {
            // A vehicle that shows none of the features is placed by the fill values.
            let shows_any = row.iter().any(|x| x.is_finite());
            let z: Vec<f64> = (row.iter().enumerate())
                .map(|(j, &x)| if x.is_finite() || !shows_any { self.standardised(j, x) } else { f64::NAN })
                .collect();
            votes.entry(*id).or_default()[self.nearest(&z)] += 1;
        }
        let mut out = pb::StyleClassification { model: Some(self.proto.clone()), ..Default::default() };
        for (id, counts) in votes {
            let majority = [1, 0, 2].into_iter().max_by_key(|&k| (counts[k], k == 1)).expect("three");
            out.vehicle_id.push(id);
            out.style.push(majority as i32 + 1);
            out.moments.push(counts.iter().sum());
            out.agreeing_moments.push(counts[majority]);
        }
        Ok(out)
    }
}

/// The classifier against the simulator's ground truth.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct StyleReport {
    pub features: Vec<String>,
    pub fitted_on: String,
    /// Rows: ground truth, columns: classified; conservative, normal, aggressive.
    pub confusion: [[u32; 3]; 3],
    /// Share of each true style classified as such.
    pub recall: [f64; 3],
    pub accuracy: f64,
    pub vehicles: u32,
    /// Vehicles without a ground-truth style (imported data): not scored.
    pub unscored_vehicles: u32,
    pub moments: u64,
    /// Moments whose own label differs from their vehicle's.
    pub disagreeing_moments: u64,
}

impl StyleReport {
    /// Scores the classification stored in `data`; None if it has none.
    pub fn of(data: &Dataset) -> Option<Self> {
        let styles = data.styles.as_ref()?;
        let model = styles.model.clone().unwrap_or_default();
        let truth: BTreeMap<u32, i32> = data.vehicles.iter().map(|v| (v.id, v.style)).collect();
        let mut report = StyleReport {
            features: model.features.clone(),
            fitted_on: format!(
                "{} seed {} ({} vehicles)",
                model.fitted_on_scenario, model.fitted_on_seed, model.fitted_on_vehicles
            ),
            confusion: [[0; 3]; 3],
            recall: [0.0; 3],
            accuracy: 0.0,
            vehicles: styles.vehicle_id.len() as u32,
            unscored_vehicles: 0,
            moments: styles.moments.iter().map(|&m| m as u64).sum(),
            disagreeing_moments: styles
                .moments
                .iter()
                .zip(&styles.agreeing_moments)
                .map(|(&m, &a)| (m - a) as u64)
                .sum(),
        };
        for (id, &label) in styles.vehicle_id.iter().zip(&styles.style) {
            match truth.get(id).copied().filter(|t| (1..=3).contains(t)) {
                Some(t) if (1..=3).contains(&label) => report.confusion[t as usize - 1][label as usize - 1] += 1,
                _ => report.unscored_vehicles += 1,
            }
        }
        let scored: u32 = report.confusion.iter().flatten().sum();
        for k in 0..3 {
            let row: u32 = report.confusion[k].iter().sum();
            report.recall[k] = if row > 0 { report.confusion[k][k] as f64 / row as f64 } else { f64::NAN };
        }
        report.accuracy = (0..3).map(|k| report.confusion[k][k]).sum::<u32>() as f64 / scored.max(1) as f64;
        Some(report)
    }
}

impl std::fmt::Display for StyleReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "driver classifier  k-means on {} (fitted on {})", self.features.join(", "), self.fitted_on)?;
        writeln!(
            f,
            "{:>14} | {:>12} {:>8} {:>10} | recall",
            "true \\ found", STYLE_NAMES[0], STYLE_NAMES[1], STYLE_NAMES[2]
        )?;
        for (k, row) in self.confusion.iter().enumerate() {
            writeln!(
                f,
                "{:>14} | {:>12} {:>8} {:>10} | {:.3}",
                STYLE_NAMES[k], row[0], row[1], row[2], self.recall[k]
            )?;
        }
        writeln!(
            f,
            "accuracy {:.3} over {} vehicles ({} without ground truth)",
            self.accuracy,
            self.vehicles - self.unscored_vehicles,
            self.unscored_vehicles
        )?;
        write!(
            f,
            "moments {}: {} ({:.1} %) differ from their vehicle's label",
            self.moments,
            self.disagreeing_moments,
            100.0 * self.disagreeing_moments as f64 / self.moments.max(1) as f64
        )
    }
}

/// Stores `classification` in the data set at `path`, replacing any earlier
/// one; every other message is kept as it was. Atomic: on any error the
/// file is left untouched.
pub fn write_classification(path: &Path, classification: &pb::StyleClassification) -> Result<(), DatasetError> {
    crate::write::rewrite_with(path, crate::topics::STYLES, "cusgail.v1.StyleClassification", classification)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GenerateOptions, generate, read};

    #[test]
    fn fitted_on_a_data_set_the_classifier_labels_every_vehicle_and_is_stored_with_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.mcap");
        let options = GenerateOptions { minutes: 1.0, seed: 3, warmup_s: 60.0, scene: true };
        generate(&Scenario::load("merge").unwrap(), &options, &path, &mut |_| {}).unwrap();
        let data = read(&path).unwrap();
        assert!(data.styles.is_none());
        let classification = fit(&data, "d.mcap", &FitOptions::default()).unwrap();
        let labelled: std::collections::BTreeSet<u32> = classification.vehicle_id.iter().copied().collect();
        let recorded: std::collections::BTreeSet<u32> =
            data.frames.iter().flat_map(|f| f.vehicle_id.iter().copied()).collect();
        assert_eq!(labelled, recorded);
        assert!(classification.style.iter().all(|s| (1..=3).contains(s)));
        // Conservative first: the longest time gap.
        let model = StyleModel::from_proto(classification.model.as_ref().unwrap()).unwrap();
        assert!(model.centres[0][0] > model.centres[1][0] && model.centres[1][0] > model.centres[2][0]);

        let bytes_before = std::fs::metadata(&path).unwrap().len();
        write_classification(&path, &classification).unwrap();
        let stored = read(&path).unwrap();
        assert_eq!(stored.styles.as_ref(), Some(&classification));
        assert_eq!((stored.frames.len(), stored.vehicles.len()), (data.frames.len(), data.vehicles.len()));
        assert!(std::fs::metadata(&path).unwrap().len() >= bytes_before, "the scene and frames are kept");
        // Classifying again replaces the earlier labels instead of adding to them.
        write_classification(&path, &classification).unwrap();
        assert_eq!(read(&path).unwrap().styles.as_ref(), Some(&classification));
        let report = StyleReport::of(&stored).unwrap();
        assert_eq!(report.vehicles as usize, recorded.len());
        assert_eq!(report.confusion.iter().flatten().sum::<u32>() + report.unscored_vehicles, report.vehicles);
        assert!(report.to_string().contains("accuracy"));
    }

    #[test]
    fn distance_grows_away_from_the_centre_and_missing_features_take_the_fill() {
        let proto = pb::StyleModel {
            features: vec!["steady_time_headway".into()],
            window_frames: 30,
            stride_frames: 10,
            mean: vec![0.5],
            scale: vec![0.25],
            fill: vec![0.5],
            centres: vec![1.0, 0.0, -1.0],
            ..Default::default()
        };
        let model = StyleModel::from_proto(&proto).unwrap();
        let column = StyleFeature::ALL.iter().position(|&f| f == StyleFeature::SteadyTimeHeadway).unwrap();
        let mut moment = [f64::NAN; StyleFeature::ALL.len()];
        // Missing: the fill 0.5 standardises to 0, the normal centre.
        assert_eq!(model.distance(&moment, 2), 0.0);
        assert_eq!(model.distance(&moment, 1), 1.0);
        moment[column] = 0.75; // z = 1: on the conservative centre
        assert_eq!(model.distance(&moment, 1), 0.0);
        assert_eq!(model.distance(&moment, 3), 2.0);
        let mut bad = proto.clone();
        bad.scale = vec![0.0];
        assert!(StyleModel::from_proto(&bad).unwrap_err().contains("scale"));
        bad = proto;
        bad.features = vec!["shoe_size".into()];
        assert!(StyleModel::from_proto(&bad).unwrap_err().contains("shoe_size"));
    }
}
