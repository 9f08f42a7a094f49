//! `delayrl-learner report`: a sweep's runs as the paper's tables and figures.
//!
//! Reads `DIR/sweep.json` and every run's `config.toml` and `metrics.csv`. A run's
//! score is the mean of its last `--last` evaluation returns; runs that differ only in
//! their seed form a group, scored mean ± S.E.M. over the seeds. Per env, each group
//! is also given in percent of the baseline group's score (`--baseline`, by default
//! vanilla at delay 0) at the same budget. Written:
//!
//! - `report.md` and `report.csv` in DIR: per env and delay setting, every method's
//!   score and percent; the Table-1 form (methods × delay settings, the percent
//!   averaged over envs, its S.E.M. from the per-env ones), the best per column and
//!   those within its S.E.M. in bold; per group, the env step at which the baseline's
//!   mean curve reached its score (how far a delayed learner lags); the runs, each
//!   linked to its `config.toml`;
//! - figures in `DIR/figures/`: percent against `T` (one line per method, S.E.M.
//!   bands) per delay kind, and learning curves per env and delay setting (mean ±
//!   S.E.M. over seeds at each evaluation);
//! - with `--results FILE`: the same Markdown between the markers
//!   `<!-- report:NAME -->` and `<!-- /report:NAME -->` of FILE (appended when they
//!   are not there yet), links made relative to FILE, so the text around stays.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Component, Path, PathBuf};

use crate::config::TrainConfig;
use crate::sweep::Sweep;

/// What to report.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// The sweep's folder (`sweep.json` and the runs).
    pub dir: PathBuf,
    /// The baseline per env: `method=M,delay=T` (T a number, or `fixed:T` /
    /// `unfixed:T`).
    #[arg(long, default_value = "method=vanilla,delay=0")]
    pub baseline: String,
    /// Evaluations averaged into a run's score (its last ones).
    #[arg(long, default_value_t = 3)]
    pub last: usize,
    /// Also write the report into this Markdown file, between its markers.
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// The markers' name (default: the sweep folder's name).
    #[arg(long)]
    pub section: Option<String>,
    /// Report the finished runs of a sweep still under way and list the others
    /// (without it, an unfinished run is an error).
    #[arg(long)]
    pub partial: bool,
    /// The uniform random policy's return per env (`delayrl-env random-score`'s CSV:
    /// `env` and `return_mean` columns): adds the normalised score
    /// `(R − R_random) / (R_baseline − R_random)` and each method's retention (its
    /// delayed score over its own score without delay), and draws the percent figures
    /// on the normalised score.
    #[arg(long, value_name = "FILE")]
    pub random: Option<PathBuf>,
    /// Also score every setting at this env step (the same trailing window of
    /// evaluations, the last ones at or before it) in its own column, and mark the step
    /// in the learning-curve figures: a long run's score where a shorter grid stopped.
    #[arg(long, value_name = "STEP")]
    pub at: Option<u64>,
}

/// Reads `random-score`'s CSV: the random policy's mean return per env.
fn random_returns(path: &Path) -> Result<BTreeMap<String, f64>, ReportError> {
    let bad = |reason: String| ReportError::Input(format!("--random {}: {reason}", path.display()));
    let text = fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| bad(format!("no `{name}` column (header: {})", header.join(","))))
    };
    let (env_col, ret_col) = (col("env")?, col("return_mean")?);
    let mut out = BTreeMap::new();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').collect();
        let (Some(env), Some(ret)) = (fields.get(env_col), fields.get(ret_col)) else {
            return Err(bad(format!("line {}: too few fields", i + 2)));
        };
        let ret: f64 = ret
            .trim()
            .parse()
            .ok()
            .filter(|r: &f64| r.is_finite())
            .ok_or_else(|| {
                bad(format!(
                    "line {}: return_mean `{ret}` is not a number",
                    i + 2
                ))
            })?;
        out.insert(env.trim().to_owned(), ret);
    }
    if out.is_empty() {
        return Err(bad("no rows".into()));
    }
    Ok(out)
}

/// Errors of a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The sweep or a run cannot be read.
    #[error("{0}")]
    Input(String),
    /// A file could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A figure could not be drawn.
    #[error("figure {}: {reason}", path.display())]
    Figure {
        /// The PNG.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_owned(),
        source,
    }
}

/// One run as the report sees it.
#[derive(Debug, Clone)]
struct Run {
    name: String,
    seed: u64,
    /// `(step, eval_return)` of every evaluation.
    curve: Vec<(f64, f64)>,
    score: f64,
    /// Its score at `--at` (`None`: not asked, or no evaluation by then).
    score_at: Option<f64>,
    budget: u64,
    /// The CPU kind it ran on (every kind, in order, where it resumed on another), from
    /// its `provenance.json` or its sweep record; `None`: not recorded.
    cpu: Option<String>,
}

/// Runs that differ only in their seed.
#[derive(Debug, Clone)]
struct Group {
    env: String,
    kind: String,
    max: u32,
    method: String,
    /// Other settings the grid varies, `key=value`.
    extra: String,
    /// The first run's config as dotted keys, but for the seed and the threads: every
    /// run of the group must have the same.
    identity: BTreeMap<String, String>,
    runs: Vec<Run>,
}

/// `cfg` as dotted `key = value` pairs, but for what may differ between the seeds of one
/// setting: `run.seed`, and the thread count (rounding only, never a run's identity).
fn identity(cfg: &TrainConfig) -> BTreeMap<String, String> {
    let table: toml::Table =
        toml::from_str(&cfg.to_toml()).expect("invariant: a config's TOML parses");
    let mut leaf = Vec::new();
    crate::config::leaves("", &table, &mut leaf);
    let mut out: BTreeMap<String, String> =
        leaf.into_iter().map(|(k, v)| (k, v.to_string())).collect();
    out.remove("run.seed");
    out.remove("run.learner_threads");
    out
}

/// The keys where `b` differs from `a`, as `key (a vs b)`.
fn differences(a: &BTreeMap<String, String>, b: &BTreeMap<String, String>) -> Vec<String> {
    let none = "unset".to_owned();
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                "{k} ({} vs {})",
                a.get(k).unwrap_or(&none),
                b.get(k).unwrap_or(&none)
            )
        })
        .collect()
}

/// The CPU kind(s) a run ran on: its `provenance.json` (every kind it ran on), else the
/// `cpu` of its sweep record, else `None`.
fn cpu_of(run_dir: &Path) -> Result<Option<String>, ReportError> {
    if let Some(p) = crate::provenance::read(run_dir)
        .map_err(|e| ReportError::Input(e.to_string()))?
        .filter(|p| p.session.cpu_model != "unknown" || !p.resumes.is_empty())
    {
        let kinds: Vec<String> = p
            .cpu_kinds()
            .into_iter()
            .filter(|k| !k.starts_with("unknown"))
            .collect();
        if !kinds.is_empty() {
            return Ok(Some(kinds.join(" then ")));
        }
    }
    let record = run_dir.join("sweep-run.json");
    Ok(fs::read_to_string(&record)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("cpu").and_then(|c| c.as_str()).map(str::to_owned)))
}

/// Mean and S.E.M. (sample std / √n). One value has no S.E.M.: `None`, not 0, so a
/// single seed never reads as a certain score.
fn mean_sem(xs: &[f64]) -> (f64, Option<f64>) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, None);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, Some((var / n).sqrt()))
}

/// The last `last` (at least one) of the first `len` evaluations: the window a run's
/// score averages, and the one `steps_to_reach` slides along the baseline's curve.
fn trailing_window<T>(xs: &[T], len: usize, last: usize) -> &[T] {
    &xs[len.saturating_sub(last.max(1))..len]
}

/// `(step, mean, S.E.M.)` per evaluation step of a group's runs.
type MeanCurve = Vec<(f64, f64, Option<f64>)>;

/// The mean curve of `runs`: at each evaluation step of the first run that every run
/// has, the mean ± S.E.M. of their returns (no S.E.M. for one run).
fn mean_curve(runs: &[Run]) -> MeanCurve {
    let Some(first) = runs.first() else {
        return Vec::new();
    };
    first
        .curve
        .iter()
        .filter_map(|(s, _)| {
            let vals: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.curve.iter().find(|(rs, _)| rs == s).map(|p| p.1))
                .collect();
            (vals.len() == runs.len()).then(|| {
                let (m, e) = mean_sem(&vals);
                (*s, m, e)
            })
        })
        .collect()
}

/// The first env step at which `curve`, averaged over a trailing window of `last`
/// evaluations (fewer at its start), as a run's score is, reaches `score`; `None` if
/// it never does. Given the baseline's mean curve: the env steps the baseline needed
/// for what a delayed setting scored at its budget, i.e. how far it lags.
fn steps_to_reach(curve: &[(f64, f64, Option<f64>)], last: usize, score: f64) -> Option<f64> {
    (0..curve.len()).find_map(|i| {
        let window = trailing_window(curve, i + 1, last);
        let mean = window.iter().map(|p| p.1).sum::<f64>() / window.len() as f64;
        (mean >= score).then_some(curve[i].0)
    })
}

impl Group {
    fn delay(&self) -> String {
        if self.max == 0 {
            "no delay".into()
        } else {
            format!("{} {}", self.kind, self.max)
        }
    }

    fn score(&self) -> (f64, Option<f64>) {
        mean_sem(&self.runs.iter().map(|r| r.score).collect::<Vec<_>>())
    }

    /// The mean ± S.E.M. of the runs' scores at `--at`, where every run has one.
    fn score_at(&self) -> Option<(f64, Option<f64>)> {
        let at: Option<Vec<f64>> = self.runs.iter().map(|r| r.score_at).collect();
        at.map(|v| mean_sem(&v))
    }

    fn label(&self) -> String {
        if self.extra.is_empty() {
            self.method.clone()
        } else {
            format!("{} ({})", self.method, self.extra)
        }
    }
}

/// `(step, eval_return)` rows of a `metrics.csv`.
fn curve(metrics: &Path) -> Result<Vec<(f64, f64)>, String> {
    Ok(crate::plot::read_curve(metrics)?
        .into_iter()
        .map(|(s, m, _)| (s, m))
        .collect())
}

/// The baseline filter: `(method, kind, max)`; kind `None` matches both.
fn baseline_filter(text: &str) -> Result<(String, Option<String>, u32), ReportError> {
    let bad = |why: &str| {
        ReportError::Input(format!(
            "--baseline {text:?}: {why} (expected method=M,delay=T)"
        ))
    };
    let (mut method, mut delay) = (None, None);
    for part in text.split(',') {
        match part.trim().split_once('=') {
            Some(("method", m)) => method = Some(m.to_owned()),
            Some(("delay", d)) => delay = Some(d.to_owned()),
            _ => return Err(bad(&format!("{part:?} is not method=… or delay=…"))),
        }
    }
    let method = method.ok_or_else(|| bad("no method"))?;
    let delay = delay.ok_or_else(|| bad("no delay"))?;
    let (kind, max) = match delay.split_once(':') {
        Some((k, t)) => (Some(k.to_owned()), t),
        None => (None, delay.as_str()),
    };
    let max = max
        .parse()
        .map_err(|_| bad(&format!("{delay:?} is not a delay")))?;
    Ok((method, kind, max))
}

/// A run of the sweep that has not finished: its name, and the env steps evaluated of
/// its budget once it has started.
type Unfinished = (String, Option<(u64, u64)>);

/// Loads the sweep's runs into groups; with `partial`, the unfinished runs are left
/// out and returned beside them (without it, the first one is an error).
fn groups(
    dir: &Path,
    last: usize,
    partial: bool,
    at: Option<u64>,
) -> Result<(Vec<Group>, Vec<Unfinished>), ReportError> {
    let listing = dir.join("sweep.json");
    let text = fs::read_to_string(&listing).map_err(|e| {
        ReportError::Input(format!(
            "{}: {e} (is {} a sweep's folder?)",
            listing.display(),
            dir.display()
        ))
    })?;
    let sweep: Sweep = serde_json::from_str(&text)
        .map_err(|e| ReportError::Input(format!("{}: {e}", listing.display())))?;
    let mut by_key: BTreeMap<Vec<String>, Group> = BTreeMap::new();
    let mut order = Vec::new();
    let mut unfinished = Vec::new();
    for r in &sweep.runs {
        let run_dir = dir.join(&r.name);
        let config = run_dir.join("config.toml");
        let metrics = run_dir.join("metrics.csv");
        if !(config.exists() && metrics.exists()) {
            if partial {
                unfinished.push((r.name.clone(), None));
                continue;
            }
            return Err(ReportError::Input(format!(
                "run {} has not started (no {}): run the sweep again, or report with --partial",
                r.name,
                if config.exists() {
                    "metrics.csv"
                } else {
                    "config.toml"
                }
            )));
        }
        let cfg = TrainConfig::load(Some(&config), &[])
            .map_err(|e| ReportError::Input(format!("run {}: {e}", r.name)))?;
        let rows =
            curve(&metrics).map_err(|e| ReportError::Input(format!("run {}: {e}", r.name)))?;
        let budget = cfg.run.total_steps;
        let evaluated = rows.last().map_or(0, |(s, _)| *s as u64);
        if evaluated < budget {
            if partial {
                unfinished.push((r.name.clone(), Some((evaluated, budget))));
                continue;
            }
            return Err(ReportError::Input(format!(
                "run {} has not finished ({evaluated} of {budget} steps evaluated): run the sweep again, or report with --partial",
                r.name
            )));
        }
        let score_upto = |len: usize| {
            let tail = trailing_window(&rows, len, last);
            tail.iter().map(|(_, v)| *v).sum::<f64>() / tail.len() as f64
        };
        let score = score_upto(rows.len());
        let score_at = at.and_then(|at| {
            let upto = rows.iter().take_while(|(s, _)| *s <= at as f64).count();
            (upto > 0).then(|| score_upto(upto))
        });
        let key: Vec<String> = r
            .overrides
            .iter()
            .filter(|o| !o.starts_with("run.seed=") && !crate::sweep::sets_threads(o))
            .cloned()
            .collect();
        let extra: Vec<String> = r
            .overrides
            .iter()
            .filter(|o| {
                let k = o.split('=').next().unwrap_or("");
                !matches!(
                    k,
                    "env.id"
                        | "env.delay.kind"
                        | "env.delay.max"
                        | "agent.method"
                        | "run.seed"
                        | "run.learner_threads"
                        | "run.torch_threads"
                )
            })
            .filter(|o| !sweep.runs.iter().all(|other| other.overrides.contains(o)))
            .map(|o| o.replace('"', ""))
            .collect();
        let run = Run {
            name: r.name.clone(),
            seed: cfg.run.seed,
            curve: rows,
            score,
            score_at,
            budget,
            cpu: cpu_of(&run_dir)?,
        };
        if !by_key.contains_key(&key) {
            order.push(key.clone());
        }
        let id = identity(&cfg);
        let group = by_key.entry(key).or_insert_with(|| Group {
            env: cfg.env.id.clone(),
            kind: cfg.env.delay.kind.to_string(),
            max: cfg.env.delay.max,
            method: cfg.agent.method.to_string(),
            extra: extra.join(", "),
            identity: id.clone(),
            runs: Vec::new(),
        });
        let diff = differences(&group.identity, &id);
        if !diff.is_empty() {
            return Err(ReportError::Input(format!(
                "runs {} and {} are seeds of one setting, but their config.toml files differ in more than the seed: {}; a report averages only runs that differ in their seed (run them again with one config, or tell them apart by an override)",
                group.runs[0].name,
                r.name,
                diff.join(", ")
            )));
        }
        group.runs.push(run);
    }
    let groups = order
        .into_iter()
        .filter_map(|k| by_key.remove(&k))
        .collect();
    Ok((groups, unfinished))
}

/// `m ± s` in percent of a baseline `b ± sb` (independent runs): the S.E.M. by the
/// delta method, `100 · √(s² + (m/b)² · sb²) / |b|`, so the baseline's own spread is
/// in every percent's error bar; the baseline itself is exactly 100 % of itself, its
/// bar its own `100 · s / |b|`. Without either S.E.M. (one seed) the percent has none.
fn percent_of(m: f64, s: Option<f64>, b: f64, sb: Option<f64>, itself: bool) -> (f64, Option<f64>) {
    let sem = if itself {
        s
    } else {
        s.zip(sb)
            .map(|(s, sb)| (s * s + (m / b).powi(2) * sb * sb).sqrt())
    };
    (100.0 * m / b.abs(), sem.map(|e| 100.0 * e / b.abs()))
}

/// `path` relative to the folder `from` (both made absolute).
pub(crate) fn relative(path: &Path, from: &Path) -> PathBuf {
    let abs = |p: &Path| -> Vec<std::ffi::OsString> {
        std::path::absolute(p)
            .unwrap_or_else(|_| p.to_owned())
            .components()
            .filter(|c| !matches!(c, Component::CurDir))
            .map(|c| c.as_os_str().to_owned())
            .collect()
    };
    let (p, f) = (abs(path), abs(from));
    let common = p.iter().zip(&f).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    out
}

/// A percent averaged over envs: the mean, its S.E.M. (where every env has one) and
/// how many envs it averages.
type EnvMean = (f64, Option<f64>, usize);

/// Which cells of one Table-1-form column are bold: the best of those that average
/// all `n_envs` envs, and those within its S.E.M. (ties only, where it has none). A
/// cell over fewer envs is bold never: its average is over another set of envs.
fn bold_in_column(cells: &[EnvMean], n_envs: usize) -> Vec<bool> {
    let best = cells
        .iter()
        .filter(|c| c.2 == n_envs)
        .max_by(|a, b| a.0.total_cmp(&b.0));
    cells
        .iter()
        .map(|&(m, _, n)| {
            best.is_some_and(|&(bm, bs, _)| {
                n == n_envs && (m >= bm || bs.is_some_and(|bs| bm - m <= bs))
            })
        })
        .collect()
}

/// The legend under the Table-1-form table. The rule for averages over fewer envs is
/// stated only where the table has one (a sweep under way, or a method not run on
/// every env): a complete grid's report does not speak of missing runs.
fn bold_legend<'a>(cells: impl IntoIterator<Item = &'a EnvMean>, n_envs: usize) -> String {
    let mut legend = format!(
        "Bold: per column, the best average over all {n_envs} envs and those within its S.E.M."
    );
    if cells.into_iter().any(|c| c.2 < n_envs) {
        legend.push_str(
            "; an average over fewer envs (marked \"(k envs)\": the sweep has not run them all yet, or the method was not run on every env) is compared with none.",
        );
    }
    legend
}

/// `mean ± sem`, or `mean ± n/a` where there is no S.E.M. (one seed).
fn fmt_pm(mean: f64, sem: Option<f64>) -> String {
    match sem {
        Some(sem) => format!("{mean:.1} ± {sem:.1}"),
        None => format!("{mean:.1} ± n/a"),
    }
}

/// A CSV field: the value, or empty where there is none.
fn csv_field(v: Option<f64>, decimals: usize) -> String {
    v.map_or(String::new(), |v| format!("{v:.decimals$}"))
}

/// What a report produced.
#[derive(Debug, Clone)]
pub struct Reported {
    /// The Markdown (links relative to DIR).
    pub markdown: PathBuf,
    /// The CSV.
    pub csv: PathBuf,
    /// The figures.
    pub figures: Vec<PathBuf>,
}

/// One Table-1-form table into `md`: methods × delay settings, each cell a score
/// averaged over the envs, the best per column and those within its S.E.M. in bold.
fn table_form(
    md: &mut String,
    title: &str,
    settings: &[(String, u32)],
    methods: &[String],
    cells: &BTreeMap<(String, String, u32), EnvMean>,
    n_envs: usize,
) {
    if settings.is_empty() || cells.is_empty() {
        return;
    }
    let _ = writeln!(md, "\n#### {title}\n");
    let header: Vec<String> = settings.iter().map(|(k, t)| format!("{k} {t}")).collect();
    let _ = writeln!(md, "| method | {} |", header.join(" | "));
    let _ = writeln!(md, "|---|{}", "---|".repeat(settings.len()));
    // Per column: which cells are bold (see `bold_in_column`).
    let bold: BTreeMap<(String, String, u32), bool> = settings
        .iter()
        .flat_map(|(k, t)| {
            let column: Vec<(&(String, String, u32), &EnvMean)> = cells
                .iter()
                .filter(|((_, ck, ct), _)| ck == k && ct == t)
                .collect();
            let values: Vec<EnvMean> = column.iter().map(|(_, v)| **v).collect();
            let flags = bold_in_column(&values, n_envs);
            column
                .into_iter()
                .zip(flags)
                .map(|((key, _), b)| (key.clone(), b))
                .collect::<Vec<_>>()
        })
        .collect();
    for label in methods {
        let row: Vec<String> = settings
            .iter()
            .map(|(k, t)| match cells.get(&(label.clone(), k.clone(), *t)) {
                None => "—".into(),
                Some((m, s, n)) => {
                    let text = if *n < n_envs {
                        let envs = if *n == 1 { "env" } else { "envs" };
                        format!("{} ({n} {envs})", fmt_pm(*m, *s))
                    } else {
                        fmt_pm(*m, *s)
                    };
                    if bold[&(label.clone(), k.clone(), *t)] {
                        format!("**{text}**")
                    } else {
                        text
                    }
                }
            })
            .collect();
        if row.iter().any(|c| c != "—") {
            let _ = writeln!(md, "| {label} | {} |", row.join(" | "));
        }
    }
    let _ = writeln!(md, "\n{}", bold_legend(cells.values(), n_envs));
}

/// Writes the report of the sweep in `args.dir`.
pub fn report(args: &ReportArgs) -> Result<Reported, ReportError> {
    let (groups, unfinished) = groups(&args.dir, args.last, args.partial, args.at)?;
    if groups.is_empty() {
        return Err(ReportError::Input(format!(
            "{}: the sweep has no {}runs",
            args.dir.display(),
            if args.partial { "finished " } else { "" }
        )));
    }
    let (b_method, b_kind, b_max) = baseline_filter(&args.baseline)?;
    let is_baseline = |g: &Group| {
        g.method == b_method && g.max == b_max && b_kind.as_ref().is_none_or(|k| *k == g.kind)
    };
    // Per env: the baseline's score, mean and S.E.M.
    let mut baseline: BTreeMap<String, (f64, Option<f64>)> = BTreeMap::new();
    for g in groups.iter().filter(|g| is_baseline(g)) {
        if baseline.insert(g.env.clone(), g.score()).is_some() {
            return Err(ReportError::Input(format!(
                "--baseline {}: more than one group of {} matches",
                args.baseline, g.env
            )));
        }
    }
    // Per env: the baseline's mean curve over its seeds, and its budget.
    let baseline_curve: BTreeMap<String, (MeanCurve, u64)> = groups
        .iter()
        .filter(|g| is_baseline(g))
        .map(|g| {
            let budget = g.runs.iter().map(|r| r.budget).min().unwrap_or(0);
            (g.env.clone(), (mean_curve(&g.runs), budget))
        })
        .collect();
    // The env steps the baseline's mean curve needed to reach a group's score: `Ok`
    // the step, `Err` the baseline's budget where it never did; `None` for the
    // baseline itself or an env without one.
    let baseline_steps = |g: &Group| -> Option<Result<f64, u64>> {
        if is_baseline(g) {
            return None;
        }
        let (curve, budget) = baseline_curve.get(&g.env)?;
        Some(steps_to_reach(curve, args.last, g.score().0).ok_or(*budget))
    };
    let percent = |g: &Group| -> Option<(f64, Option<f64>)> {
        let (b, sb) = *baseline.get(&g.env)?;
        let (m, s) = g.score();
        Some(percent_of(m, s, b, sb, is_baseline(g)))
    };
    let random = args.random.as_deref().map(random_returns).transpose()?;
    if let Some(r) = &random
        && let Some(env) = baseline.keys().find(|e| !r.contains_key(*e))
    {
        return Err(ReportError::Input(format!(
            "--random {}: no row for {env}",
            args.random.as_deref().unwrap_or(Path::new("")).display()
        )));
    }
    // `(R − R_random) / (R_baseline − R_random)` in percent (R_random a constant: its
    // own S.E.M., from 100 episodes, is left out).
    let normalised = |g: &Group| -> Option<(f64, Option<f64>)> {
        let r = *random.as_ref()?.get(&g.env)?;
        let (b, sb) = *baseline.get(&g.env)?;
        let (m, s) = g.score();
        Some(percent_of(m - r, s, b - r, sb, is_baseline(g)))
    };
    // A delayed group's score over its own method's score without delay (same env and
    // other settings), in percent.
    let retention = |g: &Group| -> Option<(f64, Option<f64>)> {
        if g.max == 0 {
            return None;
        }
        let own = groups
            .iter()
            .find(|o| o.max == 0 && o.env == g.env && o.method == g.method && o.extra == g.extra)?;
        let (m, s) = g.score();
        let (b, sb) = own.score();
        Some(percent_of(m, s, b, sb, false))
    };
    let envs: Vec<String> = {
        let mut v: Vec<String> = groups.iter().map(|g| g.env.clone()).collect();
        v.sort();
        v.dedup();
        v
    };
    let budgets: Vec<u64> = {
        let mut b: Vec<u64> = groups
            .iter()
            .flat_map(|g| g.runs.iter().map(|r| r.budget))
            .collect();
        b.sort();
        b.dedup();
        b
    };
    let seeds: usize = groups.iter().map(|g| g.runs.len()).max().unwrap_or(0);

    let figures_dir = args.dir.join("figures");
    fs::create_dir_all(&figures_dir).map_err(io(&figures_dir))?;
    let mut figures = Vec::new();
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Budget: {} env steps per run; up to {seeds} seeds per setting; a run's score is the mean of its last {} evaluation returns; ± is the S.E.M. over seeds (n/a for a single seed). Percent: of `{}` on the same env at the same budget (its ± includes the baseline's S.E.M., so it is n/a where either has a single seed). Baseline reached it at: the first env step at which the baseline's mean curve over its seeds, averaged over a trailing window of the same {} evaluations, reached the setting's score (`> budget`: it never did): how many env steps the baseline needed for what the setting scored at its budget.\n",
        budgets
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        args.last,
        args.baseline,
        args.last
    );
    if let Some(at) = args.at {
        let _ = writeln!(
            md,
            "Score at {at}: each run scored as above on its evaluations up to env step {at} (the last {} of them), mean ± S.E.M. over seeds; the figures mark that step with a dashed line.\n",
            args.last
        );
    }
    if !unfinished.is_empty() {
        let finished: usize = groups.iter().map(|g| g.runs.len()).sum();
        let _ = writeln!(
            md,
            "**A sweep under way:** {finished} of {} runs finished; the rest (listed at the end) are not in these numbers yet.\n",
            finished + unfinished.len()
        );
    }

    // Per env: every setting's score and percent.
    let mut csv = String::from(
        "env,delay_kind,delay_max,method,extra,seeds,score_mean,score_sem,percent,percent_sem,baseline_steps,runs",
    );
    if random.is_some() {
        csv.push_str(",normalised,normalised_sem,retention,retention_sem");
    }
    csv.push('\n');
    if let Some(r) = &random {
        let rs: Vec<String> = envs
            .iter()
            .filter_map(|e| r.get(e).map(|v| format!("{e} {v:.1}")))
            .collect();
        let _ = writeln!(
            md,
            "Normalised: `(R − R_random) / (R_baseline − R_random)` in percent, `R_random` the uniform random policy's mean return ({}; `--random`): 0 is a random policy, 100 the baseline, and an env whose baseline is barely above random no longer dominates an average. Retention: a delayed setting's score over the same method's own score without delay (— where that method has no undelayed run): what the method keeps under the delay, apart from what it does for sample efficiency.\n",
            rs.join(", ")
        );
    }
    let _ = writeln!(md, "#### Scores per env\n");
    let (extra_head, extra_rule) = if random.is_some() {
        (" normalised | retention |", "---|---|")
    } else {
        ("", "")
    };
    let (at_head, at_rule) = match args.at {
        Some(at) => (format!(" score at {at} |"), "---|"),
        None => (String::new(), ""),
    };
    let _ = writeln!(
        md,
        "| env | delay | method | seeds | score |{at_head} % of baseline |{extra_head} baseline reached it at |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|{at_rule}---|{extra_rule}---|");
    let pm = |v: Option<(f64, Option<f64>)>| v.map_or("—".into(), |(p, e)| fmt_pm(p, e));
    for g in &groups {
        let (m, s) = g.score();
        let pct = percent(g);
        let steps = baseline_steps(g);
        let extra_cells = if random.is_some() {
            format!(" {} | {} |", pm(normalised(g)), pm(retention(g)))
        } else {
            String::new()
        };
        let at_cell = match args.at {
            Some(_) => format!(" {} |", pm(g.score_at())),
            None => String::new(),
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} |{at_cell} {} |{extra_cells} {} |",
            g.env,
            g.delay(),
            g.label(),
            g.runs.len(),
            fmt_pm(m, s),
            pm(pct),
            match steps {
                None => "—".into(),
                Some(Ok(step)) => format!("{step:.0}"),
                Some(Err(budget)) => format!("> {budget}"),
            }
        );
        let _ = write!(
            csv,
            "{},{},{},{},\"{}\",{},{m:.3},{},{},{},{},{}",
            g.env,
            g.kind,
            g.max,
            g.method,
            g.extra,
            g.runs.len(),
            csv_field(s, 3),
            csv_field(pct.map(|(p, _)| p), 2),
            csv_field(pct.and_then(|(_, e)| e), 2),
            csv_field(steps.and_then(Result::ok), 0),
            g.runs
                .iter()
                .map(|r| r.name.as_str())
                .collect::<Vec<_>>()
                .join(" ")
        );
        if random.is_some() {
            let (n, r) = (normalised(g), retention(g));
            let _ = write!(
                csv,
                ",{},{},{},{}",
                csv_field(n.map(|(p, _)| p), 2),
                csv_field(n.and_then(|(_, e)| e), 2),
                csv_field(r.map(|(p, _)| p), 2),
                csv_field(r.and_then(|(_, e)| e), 2)
            );
        }
        csv.push('\n');
    }

    // Table-1 form: methods × delay settings, the percent averaged over envs.
    let mut settings: Vec<(String, u32)> = groups
        .iter()
        .filter(|g| g.max > 0)
        .map(|g| (g.kind.clone(), g.max))
        .collect();
    settings.sort();
    settings.dedup();
    let mut methods: Vec<String> = Vec::new();
    for g in &groups {
        if !methods.contains(&g.label()) {
            methods.push(g.label());
        }
    }
    // A score (`of`) of the groups `pick` chooses (one per env), averaged over the envs,
    // its S.E.M. from the per-env ones (none if any env has none), and how many envs it
    // averages.
    type Of<'a> = &'a dyn Fn(&Group) -> Option<(f64, Option<f64>)>;
    let env_mean_of = |of: Of, pick: &dyn Fn(&Group) -> bool| -> Option<EnvMean> {
        let per_env: Vec<(f64, Option<f64>)> =
            groups.iter().filter(|g| pick(g)).filter_map(of).collect();
        let n = per_env.len() as f64;
        (!per_env.is_empty()).then(|| {
            let mean = per_env.iter().map(|p| p.0).sum::<f64>() / n;
            let sem = per_env
                .iter()
                .map(|p| p.1.map(|e| e * e))
                .sum::<Option<f64>>()
                .map(|v| v.sqrt() / n);
            (mean, sem, per_env.len())
        })
    };
    let cells_of = |of: Of| -> BTreeMap<(String, String, u32), EnvMean> {
        let mut cells = BTreeMap::new();
        for label in &methods {
            for (kind, max) in &settings {
                let pick = |g: &Group| g.label() == *label && g.kind == *kind && g.max == *max;
                if let Some(cell) = env_mean_of(of, &pick) {
                    cells.insert((label.clone(), kind.clone(), *max), cell);
                }
            }
        }
        cells
    };
    // Without delay the kinds are one setting: each method's point at T = 0 in the
    // percent-vs-delay figures.
    let undelayed_of = |of: Of| -> BTreeMap<String, EnvMean> {
        methods
            .iter()
            .filter_map(|label| {
                let pick = |g: &Group| g.label() == *label && g.max == 0;
                env_mean_of(of, &pick).map(|c| (label.clone(), c))
            })
            .collect()
    };
    let cells = cells_of(&percent);
    table_form(
        &mut md,
        &format!(
            "Table 1 form: percent of the baseline, averaged over the envs ({})",
            envs.join(", ")
        ),
        &settings,
        &methods,
        &cells,
        envs.len(),
    );
    // With `--random`: the same on the normalised score, and each method's retention.
    let normalised_cells = random.as_ref().map(|_| cells_of(&normalised));
    if let Some(nc) = &normalised_cells {
        table_form(
            &mut md,
            &format!(
                "Table 1 form, normalised: `(R − R_random) / (R_baseline − R_random)` in percent, averaged over the envs ({})",
                envs.join(", ")
            ),
            &settings,
            &methods,
            nc,
            envs.len(),
        );
        table_form(
            &mut md,
            &format!(
                "Retention: each method's delayed score in percent of its own score without delay, averaged over the envs ({})",
                envs.join(", ")
            ),
            &settings,
            &methods,
            &cells_of(&retention),
            envs.len(),
        );
    }
    // The figures use the normalised score where there is one.
    let (fig_cells, undelayed, fig_what) = match &normalised_cells {
        Some(nc) => (nc, undelayed_of(&normalised), "normalised score"),
        None => (&cells, undelayed_of(&percent), "percent of baseline"),
    };
    // Per env and delay setting: the best method, and how it stands to the baseline.
    let mut best_rows = String::new();
    for env in &envs {
        for (kind, max) in &settings {
            let best = groups
                .iter()
                .filter(|g| g.env == *env && g.kind == *kind && g.max == *max)
                .filter_map(|g| percent(g).map(|p| (g, p)))
                .max_by(|a, b| a.1.0.total_cmp(&b.1.0));
            if let Some((g, (p, e))) = best {
                let (m, s) = g.score();
                let _ = writeln!(
                    best_rows,
                    "| {env} | {kind} {max} | {} | {} | {} | {} |",
                    g.label(),
                    g.runs.len(),
                    fmt_pm(m, s),
                    fmt_pm(p, e)
                );
            }
        }
    }
    if !best_rows.is_empty() {
        let _ = writeln!(
            md,
            "\n#### The best method per env and delay setting\n\n| env | delay | best method | seeds | score | % of baseline |\n|---|---|---|---|---|---|\n{best_rows}"
        );
    }

    // Figures: percent against T per delay kind; learning curves per env and setting.
    let mut kinds: Vec<String> = settings.iter().map(|(k, _)| k.clone()).collect();
    kinds.dedup();
    let mut figure_md = String::new();
    for kind in &kinds {
        let series: Vec<crate::plot::Series> = methods
            .iter()
            .filter_map(|label| {
                let mut pts: Vec<(f64, f64, f64)> = undelayed
                    .get(label)
                    .map(|(m, s, _)| (0.0, *m, s.unwrap_or(f64::NAN)))
                    .into_iter()
                    .collect();
                pts.extend(
                    settings
                        .iter()
                        .filter(|(k, _)| k == kind)
                        .filter_map(|(k, t)| {
                            fig_cells
                                .get(&(label.clone(), k.clone(), *t))
                                .map(|(m, s, _)| (f64::from(*t), *m, s.unwrap_or(f64::NAN)))
                        }),
                );
                // The seeds behind the points: fewest to most over their groups.
                let seeds = groups
                    .iter()
                    .filter(|g| g.label() == *label && (g.kind == *kind || g.max == 0))
                    .map(|g| g.runs.len());
                let (few, many) = (seeds.clone().min()?, seeds.max()?);
                let seeds = match (few, many) {
                    (1, 1) => "1 seed".to_owned(),
                    (a, b) if a == b => format!("{a} seeds"),
                    (a, b) => format!("{a}–{b} seeds"),
                };
                (!pts.is_empty()).then(|| (format!("{label} ({seeds})"), pts))
            })
            .collect();
        if series.is_empty() {
            continue;
        }
        let png = figures_dir.join(format!("percent-vs-delay-{kind}.png"));
        crate::plot::curves(
            &series,
            &png,
            &match &random {
                Some(_) => format!(
                    "{kind} delay: normalised score (0 random, 100 {})",
                    args.baseline
                ),
                None => format!("{kind} delay: percent of {}", args.baseline),
            },
            ("delay T (steps)", fig_what),
            None,
        )
        .map_err(|reason| ReportError::Figure {
            path: png.clone(),
            reason,
        })?;
        let _ = writeln!(
            figure_md,
            "![percent vs delay, {kind}]({})\n",
            relative(&png, &args.dir).display()
        );
        figures.push(png);
    }
    let mut curve_sets: Vec<(String, String, u32)> = groups
        .iter()
        .map(|g| (g.env.clone(), g.kind.clone(), g.max))
        .collect();
    curve_sets.sort();
    curve_sets.dedup();
    for (env, kind, max) in &curve_sets {
        let series: Vec<crate::plot::Series> = groups
            .iter()
            .filter(|g| g.env == *env && g.kind == *kind && g.max == *max)
            .map(|g| {
                // Mean ± S.E.M. over seeds at each evaluation step all runs have; one
                // seed: no band, hollow points.
                let pts = mean_curve(&g.runs)
                    .into_iter()
                    .map(|(s, m, e)| (s, m, e.unwrap_or(f64::NAN)))
                    .collect();
                let n = g.runs.len();
                let seeds = if n == 1 { "seed" } else { "seeds" };
                (format!("{} ({n} {seeds})", g.label()), pts)
            })
            .collect();
        let delay = if *max == 0 {
            "d0".to_owned()
        } else {
            format!("{kind}{max}")
        };
        let png = figures_dir.join(format!("curves-{env}-{delay}.png"));
        let title = format!(
            "{env} · {} · mean ± S.E.M. over seeds",
            if *max == 0 {
                "no delay".to_owned()
            } else {
                format!("{kind} delay {max}")
            }
        );
        let mark = args.at.map(|a| a as f64);
        crate::plot::curves(
            &series,
            &png,
            &title,
            ("env steps", "evaluation return"),
            mark,
        )
        .map_err(|reason| ReportError::Figure {
            path: png.clone(),
            reason,
        })?;
        let _ = writeln!(
            figure_md,
            "![{env} {delay}]({})\n",
            relative(&png, &args.dir).display()
        );
        figures.push(png);
    }
    let _ = writeln!(
        md,
        "\n#### Figures\n\nMean ± S.E.M. over seeds (in the percent figures, over envs \
         from the per-env S.E.M.s); a hollow point has none: one seed (in the percent \
         figures, an env with one seed).\n\n{figure_md}"
    );

    // The runs, their configs and the CPU kinds they ran on (an f32 run regenerates bit
    // for bit on the same kind only).
    let _ = writeln!(md, "#### Runs\n");
    let mut kinds: BTreeMap<&str, usize> = BTreeMap::new();
    for r in groups.iter().flat_map(|g| &g.runs) {
        *kinds
            .entry(r.cpu.as_deref().unwrap_or("not recorded"))
            .or_default() += 1;
    }
    let kinds: Vec<String> = kinds.iter().map(|(k, n)| format!("{k}: {n}")).collect();
    let _ = writeln!(
        md,
        "CPU kinds (model [the vector units that decide the kernels]), runs each: {}.\n",
        kinds.join("; ")
    );
    for g in &groups {
        let one_kind = g.runs.iter().all(|r| r.cpu == g.runs[0].cpu);
        let links: Vec<String> = g
            .runs
            .iter()
            .map(|r| {
                let cpu = if one_kind {
                    String::new()
                } else {
                    format!(", {}", r.cpu.as_deref().unwrap_or("CPU not recorded"))
                };
                format!(
                    "[seed {}]({}) ({:.1}{cpu})",
                    r.seed,
                    Path::new(&r.name).join("config.toml").display(),
                    r.score
                )
            })
            .collect();
        let on = if one_kind {
            format!(
                " · {}",
                g.runs[0].cpu.as_deref().unwrap_or("CPU not recorded")
            )
        } else {
            String::new()
        };
        let _ = writeln!(
            md,
            "- {} · {} · {}: {}{on}",
            g.env,
            g.delay(),
            g.label(),
            links.join(", ")
        );
    }

    if !unfinished.is_empty() {
        let _ = writeln!(md, "\n#### Not finished yet\n");
        for (name, progress) in &unfinished {
            if let Some((done, budget)) = progress {
                let _ = writeln!(md, "- {name}: {done} of {budget} env steps evaluated");
            }
        }
        let waiting: Vec<&str> = unfinished
            .iter()
            .filter(|(_, p)| p.is_none())
            .map(|(n, _)| n.as_str())
            .collect();
        match waiting.as_slice() {
            [] => {}
            [one] => {
                let _ = writeln!(md, "- {one}: not started");
            }
            [first, .., last] => {
                let _ = writeln!(
                    md,
                    "- {} runs not started, in the sweep's order from {first} to {last} (`sweep --dry-run` lists them)",
                    waiting.len()
                );
            }
        }
    }

    let markdown = args.dir.join("report.md");
    fs::write(&markdown, &md).map_err(io(&markdown))?;
    let csv_path = args.dir.join("report.csv");
    fs::write(&csv_path, &csv).map_err(io(&csv_path))?;
    if let Some(results) = &args.results {
        let section = args.section.clone().unwrap_or_else(|| {
            args.dir
                .file_name()
                .map_or("sweep".into(), |n| n.to_string_lossy().into_owned())
        });
        let base = results.parent().unwrap_or(Path::new("."));
        let prefix = relative(&args.dir, base);
        let prefixed = relink(&md, &prefix);
        splice(results, &section, &prefixed)?;
    }
    Ok(Reported {
        markdown,
        csv: csv_path,
        figures,
    })
}

/// The Markdown's relative links `](x)` made `](prefix/x)`.
fn relink(md: &str, prefix: &Path) -> String {
    let mut out = String::with_capacity(md.len());
    let mut rest = md;
    while let Some(at) = rest.find("](") {
        out.push_str(&rest[..at + 2]);
        rest = &rest[at + 2..];
        if !rest.starts_with("http") {
            out.push_str(&prefix.display().to_string());
            out.push('/');
        }
    }
    out.push_str(rest);
    out
}

/// Replaces what stands between the section's markers in `file` with `body`, or
/// appends the markers and `body` when the file has none; the rest stays as it is.
fn splice(file: &Path, section: &str, body: &str) -> Result<(), ReportError> {
    let begin = format!("<!-- report:{section} -->");
    let end = format!("<!-- /report:{section} -->");
    let text = match fs::read_to_string(file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(io(file)(e)),
    };
    let generated = format!(
        "{begin}\n<!-- generated by `delayrl-learner report`: edit outside the markers -->\n\n{body}\n{end}"
    );
    let new = match (text.find(&begin), text.find(&end)) {
        (Some(b), Some(e)) if b < e => {
            format!("{}{generated}{}", &text[..b], &text[e + end.len()..])
        }
        (None, None) => {
            let sep = if text.is_empty() || text.ends_with("\n\n") {
                ""
            } else if text.ends_with('\n') {
                "\n"
            } else {
                "\n\n"
            };
            format!("{text}{sep}{generated}\n")
        }
        _ => {
            return Err(ReportError::Input(format!(
                "{}: the markers of section {section} are broken (one missing, or in the wrong order)",
                file.display()
            )));
        }
    };
    let tmp = file.with_extension("md.tmp");
    fs::write(&tmp, new).map_err(io(&tmp))?;
    fs::rename(&tmp, file).map_err(io(file))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_returns_are_read_and_bad_files_named() {
        let dir = std::env::temp_dir().join(format!("delayrl-random-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("random.csv");
        fs::write(
            &file,
            "env,episodes,seed,return_mean,return_sem\nHopper-v4,100,0,18.5,0.3\nAnt-v4,100,0,-60.25,2.0\n",
        )
        .expect("csv");
        let r = random_returns(&file).expect("read");
        assert_eq!(r["Hopper-v4"], 18.5);
        assert_eq!(r["Ant-v4"], -60.25);
        for (text, said) in [
            ("env,mean\nHopper-v4,1\n", "no `return_mean` column"),
            (
                "env,return_mean\nHopper-v4,x\n",
                "line 2: return_mean `x` is not a number",
            ),
            ("env,return_mean\n", "no rows"),
        ] {
            fs::write(&file, text).expect("csv");
            let e = random_returns(&file).expect_err(text).to_string();
            assert!(e.contains("--random") && e.contains(said), "{text}: {e}");
        }
        let e = random_returns(&dir.join("none.csv")).expect_err("missing");
        assert!(e.to_string().contains("none.csv"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn mean_and_sem_of_seeds() {
        assert_eq!(mean_sem(&[2.0]), (2.0, None), "one seed has no S.E.M.");
        let (m, s) = mean_sem(&[1.0, 2.0, 3.0]);
        let s = s.expect("three seeds");
        assert!((m - 2.0).abs() < 1e-12 && (s - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(fmt_pm(2.0, None), "2.0 ± n/a");
        assert_eq!(fmt_pm(2.0, Some(0.25)), "2.0 ± 0.2");
    }

    #[test]
    fn a_percent_carries_the_baselines_spread() {
        // The baseline itself: 100 %, its own spread only.
        assert_eq!(
            percent_of(50.0, Some(5.0), 50.0, Some(5.0), true),
            (100.0, Some(10.0))
        );
        // Another group at half the baseline: √(2² + 0.5² · 4²) = √8 of 50.
        let (p, e) = percent_of(25.0, Some(2.0), 50.0, Some(4.0), false);
        let e = e.expect("both have an S.E.M.");
        assert!((p - 50.0).abs() < 1e-12 && (e - 200.0 * 8f64.sqrt() / 100.0).abs() < 1e-12);
        // A negative baseline is scaled by its size: the sign of the score stays.
        assert_eq!(
            percent_of(-10.0, Some(0.0), -20.0, Some(0.0), false),
            (-50.0, Some(0.0))
        );
        // One seed on either side: the percent is known, its S.E.M. is not.
        assert_eq!(percent_of(25.0, None, 50.0, Some(4.0), false), (50.0, None));
        assert_eq!(percent_of(25.0, Some(2.0), 50.0, None, false), (50.0, None));
        assert_eq!(percent_of(50.0, None, 50.0, None, true), (100.0, None));
    }

    #[test]
    fn the_baselines_steps_to_a_score_follow_its_mean_curve_and_window() {
        let run = |curve: &[(f64, f64)]| Run {
            name: "r".into(),
            seed: 0,
            curve: curve.to_vec(),
            score: 0.0,
            score_at: None,
            budget: 40,
            cpu: None,
        };
        // Two seeds; the second lacks step 30, so the mean curve skips it.
        let runs = [
            run(&[(10.0, 0.0), (20.0, 10.0), (30.0, 20.0), (40.0, 40.0)]),
            run(&[(10.0, 2.0), (20.0, 14.0), (40.0, 60.0)]),
        ];
        let mean = mean_curve(&runs);
        assert_eq!(
            mean.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(),
            [(10.0, 1.0), (20.0, 12.0), (40.0, 50.0)]
        );
        assert!(mean.iter().all(|p| p.2.is_some()), "two seeds: an S.E.M.");
        assert_eq!(mean_curve(&runs[..1])[0].2, None, "one seed: none");
        assert!(mean_curve(&[]).is_empty());
        // A window of one: the first step at or above the score.
        assert_eq!(steps_to_reach(&mean, 1, 12.0), Some(20.0));
        assert_eq!(steps_to_reach(&mean, 1, 12.5), Some(40.0));
        assert_eq!(steps_to_reach(&mean, 1, -5.0), Some(10.0));
        // A window of two: at 20 the mean of 1 and 12 (6.5), at 40 of 12 and 50 (31).
        assert_eq!(steps_to_reach(&mean, 2, 6.5), Some(20.0));
        assert_eq!(steps_to_reach(&mean, 2, 12.0), Some(40.0));
        // Above everything the baseline reached: never; a window of 0 counts as 1.
        assert_eq!(steps_to_reach(&mean, 2, 31.5), None);
        assert_eq!(steps_to_reach(&mean, 0, 50.0), Some(40.0));
        assert_eq!(steps_to_reach(&[], 3, 0.0), None);
    }

    #[test]
    fn bold_goes_to_the_best_over_every_env_and_those_within_its_sem() {
        // An average over one env, however high, is not compared with four-env ones.
        let cells = [(194.0, None, 4), (234.0, None, 3), (150.0, None, 4)];
        assert_eq!(bold_in_column(&cells, 4), [true, false, false]);
        // Within the best's S.E.M. is bold too; just outside it is not.
        let cells = [
            (90.0, Some(5.0), 4),
            (86.0, Some(1.0), 4),
            (84.0, Some(1.0), 4),
        ];
        assert_eq!(bold_in_column(&cells, 4), [true, true, false]);
        // Without an S.E.M., only ties with the best.
        let cells = [(90.0, None, 4), (90.0, None, 4), (89.9, None, 4)];
        assert_eq!(bold_in_column(&cells, 4), [true, true, false]);
        // No cell covers every env yet: none is bold.
        let cells = [(300.0, Some(1.0), 1), (100.0, Some(1.0), 2)];
        assert_eq!(bold_in_column(&cells, 4), [false, false]);
    }

    #[test]
    fn the_legend_names_the_fewer_envs_rule_only_where_a_cell_has_fewer() {
        let complete = [(90.0, Some(5.0), 4), (60.0, None, 4)];
        let legend = bold_legend(&complete, 4);
        assert!(legend.starts_with("Bold: per column, the best average over all 4 envs"));
        assert!(!legend.contains("fewer envs"), "{legend}");
        assert!(legend.ends_with("S.E.M."), "{legend}");
        let partial = [(90.0, Some(5.0), 4), (60.0, None, 2)];
        let legend = bold_legend(&partial, 4);
        assert!(legend.contains("an average over fewer envs"), "{legend}");
        assert!(legend.ends_with("is compared with none."), "{legend}");
    }

    #[test]
    fn the_baseline_filter_is_parsed_and_bad_ones_are_named() {
        assert_eq!(
            baseline_filter("method=vanilla,delay=0").expect("ok"),
            ("vanilla".into(), None, 0)
        );
        assert_eq!(
            baseline_filter("delay=fixed:4,method=augmented-mlp").expect("ok"),
            ("augmented-mlp".into(), Some("fixed".into()), 4)
        );
        for bad in ["method=vanilla", "delay=0", "method=v,delay=x", "speed=1"] {
            assert!(baseline_filter(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn links_are_made_relative_and_the_markers_keep_the_text_around() {
        assert_eq!(
            relative(Path::new("/a/b/c/d.png"), Path::new("/a/x")),
            PathBuf::from("../b/c/d.png")
        );
        assert_eq!(
            relink(
                "see [a](r/config.toml) and [b](https://x.org)",
                Path::new("results")
            ),
            "see [a](results/r/config.toml) and [b](https://x.org)"
        );
        let dir = std::env::temp_dir().join(format!("delayrl-splice-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("results.md");
        fs::write(&file, "# Results\n\nhand-written\n").expect("file");
        splice(&file, "t1", "first").expect("appended");
        splice(&file, "t1", "second").expect("replaced");
        let text = fs::read_to_string(&file).expect("file");
        assert!(text.starts_with("# Results\n\nhand-written\n"), "{text}");
        assert!(text.contains("second") && !text.contains("first"), "{text}");
        assert_eq!(text.matches("<!-- report:t1 -->").count(), 1);
        fs::write(&file, "<!-- /report:t1 -->\n<!-- report:t1 -->\n").expect("file");
        assert!(
            splice(&file, "t1", "x").is_err(),
            "broken markers are refused"
        );
        let _ = fs::remove_dir_all(&dir);
    }
}
