//! The synthesis report, in the shape of seed 000 Table 1: per rare class,
//! the real and generated sample counts, rejections by reason, and how close
//! the synthesized samples' distributions are to their class's real ones
//! beside how far the class is from every other sample.

use super::rare::{RareClass, RareEvent};
use super::tracks::{Row, Tracks};
use cusgail_sim::metrics::wasserstein_1d;
use std::collections::{BTreeMap, HashSet};

/// Why a candidate was not kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Rejection {
    /// An action, or the jerk, beyond the bounds.
    Infeasible,
    OffRoad,
    Collision,
    /// Not the same manoeuvre any more.
    TypeChanged,
}

impl Rejection {
    pub fn name(self) -> &'static str {
        match self {
            Rejection::Infeasible => "infeasible",
            Rejection::OffRoad => "off_road",
            Rejection::Collision => "collision",
            Rejection::TypeChanged => "type_changed",
        }
    }
}

/// Speed, acceleration and gap, the quantities the distances compare.
#[derive(Clone, Debug, Default)]
struct Values {
    speed: Vec<f64>,
    acceleration: Vec<f64>,
    gap: Vec<f64>,
}

impl Values {
    fn push(&mut self, r: &Row) {
        self.speed.push(r.speed);
        self.acceleration.push(r.acceleration);
        if r.leader != 0 {
            self.gap.push(r.gap);
        }
    }

    /// W1 distance of each quantity to `other`'s (None where either is empty).
    fn distance(&self, other: &Values) -> Distances {
        Distances {
            speed: wasserstein_1d(&self.speed, &other.speed),
            acceleration: wasserstein_1d(&self.acceleration, &other.acceleration),
            gap: wasserstein_1d(&self.gap, &other.gap),
        }
    }
}

/// W1 distances of speed (m/s), acceleration (m/s²) and gap (m).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Distances {
    pub speed: Option<f64>,
    pub acceleration: Option<f64>,
    pub gap: Option<f64>,
}

/// One row of the report.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ClassReport {
    pub class: &'static str,
    /// Rare events (trajectory samples) found, and their vehicle-frames.
    pub real_events: usize,
    pub real_samples: usize,
    /// Candidates kept, and the vehicle-frames of their events.
    pub generated_events: usize,
    pub generated_samples: usize,
    /// Candidates not kept, by reason.
    pub rejected: BTreeMap<&'static str, usize>,
    /// Synthesized samples of the class against its real samples.
    pub synthesized_to_class: Distances,
    /// The class's real samples against every other real sample.
    pub class_to_rest: Distances,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SynthesisReport {
    pub classes: Vec<ClassReport>,
}

/// Counts and values gathered while synthesizing.
pub(super) struct Tally {
    classes: Vec<(RareClass, Entry)>,
}

struct Entry {
    real_events: usize,
    real: Values,
    /// The class's real samples against every other real sample, measured
    /// at the start (the other samples are not kept: they are nearly all).
    class_to_rest: Distances,
    generated_events: usize,
    generated: Values,
    rejected: BTreeMap<Rejection, usize>,
}

impl Tally {
    /// Starts the report of `classes`: the real samples of each class's
    /// events and every other recorded sample.
    pub fn new(classes: &[RareClass], tracks: &Tracks, events: &[RareEvent]) -> Self {
        let classes = classes
            .iter()
            .map(|&class| {
                let of_class: Vec<&RareEvent> = events.iter().filter(|e| e.class == class).collect();
                let mut real = Values::default();
                let mut in_class: HashSet<(u32, usize)> = HashSet::new();
                for e in &of_class {
                    let rows = tracks.get(e.vehicle).expect("events come from tracks");
                    for r in &rows[e.first..=e.last] {
                        real.push(r);
                        in_class.insert((e.vehicle, r.frame));
                    }
                }
                let mut rest = Values::default();
                for (&id, rows) in tracks.iter() {
                    rows.iter().filter(|r| !in_class.contains(&(id, r.frame))).for_each(|r| rest.push(r));
                }
                let entry = Entry {
                    real_events: of_class.len(),
                    class_to_rest: real.distance(&rest),
                    real,
                    generated_events: 0,
                    generated: Values::default(),
                    rejected: BTreeMap::new(),
                };
                (class, entry)
            })
            .collect();
        Self { classes }
    }

    fn entry(&mut self, class: RareClass) -> &mut Entry {
        &mut self.classes.iter_mut().find(|(c, _)| *c == class).expect("a configured class").1
    }

    /// A kept candidate: `rows` are its sample vehicle's rows over the event.
    pub fn kept(&mut self, class: RareClass, rows: &[Row]) {
        let entry = self.entry(class);
        entry.generated_events += 1;
        rows.iter().for_each(|r| entry.generated.push(r));
    }

    pub fn rejected(&mut self, class: RareClass, reason: Rejection) {
        *self.entry(class).rejected.entry(reason).or_default() += 1;
    }

    pub fn report(&self) -> SynthesisReport {
        let classes = self
            .classes
            .iter()
            .map(|(class, e)| ClassReport {
                class: class.name(),
                real_events: e.real_events,
                real_samples: e.real.speed.len(),
                generated_events: e.generated_events,
                generated_samples: e.generated.speed.len(),
                rejected: e.rejected.iter().map(|(r, n)| (r.name(), *n)).collect(),
                synthesized_to_class: e.generated.distance(&e.real),
                class_to_rest: e.class_to_rest,
            })
            .collect();
        SynthesisReport { classes }
    }
}

impl std::fmt::Display for SynthesisReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let number = |d: Option<f64>| d.map_or("—".to_string(), |d| format!("{d:.2}"));
        let pair = |a: Option<f64>, b: Option<f64>| format!("{} / {}", number(a), number(b));
        writeln!(
            f,
            "{:<24} {:>6} {:>8} {:>6} {:>9} {:>9}  {:<14} {:<14} {:<14}",
            "rare class", "real", "samples", "gen.", "samples", "rejected", "W1 speed", "W1 accel.", "W1 gap"
        )?;
        for c in &self.classes {
            let rejected: usize = c.rejected.values().sum();
            let (s, r) = (&c.synthesized_to_class, &c.class_to_rest);
            writeln!(
                f,
                "{:<24} {:>6} {:>8} {:>6} {:>9} {:>9}  {:<14} {:<14} {:<14}",
                c.class,
                c.real_events,
                c.real_samples,
                c.generated_events,
                c.generated_samples,
                rejected,
                pair(s.speed, r.speed),
                pair(s.acceleration, r.acceleration),
                pair(s.gap, r.gap),
            )?;
        }
        writeln!(f, "W1: synthesized against the class's real samples / the class against all other samples")?;
        let reasons: BTreeMap<&str, usize> =
            self.classes.iter().flat_map(|c| c.rejected.iter()).fold(BTreeMap::new(), |mut all, (r, n)| {
                *all.entry(*r).or_default() += n;
                all
            });
        let listed: Vec<String> = reasons.iter().map(|(r, n)| format!("{r} {n}")).collect();
        write!(f, "rejected by reason: {}", if listed.is_empty() { "none".to_string() } else { listed.join(", ") })
    }
}
