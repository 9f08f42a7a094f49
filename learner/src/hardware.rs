//! The hardware a run trains on: the `device`, `precision` and `learner_threads` config
//! keys, and how their `"auto"` values are resolved (once, at the start of a run, so
//! the run directory's `config.toml` records what was chosen).
//!
//! - `device = "auto"`: the first CUDA device when libtorch sees one, else the CPU.
//! - `precision = "auto"`: `bf16` on CUDA and on CPUs with AMX (read from
//!   `/proc/cpuinfo`), `f32` elsewhere.
//! - `learner_threads = "auto"`: see [`ThreadsChoice::resolve`].
//!
//! `$DELAYRL_TORCH_CUDA` ([`load_torch_cuda`]) names a `libtorch_cuda.so` to load
//! before the first CUDA query, for binaries not linked to it (the GPU check's bundle,
//! `deploy/gpu/`, runs against a host's own torch).

use std::fmt;
use std::sync::OnceLock;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use tch::Device;

use crate::params::Precision;

/// The `device` key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CUDA device 0 when one is usable, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// CUDA device `N` (`"cuda"` is `"cuda:0"`).
    Cuda(usize),
}

/// A hardware choice that cannot be honoured here.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HardwareError {
    /// A CUDA device was asked for and libtorch has none (or not that one).
    #[error(
        "device = \"cuda:{asked}\", but libtorch sees {available} CUDA device(s) (a CPU build of \
         libtorch, no GPU, or no driver); run `deploy/bootstrap.sh --cuda` on a GPU host, or set \
         device = \"cpu\""
    )]
    NoCuda {
        /// The device index asked for.
        asked: usize,
        /// Devices libtorch sees.
        available: usize,
    },
}

/// The variable naming a `libtorch_cuda.so` to load at start (see [`load_torch_cuda`]).
pub const TORCH_CUDA_ENV: &str = "DELAYRL_TORCH_CUDA";

/// Loads the library `$DELAYRL_TORCH_CUDA` names, once, before CUDA is first asked for:
/// libtorch's CUDA half registers its kernels and hooks when it is loaded, so a binary
/// built without it (linked to `libtorch_cpu` alone) sees the GPUs of a host whose torch
/// has one. Unset: nothing (the binary's own linking decides). A library that does not
/// load (no CUDA libraries on this host, say) is reported once on stderr and the run
/// goes on without CUDA. Returns whether it was loaded.
pub fn load_torch_cuda() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let Some(path) = std::env::var_os(TORCH_CUDA_ENV).filter(|p| !p.is_empty()) else {
            return false;
        };
        let Ok(c) =
            std::ffi::CString::new(std::os::unix::ffi::OsStrExt::as_bytes(path.as_os_str()))
        else {
            eprintln!("{TORCH_CUDA_ENV} holds a NUL byte: not loaded");
            return false;
        };
        // SAFETY: dlopen with a NUL-terminated path; RTLD_GLOBAL so its symbols resolve
        // for libtorch_cpu's dispatcher like a linked library's.
        let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
        if handle.is_null() {
            // SAFETY: dlerror returns the last error as a C string (or null).
            let why = unsafe { libc::dlerror() };
            let why = if why.is_null() {
                "unknown error".into()
            } else {
                // SAFETY: non-null, NUL-terminated, valid until the next dl call.
                unsafe { std::ffi::CStr::from_ptr(why) }
                    .to_string_lossy()
                    .into_owned()
            };
            eprintln!(
                "{TORCH_CUDA_ENV}={}: not loaded ({why}); CUDA is unavailable",
                path.to_string_lossy()
            );
            return false;
        }
        true
    })
}

impl DeviceChoice {
    /// The concrete device; an error when a CUDA device is asked for and missing.
    pub fn resolve(self) -> Result<Device, HardwareError> {
        load_torch_cuda();
        let available = if tch::Cuda::is_available() {
            tch::Cuda::device_count().max(0) as usize
        } else {
            0
        };
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Auto if available > 0 => Ok(Device::Cuda(0)),
            DeviceChoice::Auto => Ok(Device::Cpu),
            DeviceChoice::Cuda(i) if i < available => Ok(Device::Cuda(i)),
            DeviceChoice::Cuda(asked) => Err(HardwareError::NoCuda { asked, available }),
        }
    }

    /// The choice naming `device` exactly.
    pub fn of(device: Device) -> Self {
        match device {
            Device::Cuda(i) => DeviceChoice::Cuda(i),
            _ => DeviceChoice::Cpu,
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Auto => f.write_str("auto"),
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

impl std::str::FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceChoice::Cuda)
                .ok_or_else(|| {
                    format!(
                        "unknown device {other:?} (known: \"auto\", \"cpu\", \"cuda\", \"cuda:N\")"
                    )
                }),
        }
    }
}

impl Serialize for DeviceChoice {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for DeviceChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// The `precision` key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionChoice {
    /// `bf16` where the hardware computes it fast, else `f32`.
    #[default]
    Auto,
    /// `f32` everywhere.
    F32,
    /// Mixed precision with bf16 matmuls.
    Bf16,
}

impl PrecisionChoice {
    /// The concrete precision on `device`.
    pub fn resolve(self, device: Device) -> Precision {
        match self {
            PrecisionChoice::F32 => Precision::F32,
            PrecisionChoice::Bf16 => Precision::Bf16,
            PrecisionChoice::Auto => match device {
                Device::Cpu if !cpu_has_bf16() => Precision::F32,
                _ => Precision::Bf16,
            },
        }
    }

    /// The choice naming `precision` exactly.
    pub fn of(precision: Precision) -> Self {
        match precision {
            Precision::F32 => PrecisionChoice::F32,
            Precision::Bf16 => PrecisionChoice::Bf16,
        }
    }
}

/// True when this CPU computes bf16 matmuls fast enough for `precision = "auto"` to
/// pick them: AMX-BF16 (MKL's product; measured 2.5–3× faster than f32 on an Intel
/// Xeon) or AVX-512 BF16 (delayrl's own product, `delayrl_nn::dpbf16`; measured 3.3× the
/// f32 update on an AMD EPYC Zen 5, where MKL's bf16 product had been no faster than
/// f32; `docs/benchmarks.md`, issue 34).
pub fn cpu_has_bf16() -> bool {
    delayrl_nn::blas::has_amx_bf16() || delayrl_nn::dpbf16::available()
}

/// The value of the first `name : value` line of `/proc/cpuinfo`'s text.
fn cpuinfo_field<'a>(info: &'a str, name: &str) -> Option<&'a str> {
    info.lines()
        .filter_map(|l| l.split_once(':'))
        .find(|(k, _)| k.trim() == name)
        .map(|(_, v)| v.trim())
}

/// The vector units that decide which kernels libtorch and MKL take, so which bits an
/// f32 run gives and how fast bf16 is: the ones of these this CPU has.
pub const RESULT_FLAGS: [&str; 4] = ["avx2", "avx512f", "avx512_bf16", "amx_bf16"];

/// This CPU's model name (`/proc/cpuinfo`), `unknown` off Linux.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| cpuinfo_field(&info, "model name").map(str::to_owned))
        .unwrap_or_else(|| "unknown".into())
}

/// This CPU's family, model and stepping numbers (`/proc/cpuinfo`), which tell apart
/// generations that share a model name (a virtual `AMD EPYC` is Zen 1 at family 23
/// model 1, Zen 2 at 23/49, Zen 3 at 25/1) and so their kernels' speed and bits.
pub fn cpu_id() -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let family = cpuinfo_field(&info, "cpu family")?;
    let model = cpuinfo_field(&info, "model")?;
    let stepping = cpuinfo_field(&info, "stepping").unwrap_or("?");
    Some(format!("family {family} model {model} stepping {stepping}"))
}

/// Which of [`RESULT_FLAGS`] this CPU has, in that order.
pub fn cpu_flags() -> Vec<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags = cpuinfo_field(&info, "flags").unwrap_or_default();
    RESULT_FLAGS
        .into_iter()
        .filter(|u| flags.split_whitespace().any(|f| f == *u))
        .map(str::to_owned)
        .collect()
}

/// A CPU as a run's record names it: its model, its [`cpu_id`] where known and its
/// [`RESULT_FLAGS`], e.g. `AMD EPYC (family 23 model 1 stepping 2) [avx2]`.
pub fn kind_of(model: &str, id: Option<&str>, flags: &[String]) -> String {
    match id {
        Some(id) => format!("{model} ({id}) [{}]", flags.join(" ")),
        None => format!("{model} [{}]", flags.join(" ")),
    }
}

/// This CPU as a run's record names it ([`kind_of`]); `unknown` off Linux.
pub fn cpu_kind() -> String {
    if !std::path::Path::new("/proc/cpuinfo").exists() {
        return "unknown".into();
    }
    kind_of(&cpu_model(), cpu_id().as_deref(), &cpu_flags())
}

/// Cores this process may run on.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The `learner_threads` key: a number, or `"auto"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ThreadsChoice {
    /// Chosen from the cores (see [`ThreadsChoice::resolve`]).
    #[default]
    Auto,
    /// Exactly this many threads.
    Fixed(i32),
}

impl ThreadsChoice {
    /// The learner's threads: a fixed number as given. On the CPU fast path (`fast`)
    /// they split each update (the agent's own pool); on the autograd path they are
    /// libtorch's intra-op threads. `"auto"`: one on a GPU (which leaves the CPU little
    /// to do); on the fast path every core this process may use, local actor processes
    /// or not; on the autograd path those cores less one for each actor process sharing
    /// the host (`local_actors`), at least one.
    ///
    /// Why the fast path ignores local actors: they act at the learner's pace (the
    /// update ratio holds them back), so they take a small share of a core, and a
    /// worker the OS holds off a core leaves its part of the update to the others
    /// ([`delayrl_nn::pool`]). Measured on two cores (`docs/benchmarks.md`): a
    /// distributed `train` with one actor process ran 1.7–1.8× faster with two learner
    /// threads than with one. libtorch's OpenMP threads wait for each other instead, so
    /// the autograd path keeps the actors' cores free.
    pub fn resolve(self, device: Device, local_actors: usize, fast: bool) -> i32 {
        match self {
            ThreadsChoice::Fixed(n) => n,
            ThreadsChoice::Auto if device != Device::Cpu => 1,
            ThreadsChoice::Auto if fast => available_cores() as i32,
            ThreadsChoice::Auto => available_cores().saturating_sub(local_actors).max(1) as i32,
        }
    }
}

impl Serialize for ThreadsChoice {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ThreadsChoice::Auto => s.serialize_str("auto"),
            ThreadsChoice::Fixed(n) => s.serialize_i64(i64::from(*n)),
        }
    }
}

impl<'de> Deserialize<'de> for ThreadsChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(i64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(n) if (1..=1024).contains(&n) => Ok(ThreadsChoice::Fixed(n as i32)),
            Raw::N(n) => Err(serde::de::Error::custom(format!(
                "learner_threads must be between 1 and 1024 or \"auto\", got {n}"
            ))),
            Raw::S(s) if s == "auto" => Ok(ThreadsChoice::Auto),
            Raw::S(s) => Err(serde::de::Error::custom(format!(
                "learner_threads must be a number or \"auto\", got {s:?}"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_print_and_resolve() {
        for (text, want) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("cuda", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(text.parse::<DeviceChoice>(), Ok(want));
        }
        assert_eq!(DeviceChoice::Cuda(0).to_string(), "cuda:0");
        assert!(
            "gpu"
                .parse::<DeviceChoice>()
                .expect_err("unknown")
                .contains("cuda:N")
        );
        assert!("cuda:x".parse::<DeviceChoice>().is_err());
        assert_eq!(DeviceChoice::Cpu.resolve(), Ok(Device::Cpu));
        if !tch::Cuda::is_available() {
            assert_eq!(DeviceChoice::Auto.resolve(), Ok(Device::Cpu));
            let e = DeviceChoice::Cuda(1).resolve().expect_err("no CUDA here");
            assert!(e.to_string().contains("cuda:1"), "{e}");
        }
        assert_eq!(
            PrecisionChoice::F32.resolve(Device::Cuda(0)),
            Precision::F32
        );
        assert_eq!(
            PrecisionChoice::Auto.resolve(Device::Cuda(0)),
            Precision::Bf16
        );
        let cpu = PrecisionChoice::Auto.resolve(Device::Cpu);
        assert_eq!(cpu == Precision::Bf16, cpu_has_bf16());
        assert_eq!(ThreadsChoice::Fixed(3).resolve(Device::Cpu, 8, true), 3);
        assert_eq!(ThreadsChoice::Auto.resolve(Device::Cpu, 10_000, false), 1);
        assert_eq!(
            ThreadsChoice::Auto.resolve(Device::Cpu, 0, false) as usize,
            available_cores()
        );
        assert_eq!(
            ThreadsChoice::Auto.resolve(Device::Cpu, 1, false) as usize,
            available_cores().saturating_sub(1).max(1)
        );
        assert_eq!(
            ThreadsChoice::Auto.resolve(Device::Cpu, 0, true) as usize,
            available_cores()
        );
        assert_eq!(
            ThreadsChoice::Auto.resolve(Device::Cpu, 10_000, true) as usize,
            available_cores()
        );
        assert_eq!(ThreadsChoice::Auto.resolve(Device::Cuda(0), 0, false), 1);
    }
}
