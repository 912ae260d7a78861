//! `md4all-depth pipeline FILE`: the whole md4all pipeline from one TOML file — data (the
//! synthetic world, or real manifests), ForkGAN translators per domain and the translated
//! training set, the depth runs (baseline, md4all-AD, md4all-DD, supervised …), evaluation per
//! condition, the comparison tables and the picture. `pipelines/demo.toml` is `make demo`.
//!
//! Each stage runs the toolkit's own binaries (`md4all-data`, `forkgan`, `md4all-depth`, found
//! beside this one) with the arguments the file implies, printed before it runs, so every stage
//! can be repeated by hand. Every stage skips finished work: a run folder is resumed (a finished
//! run returns at once), translations already written are kept, an evaluation newer than its
//! run's checkpoints is reused. A second run of a finished pipeline takes seconds; a killed one
//! resumes where it stopped.
use anyhow::{bail, Context};
use serde::Deserialize;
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
    /// Real manifests instead of the world (`md4all-data manifest …` writes them).
    #[serde(default)]
    pub data: Option<Data>,
    #[serde(default)]
    pub forkgan: Option<Forkgan>,
    /// The depth runs, in order (a DD run's teacher must come before it).
    #[serde(default)]
    pub depth: Vec<DepthRun>,
    #[serde(default)]
    pub report: Report,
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
    pub gan: BTreeMap<String, PathBuf>,
    #[serde(default)]
    pub gan_day: Option<PathBuf>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Forkgan {
    /// Target domains (night, day-rain, …); one translator each.
    pub domains: Vec<String>,
    #[serde(default = "demo")]
    pub preset: String,
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub size: Option<String>,
    /// Extra arguments of `forkgan train`.
    #[serde(default)]
    pub args: Vec<String>,
}

fn demo() -> String {
    "demo".into()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthRun {
    /// The row name in the tables (and the run folder `<out>/runs/depth-<name>`).
    pub name: String,
    /// baseline, ad, dd or supervised.
    pub method: String,
    #[serde(default = "demo")]
    pub preset: String,
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub epochs: Option<u64>,
    #[serde(default)]
    pub size: Option<String>,
    /// `forkgan` (the pipeline's translated training set), `oracle` (the world's rendered twins)
    /// or a `forkgan translate` output.
    #[serde(default)]
    pub translations: Option<String>,
    /// The name of an earlier run (md4all-DD's teacher).
    #[serde(default)]
    pub teacher: Option<String>,
    /// `train` (default) or `all` (every condition with its own ground truth), or a manifest.
    #[serde(default)]
    pub data: Option<String>,
    /// Extra arguments of `md4all-depth train` (e.g. ["--mix", "0.5", "--conditions", "day-clear"]).
    #[serde(default)]
    pub args: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    /// Eval modes of the printed tables: raw, pp, gt (median-scaled), pp_gt.
    #[serde(default = "modes")]
    pub modes: Vec<String>,
    #[serde(default = "cap")]
    pub cap: String,
    /// Ground truths to evaluate against, each with its own tables: lidar (the samples' sparse
    /// depth, as a real dataset gives it) and/or dense (the synthetic world's exact depth).
    #[serde(default = "lidar")]
    pub ground_truth: Vec<String>,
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

fn modes() -> Vec<String> {
    vec!["raw".into(), "gt".into()]
}
fn cap() -> String {
    "80".into()
}
fn lidar() -> Vec<String> {
    vec!["lidar".into()]
}

impl Default for Report {
    fn default() -> Self {
        Self {
            modes: modes(),
            cap: cap(),
            ground_truth: lidar(),
            picture: Vec::new(),
            picture_median_scaled: true,
        }
    }
}

impl Pipeline {
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let p: Self = toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
        p.validate().with_context(|| format!("{}", path.display()))?;
        Ok(p)
    }

    /// Checks the file before anything runs: one data source, known methods, teachers that
    /// come earlier, translations that exist.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.world.is_some() == self.data.is_some() {
            bail!("give exactly one of [world] (the synthetic world) and [data] (real manifests)");
        }
        let mut seen = Vec::new();
        for r in &self.depth {
            if !["baseline", "ad", "dd", "supervised"].contains(&r.method.as_str()) {
                bail!("depth run '{}': unknown method '{}' (baseline, ad, dd, supervised)", r.name, r.method);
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
            if r.translations.as_deref() == Some("forkgan") && self.forkgan.is_none() {
                bail!("depth run '{}' uses ForkGAN translations but the file has no [forkgan]", r.name);
            }
            if r.translations.as_deref() == Some("oracle") && self.world.is_none() {
                bail!("depth run '{}': oracle translations exist only in the synthetic world", r.name);
            }
            seen.push(&r.name);
        }
        for g in &self.report.ground_truth {
            if g != "lidar" && g != "dense" {
                bail!("[report] ground_truth: '{g}' is neither lidar nor dense");
            }
            if g == "dense" && self.world.is_none() {
                bail!("[report] ground_truth: dense depth exists only in the synthetic world");
            }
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
    fn run_dir(&self, name: &str) -> PathBuf {
        self.out.join("runs").join(format!("depth-{}", slug(name)))
    }
    fn eval_stem(&self, name: &str, ground_truth: &str) -> PathBuf {
        self.out.join("eval").join(format!("{}-{ground_truth}", slug(name)))
    }
}

/// A file-name-safe form of a run name.
/// A run's folder name: lower-case letters and digits, every other run of characters one '-'.
fn slug(name: &str) -> String {
    name.to_ascii_lowercase()
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// Runs `bin args…` (a sibling binary), stdout into `log`, stderr (progress bars) to ours.
fn run(bin: &str, args: &[String], log: &Path) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("locating md4all-depth")?;
    let path = exe.with_file_name(bin);
    eprintln!("== {bin} {}", args.iter().map(|a| shell_word(a)).collect::<Vec<_>>().join(" "));
    if let Some(d) = log.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let out = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let status = Command::new(&path)
        .args(args)
        .stdout(Stdio::from(out))
        .stderr(Stdio::inherit())
        .status()
        .with_context(|| format!("starting {}", path.display()))?;
    if !status.success() {
        bail!("{bin} failed ({status}); its output is in {}", log.display());
    }
    Ok(())
}

fn shell_word(a: &str) -> String {
    if a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=,:".contains(c)) {
        a.to_string()
    } else {
        format!("'{}'", a.replace('\'', "'\\''"))
    }
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Whether `report` is newer than every checkpoint of `run` (then the evaluation is current).
fn up_to_date(report: &Path, run: &Path) -> bool {
    let Ok(r) = std::fs::metadata(report).and_then(|m| m.modified()) else { return false };
    match md4all_runtime::RunDir::latest_checkpoint(run).and_then(|c| std::fs::metadata(c).ok()) {
        Some(c) => c.modified().map(|t| t <= r).unwrap_or(false),
        None => false,
    }
}

/// Runs every stage of `p`; returns the Markdown tables it printed.
pub fn execute(p: &Pipeline) -> anyhow::Result<String> {
    let t0 = std::time::Instant::now();
    let logs = p.out.join("logs");
    std::fs::create_dir_all(&p.out).with_context(|| format!("creating {}", p.out.display()))?;
    // 1. Data.
    if let Some(w) = &p.world {
        let mut args = vec!["synth".to_string()];
        match &w.config {
            Some(c) => args.extend(["--config".into(), s(c)]),
            None => args.extend(["--preset".into(), w.preset.clone()]),
        }
        args.extend([
            "--seed".into(),
            w.seed.to_string(),
            "--out".into(),
            s(&p.world_dir()),
            "--preview".into(),
        ]);
        run("md4all-data", &args, &logs.join("synth.json"))?;
    }
    for m in [p.train(), p.test()] {
        run("md4all-data", &["check".into(), s(&m)], &logs.join(format!("check-{}.txt", slug(&s(&m)))))?;
    }
    // 2. ForkGAN: one translator per domain, then the easy training set translated.
    let mut translated = Vec::new();
    if let Some(f) = &p.forkgan {
        for d in &f.domains {
            let run_dir = p.out.join("runs").join(format!("forkgan-{d}"));
            let mut args = vec!["train".into(), "--domain".into(), d.clone(), "--run".into(), s(&run_dir)];
            if run_dir.join("config.toml").exists() {
                args.push("--resume".into());
            } else {
                let (day, target) = match &p.data {
                    Some(data) => (
                        data.gan_day.clone().unwrap_or_else(|| data.train.clone()),
                        data.gan
                            .get(d)
                            .cloned()
                            .with_context(|| format!("[data] gan has no '{d}' manifest"))?,
                    ),
                    None => (p.train(), p.world_dir().join(format!("gan-{d}.jsonl"))),
                };
                args.extend(["--preset".into(), f.preset.clone()]);
                args.extend(["--data".into(), format!("day={},{d}={}", s(&day), s(&target))]);
                if let Some(sz) = &f.size {
                    args.extend(["--size".into(), sz.clone()]);
                }
                args.extend(f.args.iter().cloned());
            }
            if let Some(n) = f.steps {
                args.extend(["--max-steps".into(), n.to_string()]);
            }
            run("forkgan", &args, &logs.join(format!("forkgan-{d}.json")))?;
            let out_dir = p.out.join("translated").join(d);
            run(
                "forkgan",
                &[
                    "translate".into(),
                    "--domain".into(),
                    d.clone(),
                    "--run".into(),
                    s(&run_dir),
                    "--in".into(),
                    s(&p.train()),
                    "--out".into(),
                    s(&out_dir),
                ],
                &logs.join(format!("translate-{d}.json")),
            )?;
            if p.world.is_some() {
                // `forkgan eval` writes its report into the run; one newer than the translator's
                // newest checkpoint is current and is shown again instead of recomputed.
                let condition: md4all_dataset::Condition =
                    d.parse().with_context(|| format!("[forkgan] domains: '{d}'"))?;
                let report = run_dir.join("eval").join(format!("translation-{condition}.md"));
                if up_to_date(&report, &run_dir) {
                    eprintln!("== forkgan eval --domain {d}: current ({})", report.display());
                } else {
                    run(
                        "forkgan",
                        &[
                            "eval".into(),
                            "--domain".into(),
                            d.clone(),
                            "--run".into(),
                            s(&run_dir),
                            "--world".into(),
                            s(&p.world_dir()),
                        ],
                        &logs.join(format!("forkgan-eval-{d}.txt")),
                    )?;
                }
                // The run's report is what `forkgan eval` printed.
                eprint!("{}", std::fs::read_to_string(&report).unwrap_or_default());
            }
            translated.push(out_dir);
        }
    }
    // 3. Depth runs, each evaluated on the test manifest.
    for r in &p.depth {
        let run_dir = p.run_dir(&r.name);
        let mut args = vec!["train".into(), "--run".into(), s(&run_dir)];
        if run_dir.join("config.toml").exists() {
            args.push("--resume".into());
        } else {
            let data = match r.data.as_deref() {
                None | Some("train") => p.train(),
                Some("all") => match &p.data {
                    Some(d) => d
                        .all
                        .clone()
                        .with_context(|| format!("depth run '{}': [data] has no `all` manifest", r.name))?,
                    None => p.world_dir().join("train-all.jsonl"),
                },
                Some(other) => PathBuf::from(other),
            };
            args.extend([
                "--method".into(),
                r.method.clone(),
                "--preset".into(),
                r.preset.clone(),
                "--data".into(),
                s(&data),
            ]);
            match r.translations.as_deref() {
                Some("forkgan") => {
                    for t in &translated {
                        args.extend(["--translations".into(), s(t)]);
                    }
                }
                Some(t) => args.extend(["--translations".into(), t.to_string()]),
                None => {}
            }
            if let Some(t) = &r.teacher {
                args.extend(["--teacher".into(), s(&p.run_dir(t))]);
            }
            if let Some(sz) = &r.size {
                args.extend(["--size".into(), sz.clone()]);
            }
            if let Some(e) = r.epochs {
                args.extend(["--epochs".into(), e.to_string()]);
            }
            args.extend(r.args.iter().cloned());
        }
        if let Some(n) = r.steps {
            args.extend(["--max-steps".into(), n.to_string()]);
        }
        run("md4all-depth", &args, &logs.join(format!("depth-{}.json", slug(&r.name))))?;
        for gt in &p.report.ground_truth {
            let stem = p.eval_stem(&r.name, gt);
            if !up_to_date(&stem.with_extension("json"), &run_dir) {
                run(
                    "md4all-depth",
                    &[
                        "eval".into(),
                        "--run".into(),
                        s(&run_dir),
                        "--manifest".into(),
                        s(&p.test()),
                        "--ground-truth".into(),
                        gt.clone(),
                        "--cap".into(),
                        p.report.cap.clone(),
                        "--out".into(),
                        s(&stem),
                    ],
                    &logs.join(format!("eval-{}-{gt}.md", slug(&r.name))),
                )?;
            }
        }
    }
    // 4. Tables and the picture.
    let mut tables = String::new();
    if !p.depth.is_empty() {
        for gt in &p.report.ground_truth {
            for mode in &p.report.modes {
                let out = p.out.join(format!("results-{gt}-{mode}.md"));
                let mut args =
                    vec!["table".into(), "--mode".into(), mode.clone(), "--cap".into(), p.report.cap.clone()];
                args.extend(["--out".into(), s(&out)]);
                for r in &p.depth {
                    args.push(format!("{}={}", r.name, s(&p.eval_stem(&r.name, gt).with_extension("json"))));
                }
                run("md4all-depth", &args, &logs.join(format!("table-{gt}-{mode}.md")))?;
                let what = match mode.as_str() {
                    "raw" => "metric depth (the velocity supervision's scale)",
                    "gt" => "median-scaled per image",
                    "pp" => "flip post-processed",
                    _ => "flip post-processed and median-scaled",
                };
                tables.push_str(&format!(
                    "\n### {what} (mode `{mode}`, cap {} m, {gt} ground truth)\n\n",
                    p.report.cap
                ));
                tables.push_str(&std::fs::read_to_string(&out).unwrap_or_default());
            }
        }
        let picture: Vec<&DepthRun> = if p.report.picture.is_empty() {
            let mut v = vec![&p.depth[0]];
            if p.depth.len() > 1 {
                v.push(p.depth.last().expect("a run"));
            }
            v
        } else {
            p.report.picture.iter().filter_map(|n| p.depth.iter().find(|r| &r.name == n)).collect()
        };
        let png = p.out.join("comparison.png");
        let mut args = vec!["picture".into(), "--manifest".into(), s(&p.test()), "--out".into(), s(&png)];
        args.extend([
            "--ground-truth".into(),
            p.report.ground_truth.last().cloned().unwrap_or_else(|| "lidar".into()),
        ]);
        for r in &picture {
            args.extend(["--run".into(), s(&p.run_dir(&r.name))]);
        }
        if p.report.picture_median_scaled {
            args.push("--median-scaled".into());
        }
        run("md4all-depth", &args, &logs.join("picture.txt"))?;
        tables.push_str(&format!(
            "\nPicture: {} (rows: conditions; columns: input | {} | ground truth{})\n",
            png.display(),
            picture.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(" | "),
            if p.report.picture_median_scaled {
                "; each depth median-scaled to the ground truth"
            } else {
                ""
            }
        ));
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
        let p: Pipeline = toml::from_str(text)?;
        p.validate()?;
        Ok(p)
    }

    #[test]
    fn the_repository_pipelines_parse_and_validate() {
        for f in ["demo.toml", "synthetic-reproduction.toml"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines").join(f);
            Pipeline::read(&path).unwrap();
        }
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
        assert!(e.contains("unknown method 'monodepth'"), "{e}");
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
