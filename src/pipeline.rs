//! `md4all pipeline FILE`: the whole md4all pipeline from one TOML file — data (the synthetic
//! world, or real manifests), ForkGAN translators per domain and the translated training set,
//! the depth runs (baseline, md4all-AD, md4all-DD, supervised …), evaluation per condition, the
//! comparison tables and the picture. `pipelines/demo.toml` is `make demo`; the file format is
//! `pipelines/README.md`.
//!
//! The file is first turned into a plan ([`plan`]): one [`Stage`] per run of a tool
//! (`md4all-data`, `forkgan`, `md4all-depth`), its command line built from the tool's own clap
//! argument struct (`md4all_runtime::argv`) and read back through the tool's parser, so a flag
//! the file's `args` misspell, or one a tool renamed, stops the pipeline before anything runs.
//! `--dry-run` prints the plan. Each stage's line is printed before it runs, so every stage can
//! be repeated by hand. Every stage skips finished work: a run folder is resumed (a finished run
//! returns at once), translations already written are kept, an evaluation newer than its run's
//! checkpoints is reused. A second run of a finished pipeline takes seconds; a killed one resumes
//! where it stopped.
use anyhow::{bail, Context};
use clap::Parser;
use md4all_dataset::Condition;
use md4all_depth::config::Method;
use md4all_depth::eval::GroundTruth;
use md4all_depth::metrics::{Cap, EvalMode};
use md4all_runtime::argv;
use md4all_runtime::cli::Size;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// A pipeline file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pipeline {
    /// Everything the pipeline writes goes below this folder (relative to the working directory).
    pub out: PathBuf,
    /// The synthetic world, rendered into `<out>/world` (the default data).
    #[serde(default)]
    pub world: Option<World>,
    /// Real manifests instead of the world (`md4all-data manifest …` writes them, by hand or in
    /// the file's `[[manifest]]` stages).
    #[serde(default)]
    pub data: Option<Data>,
    /// `md4all-data manifest` runs, first of all (each skipped once it has written its manifests
    /// with the same command line).
    #[serde(default)]
    pub manifest: Vec<ManifestStage>,
    #[serde(default)]
    pub forkgan: Option<Forkgan>,
    /// The depth runs, in order (a DD run's teacher must come before it).
    #[serde(default)]
    pub depth: Vec<DepthRun>,
    /// Training seeds: every depth run is trained once per seed (`--seed`, folder
    /// `depth-<name>-seed-<s>`; a DD run learns from its teacher of the same seed), and each
    /// table cell is the mean ± sd over the seeds. Empty: one run each, with the preset's seed.
    #[serde(default)]
    pub seeds: Vec<u64>,
    #[serde(default)]
    pub report: Report,
    /// The file's inputs by name (`nuscenes = "${MD4ALL_NUSCENES}"`), after expansion; every other
    /// string of the file may use them as `${nuscenes}`. Each must exist before anything runs.
    #[serde(default)]
    pub paths: BTreeMap<String, PathBuf>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct World {
    /// tiny, demo, small or bench (`data_manifests/synth-*.toml`), or `config` for a world file.
    #[serde(default = "tiny")]
    pub preset: String,
    #[serde(default)]
    pub config: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
}

fn tiny() -> String {
    "tiny".into()
}

/// One `md4all-data manifest KIND` run: its flags by their long names, as TOML values
/// (`root = "/data/nuscenes"`, `keep_static = true`, `conditions = ["night"]`).
#[derive(Debug, Clone, Deserialize)]
pub struct ManifestStage {
    /// The stage's name (its log is `logs/manifest-<name>.json`).
    pub name: String,
    /// nuscenes, robotcar, bdd100k, folder or merge.
    pub kind: ManifestKind,
    /// Every other key: a flag of `md4all-data manifest KIND`.
    #[serde(flatten)]
    pub flags: toml::Table,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ManifestKind {
    Nuscenes,
    Robotcar,
    Bdd100k,
    Folder,
    Merge,
}

impl ManifestKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Nuscenes => "nuscenes",
            Self::Robotcar => "robotcar",
            Self::Bdd100k => "bdd100k",
            Self::Folder => "folder",
            Self::Merge => "merge",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Data {
    /// The easy (day-clear) training manifest, with prev/next frames.
    pub train: PathBuf,
    /// Every condition with its own ground truth (supervised runs with `data = "all"`).
    #[serde(default)]
    pub all: Option<PathBuf>,
    /// The evaluation manifest (with depth ground truth).
    pub test: PathBuf,
    /// ForkGAN's target-domain images per domain (e.g. BDD100K night), and its day images
    /// (default: `train`).
    #[serde(default)]
    pub gan: BTreeMap<Condition, PathBuf>,
    #[serde(default)]
    pub gan_day: Option<PathBuf>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Forkgan {
    /// Target domains (night, day-rain, …); one translator each.
    pub domains: Vec<Condition>,
    #[serde(default = "demo")]
    pub preset: String,
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub size: Option<Size>,
    /// Extra arguments of `forkgan train`.
    #[serde(default)]
    pub args: Vec<String>,
    /// Per domain, a first run on other images that the domain's translator is then fine-tuned
    /// from (`--init-from`); md4all's nuScenes day→night was pre-trained on BDD100K.
    #[serde(default)]
    pub pretrain: BTreeMap<Condition, Pretrain>,
}

/// A translator's pre-training run (`<out>/runs/forkgan-<domain>-pretrain`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pretrain {
    /// Its day images and its target-domain images (manifests or folders).
    pub day: PathBuf,
    pub target: PathBuf,
    /// Default: `[forkgan]`'s `steps`.
    #[serde(default)]
    pub steps: Option<u64>,
    /// Extra arguments of its `forkgan train`, after `[forkgan]`'s.
    #[serde(default)]
    pub args: Vec<String>,
}

fn demo() -> String {
    "demo".into()
}

/// Where a depth run's translations come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Translations {
    /// `forkgan`: the pipeline's own translated training set, every domain of `[forkgan]`.
    Forkgan,
    /// `oracle`: the synthetic world's rendered twins of each training frame.
    Oracle,
    /// Any other string: a `forkgan translate` output (folder or .jsonl), or `COND=FOLDER`.
    Path(String),
}

impl<'de> Deserialize<'de> for Translations {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(match String::deserialize(d)?.as_str() {
            "forkgan" => Self::Forkgan,
            "oracle" => Self::Oracle,
            other => Self::Path(other.to_string()),
        })
    }
}

/// A depth run's training manifest.
#[derive(Debug, Clone, PartialEq)]
pub enum TrainData {
    /// `train`: the easy training manifest (the default).
    Train,
    /// `all`: every condition with its own ground truth.
    All,
    /// Any other string: a manifest.
    Manifest(PathBuf),
}

impl<'de> Deserialize<'de> for TrainData {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(match String::deserialize(d)?.as_str() {
            "train" => Self::Train,
            "all" => Self::All,
            other => Self::Manifest(other.into()),
        })
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthRun {
    /// The row name in the tables (and the run folder `<out>/runs/depth-<name>`).
    pub name: String,
    /// baseline, ad, dd or supervised.
    pub method: Method,
    #[serde(default = "demo")]
    pub preset: String,
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub epochs: Option<u64>,
    #[serde(default)]
    pub size: Option<Size>,
    #[serde(default)]
    pub translations: Option<Translations>,
    /// The name of an earlier run (md4all-DD's teacher).
    #[serde(default)]
    pub teacher: Option<String>,
    #[serde(default)]
    pub data: Option<TrainData>,
    /// Extra arguments of `md4all-depth train` (e.g. ["--mix", "0.5", "--conditions", "day-clear"]).
    #[serde(default)]
    pub args: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    /// Eval modes of the printed tables: raw, pp, gt (median-scaled), pp_gt.
    #[serde(default = "modes")]
    pub modes: Vec<EvalMode>,
    #[serde(default)]
    pub cap: Cap,
    /// The tables' columns (default: every condition): nuScenes' day-clear, night, day-rain, …
    #[serde(default)]
    pub conditions: Vec<Condition>,
    /// A first column of all test images (md4all's "all").
    #[serde(default)]
    pub all: bool,
    /// Ground truths to evaluate against, each with its own tables: lidar (the samples' sparse
    /// depth, as a real dataset gives it) and/or dense (the synthetic world's exact depth).
    #[serde(default = "lidar")]
    pub ground_truth: Vec<GroundTruth>,
    /// The runs whose depth the picture shows, in column order (default: the first and the last).
    #[serde(default)]
    pub picture: Vec<String>,
    /// Whether the picture median-scales each prediction to the ground truth before colouring it
    /// (default: yes; short self-supervised runs get the structure right before the metric
    /// scale, and a raw picture of them is one saturated colour).
    #[serde(default = "yes")]
    pub picture_median_scaled: bool,
}

fn yes() -> bool {
    true
}

fn modes() -> Vec<EvalMode> {
    vec![EvalMode::Raw, EvalMode::Gt]
}
fn lidar() -> Vec<GroundTruth> {
    vec![GroundTruth::Lidar]
}

impl Default for Report {
    fn default() -> Self {
        Self {
            modes: modes(),
            cap: Cap::default(),
            conditions: Vec::new(),
            all: false,
            ground_truth: lidar(),
            picture: Vec::new(),
            picture_median_scaled: true,
        }
    }
}

/// Expands `${NAME}` and `${NAME:-default}` in `s` with `lookup(NAME)`; an unset name without a
/// default is an error naming it.
fn expand(s: &str, lookup: &dyn Fn(&str) -> Option<String>) -> anyhow::Result<String> {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        out.push_str(&rest[..i]);
        let end = rest[i..].find('}').with_context(|| format!("'{s}': a `${{` without its `}}`"))? + i;
        let inner = &rest[i + 2..end];
        let (name, default) = match inner.split_once(":-") {
            Some((n, d)) => (n, Some(d)),
            None => (inner, None),
        };
        match (lookup(name), default) {
            (Some(v), _) => out.push_str(&v),
            (None, Some(d)) => out.push_str(d),
            (None, None) => bail!("'{s}': `{name}` is not set"),
        }
        rest = &rest[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Replaces `${name}` in every string of `value` by the file's `[paths]` entry `name`.
fn substitute(value: &mut toml::Value, paths: &BTreeMap<String, String>, at: &str) -> anyhow::Result<()> {
    match value {
        toml::Value::String(s) => {
            *s = expand(s, &|n| paths.get(n).cloned()).with_context(|| {
                format!(
                    "{at}: use a name of [paths] ({})",
                    paths.keys().cloned().collect::<Vec<_>>().join(", ")
                )
            })?
        }
        toml::Value::Array(items) => {
            for v in items {
                substitute(v, paths, at)?;
            }
        }
        toml::Value::Table(t) => {
            for (k, v) in t.iter_mut() {
                substitute(v, paths, &format!("{at}.{k}"))?;
            }
        }
        _ => {}
    }
    Ok(())
}

/// Lays `over` onto `base`: tables merge key by key; lists of tables whose entries all have a
/// `name` (`[[depth]]`, `[[manifest]]`) merge entry by entry, an entry of a new name appended;
/// every other value is replaced.
fn overlay(base: &mut toml::Table, over: toml::Table) {
    fn named(items: &[toml::Value]) -> bool {
        items.iter().all(|v| v.get("name").and_then(toml::Value::as_str).is_some())
    }
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => overlay(b, o),
            (Some(toml::Value::Array(b)), toml::Value::Array(o)) if named(b) && named(&o) => {
                for entry in o {
                    let name = entry.get("name").cloned();
                    match (b.iter_mut().find(|v| v.get("name") == name.as_ref()), entry) {
                        (Some(toml::Value::Table(t)), toml::Value::Table(e)) => overlay(t, e),
                        (_, e) => b.push(e),
                    }
                }
            }
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

fn read_table(path: &Path) -> anyhow::Result<toml::Table> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}", path.display()))
}

impl Pipeline {
    /// Reads a pipeline file with override files laid onto it in order ([`overlay`]): e.g. a
    /// recipe run on small fixtures with tiny presets, without a copy of the recipe.
    pub fn read_with(path: &Path, overrides: &[PathBuf]) -> anyhow::Result<Self> {
        let mut doc = read_table(path)?;
        for o in overrides {
            overlay(&mut doc, read_table(o)?);
        }
        let at = std::iter::once(path)
            .chain(overrides.iter().map(PathBuf::as_path))
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" + ");
        let p = Self::from_table(doc, &|n| std::env::var(n).ok()).context(at.clone())?;
        p.validate().context(at)?;
        Ok(p)
    }

    /// Parses a pipeline file: `[paths]` expanded from the environment (`env`), then its names
    /// substituted into every other string.
    #[cfg(test)]
    pub fn parse(text: &str, env: &dyn Fn(&str) -> Option<String>) -> anyhow::Result<Self> {
        Self::from_table(toml::from_str(text)?, env)
    }

    /// [`Pipeline::parse`] of a parsed file. Besides the `[paths]` names, `${out}` stands for
    /// the pipeline's output folder.
    fn from_table(mut doc: toml::Table, env: &dyn Fn(&str) -> Option<String>) -> anyhow::Result<Self> {
        let mut paths = BTreeMap::new();
        if let Some(table) = doc.remove("paths") {
            let toml::Value::Table(table) = table else {
                bail!("[paths] must be a table of names and paths")
            };
            let mut unset = Vec::new();
            for (name, v) in table {
                let toml::Value::String(s) = v else { bail!("[paths] {name}: a path is a string") };
                match expand(&s, env) {
                    Ok(value) => drop(paths.insert(name, value)),
                    Err(e) => unset.push(format!("[paths] {name}: {e}")),
                }
            }
            if !unset.is_empty() {
                bail!("{}; set the environment variables", unset.join("; "));
            }
        }
        if paths.contains_key("out") {
            bail!("[paths] out: `${{out}}` is the pipeline's output folder; give the input another name");
        }
        let mut names = paths.clone();
        if let Some(out) = doc.get_mut("out") {
            // The output folder may come from the environment too (`${MD4ALL_OUT:-runs/x}`).
            let lookup = |n: &str| paths.get(n).cloned().or_else(|| env(n));
            if let toml::Value::String(o) = out {
                *o = expand(o, &lookup).context("out: set the environment variable")?;
            }
            if let toml::Value::String(o) = out {
                names.insert("out".into(), o.clone());
            }
        }
        for (k, v) in doc.iter_mut().filter(|(k, _)| k.as_str() != "out") {
            substitute(v, &names, k)?;
        }
        doc.insert("paths".into(), toml::Value::try_from(&paths)?);
        Ok(doc.try_into()?)
    }

    /// Refuses a file whose `[paths]` inputs do not exist, naming every missing one.
    pub fn check_inputs(&self) -> anyhow::Result<()> {
        let missing: Vec<String> = self
            .paths
            .iter()
            .filter(|(_, p)| !p.exists())
            .map(|(name, p)| format!("[paths] {name}: {} does not exist", p.display()))
            .collect();
        if !missing.is_empty() {
            bail!("{}", missing.join("; "));
        }
        Ok(())
    }

    /// Checks the file before anything runs: one data source, teachers that come earlier,
    /// translations that exist.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.world.is_some() == self.data.is_some() {
            bail!("give exactly one of [world] (the synthetic world) and [data] (real manifests)");
        }
        let mut names: Vec<&str> = Vec::new();
        for m in &self.manifest {
            if names.iter().any(|n| slug(n) == slug(&m.name)) {
                bail!("[[manifest]] '{}': another manifest stage has that name", m.name);
            }
            names.push(&m.name);
        }
        if let Some(f) = &self.forkgan {
            if let Some(d) = f.pretrain.keys().find(|d| !f.domains.contains(d)) {
                bail!("[forkgan] pretrain.{d}: '{d}' is not one of the domains");
            }
        }
        let mut seeds = self.seeds.clone();
        seeds.sort_unstable();
        seeds.dedup();
        if seeds.len() != self.seeds.len() {
            bail!("seeds = {:?}: a seed is given twice", self.seeds);
        }
        let mut seen = Vec::new();
        for r in &self.depth {
            if !self.seeds.is_empty() && r.args.iter().any(|a| a == "--seed" || a.starts_with("--seed=")) {
                bail!("depth run '{}': --seed in its args, but the file's `seeds` sets the seeds", r.name);
            }
            if seen.contains(&r.name.as_str()) {
                bail!("depth run '{}' is named twice", r.name);
            }
            if let Some(other) = seen.iter().find(|n| slug(n) == slug(&r.name)) {
                bail!(
                    "depth runs '{other}' and '{}' would share the folder depth-{}: rename one",
                    r.name,
                    slug(&r.name)
                );
            }
            if let Some(t) = &r.teacher {
                if !seen.contains(&t.as_str()) {
                    bail!("depth run '{}': its teacher '{t}' must be an earlier run", r.name);
                }
            }
            if r.translations == Some(Translations::Forkgan) && self.forkgan.is_none() {
                bail!("depth run '{}' uses ForkGAN translations but the file has no [forkgan]", r.name);
            }
            if r.translations == Some(Translations::Oracle) && self.world.is_none() {
                bail!("depth run '{}': oracle translations exist only in the synthetic world", r.name);
            }
            seen.push(&r.name);
        }
        if self.report.ground_truth.contains(&GroundTruth::Dense) && self.world.is_none() {
            bail!("[report] ground_truth: dense depth exists only in the synthetic world");
        }
        for p in &self.report.picture {
            if !seen.contains(&p.as_str()) {
                bail!("[report] picture: no depth run is named '{p}'");
            }
        }
        Ok(())
    }

    fn world_dir(&self) -> PathBuf {
        self.out.join("world")
    }
    fn train(&self) -> PathBuf {
        match &self.data {
            Some(d) => d.train.clone(),
            None => self.world_dir().join("train.jsonl"),
        }
    }
    fn test(&self) -> PathBuf {
        match &self.data {
            Some(d) => d.test.clone(),
            None => self.world_dir().join("test.jsonl"),
        }
    }
    fn forkgan_dir(&self, d: Condition) -> PathBuf {
        self.out.join("runs").join(format!("forkgan-{d}"))
    }
    fn translated_dir(&self, d: Condition) -> PathBuf {
        self.out.join("translated").join(d.name())
    }
    /// The training seeds of every depth run: `None` (the preset's) when the file gives none.
    fn run_seeds(&self) -> Vec<Option<u64>> {
        if self.seeds.is_empty() {
            vec![None]
        } else {
            self.seeds.iter().copied().map(Some).collect()
        }
    }
    /// The folder of run `name` trained with `seed`.
    fn run_dir(&self, name: &str, seed: Option<u64>) -> PathBuf {
        self.out.join("runs").join(format!("depth-{}", seeded(name, seed)))
    }
    fn eval_stem(&self, name: &str, seed: Option<u64>, ground_truth: GroundTruth) -> PathBuf {
        self.out.join("eval").join(format!("{}-{}", seeded(name, seed), ground_truth.name()))
    }
    fn picture_runs(&self) -> Vec<&DepthRun> {
        if self.report.picture.is_empty() {
            let mut v = vec![&self.depth[0]];
            if self.depth.len() > 1 {
                v.push(self.depth.last().expect("a run"));
            }
            v
        } else {
            self.report.picture.iter().filter_map(|n| self.depth.iter().find(|r| &r.name == n)).collect()
        }
    }
}

/// The slug of run `name` trained with `seed` (`baseline-seed-1`; just the name's without one).
fn seeded(name: &str, seed: Option<u64>) -> String {
    match seed {
        Some(s) => format!("{}-seed-{s}", slug(name)),
        None => slug(name),
    }
}

/// A run's folder name: lower-case letters and digits, every other run of characters one '-'.
fn slug(name: &str) -> String {
    name.to_ascii_lowercase()
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// One of the toolkit's binaries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tool {
    Data,
    Forkgan,
    Depth,
}

impl Tool {
    pub fn binary(self) -> &'static str {
        match self {
            Tool::Data => "md4all-data",
            Tool::Forkgan => "forkgan",
            Tool::Depth => "md4all-depth",
        }
    }

    /// Reads `argv` (subcommand first) through the tool's own parser; returns the subcommand's
    /// arguments as their serde form (what the planner's struct serializes to).
    pub fn parse(self, argv: &[String]) -> anyhow::Result<serde_json::Value> {
        let line = std::iter::once(self.binary().to_string()).chain(argv.iter().cloned());
        let err = |e: clap::Error| anyhow::anyhow!("{}", e.render().to_string().trim_end());
        let value = match self {
            Tool::Data => {
                use md4all_dataset::cli::{Cli, Command, ManifestCommand as M};
                match Cli::try_parse_from(line).map_err(err)?.command {
                    Command::Synth(a) => serde_json::to_value(a),
                    Command::Check(a) => serde_json::to_value(a),
                    Command::Manifest(M::Nuscenes(a)) => serde_json::to_value(a),
                    Command::Manifest(M::Robotcar(a)) => serde_json::to_value(a),
                    Command::Manifest(M::Bdd100k(a)) => serde_json::to_value(a),
                    Command::Manifest(M::Folder(a)) => serde_json::to_value(a),
                    Command::Manifest(M::Merge(a)) => serde_json::to_value(a),
                    other => bail!("the pipeline runs no `md4all-data {other:?}`"),
                }
            }
            Tool::Forkgan => {
                use md4all_forkgan::cli::{Cli, Command};
                match Cli::try_parse_from(line).map_err(err)?.command {
                    Command::Train(a) => serde_json::to_value(a),
                    Command::Translate(a) => serde_json::to_value(a),
                    Command::Eval(a) => serde_json::to_value(a),
                    other => bail!("the pipeline runs no `forkgan {other:?}`"),
                }
            }
            Tool::Depth => {
                use md4all_depth::cli::{Cli, Command};
                match Cli::try_parse_from(line).map_err(err)?.command {
                    Command::Train(a) => serde_json::to_value(a),
                    Command::Eval(a) => serde_json::to_value(a),
                    Command::Table(a) => serde_json::to_value(a),
                    Command::Picture(a) => serde_json::to_value(a),
                    other => bail!("the pipeline runs no `md4all-depth {other:?}`"),
                }
            }
        };
        Ok(value?)
    }
}

/// What is done with a stage's output once it ran (or was found current).
#[derive(Debug, Clone, PartialEq)]
pub enum Then {
    Nothing,
    /// Print this file (`forkgan eval`'s report).
    Show(PathBuf),
    /// Append this table file to the results under a heading.
    Table {
        file: PathBuf,
        heading: String,
    },
    /// Append a line to the results.
    Note(String),
}

/// One run of a tool.
#[derive(Debug, Clone)]
pub struct Stage {
    pub tool: Tool,
    /// Subcommand first, then the flags.
    pub argv: Vec<String>,
    /// The tool's stdout goes here.
    pub log: PathBuf,
    /// The arguments the planner meant, in their serde form, before the file's extra `args`.
    pub planned: serde_json::Value,
    /// The file's extra `args` appended to this stage.
    pub extra: usize,
    /// Skip the stage when this report is newer than every checkpoint of this run.
    pub current_if: Option<(PathBuf, PathBuf)>,
    /// Skip the stage once it has finished with the same command line ([`Stage::finished`]).
    pub once: bool,
    pub then: Then,
}

impl Stage {
    fn new<A: clap::Args + Serialize>(
        tool: Tool,
        subcommand: &str,
        args: &A,
        extra: &[String],
        log: PathBuf,
    ) -> anyhow::Result<Self> {
        let mut argv: Vec<String> = subcommand.split(' ').map(String::from).collect();
        argv.extend(argv::to_argv(args)?);
        argv.extend(extra.iter().cloned());
        let stage = Stage {
            tool,
            argv,
            log,
            planned: serde_json::to_value(args)?,
            extra: extra.len(),
            current_if: None,
            once: false,
            then: Then::Nothing,
        };
        stage.round_trip().with_context(|| format!("`{}`", stage.command_line()))?;
        Ok(stage)
    }

    /// Reads the stage's line back through its tool's parser: it must parse, and without extra
    /// `args` from the file it must give back exactly the arguments the planner meant.
    pub fn round_trip(&self) -> anyhow::Result<()> {
        let parsed = self.tool.parse(&self.argv)?;
        if self.extra == 0 && parsed != self.planned {
            bail!("the line reads back as {parsed}, not as the planned {}", self.planned);
        }
        Ok(())
    }

    fn current_if(mut self, report: PathBuf, run: PathBuf) -> Self {
        self.current_if = Some((report, run));
        self
    }

    fn then(mut self, then: Then) -> Self {
        self.then = then;
        self
    }

    fn once(mut self) -> Self {
        self.once = true;
        self
    }

    /// Where a stage run [`once`](Stage::once) records its command line when it succeeded.
    fn stamp(&self) -> PathBuf {
        let mut s = self.log.clone().into_os_string();
        s.push(".done");
        PathBuf::from(s)
    }

    /// Whether the stage has finished with this command line, and every manifest its report
    /// (the tool's JSON on stdout, kept in the log) names still exists.
    pub fn finished(&self) -> bool {
        let same = std::fs::read_to_string(self.stamp()).is_ok_and(|l| l.trim_end() == self.command_line());
        let report: Option<serde_json::Value> =
            std::fs::read(&self.log).ok().and_then(|b| serde_json::from_slice(&b).ok());
        let Some(report) = report.filter(|_| same) else { return false };
        let single = report.get("manifest").and_then(|v| v.as_str());
        let listed = report.get("manifests").and_then(|v| v.as_array()).into_iter().flatten();
        single.into_iter().chain(listed.filter_map(|v| v.as_str())).all(|m| Path::new(m).is_file())
    }

    /// The stage as a shell line.
    pub fn command_line(&self) -> String {
        std::iter::once(self.tool.binary().to_string())
            .chain(self.argv.iter().map(|a| shell_word(a)))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

fn shell_word(a: &str) -> String {
    if a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=,:".contains(c)) {
        a.to_string()
    } else {
        format!("'{}'", a.replace('\'', "'\\''"))
    }
}

/// Every stage of `p`, in order, each checked by its tool's parser, after its inputs are found.
pub fn plan(p: &Pipeline) -> anyhow::Result<Vec<Stage>> {
    p.check_inputs()?;
    let mut stages = Vec::new();
    for m in &p.manifest {
        stages.push(plan_manifest(p, m).with_context(|| format!("[[manifest]] '{}'", m.name))?);
    }
    stages.extend(plan_data(p)?);
    stages.extend(plan_forkgan(p)?);
    for r in &p.depth {
        for seed in p.run_seeds() {
            stages.extend(plan_depth_run(p, r, seed).with_context(|| format!("depth run '{}'", r.name))?);
        }
    }
    stages.extend(plan_report(p)?);
    Ok(stages)
}

/// One `md4all-data manifest` run, its flags read through the tool's own argument struct.
fn plan_manifest(p: &Pipeline, m: &ManifestStage) -> anyhow::Result<Stage> {
    use md4all_dataset::cli::{Bdd100kArgs, FolderArgs, MergeArgs, NuscenesArgs, RobotcarArgs};
    let flags = serde_json::to_value(&m.flags)?;
    let flags = flags.as_object().context("the flags must be a table")?;
    let log = p.out.join("logs").join(format!("manifest-{}.json", slug(&m.name)));
    let sub = format!("manifest {}", m.kind.name());
    fn args<A: clap::Args + clap::FromArgMatches>(
        flags: &serde_json::Map<String, serde_json::Value>,
        sub: &str,
    ) -> anyhow::Result<A> {
        argv::parse(&argv::table_argv::<A>(flags)?).with_context(|| format!("md4all-data {sub}"))
    }
    let stage = match m.kind {
        ManifestKind::Nuscenes => Stage::new(Tool::Data, &sub, &args::<NuscenesArgs>(flags, &sub)?, &[], log),
        ManifestKind::Robotcar => Stage::new(Tool::Data, &sub, &args::<RobotcarArgs>(flags, &sub)?, &[], log),
        ManifestKind::Bdd100k => Stage::new(Tool::Data, &sub, &args::<Bdd100kArgs>(flags, &sub)?, &[], log),
        ManifestKind::Folder => Stage::new(Tool::Data, &sub, &args::<FolderArgs>(flags, &sub)?, &[], log),
        ManifestKind::Merge => Stage::new(Tool::Data, &sub, &args::<MergeArgs>(flags, &sub)?, &[], log),
    };
    Ok(stage?.once())
}

/// The world rendered (when the file has one), then the training and test manifests checked.
fn plan_data(p: &Pipeline) -> anyhow::Result<Vec<Stage>> {
    use md4all_dataset::cli::{CheckArgs, SynthArgs};
    let logs = p.out.join("logs");
    let mut stages = Vec::new();
    if let Some(w) = &p.world {
        let mut a: SynthArgs = argv::parse(&[])?;
        match &w.config {
            Some(c) => a.config = Some(c.clone()),
            None => a.preset = Some(w.preset.clone()),
        }
        (a.seed, a.out, a.preview) = (w.seed, p.world_dir(), true);
        stages.push(Stage::new(Tool::Data, "synth", &a, &[], logs.join("synth.json"))?);
    }
    for m in [p.train(), p.test()] {
        let log = logs.join(format!("check-{}.txt", slug(&m.display().to_string())));
        stages.push(Stage::new(Tool::Data, "check", &CheckArgs { manifest: m, json: false }, &[], log)?);
    }
    Ok(stages)
}

/// Per domain: the translator trained (or resumed), after its pre-training run when it has one,
/// the training set translated, and on the synthetic world the translations scored against the
/// oracle.
fn plan_forkgan(p: &Pipeline) -> anyhow::Result<Vec<Stage>> {
    use md4all_forkgan::cli::{EvalArgs, TranslateArgs};
    let Some(f) = &p.forkgan else { return Ok(Vec::new()) };
    let logs = p.out.join("logs");
    let mut stages = Vec::new();
    for &d in &f.domains {
        let run_dir = p.forkgan_dir(d);
        let mut init_from = None;
        if let Some(pt) = f.pretrain.get(&d) {
            let dir = run_dir.with_file_name(format!("forkgan-{d}-pretrain"));
            let extra: Vec<String> = f.args.iter().chain(&pt.args).cloned().collect();
            let data = (pt.day.clone(), pt.target.clone());
            let run =
                GanRun { domain: d, dir: dir.clone(), data, steps: pt.steps.or(f.steps), init_from: None };
            let log = logs.join(format!("forkgan-{d}-pretrain.json"));
            stages.push(forkgan_train(f, &run, &extra, log).context("[forkgan] pretrain")?);
            init_from = Some(dir);
        }
        let data = match &p.data {
            Some(data) => (
                data.gan_day.clone().unwrap_or_else(|| data.train.clone()),
                data.gan.get(&d).cloned().with_context(|| format!("[data] gan has no '{d}' manifest"))?,
            ),
            None => (p.train(), p.world_dir().join(format!("gan-{d}.jsonl"))),
        };
        let run = GanRun { domain: d, dir: run_dir.clone(), data, steps: f.steps, init_from };
        let log = logs.join(format!("forkgan-{d}.json"));
        stages.push(forkgan_train(f, &run, &f.args, log).context("[forkgan]")?);
        let mut t = TranslateArgs::new(p.train(), p.translated_dir(d));
        (t.translator.domain, t.translator.run) = (d, Some(run_dir.clone()));
        stages.push(Stage::new(
            Tool::Forkgan,
            "translate",
            &t,
            &[],
            logs.join(format!("translate-{d}.json")),
        )?);
        if p.world.is_some() {
            // `forkgan eval` writes its report into the run; one newer than the translator's
            // newest checkpoint is current and is shown again instead of recomputed.
            let mut e: EvalArgs = argv::parse(&[])?;
            (e.translator.domain, e.translator.run, e.world) = (d, Some(run_dir.clone()), p.world_dir());
            let report = run_dir.join("eval").join(format!("translation-{d}.md"));
            let eval =
                Stage::new(Tool::Forkgan, "eval", &e, &[], logs.join(format!("forkgan-eval-{d}.txt")))?
                    .current_if(report.clone(), run_dir)
                    .then(Then::Show(report));
            stages.push(eval);
        }
    }
    Ok(stages)
}

/// One `forkgan train` run of a pipeline: its domain, folder, (day, target) images, steps and
/// the run it starts from.
struct GanRun {
    domain: Condition,
    dir: PathBuf,
    data: (PathBuf, PathBuf),
    steps: Option<u64>,
    init_from: Option<PathBuf>,
}

/// A translator trained, or resumed when its folder holds a run (then the file's settings and
/// extra `args` are the run's own).
fn forkgan_train(f: &Forkgan, r: &GanRun, extra: &[String], log: PathBuf) -> anyhow::Result<Stage> {
    use md4all_forkgan::cli::TrainArgs;
    let mut a: TrainArgs = argv::parse(&[])?;
    (a.domain, a.run, a.max_steps) = (r.domain, Some(r.dir.clone()), r.steps);
    let mut extra = extra;
    if r.dir.join("config.toml").exists() {
        a.resume = true;
        extra = &[];
    } else {
        a.preset = Some(f.preset.clone());
        a.data = Some(format!("day={},{}={}", r.data.0.display(), r.domain, r.data.1.display()));
        (a.size, a.init_from) = (f.size, r.init_from.clone());
    }
    Stage::new(Tool::Forkgan, "train", &a, extra, log)
}

/// One depth run trained (or resumed) with `seed`, then evaluated against each ground truth.
fn plan_depth_run(p: &Pipeline, r: &DepthRun, seed: Option<u64>) -> anyhow::Result<Vec<Stage>> {
    use md4all_depth::cli::{EvalArgs, TrainArgs};
    let logs = p.out.join("logs");
    let run_dir = p.run_dir(&r.name, seed);
    let mut a: TrainArgs = argv::parse(&[])?;
    (a.run, a.max_steps) = (Some(run_dir.clone()), r.steps);
    let mut extra: &[String] = &[];
    if run_dir.join("config.toml").exists() {
        a.resume = true;
    } else {
        a.data = Some(match &r.data {
            None | Some(TrainData::Train) => p.train(),
            Some(TrainData::All) => match &p.data {
                Some(d) => d.all.clone().context("[data] has no `all` manifest")?,
                None => p.world_dir().join("train-all.jsonl"),
            },
            Some(TrainData::Manifest(m)) => m.clone(),
        });
        (a.method, a.preset, a.size, a.epochs) = (Some(r.method), Some(r.preset.clone()), r.size, r.epochs);
        a.translations = match &r.translations {
            Some(Translations::Forkgan) => p
                .forkgan
                .iter()
                .flat_map(|f| f.domains.iter().map(|&d| p.translated_dir(d).display().to_string()))
                .collect(),
            Some(Translations::Oracle) => vec!["oracle".into()],
            Some(Translations::Path(t)) => vec![t.clone()],
            None => Vec::new(),
        };
        a.teacher = r.teacher.as_ref().map(|t| p.run_dir(t, seed));
        a.seed = seed;
        extra = &r.args;
    }
    let log = logs.join(format!("depth-{}.json", seeded(&r.name, seed)));
    let mut stages = vec![Stage::new(Tool::Depth, "train", &a, extra, log)?];
    for &gt in &p.report.ground_truth {
        let stem = p.eval_stem(&r.name, seed, gt);
        let mut e: EvalArgs = argv::parse(&[])?;
        (e.run, e.manifest, e.scoring.ground_truth) = (Some(run_dir.clone()), Some(p.test()), gt);
        (e.cap, e.out) = (p.report.cap, Some(stem.clone()));
        let log = logs.join(format!("eval-{}-{}.md", seeded(&r.name, seed), gt.name()));
        stages.push(
            Stage::new(Tool::Depth, "eval", &e, &[], log)?
                .current_if(stem.with_extension("json"), run_dir.clone()),
        );
    }
    Ok(stages)
}

/// The comparison tables (per ground truth and mode) and the picture.
fn plan_report(p: &Pipeline) -> anyhow::Result<Vec<Stage>> {
    use md4all_depth::cli::{PictureArgs, TableArgs};
    if p.depth.is_empty() {
        return Ok(Vec::new());
    }
    let logs = p.out.join("logs");
    let mut stages = Vec::new();
    for &gt in &p.report.ground_truth {
        for &mode in &p.report.modes {
            let g = gt.name();
            let out = p.out.join(format!("results-{g}-{}.md", mode.as_str()));
            // One NAME=REPORT per run and seed: the table makes a row of a name's seeds.
            let reports = p
                .depth
                .iter()
                .flat_map(|r| p.run_seeds().into_iter().map(move |s| (r, s)))
                .map(|(r, s)| {
                    format!("{}={}", r.name, p.eval_stem(&r.name, s, gt).with_extension("json").display())
                })
                .collect();
            let mut a = TableArgs::new(reports);
            (a.mode, a.cap, a.out, a.all) = (mode, p.report.cap, Some(out.clone()), p.report.all);
            // The floor beside the runs: a constant depth, median-scaled, on the same split.
            (a.constant_depth, a.scoring.ground_truth) = (Some(p.test()), gt);
            if !p.report.conditions.is_empty() {
                a.conditions = p.report.conditions.clone();
            }
            let what = match mode {
                EvalMode::Raw => "metric depth (the velocity supervision's scale)",
                EvalMode::Gt => "median-scaled per image",
                EvalMode::Pp => "flip post-processed",
                EvalMode::PpGt => "flip post-processed and median-scaled",
            };
            let heading = format!(
                "\n### {what} (mode `{}`, cap {} m, {g} ground truth)\n\n",
                mode.as_str(),
                p.report.cap
            );
            let log = logs.join(format!("table-{g}-{}.md", mode.as_str()));
            stages.push(
                Stage::new(Tool::Depth, "table", &a, &[], log)?.then(Then::Table { file: out, heading }),
            );
        }
    }
    let picture = p.picture_runs();
    let png = p.out.join("comparison.png");
    // The picture shows each run's first seed.
    let first = p.run_seeds()[0];
    let runs: Vec<PathBuf> = picture.iter().map(|r| p.run_dir(&r.name, first)).collect();
    let mut a = PictureArgs::new(&runs, png.clone());
    a.manifest = Some(p.test());
    a.ground_truth = p.report.ground_truth.last().copied().unwrap_or_default();
    a.median_scaled = p.report.picture_median_scaled;
    if !p.report.conditions.is_empty() {
        a.conditions = p.report.conditions.clone();
    }
    let note = format!(
        "\nPicture: {} (rows: conditions; columns: input | {} | ground truth{})\n",
        png.display(),
        picture.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(" | "),
        if a.median_scaled { "; each depth median-scaled to the ground truth" } else { "" }
    );
    stages
        .push(Stage::new(Tool::Depth, "picture", &a, &[], logs.join("picture.txt"))?.then(Then::Note(note)));
    Ok(stages)
}

/// The tools' global `--threads N` (libtorch's intra-op threads) when `threads` is given.
fn thread_args(threads: Option<usize>) -> Vec<String> {
    threads.map(|n| vec!["--threads".to_string(), n.to_string()]).unwrap_or_default()
}

/// Runs `stage`'s tool (with `--threads` when given), stdout into its log, stderr (progress
/// bars) to ours. The thread count is not part of the stage's recorded command line: a run
/// resumed with another count skips the stages it finished.
fn run(stage: &Stage, threads: Option<usize>) -> anyhow::Result<()> {
    let path = argv::find_tool(stage.tool.binary())?;
    let global = thread_args(threads);
    eprintln!(
        "== {}{}",
        stage.command_line(),
        threads.map(|n| format!(" (--threads {n})")).unwrap_or_default()
    );
    if let Some(d) = stage.log.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let stamp = stage.stamp();
    if stage.once && stamp.exists() {
        std::fs::remove_file(&stamp).with_context(|| format!("removing {}", stamp.display()))?;
    }
    // The output goes beside the log first: a finished run resumed, which trains nothing,
    // keeps the log of its training (`settle_log`).
    let fresh = md4all_runtime::fsutil::temp_sibling(&stage.log);
    let out = std::fs::File::create(&fresh).with_context(|| format!("creating {}", fresh.display()))?;
    let status = Command::new(&path)
        .args(&global)
        .args(&stage.argv)
        .stdout(Stdio::from(out))
        .stderr(Stdio::inherit())
        .status()
        .with_context(|| format!("starting {}", path.display()))?;
    if !settle_log(&stage.log, &fresh, status.success())? {
        eprintln!("   trained no step: {} keeps the report of the training", stage.log.display());
    }
    if !status.success() {
        bail!("{} failed ({status}); its output is in {}", stage.tool.binary(), stage.log.display());
    }
    if stage.once {
        let line = format!("{}\n", stage.command_line());
        md4all_runtime::fsutil::write_atomic(&stamp, line.as_bytes())
            .with_context(|| format!("writing {}", stamp.display()))?;
    }
    Ok(())
}

/// Moves a finished stage's output `fresh` onto its `log`, except a trainer's report of no
/// step trained (`"steps_done": 0`: a finished run resumed) while `log` holds an earlier
/// report: that one, the record of the training, stays and `fresh` is dropped.
/// Returns whether `log` now holds the new output. A failed stage's output always replaces the
/// log (it is what the error message points at).
fn settle_log(log: &Path, fresh: &Path, succeeded: bool) -> anyhow::Result<bool> {
    let trained_nothing = || {
        let text = std::fs::read_to_string(fresh).unwrap_or_default();
        let report: Option<serde_json::Value> = serde_json::from_str(&text).ok();
        report.and_then(|r| r.get("steps_done")?.as_u64()) == Some(0)
    };
    if succeeded && log.exists() && trained_nothing() {
        std::fs::remove_file(fresh).with_context(|| format!("removing {}", fresh.display()))?;
        return Ok(false);
    }
    std::fs::rename(fresh, log)
        .with_context(|| format!("moving {} to {}", fresh.display(), log.display()))?;
    Ok(true)
}

/// Whether `report` is newer than every checkpoint of `run` (then the evaluation is current).
fn up_to_date(report: &Path, run: &Path) -> bool {
    let Ok(r) = std::fs::metadata(report).and_then(|m| m.modified()) else { return false };
    match md4all_runtime::RunDir::latest_checkpoint(run).and_then(|c| std::fs::metadata(c).ok()) {
        Some(c) => c.modified().map(|t| t <= r).unwrap_or(false),
        None => false,
    }
}

/// Prints the plan of `p` without running it.
pub fn dry_run(p: &Pipeline) -> anyhow::Result<String> {
    let mut out = String::new();
    for s in plan(p)? {
        out.push_str(&s.command_line());
        if let Some((report, _)) = &s.current_if {
            out.push_str(&format!("    # skipped while {} is current", report.display()));
        }
        if s.once {
            out.push_str("    # once: skipped after it finished with this line");
        }
        out.push('\n');
    }
    Ok(out)
}

/// Runs every stage of `p` that is not done yet, the tools with `--threads threads` when given;
/// returns the Markdown tables it printed.
pub fn execute(p: &Pipeline, threads: Option<usize>) -> anyhow::Result<String> {
    let t0 = std::time::Instant::now();
    std::fs::create_dir_all(&p.out).with_context(|| format!("creating {}", p.out.display()))?;
    let stages = plan(p)?;
    let mut tables = String::new();
    for s in &stages {
        match &s.current_if {
            Some((report, run_dir)) if up_to_date(report, run_dir) => {
                eprintln!("== {}: current ({})", s.command_line(), report.display())
            }
            _ if s.once && s.finished() => {
                eprintln!("== {}: done before ({})", s.command_line(), s.log.display())
            }
            _ => run(s, threads)?,
        }
        match &s.then {
            Then::Nothing => {}
            Then::Show(f) => eprint!("{}", std::fs::read_to_string(f).unwrap_or_default()),
            Then::Table { file, heading } => {
                tables.push_str(heading);
                tables.push_str(&std::fs::read_to_string(file).unwrap_or_default());
            }
            Then::Note(n) => tables.push_str(n),
        }
    }
    let md = p.out.join("results.md");
    md4all_runtime::fsutil::write_atomic(&md, tables.as_bytes())
        .with_context(|| format!("writing {}", md.display()))?;
    eprintln!("pipeline finished in {:.1} s; tables in {}", t0.elapsed().as_secs_f64(), md.display());
    Ok(tables)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> anyhow::Result<Pipeline> {
        let p = Pipeline::parse(text, &|_| None)?;
        p.validate()?;
        Ok(p)
    }

    fn repository_pipeline(name: &str) -> Pipeline {
        Pipeline::read_with(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines").join(name), &[]).unwrap()
    }

    /// Every stage's line, read back through its tool's parser, means what the planner meant:
    /// the same values in every field (a stage with the file's extra `args` must at least parse).
    fn assert_round_trip(stages: &[Stage]) {
        for s in stages {
            s.round_trip().unwrap_or_else(|e| panic!("{}: {e}", s.command_line()));
        }
    }

    #[test]
    fn the_repository_pipelines_plan_and_every_stage_round_trips() {
        for f in ["demo.toml", "synthetic-reproduction.toml"] {
            let mut p = repository_pipeline(f);
            p.out = PathBuf::from("/nonexistent/out");
            let stages = plan(&p).unwrap_or_else(|e| panic!("{f}: {e:#}"));
            assert_round_trip(&stages);
            let tools: Vec<_> = stages.iter().map(|s| (s.tool, s.argv[0].as_str())).collect();
            assert!(
                tools.contains(&(Tool::Forkgan, "translate")) && tools.contains(&(Tool::Depth, "picture"))
            );
        }
    }

    /// Every `[[depth]]` row of `p`, each in full (its Debug form), to compare two files' rows.
    fn depth_rows(p: &Pipeline) -> Vec<String> {
        p.depth.iter().map(|r| format!("{r:?}")).collect()
    }

    #[test]
    fn the_second_street_changes_the_reproductions_world_seed_and_folder_only() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
        let base = repository_pipeline("synthetic-reproduction.toml");
        let street = Pipeline::read_with(
            &dir.join("synthetic-reproduction.toml"),
            &[dir.join("reproduction-street1.toml")],
        )
        .unwrap();
        assert_eq!(street.out, PathBuf::from("runs/reproduction-street1"));
        let (w, w0) = (street.world.as_ref().unwrap(), base.world.as_ref().unwrap());
        assert_eq!((w.seed, w0.seed), (1, 0));
        assert_eq!((&w.config, &w.preset), (&w0.config, &w0.preset));
        assert_eq!(street.seeds, base.seeds);
        assert_eq!(depth_rows(&street), depth_rows(&base));
    }

    #[test]
    fn the_demo_steps_overlay_adds_seeds_and_rows_and_keeps_the_demos_own() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
        let base = repository_pipeline("demo.toml");
        let steps = Pipeline::read_with(&dir.join("demo.toml"), &[dir.join("demo-steps.toml")]).unwrap();
        assert_eq!((&steps.out, &steps.seeds), (&base.out, &vec![42, 1, 2]));
        assert_eq!(
            depth_rows(&steps)[..base.depth.len()],
            depth_rows(&base)[..],
            "the demo's rows come first, unchanged"
        );
        let extra: Vec<(&str, Option<u64>)> =
            steps.depth[base.depth.len()..].iter().map(|r| (r.name.as_str(), r.steps)).collect();
        assert_eq!(
            extra,
            [
                ("md4all-DD (300 steps)", Some(300)),
                ("md4all-DD (600 steps)", Some(600)),
                ("md4all-AD (mix 0.33)", Some(400)),
                ("baseline (1200 steps)", Some(1200)),
                ("md4all-AD (1200 steps)", Some(1200)),
            ]
        );
        let mut p = steps;
        p.out = PathBuf::from("/nonexistent/out");
        assert_round_trip(&plan(&p).unwrap());
    }

    /// A recipe with every dataset root and the weights pointing at an existing file, and the
    /// fixture override laid over it when `tiny`.
    fn recipe(name: &str, tiny: bool) -> Pipeline {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut doc = read_table(&root.join("pipelines").join(name)).unwrap();
        if tiny {
            overlay(&mut doc, read_table(&root.join("tests/fixtures/recipes/tiny.toml")).unwrap());
        }
        let env = |n: &str| match n {
            "MD4ALL_OUT" => Some("/nonexistent/out".to_string()),
            n if n.starts_with("MD4ALL_") => Some(env!("CARGO_MANIFEST_DIR").to_string()),
            _ => None,
        };
        let p = Pipeline::from_table(doc, &env).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        p.validate().unwrap();
        p
    }

    #[test]
    fn the_recipes_plan_and_every_stage_round_trips() {
        for (name, manifests, translators) in [("nuscenes.toml", 5, 3), ("robotcar.toml", 6, 1)] {
            for tiny in [false, true] {
                let p = recipe(name, tiny);
                assert_eq!(p.out, PathBuf::from("/nonexistent/out"));
                let stages = plan(&p).unwrap_or_else(|e| panic!("{name}: {e:#}"));
                assert_round_trip(&stages);
                let count =
                    |tool, sub: &str| stages.iter().filter(|s| s.tool == tool && s.argv[0] == sub).count();
                assert_eq!(count(Tool::Data, "manifest"), manifests, "{name}");
                assert_eq!(count(Tool::Forkgan, "train"), translators, "{name}");
                assert_eq!(count(Tool::Depth, "train"), 3, "{name}");
                assert!(stages.iter().filter(|s| s.argv[0] == "manifest").all(|s| s.once));
            }
        }
        // The override changes presets and steps only.
        let (full, tiny) = (recipe("nuscenes.toml", false), recipe("nuscenes.toml", true));
        assert_eq!((full.depth[2].preset.as_str(), tiny.depth[2].preset.as_str()), ("md4all", "tiny"));
        assert_eq!((full.depth[2].steps, tiny.depth[2].steps), (None, Some(2)));
        assert_eq!(full.depth[2].args, tiny.depth[2].args);
        assert_eq!(full.depth[2].teacher, tiny.depth[2].teacher);
        assert_eq!(full.manifest.len(), tiny.manifest.len());
        let f = tiny.forkgan.as_ref().unwrap();
        assert_eq!(
            (f.preset.as_str(), f.steps, f.pretrain[&Condition::Night].steps),
            ("tiny", Some(2), None)
        );
    }

    #[test]
    fn the_nuscenes_recipe_fine_tunes_night_from_its_bdd100k_run() {
        let p = recipe("nuscenes.toml", false);
        let stages = plan(&p).unwrap();
        let gan: Vec<String> = stages
            .iter()
            .filter(|s| s.tool == Tool::Forkgan && s.argv[0] == "train")
            .map(Stage::command_line)
            .collect();
        assert!(gan[0].contains("--run /nonexistent/out/runs/forkgan-night-pretrain"), "{gan:#?}");
        assert!(
            gan[0].contains("--data day=/nonexistent/out/manifests/bdd100k/day.jsonl,night="),
            "{gan:#?}"
        );
        assert!(gan[1].contains("--init-from /nonexistent/out/runs/forkgan-night-pretrain"), "{gan:#?}");
        assert!(gan[1].contains("night=/nonexistent/out/manifests/nuscenes-night/train.jsonl"), "{gan:#?}");
        assert!(!gan[2].contains("--init-from") && gan[2].contains("--domain day-rain"), "{gan:#?}");
        let m = stages.iter().find(|s| s.log.ends_with("manifest-nuscenes-train-night.json")).unwrap();
        let line = m.command_line();
        assert!(line.starts_with("md4all-data manifest nuscenes --root "), "{line}");
        assert!(line.contains("--conditions night") && line.contains("--keep-static"), "{line}");
        assert!(line.contains("--static-speed ego"), "defaults are spelled out: {line}");
    }

    #[test]
    fn overrides_merge_tables_and_named_entries() {
        let mut base: toml::Table = toml::from_str(
            "out = \"a\"\n[forkgan]\ndomains = [\"night\"]\nsteps = 5\n\
             [[depth]]\nname = \"b\"\nmethod = \"baseline\"\nargs = [\"--x\"]\n\
             [[depth]]\nname = \"c\"\nmethod = \"ad\"\n",
        )
        .unwrap();
        let over: toml::Table = toml::from_str(
            "out = \"z\"\n[forkgan]\nsteps = 2\n[[depth]]\nname = \"c\"\nsteps = 1\n\
             [[depth]]\nname = \"d\"\nmethod = \"dd\"\n[[depth]]\nname = \"b\"\nargs = []\n",
        )
        .unwrap();
        overlay(&mut base, over);
        let want: toml::Table = toml::from_str(
            "out = \"z\"\n[forkgan]\ndomains = [\"night\"]\nsteps = 2\n\
             [[depth]]\nname = \"b\"\nmethod = \"baseline\"\nargs = []\n\
             [[depth]]\nname = \"c\"\nmethod = \"ad\"\nsteps = 1\n[[depth]]\nname = \"d\"\nmethod = \"dd\"\n",
        )
        .unwrap();
        assert_eq!(base, want);
    }

    #[test]
    fn a_manifest_stage_s_flags_are_the_tool_s() {
        let text =
            "out = \"/nonexistent/m\"\n[[manifest]]\nname = \"v\"\nkind = \"nuscenes\"\nroot = \"/r\"\n\
                    split = \"val\"\nout = \"${out}/nus\"\n[data]\ntrain = \"${out}/nus/val.jsonl\"\n\
                    test = \"${out}/nus/val.jsonl\"\n";
        let p = parse(text).unwrap();
        let stages = plan(&p).unwrap();
        assert_eq!(
            stages[0].argv[..6],
            ["manifest", "nuscenes", "--root", "/r", "--version", "v1.0-trainval"]
        );
        assert!(
            stages[0].command_line().contains("--out /nonexistent/m/nus"),
            "{}",
            stages[0].command_line()
        );
        assert_eq!(p.data.as_ref().unwrap().test, PathBuf::from("/nonexistent/m/nus/val.jsonl"));
        let e = format!("{:#}", plan(&parse(&text.replace("split =", "splitt =")).unwrap()).unwrap_err());
        assert!(e.contains("[[manifest]] 'v'") && e.contains("'--splitt'"), "{e}");
        let e = parse(&text.replace("kind = \"nuscenes\"", "kind = \"kitti\"")).unwrap_err().to_string();
        assert!(e.contains("unknown variant `kitti`"), "{e}");
        let e = parse(&format!("{text}[paths]\nout = \"/\"\n")).unwrap_err().to_string();
        assert!(e.contains("[paths] out"), "{e}");
    }

    #[test]
    fn a_resumed_run_that_trains_nothing_keeps_the_log_of_its_training() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("depth-baseline.json");
        let fresh = md4all_runtime::fsutil::temp_sibling(&log);
        let write = |path: &Path, text: &str| std::fs::write(path, text).unwrap();
        let read = || std::fs::read_to_string(&log).unwrap();
        // The first training: its report becomes the log.
        write(&fresh, r#"{"steps_done": 800, "seconds": 369.0}"#);
        assert!(settle_log(&log, &fresh, true).unwrap());
        assert_eq!(read(), r#"{"steps_done": 800, "seconds": 369.0}"#);
        // Resumed when finished: no step, the first report stays and the partial file goes.
        write(&fresh, r#"{"steps_done": 0, "seconds": 0.0}"#);
        assert!(!settle_log(&log, &fresh, true).unwrap());
        assert_eq!(read(), r#"{"steps_done": 800, "seconds": 369.0}"#);
        assert!(!fresh.exists());
        // Resumed midway: the new report replaces it.
        write(&fresh, r#"{"steps_done": 100, "seconds": 40.0}"#);
        assert!(settle_log(&log, &fresh, true).unwrap());
        assert_eq!(read(), r#"{"steps_done": 100, "seconds": 40.0}"#);
        // A failure's output and any non-trainer output always replace it.
        write(&fresh, "");
        assert!(settle_log(&log, &fresh, false).unwrap());
        assert_eq!(read(), "");
        write(&fresh, r#"{"steps_done": 0}"#);
        let other = dir.path().join("eval.md");
        assert!(settle_log(&other, &fresh, true).unwrap(), "no earlier log: the report is kept");
        assert_eq!(std::fs::read_to_string(&other).unwrap(), r#"{"steps_done": 0}"#);
    }

    #[test]
    fn a_once_stage_is_finished_only_with_the_same_line_and_its_manifests_there() {
        let dir = tempfile::tempdir().unwrap();
        let m = dir.path().join("train.jsonl");
        let text = format!(
            "out = \"{}\"\n[[manifest]]\nname = \"f\"\nkind = \"folder\"\nroot = \"/r\"\nout = \"{}\"\n\
             [data]\ntrain = \"{1}/train.jsonl\"\ntest = \"{1}/train.jsonl\"\n",
            dir.path().display(),
            dir.path().display()
        );
        let stage = plan(&parse(&text).unwrap()).unwrap().remove(0);
        assert!(!stage.finished());
        std::fs::create_dir_all(stage.log.parent().unwrap()).unwrap();
        std::fs::write(&stage.log, format!("{{\"manifests\": [\"{}\"]}}", m.display())).unwrap();
        std::fs::write(stage.stamp(), format!("{}\n", stage.command_line())).unwrap();
        assert!(!stage.finished(), "the manifest it names is missing");
        std::fs::write(&m, "").unwrap();
        assert!(stage.finished());
        std::fs::write(stage.stamp(), "md4all-data manifest folder --root /other\n").unwrap();
        assert!(!stage.finished(), "another command line");
    }

    #[test]
    fn a_demo_stage_line_is_what_the_tool_reads() {
        let mut p = repository_pipeline("demo.toml");
        p.out = PathBuf::from("/nonexistent/out");
        let stages = plan(&p).unwrap();
        let dd =
            stages.iter().find(|s| s.argv[0] == "train" && s.log.ends_with("depth-md4all-dd.json")).unwrap();
        let line = dd.command_line();
        for part in [
            "md4all-depth train",
            "--method dd",
            "--translations /nonexistent/out/translated/night --translations /nonexistent/out/translated/day-rain",
            "--teacher /nonexistent/out/runs/depth-baseline",
            "--max-steps 900",
            "--run /nonexistent/out/runs/depth-md4all-dd",
        ] {
            assert!(line.contains(part), "{line} lacks {part}");
        }
        let t = stages.iter().find(|s| s.argv[0] == "table").unwrap();
        assert_eq!(t.planned["mode"], "raw");
        assert!(t.command_line().contains("--cap 80"), "defaults are spelled out: {}", t.command_line());
        // The constant-depth floor on the runs' own test split and ground truth.
        assert!(t
            .command_line()
            .contains("--constant-depth /nonexistent/out/world/test.jsonl --ground-truth lidar"));
    }

    #[test]
    fn seeds_train_every_run_per_seed_and_the_tables_group_them() {
        let p = parse(
            "out = \"/nonexistent/s\"\nseeds = [3, 7]\n[world]\n\
             [[depth]]\nname = \"baseline\"\nmethod = \"baseline\"\n\
             [[depth]]\nname = \"md4all-DD (oracle)\"\nmethod = \"dd\"\ntranslations = \"oracle\"\nteacher = \"baseline\"\n",
        )
        .unwrap();
        let stages = plan(&p).unwrap();
        assert_round_trip(&stages);
        let trains: Vec<&Stage> = stages.iter().filter(|s| s.argv[0] == "train").collect();
        let runs: Vec<(String, u64)> = trains
            .iter()
            .map(|s| (s.planned["run"].as_str().unwrap().to_string(), s.planned["seed"].as_u64().unwrap()))
            .collect();
        assert_eq!(
            runs,
            [
                ("/nonexistent/s/runs/depth-baseline-seed-3", 3),
                ("/nonexistent/s/runs/depth-baseline-seed-7", 7),
                ("/nonexistent/s/runs/depth-md4all-dd-oracle-seed-3", 3),
                ("/nonexistent/s/runs/depth-md4all-dd-oracle-seed-7", 7),
            ]
            .map(|(r, s)| (r.to_string(), s))
        );
        // Each student learns from the teacher of its own seed.
        assert_eq!(trains[3].planned["teacher"], "/nonexistent/s/runs/depth-baseline-seed-7");
        let table = stages.iter().find(|s| s.argv[0] == "table").unwrap();
        let reports: Vec<&str> =
            table.planned["reports"].as_array().unwrap().iter().map(|r| r.as_str().unwrap()).collect();
        assert_eq!(
            reports,
            [
                "baseline=/nonexistent/s/eval/baseline-seed-3-lidar.json",
                "baseline=/nonexistent/s/eval/baseline-seed-7-lidar.json",
                "md4all-DD (oracle)=/nonexistent/s/eval/md4all-dd-oracle-seed-3-lidar.json",
                "md4all-DD (oracle)=/nonexistent/s/eval/md4all-dd-oracle-seed-7-lidar.json",
            ]
        );
        // Without seeds the folders are the rows' own, with the preset's seed.
        let p = parse(
            "out = \"/nonexistent/s\"\n[world]\n[[depth]]\nname = \"baseline\"\nmethod = \"baseline\"\n",
        )
        .unwrap();
        let train = plan(&p).unwrap().into_iter().find(|s| s.argv[0] == "train").unwrap();
        assert_eq!(train.planned["run"], "/nonexistent/s/runs/depth-baseline");
        assert!(train.planned["seed"].is_null());
        // A seed twice, or a seed in a run's own args beside `seeds`, is refused.
        let twice = parse("out = \"x\"\nseeds = [1, 1]\n[world]\n").unwrap_err().to_string();
        assert!(twice.contains("a seed is given twice"), "{twice}");
        let own = parse(
            "out = \"x\"\nseeds = [1]\n[world]\n[[depth]]\nname = \"a\"\nmethod = \"ad\"\nargs = [\"--seed\", \"4\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(own.contains("--seed in its args"), "{own}");
    }

    #[test]
    fn a_misspelt_extra_argument_stops_the_plan_with_the_tool_s_message() {
        let p = parse(
            "out = \"/nonexistent/x\"\n[world]\n[[depth]]\nname = \"a\"\nmethod = \"ad\"\nargs = [\"--mixx\", \"0.5\"]\n",
        )
        .unwrap();
        let e = format!("{:#}", plan(&p).unwrap_err());
        assert!(e.contains("depth run 'a'") && e.contains("--mixx"), "{e}");
    }

    #[test]
    fn real_data_pipelines_plan_from_the_manifests() {
        let p = parse(
            "out = \"/nonexistent/r\"\n[data]\ntrain = \"m/train.jsonl\"\ntest = \"m/val.jsonl\"\n\
             all = \"m/all.jsonl\"\ngan = { night = \"m/bdd-night.jsonl\" }\n\
             [forkgan]\ndomains = [\"night\"]\npreset = \"md4all\"\nsize = \"320x576\"\n\
             [[depth]]\nname = \"sup\"\nmethod = \"supervised\"\ndata = \"all\"\n[report]\ncap = 50\n",
        )
        .unwrap();
        let stages = plan(&p).unwrap();
        assert_round_trip(&stages);
        let lines: Vec<String> = stages.iter().map(Stage::command_line).collect();
        assert!(
            lines.iter().any(|l| l.contains("--data day=m/train.jsonl,night=m/bdd-night.jsonl")),
            "{lines:#?}"
        );
        assert!(lines.iter().any(|l| l.contains("--size 320x576")), "{lines:#?}");
        assert!(lines.iter().any(|l| l.contains("--data m/all.jsonl")), "{lines:#?}");
        assert!(
            lines.iter().any(|l| l.starts_with("md4all-depth eval") && l.contains("--cap 50")),
            "{lines:#?}"
        );
        assert!(!lines.iter().any(|l| l.contains(" synth")), "no world is rendered: {lines:#?}");
    }

    #[test]
    fn paths_come_from_the_environment_and_fill_the_file() {
        let text = "out = \"${root}/out\"\n[paths]\nroot = \"${MD4ALL_X}\"\nweights = \"${MD4ALL_W:-w.safetensors}\"\n\
                    [data]\ntrain = \"${root}/train.jsonl\"\ntest = \"${root}/val.jsonl\"\n\
                    [[depth]]\nname = \"b\"\nmethod = \"baseline\"\nargs = [\"--encoder-weights\", \"${weights}\"]\n";
        let env = |n: &str| (n == "MD4ALL_X").then(|| "/data/x".to_string());
        let p = Pipeline::parse(text, &env).unwrap();
        assert_eq!(p.out, PathBuf::from("/data/x/out"));
        assert_eq!(p.data.as_ref().unwrap().test, PathBuf::from("/data/x/val.jsonl"));
        assert_eq!(p.depth[0].args, ["--encoder-weights", "w.safetensors"]);
        let e = format!("{:#}", Pipeline::parse(text, &|_| None).unwrap_err());
        assert!(e.contains("[paths] root") && e.contains("`MD4ALL_X` is not set"), "{e}");
        let e = format!("{:#}", Pipeline::parse("out = \"${nowhere}\"\n", &env).unwrap_err());
        assert!(e.contains("out") && e.contains("`nowhere` is not set"), "{e}");
        // A missing input stops the plan (and a dry run) before any stage, naming it.
        let e = plan(&p).unwrap_err().to_string();
        assert_eq!(e, "[paths] root: /data/x does not exist; [paths] weights: w.safetensors does not exist");
    }

    #[test]
    fn bad_pipelines_are_refused_with_the_reason() {
        let base = "out = \"x\"\n[world]\n";
        let e = parse("out = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("exactly one of [world]"), "{e}");
        let e = parse(&format!("{base}[[depth]]\nname = \"a\"\nmethod = \"dd\"\nteacher = \"b\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("teacher 'b' must be an earlier run"), "{e}");
        let e = parse(&format!("{base}[[depth]]\nname = \"a\"\nmethod = \"monodepth\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown variant `monodepth`"), "{e}");
        let e = parse(&format!("{base}[report]\nmodes = [\"median\"]\n")).unwrap_err().to_string();
        assert!(e.contains("unknown variant `median`"), "{e}");
        let e = parse(&format!("{base}[report]\ncap = 70\n")).unwrap_err().to_string();
        assert!(e.contains("the protocol's caps are 40, 50, 60, 80 m"), "{e}");
        let e = parse(&format!("{base}[forkgan]\ndomains = [\"dusk\"]\n")).unwrap_err().to_string();
        assert!(e.contains("dusk"), "{e}");
        let e =
            parse(&format!("{base}[[depth]]\nname = \"a\"\nmethod = \"ad\"\ntranslations = \"forkgan\"\n"))
                .unwrap_err()
                .to_string();
        assert!(e.contains("no [forkgan]"), "{e}");
        let e = parse(&format!(
            "{base}[[depth]]\nname = \"a\"\nmethod = \"ad\"\n[[depth]]\nname = \"a\"\nmethod = \"ad\"\n"
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("named twice"), "{e}");
        let e = parse(&format!(
            "{base}[[depth]]\nname = \"AD (x)\"\nmethod = \"ad\"\n[[depth]]\nname = \"ad-x\"\nmethod = \"ad\"\n"
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("share the folder depth-ad-x"), "{e}");
        assert!(parse(&format!("{base}typo = 1\n")).is_err(), "unknown fields are refused");
        assert_eq!(slug("md4all-DD (oracle)"), "md4all-dd-oracle");
        assert_eq!(slug("supervised md4all-AD (ForkGAN rain)"), "supervised-md4all-ad-forkgan-rain");
    }
}
