//! `report.md` of a study and its figures: the shape of seed 000's Tables
//! 3–6 (micro and macro metrics, training and test road, mean ± 95 %
//! confidence interval over seeds, with the oracle row), seed 001's Figure 1
//! (every metric against the agent count), the balance-penalty study (γ
//! against discriminator collapse) and each paper claim checked on the
//! numbers. Everything here is read from the runs' records; no metric is
//! computed here but means, intervals and the collapse rule.

use super::RunRecord;
use super::plan::{Collapse, Group, Plan, gamma_label};
use super::plot::{self, Axis, Line, Panel};
use anyhow::{Context, Result};
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A metric of an evaluation row, as the tables and figures show it.
struct Metric {
    label: &'static str,
    get: fn(&Value) -> Option<f64>,
}

fn field(name: &'static str) -> impl Fn(&Value) -> Option<f64> {
    move |row| row[name].as_f64()
}

macro_rules! metric {
    ($label:literal, $field:literal) => {
        Metric { label: $label, get: |row| field($field)(row) }
    };
}

const RMSE: Metric = metric!("RMSE m", "rmse_episode");
const NORMALISED_RMSE: Metric = metric!("nRMSE", "rmse_episode_normalised");
const RMSE_10S: Metric = Metric { label: "RMSE@10s m", get: |row| row["rmse_at_horizon"][9].as_f64() };
const MCE: Metric = metric!("MCE", "mce");
const FRECHET: Metric = metric!("Fréchet m", "frechet");
const TRAVEL: Metric = metric!("travel m", "travelled_distance");
const TSR: Metric = metric!("TSR", "tsr");
const CR: Metric = metric!("CR", "cr");
const OFF_ROAD: Metric = metric!("off-road", "off_road_rate");
const HARD_BRAKE: Metric = metric!("hard-brake", "hard_brake_rate");
const TH: Metric = metric!("TH s", "th");
const AFS: Metric = metric!("AFS m/s", "afs");
const TRIGGER: Metric = metric!("CA trigger", "avoidance_trigger_rate");
const REALISM: Metric = metric!("realism", "realism");
const REALISM_KINEMATIC: Metric = metric!("kinematic", "realism_kinematic");
const REALISM_INTERACTIVE: Metric = metric!("interactive", "realism_interactive");
const REALISM_MAP: Metric = metric!("map", "realism_map");
const REALISM_CEILING: Metric = metric!("ceiling", "realism_ceiling");
const REALISM_EXPERTS: Metric = metric!("experts", "realism_experts");
const REALISM_FLOOR: Metric = metric!("const. velocity", "realism_constant_velocity");
const REALISM_MICROSIMULATOR: Metric = metric!("IDM+MOBIL", "realism_idm_mobil");

const MICRO: [&Metric; 3] = [&RMSE, &NORMALISED_RMSE, &MCE];
const MACRO: [&Metric; 7] = [&TSR, &CR, &OFF_ROAD, &HARD_BRAKE, &TH, &AFS, &TRIGGER];
const REALISM_PARTS: [&Metric; 8] = [
    &REALISM,
    &REALISM_KINEMATIC,
    &REALISM_INTERACTIVE,
    &REALISM_MAP,
    &REALISM_CEILING,
    &REALISM_EXPERTS,
    &REALISM_FLOOR,
    &REALISM_MICROSIMULATOR,
];
const FIGURE: [&Metric; 12] =
    [&NORMALISED_RMSE, &RMSE_10S, &MCE, &FRECHET, &TRAVEL, &TSR, &CR, &OFF_ROAD, &HARD_BRAKE, &TH, &AFS, &REALISM];

/// The two roads every run is evaluated on, as local mode's result.json names them.
const ROADS: [(&str, &str); 2] = [("training", "training road"), ("test", "test road")];

/// Mean and the half width of its 95 % confidence interval (Student's t
/// over the seeds; none from one value).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub half_width: Option<f64>,
}

/// t_{0.975, df} for df = 1..=30; above, the normal quantile.
const T_975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120,
    2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
];

pub fn summary(values: &[f64]) -> Option<Summary> {
    let values: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let half_width = (n > 1).then(|| {
        let variance = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let t = T_975.get(n - 2).copied().unwrap_or(1.960);
        t * (variance / n as f64).sqrt()
    });
    Some(Summary { n, mean, half_width })
}

fn cell(summary: Option<Summary>) -> String {
    match summary {
        None => "–".into(),
        Some(Summary { mean, half_width: None, .. }) => format!("{mean:.3}"),
        Some(Summary { mean, half_width: Some(h), .. }) => format!("{mean:.3} ± {h:.3}"),
    }
}

/// The finished runs' evaluation rows of one table row (by its label).
struct RowRuns<'a> {
    runs: Vec<&'a RunRecord>,
}

impl<'a> RowRuns<'a> {
    fn of(records: &'a [RunRecord], group: Group, label: &str) -> Self {
        let runs = records
            .iter()
            .filter(|r| r.status == "finished" && r.rows.iter().any(|(g, l)| *g == group && l == label))
            .collect();
        Self { runs }
    }

    /// Each run's evaluation row on `road` at `agents`.
    fn rows(&self, road: &str, agents: u32) -> Vec<&'a Value> {
        self.runs.iter().filter_map(|r| evaluation_row(r.result.as_ref()?, road, agents)).collect()
    }

    fn summary(&self, road: &str, agents: u32, metric: &Metric) -> Option<Summary> {
        summary(&self.rows(road, agents).iter().filter_map(|row| (metric.get)(row)).collect::<Vec<_>>())
    }

    /// The least number of agents any of its episodes at `agents` drove, if below `agents`.
    fn capped(&self, road: &str, agents: u32) -> Option<u64> {
        let least = self.rows(road, agents).iter().filter_map(|row| row["agents_driven_min"].as_u64()).min()?;
        (least < u64::from(agents)).then_some(least)
    }
}

fn evaluation_row<'a>(result: &'a Value, road: &str, agents: u32) -> Option<&'a Value> {
    result[road]["rows"].as_array()?.iter().find(|row| row["agents"].as_u64() == Some(u64::from(agents)))
}

/// The oracle row of `road` (the expert data on the same episodes; the
/// same for every run, as the evaluated episodes follow the evaluation seed).
fn oracle<'a>(records: &'a [RunRecord], road: &str) -> Option<&'a Value> {
    records.iter().filter_map(|r| r.result.as_ref()).map(|result| &result[road]["oracle"]).find(|o| o.is_object())
}

/// Writes `report.md` and its figures into `out`; returns the report's path.
pub fn write(plan: &Plan, records: &[RunRecord], out: &Path, command: &str) -> Result<PathBuf> {
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures).with_context(|| format!("creating {}", figures.display()))?;
    let mut md = String::new();
    let finished = records.iter().filter(|r| r.status == "finished").count();
    let hours = records.iter().filter_map(|r| r.wall_s).sum::<f64>() / 3600.0;
    let _ = writeln!(md, "# Study `{}`\n", plan.name);
    let _ = writeln!(md, "Made by `{command}`: {finished} of {} runs finished, {hours:.2} h of runs.", records.len());
    let _ = writeln!(
        md,
        "{} Tables show the rows at **{} agents** per simulation, mean ± 95 % confidence interval \
         (Student's t) over the seeds finished (n). Every run's full evaluation is in `results.json`.\n",
        if plan.lockstep { "Lock-step runs (a seed gives the same run every time)." } else { "Free-running runs." },
        plan.table_agents
    );
    md += "Units: RMSE in m (episode position RMSE, an agent that failed held where it ended); nRMSE is \
           the same error relative to how far the experts moved (`sim::metrics`: 0 is a perfect replay, 1 \
           what an agent that never leaves its start scores), our reading of the dimensionless 0.05–0.8 \
           scale of seed 000's Tables 3 and 5, which do not say how theirs is normalised. MCE is \
           dimensionless (control error over the experts' spread); TH in s, AFS in m/s; the rates are \
           shares of the controlled agents. Realism is the distributional realism score \
           (`sim::realism`, after the Waymo Open Sim Agents Challenge's meta-metric): the likelihood, \
           in (0, 1], of the logged vehicles under the policy's stochastic rollouts of the same \
           episodes, with its kinematic, interactive and map parts; its ceiling scores the log as its \
           own rollouts (the most a policy can score), \"experts\" the log against other episodes' \
           experts, its floor a constant-velocity driver; \"IDM+MOBIL\" is the classic \
           microsimulator (each agent driven by its own IDM and MOBIL driver: on generated data the \
           family that made the data, so near the ceiling).\n\n";
    if !plan.methods.is_empty() {
        md += "## Methods (seed 000, Tables 3 and 4)\n\n";
        md += &tables(plan, records, Group::Method, &plan.methods);
        md += "## Every metric against the agent count (seed 001, Figure 1)\n\n";
        md += &agent_count_figure(plan, records, &figures)?;
    }
    if !plan.ablations.is_empty() {
        md += "## Ablation (seed 000, Tables 5 and 6)\n\n";
        md += &tables(plan, records, Group::Ablation, &plan.ablations);
    }
    if !plan.gammas.is_empty() {
        md += &balance_penalty(plan, records, &figures)?;
    }
    md += &claims(plan, records);
    md += &run_list(records);
    let path = out.join("report.md");
    cusgail_dataset::atomic::write_file(&path, md.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The micro table (both roads) and the macro tables (each road) of `labels`.
fn tables(plan: &Plan, records: &[RunRecord], group: Group, labels: &[String]) -> String {
    let agents = plan.table_agents;
    let mut md = String::new();
    let header = |metrics: &[&Metric], roads: &[(&str, &str)]| {
        let mut columns = vec!["row".to_string(), "n".to_string()];
        for (_, road) in roads {
            columns.extend(metrics.iter().map(|m| format!("{} ({road})", m.label)));
        }
        format!("| {} |\n|{}\n", columns.join(" | "), "---|".repeat(columns.len()))
    };
    let mut notes = Vec::new();
    let mut body = |metrics: &[&Metric], roads: &[(&str, &str)]| {
        let mut text = header(metrics, roads);
        for label in labels {
            let runs = RowRuns::of(records, group, label);
            let mut cells = vec![label.clone(), runs.runs.len().to_string()];
            for (road, name) in roads {
                if let Some(least) = runs.capped(road, agents) {
                    notes.push(format!("{label} on the {name}: some episode drove only {least} of {agents} agents"));
                }
                cells.extend(metrics.iter().map(|m| cell(runs.summary(road, agents, m))));
            }
            let _ = writeln!(text, "| {} |", cells.join(" | "));
        }
        let mut cells = vec!["oracle".to_string(), String::new()];
        for (road, _) in roads {
            let row = oracle(records, road);
            cells.extend(metrics.iter().map(|m| cell(row.and_then(|r| (m.get)(r)).and_then(|v| summary(&[v])))));
        }
        let _ = writeln!(text, "| {} |", cells.join(" | "));
        text
    };
    md += "Microscopic, on the training and the test road:\n\n";
    md += &body(&MICRO, &ROADS);
    for road in ROADS {
        let _ = write!(md, "\nMacroscopic, on the {}:\n\n", road.1);
        md += &body(&MACRO, &[road]);
    }
    for road in ROADS {
        let _ = write!(
            md,
            "\nDistributional realism on the {} (beside its ceiling, floor and the microsimulator on the same episodes):\n\n",
            road.1
        );
        md += &body(&REALISM_PARTS, &[road]);
    }
    notes.sort();
    notes.dedup();
    for note in notes {
        let _ = writeln!(md, "\n‡ {note}.");
    }
    md += "\n";
    md
}

/// Figure 1: every metric against the agent count on the test road, one
/// line per method (mean over seeds, 95 % whiskers), and what the scenes
/// could hold at each count.
fn agent_count_figure(plan: &Plan, records: &[RunRecord], figures: &Path) -> Result<String> {
    let panels: Vec<Panel> = FIGURE
        .iter()
        .map(|metric| Panel {
            title: metric.label.to_string(),
            lines: plan
                .methods
                .iter()
                .enumerate()
                .map(|(colour, label)| {
                    let runs = RowRuns::of(records, Group::Method, label);
                    let at: Vec<(f64, Summary)> = plan
                        .agent_counts
                        .iter()
                        .filter_map(|&a| Some((f64::from(a), runs.summary("test", a, metric)?)))
                        .collect();
                    Line {
                        label: Some(label.clone()),
                        colour,
                        points: at.iter().map(|(x, s)| (*x, s.mean)).collect(),
                        whiskers: at
                            .iter()
                            .filter_map(|(x, s)| s.half_width.map(|h| (*x, s.mean - h, s.mean + h)))
                            .collect(),
                    }
                })
                .collect(),
        })
        .collect();
    let path = figures.join("agent-counts.png");
    let axis = Axis { label: "controlled agents per simulation".into(), log: true };
    plot::draw(&path, "Metrics on the test road against the agent count (mean, 95 % CI)", &axis, &panels, 3)?;
    let mut md = String::from("![Every metric against the agent count](figures/agent-counts.png)\n\n");
    md += "Agents driven per episode on the test road (a scene holds only the vehicles its road has; a \
           count it cannot fill is driven with all it has, and said so here):\n\n";
    md += "| agents asked | least driven | mean driven |\n|---|---|---|\n";
    let any = records.iter().find(|r| r.status == "finished");
    for &agents in &plan.agent_counts {
        let row = any.and_then(|r| evaluation_row(r.result.as_ref()?, "test", agents));
        let least = row.and_then(|r| r["agents_driven_min"].as_u64()).map_or("–".into(), |v| v.to_string());
        let mean = row.and_then(|r| r["agents_driven_mean"].as_f64()).map_or("–".into(), |v| format!("{v:.1}"));
        let _ = writeln!(md, "| {agents} | {least} | {mean} |");
    }
    md += "\n";
    Ok(md)
}

/// How a run's discriminator fared under the collapse rule.
#[derive(Debug, PartialEq)]
pub struct Saturation {
    /// The first iteration of the first stretch of at least
    /// `collapse.iterations` iterations with accuracy above `collapse.accuracy`.
    pub from: Option<i64>,
    /// That stretch with the validation loss higher at its end than at its start.
    pub collapsed: bool,
}

pub fn saturation(curves: &BTreeMap<String, Vec<(i64, f64)>>, collapse: &Collapse) -> Saturation {
    let empty = Vec::new();
    let accuracy = curves.get("discriminator/accuracy").unwrap_or(&empty);
    let validation = curves.get("validation/loss").unwrap_or(&empty);
    let above = |k: usize| accuracy[k].1 > collapse.accuracy;
    let mut i = 0;
    while i < accuracy.len() {
        if !above(i) {
            i += 1;
            continue;
        }
        // The stretch from i: consecutive iterations, all above.
        let mut j = i;
        while j + 1 < accuracy.len() && above(j + 1) && accuracy[j + 1].0 == accuracy[j].0 + 1 {
            j += 1;
        }
        let (from, to) = (accuracy[i].0, accuracy[j].0);
        if to - from + 1 >= i64::from(collapse.iterations) {
            // The last validation at or before a step (the first one where none is before).
            let loss_at =
                |step: i64| validation.iter().rev().find(|(s, _)| *s <= step).or(validation.first()).map(|v| v.1);
            let collapsed = matches!((loss_at(from), loss_at(to)), (Some(a), Some(b)) if b > a);
            return Saturation { from: Some(from), collapsed };
        }
        i = j + 1;
    }
    Saturation { from: None, collapsed: false }
}

/// γ against collapse: the count per γ, the curves, and the metric table.
fn balance_penalty(plan: &Plan, records: &[RunRecord], figures: &Path) -> Result<String> {
    let c = &plan.collapse;
    let mut md = String::from("## Balance penalty (seed 001, §3)\n\n");
    let _ = writeln!(
        md,
        "A run **saturates** when its discriminator's accuracy stays above {} for at least {} iterations \
         in a row, and **collapses** when, besides, the validation loss is higher at the end of that \
         stretch than at its start (the policy got worse while D won).\n",
        c.accuracy, c.iterations
    );
    let agents = plan.table_agents;
    let metrics = [&NORMALISED_RMSE, &MCE, &TSR, &CR, &TH, &AFS];
    let mut columns = vec!["γ", "n", "saturated", "collapsed"].into_iter().map(String::from).collect::<Vec<_>>();
    columns.extend(metrics.iter().map(|m| format!("{} (test)", m.label)));
    let _ = writeln!(md, "| {} |\n|{}", columns.join(" | "), "---|".repeat(columns.len()));
    let mut accuracy_lines = Vec::new();
    let mut reward_lines = Vec::new();
    for (colour, &gamma) in plan.gammas.iter().enumerate() {
        let label = gamma_label(gamma);
        let runs = RowRuns::of(records, Group::BalancePenalty, &label);
        let judged: Vec<Saturation> = runs.runs.iter().map(|r| saturation(&r.curves, c)).collect();
        let saturated = judged.iter().filter(|s| s.from.is_some()).count();
        let collapsed = judged.iter().filter(|s| s.collapsed).count();
        let mut cells =
            vec![format!("{gamma}"), runs.runs.len().to_string(), saturated.to_string(), collapsed.to_string()];
        cells.extend(metrics.iter().map(|m| cell(runs.summary("test", agents, m))));
        let _ = writeln!(md, "| {} |", cells.join(" | "));
        for (tag, lines) in
            [("discriminator/accuracy", &mut accuracy_lines), ("rollout/reward_mean", &mut reward_lines)]
        {
            let per_run: Vec<&Vec<(i64, f64)>> = runs.runs.iter().filter_map(|r| r.curves.get(tag)).collect();
            for curve in &per_run {
                let points = curve.iter().map(|&(s, v)| (s as f64, v)).collect();
                lines.push(Line { label: None, colour, points, whiskers: Vec::new() });
            }
            lines.push(Line { label: Some(label.clone()), colour, points: mean_curve(&per_run), whiskers: Vec::new() });
        }
    }
    let panels = [
        Panel { title: "discriminator accuracy".into(), lines: accuracy_lines },
        Panel { title: "generator reward (mean per sample)".into(), lines: reward_lines },
    ];
    let axis = Axis { label: "iteration".into(), log: false };
    plot::draw(
        &figures.join("balance-penalty.png"),
        "Balance penalty γ: each seed (thin) and their mean",
        &axis,
        &panels,
        2,
    )?;
    md += "\n![Discriminator accuracy and generator reward by γ](figures/balance-penalty.png)\n\n";
    Ok(md)
}

/// The mean over runs at each iteration every run logged.
fn mean_curve(curves: &[&Vec<(i64, f64)>]) -> Vec<(f64, f64)> {
    let mut at: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
    for curve in curves {
        for &(step, value) in curve.iter() {
            at.entry(step).or_default().push(value);
        }
    }
    at.into_iter()
        .filter(|(_, values)| values.len() == curves.len())
        .map(|(step, values)| (step as f64, values.iter().sum::<f64>() / values.len() as f64))
        .collect()
}

/// Each paper claim checked on the numbers, with the numbers: a claim
/// holds where the means are ordered as the paper says; "clearly" where
/// the 95 % intervals do not overlap either.
fn claims(plan: &Plan, records: &[RunRecord]) -> String {
    let agents = plan.table_agents;
    let mut md = String::from("## The papers' claims on these numbers\n\n");
    md += "Rows of [[method]] and [[ablation]] are listed worst first, as the papers order them; each \
           step down is checked for a lower test-road nRMSE and MCE at the table's agent count. \
           \"clearly\": the 95 % intervals do not overlap.\n\n";
    let step_checks = |group: Group, labels: &[String], md: &mut String| {
        for pair in labels.windows(2) {
            for metric in [&NORMALISED_RMSE, &MCE] {
                let a = RowRuns::of(records, group, &pair[0]).summary("test", agents, metric);
                let b = RowRuns::of(records, group, &pair[1]).summary("test", agents, metric);
                let _ = writeln!(md, "- {} below {}, {}: {}", pair[1], pair[0], metric.label, lower(b, a));
            }
        }
    };
    if plan.methods.len() > 1 {
        md += "Seed 000, Tables 3–4 (each method beats the one before it):\n\n";
        step_checks(Group::Method, &plan.methods, &mut md);
        md += "\n";
    }
    if plan.ablations.len() > 1 {
        md += "Seed 000, Tables 5–6 (each module helps):\n\n";
        step_checks(Group::Ablation, &plan.ablations, &mut md);
        md += "\n";
    }
    let find = |name: &str| plan.methods.iter().find(|l| l.eq_ignore_ascii_case(name));
    if let (Some(gail), Some(ps_gail)) = (find("GAIL"), find("PS-GAIL")) {
        md += "Seed 001, Figure 1 (PS-GAIL's advantage over GAIL grows with the agent count), test-road nRMSE \
               and CR, GAIL minus PS-GAIL:\n\n";
        for metric in [&NORMALISED_RMSE, &CR] {
            let gap = |a: u32| {
                let g = RowRuns::of(records, Group::Method, gail).summary("test", a, metric)?;
                let p = RowRuns::of(records, Group::Method, ps_gail).summary("test", a, metric)?;
                Some(g.mean - p.mean)
            };
            let gaps: Vec<String> = plan
                .agent_counts
                .iter()
                .map(|&a| format!("{a}: {}", gap(a).map_or("–".into(), |g| format!("{g:+.3}"))))
                .collect();
            let (first, last) =
                (plan.agent_counts.first().and_then(|&a| gap(a)), plan.agent_counts.last().and_then(|&a| gap(a)));
            let verdict = match (first, last) {
                (Some(f), Some(l)) if l > f && l > 0.0 => "holds",
                (Some(_), Some(_)) => "does not hold",
                _ => "not measured",
            };
            let _ = writeln!(md, "- {}: {} → {verdict}", metric.label, gaps.join(", "));
        }
        md += "\n";
    }
    if plan.gammas.contains(&0.0) && plan.gammas.iter().any(|&g| g > 0.0) {
        let collapses = |gamma: f64| {
            let runs = RowRuns::of(records, Group::BalancePenalty, &gamma_label(gamma));
            let n = runs.runs.len();
            (runs.runs.iter().filter(|r| saturation(&r.curves, &plan.collapse).collapsed).count(), n)
        };
        let (none, n0) = collapses(0.0);
        let others: Vec<String> = plan
            .gammas
            .iter()
            .filter(|&&g| g > 0.0)
            .map(|&g| {
                let (c, n) = collapses(g);
                format!("γ = {g}: {c} of {n}")
            })
            .collect();
        let fewer = plan.gammas.iter().filter(|&&g| g > 0.0).all(|&g| {
            let (c, n) = collapses(g);
            n > 0 && n0 > 0 && (c as f64 / n as f64) < (none as f64 / n0 as f64)
        });
        let verdict = match (none, fewer) {
            (0, _) => "cannot tell: no run collapsed without the penalty",
            (_, true) => "holds",
            (_, false) => "does not hold",
        };
        let _ = writeln!(
            md,
            "Seed 001, §3 (γ > 0 collapses less often than γ = 0): γ = 0: {none} of {n0}; {} → {verdict}\n",
            others.join("; ")
        );
    }
    md
}

/// Whether `a` is below `b`, in words, with both values.
fn lower(a: Option<Summary>, b: Option<Summary>) -> String {
    let (Some(a), Some(b)) = (a, b) else { return "not measured".into() };
    let clearly = match (a.half_width, b.half_width) {
        (Some(ha), Some(hb)) => a.mean + ha < b.mean - hb,
        _ => false,
    };
    let verdict = match (a.mean < b.mean, clearly) {
        (true, true) => "holds, clearly",
        (true, false) => "holds (the intervals overlap)",
        (false, _) => "does not hold",
    };
    format!("{:.3} against {:.3} → {verdict}", a.mean, b.mean)
}

fn run_list(records: &[RunRecord]) -> String {
    let mut md =
        String::from("## Runs\n\n| run | rows | seed | status | wall | best policy |\n|---|---|---|---|---|---|\n");
    for r in records {
        let rows: Vec<&str> = r.rows.iter().map(|(_, l)| l.as_str()).collect();
        let wall = r.wall_s.map_or("–".into(), |s| format!("{:.1} min", s / 60.0));
        let best = r
            .result
            .as_ref()
            .and_then(|v| v["test"]["policy_version"].as_u64())
            .map_or("–".into(), |v| format!("v{v}"));
        let status = match &r.error {
            Some(error) => format!("{}: {}", r.status, error.lines().next().unwrap_or("")),
            None => r.status.clone(),
        };
        let _ = writeln!(md, "| `runs/{}` | {} | {} | {status} | {wall} | {best} |", r.id, rows.join(", "), r.seed);
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_is_students_t_over_the_seeds() {
        let s = summary(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((s.n, s.mean), (3, 2.0));
        // sd 1, n 3: t(0.975, 2) · 1 / √3
        assert!((s.half_width.unwrap() - 4.303 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(summary(&[5.0, f64::NAN]).unwrap(), Summary { n: 1, mean: 5.0, half_width: None });
        assert_eq!(summary(&[]), None);
        assert_eq!(cell(summary(&[1.0, 2.0, 3.0])), "2.000 ± 2.484");
    }

    fn curves(accuracy: &[(i64, f64)], validation: &[(i64, f64)]) -> BTreeMap<String, Vec<(i64, f64)>> {
        BTreeMap::from([
            ("discriminator/accuracy".to_string(), accuracy.to_vec()),
            ("validation/loss".to_string(), validation.to_vec()),
        ])
    }

    #[test]
    fn a_collapse_is_a_long_stretch_of_a_winning_discriminator_with_validation_worsening() {
        let rule = Collapse { accuracy: 0.98, iterations: 5 };
        let winning: Vec<(i64, f64)> = (0..20).map(|i| (i, if (8..16).contains(&i) { 0.99 } else { 0.8 })).collect();
        let rising = [(0, 0.5), (10, 0.6), (15, 0.9)];
        assert_eq!(saturation(&curves(&winning, &rising), &rule), Saturation { from: Some(8), collapsed: true });
        let falling = [(0, 0.9), (10, 0.6), (15, 0.5)];
        assert_eq!(saturation(&curves(&winning, &falling), &rule), Saturation { from: Some(8), collapsed: false });
        // Four iterations in a row, a gap, four more: never five in a row.
        let broken: Vec<(i64, f64)> = (0..20).map(|i| (i, if i != 4 && i < 9 { 0.99 } else { 0.7 })).collect();
        assert_eq!(saturation(&curves(&broken, &rising), &rule), Saturation { from: None, collapsed: false });
        // Missing iterations break a stretch too.
        let sparse: Vec<(i64, f64)> = (0..10).map(|i| (2 * i, 0.99)).collect();
        assert_eq!(saturation(&curves(&sparse, &rising), &rule).from, None);
    }

    #[test]
    fn the_mean_curve_keeps_the_iterations_every_run_logged() {
        let a = vec![(1, 1.0), (2, 2.0), (3, 3.0)];
        let b = vec![(2, 4.0), (3, 5.0)];
        assert_eq!(mean_curve(&[&a, &b]), [(2.0, 3.0), (3.0, 4.0)]);
    }

    #[test]
    fn lower_says_whether_and_how_clearly() {
        let s = |mean, h| Some(Summary { n: 3, mean, half_width: Some(h) });
        assert!(lower(s(1.0, 0.1), s(2.0, 0.1)).ends_with("holds, clearly"));
        assert!(lower(s(1.0, 1.0), s(2.0, 1.0)).ends_with("holds (the intervals overlap)"));
        assert!(lower(s(3.0, 0.1), s(2.0, 0.1)).ends_with("does not hold"));
        assert_eq!(lower(None, s(2.0, 0.1)), "not measured");
    }
}
