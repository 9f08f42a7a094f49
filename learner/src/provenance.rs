//! `provenance.json`: what made a run. The code (git commit, whether the sources
//! differed from it, the crate and rustc versions), the libraries the process ran
//! (libtorch, MuJoCo, MKL), the CPU (its model and the vector units that decide which
//! kernels run, so which bits an f32 run gives) and the resolved hardware settings
//! (device, precision, learner threads), with the start and end times.
//!
//! Written when a run starts; a resumed run keeps the file and appends what resumed it
//! (a run resumed on another CPU kind or at another commit says so); `finished` is set
//! when every env step is in. Its own file, not a table of `config.toml`, so that
//! configs stay loadable and comparable whatever made them.

use std::path::Path;
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;

/// The file's name in a run directory.
pub const FILE: &str = "provenance.json";

/// What one process that ran (part of) a run was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Session {
    /// The git commit the binary was built at (`unknown` outside a git checkout).
    pub commit: String,
    /// Whether the binary's sources differed from `commit` (`null`: not known).
    pub dirty: Option<bool>,
    /// The crate version.
    pub delayrl: String,
    /// `rustc --version` of the build.
    pub rustc: String,
    /// The libtorch the process loaded (its Python package's `__version__`).
    pub libtorch: String,
    /// MuJoCo's `mj_versionString`.
    pub mujoco: String,
    /// MKL's version string, where libtorch carries MKL (`null`: none found).
    pub mkl: Option<String>,
    /// `/proc/cpuinfo`'s model name.
    pub cpu_model: String,
    /// Its family, model and stepping numbers (`null`: not known), which tell apart
    /// CPUs of one model name.
    #[serde(default)]
    pub cpu_id: Option<String>,
    /// Which of `avx2`, `avx512f`, `avx512_bf16`, `amx_bf16` the CPU has.
    pub cpu_flags: Vec<String>,
    /// The resolved device (`cpu`, `cuda:0`).
    pub device: String,
    /// The resolved precision (`f32`, `bf16`).
    pub precision: String,
    /// The resolved learner threads.
    pub learner_threads: i64,
}

/// A resume of the run: the process that went on and where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Resume {
    /// The env step it went on from.
    pub at_step: u64,
    /// When (UTC).
    pub time: String,
    /// The process.
    #[serde(flatten)]
    pub session: Session,
}

/// A run's provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The process that started the run.
    #[serde(flatten)]
    pub session: Session,
    /// When the run started (UTC, RFC 3339).
    pub started: String,
    /// When every env step was in (UTC); `null` while the run is unfinished.
    pub finished: Option<String>,
    /// Each resume, in order.
    #[serde(default)]
    pub resumes: Vec<Resume>,
    /// For a run made before runs recorded their provenance: how this record was
    /// made afterwards and which of its values are recorded, inferred or unknown
    /// (`deploy/experiments/backfill_provenance.py`); absent in a run's own record.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backfilled: Option<serde_json::Value>,
}

impl Session {
    /// Its CPU kind, as `report` and sweep records name it.
    pub fn cpu_kind(&self) -> String {
        crate::hardware::kind_of(&self.cpu_model, self.cpu_id.as_deref(), &self.cpu_flags)
    }
}

impl Provenance {
    /// The CPU kind of the run's first process, as `report` and sweep records name it.
    pub fn cpu_kind(&self) -> String {
        self.session.cpu_kind()
    }

    /// The CPU kinds of every process of the run, first one first, each once.
    pub fn cpu_kinds(&self) -> Vec<String> {
        let mut kinds = vec![self.cpu_kind()];
        for r in &self.resumes {
            let k = r.session.cpu_kind();
            if !kinds.contains(&k) {
                kinds.push(k);
            }
        }
        kinds
    }
}

/// Errors reading or writing `provenance.json`.
#[derive(Debug, thiserror::Error)]
pub enum ProvenanceError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The file is not a provenance record.
    #[error("{path}: not a provenance record: {reason}")]
    Malformed {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Reads `run_dir/provenance.json`; `Ok(None)` when the run has none.
pub fn read(run_dir: &Path) -> Result<Option<Provenance>, ProvenanceError> {
    let path = run_dir.join(FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(ProvenanceError::Io { path, source }),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| ProvenanceError::Malformed {
            path,
            reason: e.to_string(),
        })
}

fn write(run_dir: &Path, p: &Provenance) -> Result<(), ProvenanceError> {
    let path = run_dir.join(FILE);
    let text = serde_json::to_string_pretty(p).expect("invariant: provenance serialises") + "\n";
    // Whole or not at all: a run killed while writing keeps the previous record.
    let tmp = run_dir.join(format!("{FILE}.tmp"));
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, &path))
        .map_err(|source| ProvenanceError::Io { path, source })
}

/// This process, running `cfg` (resolved: concrete device, precision and threads).
pub fn this_session(cfg: &TrainConfig) -> Session {
    Session {
        commit: env!("DELAYRL_COMMIT").into(),
        dirty: match env!("DELAYRL_DIRTY") {
            "true" => Some(true),
            "false" => Some(false),
            _ => None,
        },
        delayrl: env!("CARGO_PKG_VERSION").into(),
        rustc: env!("DELAYRL_RUSTC").into(),
        libtorch: libtorch_version(),
        mujoco: delayrl_common::env::mujoco::mujoco_version(),
        mkl: mkl_version(),
        cpu_model: crate::hardware::cpu_model(),
        cpu_id: crate::hardware::cpu_id(),
        cpu_flags: crate::hardware::cpu_flags(),
        device: cfg.agent.device.to_string(),
        precision: serde_json::to_value(cfg.agent.precision)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_else(|| "unknown".into()),
        learner_threads: i64::from(cfg.learner_threads()),
    }
}

/// Records the start of a run in `run_dir`: a new record, or (`resumed_at`: the env step a
/// resumed run goes on from) a resume appended to the record there. A resumed run that
/// has none (made before provenance was recorded) gets one that says it started unseen.
pub fn started(
    run_dir: &Path,
    cfg: &TrainConfig,
    resumed_at: Option<u64>,
) -> Result<(), ProvenanceError> {
    let session = this_session(cfg);
    let now = utc(SystemTime::now());
    let record = match (resumed_at, read(run_dir)?) {
        (Some(at_step), Some(mut p)) => {
            p.finished = None;
            p.resumes.push(Resume {
                at_step,
                time: now,
                session,
            });
            p
        }
        (Some(at_step), None) => Provenance {
            session: Session {
                commit: "unknown".into(),
                dirty: None,
                delayrl: "unknown".into(),
                rustc: "unknown".into(),
                libtorch: "unknown".into(),
                mujoco: "unknown".into(),
                mkl: None,
                cpu_model: "unknown".into(),
                cpu_id: None,
                cpu_flags: Vec::new(),
                ..session.clone()
            },
            started: "unknown".into(),
            finished: None,
            resumes: vec![Resume {
                at_step,
                time: now,
                session,
            }],
            backfilled: None,
        },
        (None, _) => Provenance {
            session,
            started: now,
            finished: None,
            resumes: Vec::new(),
            backfilled: None,
        },
    };
    write(run_dir, &record)
}

/// Records that every env step of the run in `run_dir` is in.
pub fn finished(run_dir: &Path) -> Result<(), ProvenanceError> {
    let Some(mut p) = read(run_dir)? else {
        return Ok(());
    };
    p.finished = Some(utc(SystemTime::now()));
    write(run_dir, &p)
}

/// The version of the libtorch this process loaded: the `__version__` of the Python
/// package it came from (`torch/version.py` beside `torch/lib/`), or its `build-version`
/// file (a libtorch archive); `unknown (PATH)` when neither is there.
pub fn libtorch_version() -> String {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let Some(lib) = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .find(|p| {
            Path::new(p)
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("libtorch_cpu.so"))
        })
    else {
        return "unknown (libtorch_cpu not loaded)".into();
    };
    let root = Path::new(lib).parent().and_then(Path::parent);
    let from_py = root
        .and_then(|r| std::fs::read_to_string(r.join("version.py")).ok())
        .and_then(|text| {
            text.lines()
                .find_map(|l| l.strip_prefix("__version__ = "))
                .map(|v| v.trim().trim_matches(['\'', '"']).to_owned())
        });
    let from_file = || {
        root.and_then(|r| std::fs::read_to_string(r.join("build-version")).ok())
            .map(|v| v.trim().to_owned())
    };
    from_py
        .or_else(from_file)
        .unwrap_or_else(|| format!("unknown ({lib})"))
}

/// MKL's version string, where the loaded libtorch carries MKL (`MKL_Get_Version_String`
/// among the process's symbols).
pub fn mkl_version() -> Option<String> {
    // SAFETY: dlsym on the default scope with a NUL-terminated name; the symbol, when
    // found, is MKL's `void MKL_Get_Version_String(char *buffer, int len)`, which writes
    // at most `len` bytes, NUL-terminated.
    unsafe {
        let f = libc::dlsym(libc::RTLD_DEFAULT, c"MKL_Get_Version_String".as_ptr());
        if f.is_null() {
            return None;
        }
        let f: extern "C" fn(*mut libc::c_char, libc::c_int) = std::mem::transmute(f);
        let mut buf = [0 as libc::c_char; 256];
        f(buf.as_mut_ptr(), buf.len() as libc::c_int);
        buf[buf.len() - 1] = 0;
        let s = std::ffi::CStr::from_ptr(buf.as_ptr()).to_string_lossy();
        Some(s.trim().to_owned())
    }
}

/// `t` as RFC 3339 UTC to the second, e.g. `2026-12-25T01:41:44Z`.
pub fn utc(t: SystemTime) -> String {
    let secs = t
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Days since 1970-01-01 to a civil date (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn times_are_utc_dates() {
        let at = |s: u64| utc(SystemTime::UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01T00:00:00Z");
        // 2000-02-29 (a leap day of a century leap year) and the day after.
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(at(951_868_799), "2000-02-29T23:59:59Z");
        assert_eq!(at(951_868_800), "2000-03-01T00:00:00Z");
        assert_eq!(at(1_798_162_904), "2026-12-25T01:41:44Z");
    }

    #[test]
    fn this_process_names_its_libraries_and_cpu() {
        let cfg = TrainConfig::default().resolved(0).expect("cpu resolves");
        let s = this_session(&cfg);
        assert!(
            s.libtorch.starts_with(|c: char| c.is_ascii_digit()),
            "libtorch version read from the loaded library's package: {}",
            s.libtorch
        );
        assert!(s.mujoco.starts_with('3'), "MuJoCo 3: {}", s.mujoco);
        assert!(s.rustc.starts_with("rustc "), "{}", s.rustc);
        assert!(
            s.commit == "unknown" || (s.commit.len() == 40 && s.dirty.is_some()),
            "a commit is 40 hex digits with a dirty flag: {} {:?}",
            s.commit,
            s.dirty
        );
        assert_eq!(s.device, "cpu");
        assert!(s.learner_threads >= 1);
        if std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|c| c.contains(" avx2")) {
            assert!(s.cpu_flags.iter().any(|f| f == "avx2"), "{:?}", s.cpu_flags);
        }
    }

    #[test]
    fn a_resume_is_appended_and_a_finish_recorded() {
        let scratch = |name: &str| {
            let d =
                std::env::temp_dir().join(format!("delayrl-prov-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).expect("dir");
            d
        };
        let dir = scratch("a");
        let cfg = TrainConfig::default().resolved(0).expect("cpu resolves");
        started(&dir, &cfg, None).expect("start");
        let first = read(&dir).expect("read").expect("written");
        assert!(first.resumes.is_empty() && first.finished.is_none());
        started(&dir, &cfg, Some(5000)).expect("resume");
        finished(&dir).expect("finish");
        let p = read(&dir).expect("read").expect("kept");
        assert_eq!(p.session, first.session, "the start is kept on resume");
        assert_eq!(p.started, first.started);
        assert_eq!(p.resumes.len(), 1);
        assert_eq!(p.resumes[0].at_step, 5000);
        assert!(p.finished.is_some());
        assert_eq!(p.cpu_kinds().len(), 1, "one CPU kind: {:?}", p.cpu_kinds());
        // A resume of a run that never had a record says it started unseen.
        let old = scratch("b");
        started(&old, &cfg, Some(7000)).expect("resume without a record");
        let p = read(&old).expect("read").expect("written");
        assert_eq!(p.started, "unknown");
        assert_eq!(p.session.commit, "unknown");
        assert_eq!(p.resumes[0].at_step, 7000);
        // A broken record is named, not replaced.
        std::fs::write(old.join(FILE), "{").expect("write");
        let e = started(&old, &cfg, Some(8000)).expect_err("malformed");
        assert!(e.to_string().contains("not a provenance record"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_dir_all(&old);
    }
}
