//! A study plan (`cusgail study PLAN.toml`): which experiments to run, with
//! which seeds and changes, and which table of the report each belongs to;
//! expanded here into the runs to make, each with the experiment file it
//! trains. Runs that two tables share (the same experiment after the plan's
//! changes, the same seed and actors) are made once.

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The file as written; see `studies/quick.toml` for every key explained.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanFile {
    name: String,
    seeds: Vec<u64>,
    #[serde(default = "default_actors")]
    actors: u32,
    #[serde(default)]
    lockstep: bool,
    #[serde(default = "default_parallel")]
    parallel: u32,
    #[serde(default = "default_retries")]
    retries: u32,
    #[serde(default = "default_stall_minutes")]
    stall_minutes: f64,
    #[serde(default = "default_sims")]
    sims: u32,
    #[serde(default = "default_history_frames")]
    history_frames: u32,
    data: Option<DataFile>,
    agent_counts: Vec<u32>,
    #[serde(default = "default_episodes")]
    episodes: u32,
    table_agents: u32,
    #[serde(default)]
    set: toml::Table,
    #[serde(default)]
    method: Vec<EntryFile>,
    #[serde(default)]
    ablation: Vec<EntryFile>,
    balance_penalty: Option<PenaltyFile>,
}

fn default_actors() -> u32 {
    2
}
fn default_parallel() -> u32 {
    1
}
fn default_retries() -> u32 {
    1
}
fn default_stall_minutes() -> f64 {
    15.0
}
fn default_sims() -> u32 {
    4
}
fn default_history_frames() -> u32 {
    4
}
fn default_episodes() -> u32 {
    10
}
fn default_collapse_accuracy() -> f64 {
    0.98
}
fn default_collapse_iterations() -> u32 {
    50
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DataFile {
    train: Vec<PathBuf>,
    test: PathBuf,
    validation: PathBuf,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryFile {
    label: String,
    experiment: PathBuf,
    #[serde(default)]
    set: toml::Table,
    actors: Option<u32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PenaltyFile {
    experiment: PathBuf,
    values: Vec<f64>,
    seeds: Option<Vec<u64>>,
    #[serde(default)]
    set: toml::Table,
    #[serde(default = "default_collapse_accuracy")]
    collapse_accuracy: f64,
    #[serde(default = "default_collapse_iterations")]
    collapse_iterations: u32,
}

/// The tables of the report a run belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    /// Seed 000's Tables 3–4 and seed 001's Figure 1.
    Method,
    /// Seed 000's Tables 5–6.
    Ablation,
    /// Seed 001's balance penalty: γ against discriminator collapse.
    BalancePenalty,
}

/// One training run of the study.
#[derive(Clone, Debug)]
pub struct Run {
    /// Directory name under `runs/`: label, seed and the digest of what it trains.
    pub id: String,
    /// The row it is in, for each table it is in.
    pub rows: Vec<(Group, String)>,
    pub seed: u64,
    /// γ, for a run of the balance-penalty study.
    pub gamma: Option<f64>,
    /// The experiment file it trains (the plan's changes made).
    pub experiment: String,
    pub actors: u32,
    pub lockstep: bool,
}

/// When a run counts as a collapse of its discriminator: accuracy above
/// `accuracy` for at least `iterations` iterations in a row, with the
/// validation loss higher at the end of that stretch than at its start.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Collapse {
    pub accuracy: f64,
    pub iterations: u32,
}

/// The data sets every run trains, validates and is tested on, where the
/// plan names them (otherwise local mode's generated defaults).
#[derive(Clone, Debug)]
pub struct Data {
    /// The first is also the road of the training-road evaluation.
    pub train: Vec<PathBuf>,
    pub test: PathBuf,
    pub validation: PathBuf,
}

/// A plan, validated and expanded.
pub struct Plan {
    pub name: String,
    pub parallel: u32,
    pub lockstep: bool,
    /// Simulations per actor and history frames, as `cusgail local` takes them.
    pub sims: u32,
    pub history_frames: u32,
    pub data: Option<Data>,
    /// Times a failed run is made again (at the end of the queue) before
    /// the study gives it up.
    pub retries: u32,
    /// A run that writes nothing but logs this long is stopped as failed.
    pub stall: std::time::Duration,
    pub agent_counts: Vec<u32>,
    /// The agent count whose rows the report's tables show.
    pub table_agents: u32,
    /// The rows of each table, in the plan's order.
    pub methods: Vec<String>,
    pub ablations: Vec<String>,
    pub gammas: Vec<f64>,
    pub collapse: Collapse,
    pub runs: Vec<Run>,
}

/// Most seeds, values and rows a plan may list (a study of more runs than
/// this is a typo, not a plan).
const MAX_LIST: usize = 100;

impl Plan {
    /// Reads and expands `path`; experiment paths are relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let file: PlanFile = toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
        let folder = path.parent().unwrap_or(Path::new("."));
        Self::expand(file, folder).with_context(|| format!("{}", path.display()))
    }

    fn expand(file: PlanFile, folder: &Path) -> Result<Self> {
        check_name("name", &file.name)?;
        check_non_empty("seeds", &file.seeds)?;
        check_non_empty("agent_counts", &file.agent_counts)?;
        if file.agent_counts.iter().any(|&a| a == 0 || a > 100) {
            bail!("agent_counts = {:?}: each must be in 1..=100", file.agent_counts);
        }
        if !file.agent_counts.contains(&file.table_agents) {
            bail!("table_agents = {}: not one of agent_counts {:?}", file.table_agents, file.agent_counts);
        }
        if !(1..=64).contains(&file.actors) || !(1..=64).contains(&file.parallel) {
            bail!("actors = {} and parallel = {}: each must be in 1..=64", file.actors, file.parallel);
        }
        if !(1..=1000).contains(&file.episodes) {
            bail!("episodes = {}: must be in 1..=1000", file.episodes);
        }
        if file.retries > 10 || !(1.0..=1440.0).contains(&file.stall_minutes) {
            bail!(
                "retries = {} and stall_minutes = {}: must be in 0..=10 and 1..=1440",
                file.retries,
                file.stall_minutes
            );
        }
        if !(1..=256).contains(&file.sims) || !(1..=64).contains(&file.history_frames) {
            bail!("sims = {} and history_frames = {}: must be in 1..=256 and 1..=64", file.sims, file.history_frames);
        }
        let data = match &file.data {
            None => None,
            Some(data) => {
                check_non_empty("data.train", &data.train)?;
                let resolve = |key: &str, path: &Path| {
                    let path = folder.join(path);
                    if path.is_file() {
                        Ok(path)
                    } else {
                        Err(anyhow::anyhow!("{key} = {}: no such file", path.display()))
                    }
                };
                let train = data.train.iter().map(|p| resolve("data.train", p)).collect::<Result<_>>()?;
                Some(Data {
                    train,
                    test: resolve("data.test", &data.test)?,
                    validation: resolve("data.validation", &data.validation)?,
                })
            }
        };
        if file.method.is_empty() && file.ablation.is_empty() && file.balance_penalty.is_none() {
            bail!("nothing to run: give [[method]], [[ablation]] or [balance_penalty]");
        }
        let mut evaluation = toml::Table::new();
        let counts = file.agent_counts.iter().map(|&a| toml::Value::Integer(a.into())).collect();
        evaluation.insert("agent_counts".into(), toml::Value::Array(counts));
        evaluation.insert("episodes".into(), i64::from(file.episodes).into());
        let common = Changes { set: &file.set, evaluation: &evaluation };
        let mut plan = Plan {
            name: file.name,
            parallel: file.parallel,
            lockstep: file.lockstep,
            sims: file.sims,
            history_frames: file.history_frames,
            data,
            retries: file.retries,
            stall: std::time::Duration::from_secs_f64(file.stall_minutes * 60.0),
            agent_counts: file.agent_counts,
            table_agents: file.table_agents,
            methods: Vec::new(),
            ablations: Vec::new(),
            gammas: Vec::new(),
            collapse: Collapse { accuracy: default_collapse_accuracy(), iterations: default_collapse_iterations() },
            runs: Vec::new(),
        };
        for (group, entries, key) in
            [(Group::Method, &file.method, "method"), (Group::Ablation, &file.ablation, "ablation")]
        {
            check_list(key, entries)?;
            for (k, entry) in entries.iter().enumerate() {
                let at = format!("{key}[{k}]");
                check_name(&format!("{at}.label"), &entry.label)?;
                let labels = if group == Group::Method { &mut plan.methods } else { &mut plan.ablations };
                if labels.contains(&entry.label) {
                    bail!("{at}.label = {:?}: two rows of [[{key}]] have that label", entry.label);
                }
                labels.push(entry.label.clone());
                let base = read_experiment(folder, &entry.experiment).with_context(|| format!("{at}.experiment"))?;
                let actors = entry.actors.unwrap_or(file.actors);
                if !(1..=64).contains(&actors) {
                    bail!("{at}.actors = {actors}: must be in 1..=64");
                }
                for &seed in &file.seeds {
                    let experiment = common.apply(&base, &entry.set).with_context(|| format!("{at}.set"))?;
                    plan.add(group, &entry.label, seed, None, experiment, actors);
                }
            }
        }
        if let Some(penalty) = &file.balance_penalty {
            let at = "balance_penalty";
            check_non_empty(&format!("{at}.values"), &penalty.values)?;
            if let Some(bad) = penalty.values.iter().find(|g| !(0.0..=1000.0).contains(*g)) {
                bail!("{at}.values: {bad} is not a γ in [0, 1000]");
            }
            if !(0.5..=1.0).contains(&penalty.collapse_accuracy) || penalty.collapse_iterations == 0 {
                bail!("{at}: collapse_accuracy must be in [0.5, 1] and collapse_iterations at least 1");
            }
            plan.collapse = Collapse { accuracy: penalty.collapse_accuracy, iterations: penalty.collapse_iterations };
            let seeds = penalty.seeds.as_ref().unwrap_or(&file.seeds);
            check_non_empty(&format!("{at}.seeds"), seeds)?;
            let base = read_experiment(folder, &penalty.experiment).with_context(|| format!("{at}.experiment"))?;
            for &gamma in &penalty.values {
                plan.gammas.push(gamma);
                let mut set = penalty.set.clone();
                set.insert("discriminator.balance_penalty".into(), gamma.into());
                for &seed in seeds {
                    let experiment = common.apply(&base, &set).with_context(|| format!("{at}.set"))?;
                    let label = gamma_label(gamma);
                    plan.add(Group::BalancePenalty, &label, seed, Some(gamma), experiment, file.actors);
                }
            }
        }
        Ok(plan)
    }

    /// Adds a run, or a row to the identical run already planned.
    fn add(&mut self, group: Group, label: &str, seed: u64, gamma: Option<f64>, experiment: toml::Table, actors: u32) {
        let lockstep = self.lockstep;
        // What decides the run's outcome, without the name it is filed under.
        let mut identity = experiment.clone();
        identity.remove("name");
        let digest = Sha256::digest(format!(
            "{identity}\nseed={seed}\nactors={actors}\nlockstep={lockstep}\nsims={}\nhistory_frames={}\ndata={:?}",
            self.sims, self.history_frames, self.data
        ));
        let digest: String = digest[..4].iter().map(|b| format!("{b:02x}")).collect();
        if let Some(run) = self.runs.iter_mut().find(|r| r.id.ends_with(&digest) && r.seed == seed) {
            run.rows.push((group, label.to_string()));
            return;
        }
        let id = format!("{}-seed{seed}-{digest}", slug(label));
        let mut experiment = experiment;
        experiment.insert("name".into(), slug(label).into());
        self.runs.push(Run {
            id,
            rows: vec![(group, label.to_string())],
            seed,
            gamma,
            experiment: toml::to_string(&experiment).expect("a TOML table serialises"),
            actors,
            lockstep,
        });
    }
}

/// The row label of a γ.
pub fn gamma_label(gamma: f64) -> String {
    format!("γ = {gamma}")
}

/// What the plan changes in every experiment: its `set` keys and the evaluation.
struct Changes<'a> {
    set: &'a toml::Table,
    evaluation: &'a toml::Table,
}

impl Changes<'_> {
    /// `base` with the plan's keys set, then the entry's own (which win).
    fn apply(&self, base: &toml::Table, own: &toml::Table) -> Result<toml::Table> {
        let mut experiment = base.clone();
        for (key, value) in self.set.iter().chain(own) {
            set_dotted(&mut experiment, key, value.clone())?;
        }
        for (key, value) in self.evaluation {
            set_dotted(&mut experiment, &format!("evaluation.{key}"), value.clone())?;
        }
        Ok(experiment)
    }
}

/// Sets `key` (dotted: `ppo.epochs`) in `table`, making missing tables; a
/// table value (`[set.ppo]`) is merged key by key, never replacing the
/// experiment's whole table.
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    if let toml::Value::Table(values) = value {
        for (inner, value) in values {
            set_dotted(table, &format!("{key}.{inner}"), value)?;
        }
        return Ok(());
    }
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().expect("split yields one part");
    if last.is_empty() || parts.iter().any(|p| p.is_empty()) {
        bail!("{key:?}: not a dotted key");
    }
    let mut at = table;
    for (depth, part) in parts.iter().enumerate() {
        let entry = at.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = entry.as_table_mut().with_context(|| format!("{key}: {} is not a table", parts[..=depth].join(".")))?;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

fn read_experiment(folder: &Path, path: &Path) -> Result<toml::Table> {
    let path = folder.join(path);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}", path.display()))
}

fn check_list<T>(key: &str, list: &[T]) -> Result<()> {
    if list.len() > MAX_LIST {
        bail!("{key}: {} entries; at most {MAX_LIST}", list.len());
    }
    Ok(())
}

fn check_non_empty<T>(key: &str, list: &[T]) -> Result<()> {
    check_list(key, list)?;
    if list.is_empty() {
        bail!("{key}: must not be empty");
    }
    Ok(())
}

fn check_name(key: &str, name: &str) -> Result<()> {
    if name.trim().is_empty() || name.len() > 64 || name.chars().any(char::is_control) {
        bail!("{key} = {name:?}: must be 1 to 64 printable characters");
    }
    Ok(())
}

/// A label as a file name: lower-case letters, digits and dashes.
pub fn slug(label: &str) -> String {
    let mut slug = String::new();
    for c in label.chars() {
        match c {
            'a'..='z' | '0'..='9' => slug.push(c),
            'A'..='Z' => slug.push(c.to_ascii_lowercase()),
            '+' => slug.push_str("-plus-"),
            'γ' => slug.push_str("gamma"),
            '.' => slug.push('_'),
            _ => slug.push('-'),
        }
    }
    let parts: Vec<&str> = slug.split('-').filter(|p| !p.is_empty()).collect();
    if parts.is_empty() { "run".into() } else { parts.join("-") }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(text: &str) -> Result<Plan> {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("gail.toml"), "name = \"gail\"\nalgorithm = \"gail\"\n[ppo]\nclip = 0.1\n")
            .unwrap();
        std::fs::write(dir.path().join("bc.toml"), "name = \"bc\"\nalgorithm = \"bc\"\n").unwrap();
        let path = dir.path().join("plan.toml");
        std::fs::write(&path, text).unwrap();
        Plan::load(&path)
    }

    const BASE: &str = "name = \"t\"\nseeds = [1, 2]\nagent_counts = [1, 5]\ntable_agents = 5\n\
        [set]\niterations = 20\n[set.ppo]\nepochs = 2\n";

    #[test]
    fn runs_shared_by_two_tables_are_made_once_and_the_plans_keys_reach_the_experiment() {
        let text = format!(
            "{BASE}[[method]]\nlabel = \"BC\"\nexperiment = \"bc.toml\"\nactors = 1\n\
             [[method]]\nlabel = \"GAIL\"\nexperiment = \"gail.toml\"\n\
             [[ablation]]\nlabel = \"GAIL\"\nexperiment = \"gail.toml\"\n\
             [[ablation]]\nlabel = \"+DC\"\nexperiment = \"gail.toml\"\nset = {{ \"ppo.epochs\" = 3 }}\n\
             [balance_penalty]\nexperiment = \"gail.toml\"\nvalues = [0.0, 1.5]\nseeds = [1, 2, 3]\n"
        );
        let plan = plan(&text).unwrap();
        // BC, GAIL (both tables), +DC: 3 × 2 seeds; γ: 2 × 3 seeds.
        assert_eq!(plan.runs.len(), 6 + 6, "{:?}", plan.runs.iter().map(|r| &r.id).collect::<Vec<_>>());
        let gail = plan.runs.iter().find(|r| r.id.starts_with("gail-seed1-")).unwrap();
        assert_eq!(gail.rows, [(Group::Method, "GAIL".into()), (Group::Ablation, "GAIL".into())]);
        let experiment: toml::Table = gail.experiment.parse().unwrap();
        assert_eq!(experiment["iterations"].as_integer(), Some(20));
        assert_eq!(experiment["ppo"]["epochs"].as_integer(), Some(2));
        assert_eq!(experiment["ppo"]["clip"].as_float(), Some(0.1), "[set.ppo] merges into [ppo]");
        assert_eq!(experiment["evaluation"]["agent_counts"].as_array().unwrap().len(), 2);
        let dc: toml::Table =
            plan.runs.iter().find(|r| r.id.starts_with("plus-dc-seed2")).unwrap().experiment.parse().unwrap();
        assert_eq!(dc["ppo"]["epochs"].as_integer(), Some(3), "an entry's own keys win");
        let penalty = plan.runs.iter().filter(|r| r.gamma == Some(0.0)).count();
        assert_eq!(penalty, 3);
        let g: toml::Table = plan.runs.iter().find(|r| r.gamma == Some(1.5)).unwrap().experiment.parse().unwrap();
        assert_eq!(g["discriminator"]["balance_penalty"].as_float(), Some(1.5));
        assert_eq!(plan.runs.iter().find(|r| r.id.starts_with("bc-")).unwrap().actors, 1);
        // The same plan gives the same ids (a restarted study finds its runs).
        let again = super::tests::plan(&text).unwrap();
        assert_eq!(
            again.runs.iter().map(|r| &r.id).collect::<Vec<_>>(),
            plan.runs.iter().map(|r| &r.id).collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_bad_plan_is_refused_naming_the_key() {
        let cases = [
            (BASE.to_string(), "nothing to run"),
            (
                BASE.replace("table_agents = 5", "table_agents = 7")
                    + "[[method]]\nlabel = \"a\"\nexperiment = \"gail.toml\"\n",
                "table_agents = 7",
            ),
            (format!("{BASE}[[method]]\nlabel = \"a\"\nexperiment = \"none.toml\"\n"), "method[0].experiment"),
            (
                format!(
                    "{BASE}[[method]]\nlabel = \"a\"\nexperiment = \"gail.toml\"\n[[method]]\nlabel = \"a\"\nexperiment = \"bc.toml\"\n"
                ),
                "method[1].label",
            ),
            (
                format!(
                    "{BASE}[[method]]\nlabel = \"a\"\nexperiment = \"gail.toml\"\nset = {{ \"iterations.x\" = 1 }}\n"
                ),
                "iterations is not a table",
            ),
            (
                format!("{BASE}[balance_penalty]\nexperiment = \"gail.toml\"\nvalues = [-1.0]\n"),
                "balance_penalty.values",
            ),
            (format!("colour = 1\n{BASE}"), "colour"),
            (
                BASE.replace("seeds = [1, 2]", "seeds = []")
                    + "[[method]]\nlabel = \"a\"\nexperiment = \"gail.toml\"\n",
                "seeds: must not be empty",
            ),
        ];
        for (text, expected) in cases {
            let error = format!("{:#}", plan(&text).err().unwrap_or_else(|| panic!("accepted: {text}")));
            assert!(error.contains(expected) && error.contains("plan.toml"), "{expected:?} not in {error:?}");
        }
    }

    #[test]
    fn slugs_are_file_names() {
        assert_eq!(slug("+DC+CIL"), "plus-dc-plus-cil");
        assert_eq!(slug("γ = 1.5"), "gamma-1_5");
        assert_eq!(slug("PS-GAIL"), "ps-gail");
        assert_eq!(slug("!!"), "run");
    }
}
