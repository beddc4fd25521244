//! What a data set holds, in numbers (`cusgail data info`).

use crate::read::Dataset;
use cusgail_proto::cusgail::v1 as pb;
use cusgail_sim::driver::{Manoeuvre, RareBehaviours, Style};
use cusgail_sim::metrics::FrameSample;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt;

/// Sample statistics of one quantity.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Distribution {
    pub count: usize,
    pub mean: f64,
    pub std: f64,
    pub p5: f64,
    pub p50: f64,
    pub p95: f64,
}

impl Distribution {
    /// Statistics of the finite values (None if there are none).
    pub fn of(values: &mut Vec<f64>) -> Option<Self> {
        values.retain(|v| v.is_finite());
        if values.is_empty() {
            return None;
        }
        values.sort_by(f64::total_cmp);
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let quantile = |q: f64| values[((q * (n - 1.0)).round() as usize).min(values.len() - 1)];
        Some(Self { count: values.len(), mean, std, p5: quantile(0.05), p50: quantile(0.5), p95: quantile(0.95) })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub seed: u64,
    pub frames: usize,
    pub minutes: f64,
    pub vehicles: usize,
    pub vehicle_frames: usize,
    pub styles: BTreeMap<&'static str, usize>,
    /// Vehicles disposed to each rare behaviour.
    pub rare_behaviours: BTreeMap<&'static str, usize>,
    /// Manoeuvres performed, counted per vehicle from its labels.
    pub events: BTreeMap<&'static str, u64>,
    /// Frames labelled with each manoeuvre.
    pub manoeuvre_frames: BTreeMap<&'static str, usize>,
    pub departures: BTreeMap<String, usize>,
    pub speed: Option<Distribution>,
    pub acceleration: Option<Distribution>,
    /// Time headway of following vehicles (metrics::FrameSample rule), s.
    pub time_headway: Option<Distribution>,
}

impl Summary {
    pub fn of(data: &Dataset) -> Self {
        let mut styles = BTreeMap::new();
        let mut rare_behaviours = BTreeMap::new();
        let mut events: BTreeMap<&'static str, u64> = BTreeMap::new();
        let mut departures = BTreeMap::new();
        for v in &data.vehicles {
            let style = Style::ALL.iter().find(|s| **s as i32 == v.style).map_or("unknown", |s| s.name());
            *styles.entry(style).or_insert(0) += 1;
            for (bit, name) in RareBehaviours::NAMES {
                if v.rare_behaviours & bit as u32 != 0 {
                    *rare_behaviours.entry(name).or_insert(0) += 1;
                }
            }
            if let Some(e) = &v.events {
                for (name, count) in [
                    ("lane_changes", e.lane_changes),
                    ("overtakes", e.overtakes),
                    ("cut_ins", e.cut_ins),
                    ("restricted_entries", e.restricted_entries),
                    ("red_light_runs", e.red_light_runs),
                ] {
                    *events.entry(name).or_insert(0) += count as u64;
                }
            }
            let reason = pb::DepartureReason::try_from(v.departure).map_or("unknown".to_string(), |r| {
                r.as_str_name().trim_start_matches("DEPARTURE_REASON_").to_lowercase()
            });
            *departures.entry(reason).or_insert(0) += 1;
        }
        let mut manoeuvre_frames = BTreeMap::new();
        let (mut speeds, mut accelerations, mut headways) = (Vec::new(), Vec::new(), Vec::new());
        let mut vehicle_frames = 0;
        for f in &data.frames {
            vehicle_frames += f.vehicle_id.len();
            for k in 0..f.vehicle_id.len() {
                let name =
                    u8::try_from(f.manoeuvre[k]).ok().and_then(Manoeuvre::from_u8).map_or("unknown", |m| m.name());
                *manoeuvre_frames.entry(name).or_insert(0) += 1;
                let sample = FrameSample {
                    speed: f.speed[k] as f64,
                    acceleration: f.acceleration[k] as f64,
                    gap_to_leader: (f.leader_id[k] != 0).then_some(f.gap[k] as f64),
                };
                speeds.push(sample.speed);
                accelerations.push(sample.acceleration);
                headways.extend(sample.following_headway());
            }
        }
        Self {
            scenario: data.info.scenario_name.clone(),
            seed: data.info.seed,
            frames: data.frames.len(),
            minutes: data.info.duration / 60.0,
            vehicles: data.vehicles.len(),
            vehicle_frames,
            styles,
            rare_behaviours,
            events,
            manoeuvre_frames,
            departures,
            speed: Distribution::of(&mut speeds),
            acceleration: Distribution::of(&mut accelerations),
            time_headway: Distribution::of(&mut headways),
        }
    }
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "scenario        {} (seed {})", self.scenario, self.seed)?;
        writeln!(f, "duration        {:.1} min, {} frames at 10 Hz", self.minutes, self.frames)?;
        writeln!(f, "vehicles        {} ({} vehicle-frames)", self.vehicles, self.vehicle_frames)?;
        let counts =
            |map: &BTreeMap<&str, usize>| map.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ");
        writeln!(f, "styles          {}", counts(&self.styles))?;
        writeln!(
            f,
            "rare behaviours {}",
            if self.rare_behaviours.is_empty() { "none".into() } else { counts(&self.rare_behaviours) }
        )?;
        writeln!(
            f,
            "events          {}",
            self.events.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        )?;
        writeln!(
            f,
            "departures      {}",
            self.departures.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        )?;
        writeln!(f, "frames by manoeuvre {}", counts(&self.manoeuvre_frames))?;
        writeln!(f, "{:<22}{:>8}{:>8}{:>8}{:>8}{:>8}", "", "mean", "std", "p5", "p50", "p95")?;
        for (name, d) in [
            ("speed (m/s)", &self.speed),
            ("acceleration (m/s²)", &self.acceleration),
            ("time headway (s)", &self.time_headway),
        ] {
            match d {
                Some(d) => {
                    writeln!(f, "{name:<22}{:>8.2}{:>8.2}{:>8.2}{:>8.2}{:>8.2}", d.mean, d.std, d.p5, d.p50, d.p95)?
                }
                None => writeln!(f, "{name:<22}{:>8}", "-")?,
            }
        }
        Ok(())
    }
}
