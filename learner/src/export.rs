//! `delayrl-learner export`: a trained run's deterministic actor as files that run
//! without the learner (`docs/policy-export.md` is the format's reference):
//!
//! - `policy.safetensors`: the actor network's weights (the snapshot's tensors, `f32`);
//! - `policy.json`: the typed policy spec, the input row's layout, the network's parts;
//! - `policy.pt`: a TorchScript trace of the deterministic actor over input rows;
//! - `reference.json`: episodes of the run's env acted by the learner's own actor, per
//!   step the inputs and the action, to check any port of the policy against (none for
//!   an external env, which the learner cannot step).

use std::fs;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use delayrl_actor::policy::{PolicyNet, SnapshotError, SnapshotPolicy, decode_tensors};
use delayrl_actor::{Actor, Policy};
use delayrl_nn::method::{Algo, Aux, SequenceModel};
use delayrl_nn::nets::Activation;

use crate::config::{ConfigError, TrainConfig};
use crate::snapshot::{SnapshotMeta, snapshot};
use crate::train::{self, TrainError};

/// The format tag of `policy.json`.
pub const FORMAT: &str = "delayrl.policy/1";

/// What to export.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// The run directory.
    #[arg(long)]
    pub run: PathBuf,
    /// The checkpoint written at this env step (default: the newest).
    #[arg(long)]
    pub checkpoint: Option<u64>,
    /// The folder to write into (created; the export's files in it are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Steps of the reference episodes (an episode that ends is followed by the next).
    #[arg(long, default_value_t = 200)]
    pub reference_steps: usize,
    /// Seed of the reference episode's env.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Errors of an export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The run's config.
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    /// The run or its checkpoint.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The policy could not be rebuilt from the checkpoint's weights (a bug).
    #[error("the checkpoint's policy: {0}")]
    Snapshot(#[from] SnapshotError),
    /// libtorch failed to write a file or to trace the actor.
    #[error("{}: {source}", path.display())]
    Torch {
        /// The file.
        path: PathBuf,
        /// What libtorch said.
        #[source]
        source: tch::TchError,
    },
    /// A file could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The reference episode's env failed.
    #[error("the reference episode: {0}")]
    Env(#[from] delayrl_common::env::EnvError),
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The folder.
    pub out: PathBuf,
    /// The checkpoint folder read.
    pub checkpoint: PathBuf,
    /// Its env steps.
    pub env_steps: u64,
    /// Steps of the reference episodes (0: none written, an external env's run).
    pub reference_steps: usize,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Writes `bytes` to `path` through a temporary file beside it, so a failed export
/// leaves no half-written file under the final name.
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ExportError> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(io(&tmp))?;
    fs::rename(&tmp, path).map_err(io(path))
}

/// Exports the run as [`ExportArgs`] says.
pub fn export(args: &ExportArgs) -> Result<Exported, ExportError> {
    let config = args.run.join("config.toml");
    if !config.is_file() {
        return Err(TrainError::Missing(format!(
            "{} is not a run directory (no {})",
            args.run.display(),
            config.display()
        ))
        .into());
    }
    let mut cfg = TrainConfig::load(Some(&config), &[])?;
    // Acting runs on the CPU: a GPU run exports on any machine.
    cfg.agent.device = crate::hardware::DeviceChoice::Cpu;
    tch::set_num_threads(cfg.torch_threads());
    let mut agent = train::build_agent(&cfg)?;
    let (state, checkpoint) = match args.checkpoint {
        Some(step) => train::load_checkpoint_at(&args.run, step, &mut agent)?,
        None => train::load_checkpoint_from(&args.run, &mut agent)?,
    };
    // The run's name (its directory's), for the record: a run id has the serving
    // process's id in it, which an export has not.
    let run_id = args
        .run
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "run".to_owned());
    let snap = snapshot(
        &agent,
        &cfg,
        SnapshotMeta {
            run_id: &run_id,
            version: state.policy_version,
            env_steps: state.env_steps,
            warmup: false,
        },
    );
    let policy = SnapshotPolicy::from_snapshot(&snap, cfg.run.seed)?;
    fs::create_dir_all(&args.out).map_err(io(&args.out))?;

    // Weights: the snapshot's tensors by name, in name order.
    let mut tensors: Vec<(String, tch::Tensor)> = decode_tensors(&snap)?.into_iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let weights = args.out.join("policy.safetensors");
    let tmp = weights.with_extension("tmp");
    tch::Tensor::write_safetensors(&tensors, &tmp).map_err(|source| ExportError::Torch {
        path: tmp.clone(),
        source,
    })?;
    fs::rename(&tmp, &weights).map_err(io(&weights))?;

    let checkpoint_name = checkpoint
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let spec = policy_json(
        policy.net(),
        &cfg,
        &run_id,
        state.env_steps,
        &checkpoint_name,
        &tensors,
    );
    write_file(
        &args.out.join("policy.json"),
        serde_json::to_string_pretty(&spec)
            .expect("invariant: JSON values serialise")
            .as_bytes(),
    )?;

    let module = args.out.join("policy.pt");
    let tmp = module.with_extension("tmp");
    let traced = policy.trace().map_err(|source| ExportError::Torch {
        path: module.clone(),
        source,
    })?;
    traced.save(&tmp).map_err(|source| ExportError::Torch {
        path: tmp.clone(),
        source,
    })?;
    fs::rename(&tmp, &module).map_err(io(&module))?;

    // An external env cannot be stepped here: its export has no reference.
    let reference_path = args.out.join("reference.json");
    let n = if cfg.env.is_external() {
        match fs::remove_file(&reference_path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(io(&reference_path)(e));
            }
            _ => 0,
        }
    } else {
        let steps = reference(&mut agent, policy.net(), &cfg, args)?;
        let reference = json!({"deterministic": true, "seed": args.seed, "steps": steps});
        write_file(
            &reference_path,
            serde_json::to_string(&reference)
                .expect("invariant: JSON values serialise")
                .as_bytes(),
        )?;
        steps.len()
    };
    Ok(Exported {
        out: args.out.clone(),
        checkpoint,
        env_steps: state.env_steps,
        reference_steps: n,
    })
}

/// `reference_steps` steps of the run's env (one episode after the other), acted by
/// the learner's own actor (deterministic).
fn reference(
    agent: &mut crate::agent::Agent,
    net: &PolicyNet,
    cfg: &TrainConfig,
    args: &ExportArgs,
) -> Result<Vec<Value>, ExportError> {
    let mut actor = Actor::new(
        0,
        &cfg.env,
        1,
        args.seed,
        cfg.history_len(),
        cfg.window_len(),
    )?;
    let mut steps = Vec::new();
    let mut row = Vec::new();
    let (mut episode, mut t) = (0u64, 0u64);
    for _ in 0..args.reference_steps {
        let inputs = actor.inputs();
        let action = agent.act(&inputs, true);
        net.export_rows(&inputs, &mut row);
        let mut step = json!({
            "episode": episode,
            "t": t,
            "obs": inputs.obs,
            "delay": inputs.delay[0],
            "input": row,
            "action": action,
        });
        if t == 0 {
            step["first_obs"] = json!(inputs.obs);
        }
        steps.push(step);
        // An episode that ends goes on with the next (the env resets at once).
        if actor.step(&action, 0)?.finished.is_empty() {
            t += 1;
        } else {
            (episode, t) = (episode + 1, 0);
        }
    }
    Ok(steps)
}

/// `policy.json` (see `docs/policy-export.md`).
fn policy_json(
    net: &PolicyNet,
    cfg: &TrainConfig,
    run_id: &str,
    env_steps: u64,
    checkpoint: &str,
    tensors: &[(String, tch::Tensor)],
) -> Value {
    let spec = net.spec();
    let mut layout = Vec::new();
    let mut offset = 0;
    for (name, length, shape) in net.row_layout() {
        let mut slice = json!({"name": name, "offset": offset, "length": length});
        match name {
            "history" | "window_actions" => slice["transform"] = json!("normalise-action"),
            "delay" => {
                slice["transform"] = json!("divide");
                slice["by"] = json!(f64::from(net.delay_scale()));
            }
            _ => slice["transform"] = json!("identity"),
        }
        if shape.len() > 1 {
            slice["shape"] = json!(shape);
        }
        layout.push(slice);
        offset += length;
    }
    // The layers of every MLP of the network, by the names their weights carry.
    let layers = |prefix: &str| -> Vec<String> {
        let mut names: Vec<String> = tensors
            .iter()
            .filter_map(|(n, _)| {
                n.strip_prefix(prefix)?
                    .strip_suffix("/weight")
                    .filter(|l| l.starts_with('l') && l[1..].parse::<u32>().is_ok())
                    .map(|l| format!("{prefix}{l}"))
            })
            .collect();
        names.sort_by_key(|n| {
            n.rsplit('l')
                .next()
                .and_then(|i| i.parse::<u32>().ok())
                .unwrap_or(0)
        });
        names
    };
    let mut mlps = serde_json::Map::new();
    mlps.insert("head".into(), json!(layers("actor/head/")));
    let aux = match spec.method.aux() {
        Aux::None => "none",
        Aux::Prediction { .. } => {
            mlps.insert("predictor".into(), json!(layers("actor/predictor/")));
            "predictor"
        }
        Aux::Encoding { .. } => {
            mlps.insert("encoder".into(), json!(layers("actor/encoder/")));
            mlps.insert("decoder".into(), json!(layers("actor/decoder/")));
            "encoder"
        }
    };
    let trunk = match spec.method.sequence_model() {
        None => "flat",
        Some(SequenceModel::Gru) => "gru",
        Some(SequenceModel::Attention) => "attention",
    };
    json!({
        "format": FORMAT,
        "run": run_id,
        "env_steps": env_steps,
        "checkpoint": checkpoint,
        "method": spec.method.to_string(),
        "algo": spec.algo.to_string(),
        "obs_dim": spec.obs_dim,
        "action_dim": spec.action_dim,
        "history": spec.history,
        "window": spec.window,
        "hidden": spec.hidden,
        "activation": match spec.activation {
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
        },
        "action_low": spec.action_low,
        "action_high": spec.action_high,
        "start": spec.start.to_string(),
        "max_delay": spec.max_delay,
        "exploration_noise": spec.exploration_noise,
        "env": serde_json::to_value(&cfg.env).unwrap_or(Value::Null),
        "input": {"width": net.row_width(), "layout": layout},
        "network": {
            "trunk": trunk,
            "aux": aux,
            "mlps": mlps,
            "head_output": match spec.algo {
                Algo::Sac => "sac-mean-log-std",
                Algo::Td3 | Algo::Ddpg => "tanh",
            },
        },
        "action": {"mid": net.mid(), "half": net.half()},
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::method::Method;
    use crate::train::{RunState, build_agent, save_checkpoint};

    /// A run directory with a config and one checkpoint (at env step 500) of a freshly
    /// initialised agent of `method`/`algo`.
    fn run_dir(name: &str, method: Method, algo: Algo) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("delayrl-export-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).expect("dir");
        let mut cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [16, 16]\nwindow = 3\nhistory = 2\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = { kind = \"unfixed\", max = 3 }\n",
        )
        .expect("config");
        cfg.agent.method = method;
        cfg.agent.algo = algo;
        fs::write(dir.join("config.toml"), cfg.to_toml()).expect("config");
        let agent = build_agent(&cfg).expect("agent");
        let state = RunState {
            env_steps: 500,
            ..RunState::default()
        };
        save_checkpoint(&dir, &agent, &state).expect("checkpoint");
        dir
    }

    fn floats(v: &Value) -> Vec<f32> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number") as f32)
            .collect()
    }

    #[test]
    fn every_method_exports_a_torchscript_module_that_acts_as_the_learner() {
        for method in Method::ALL {
            for algo in [Algo::Sac, Algo::Td3] {
                let name = format!("{method}-{algo}");
                let dir = run_dir(&name, method, algo);
                let out = dir.join("export");
                let done = export(&ExportArgs {
                    run: dir.clone(),
                    checkpoint: None,
                    out: out.clone(),
                    reference_steps: 30,
                    seed: 3,
                })
                .expect("export");
                assert_eq!(done.env_steps, 500);
                assert_eq!(done.reference_steps, 30, "{name}");
                let spec: Value = serde_json::from_str(
                    &fs::read_to_string(out.join("policy.json")).expect("json"),
                )
                .expect("json");
                assert_eq!(spec["format"], FORMAT);
                assert_eq!(spec["method"], method.to_string());
                let width = spec["input"]["width"].as_u64().expect("width") as i64;
                // The layout tiles the row exactly.
                let covered: u64 = spec["input"]["layout"]
                    .as_array()
                    .expect("layout")
                    .iter()
                    .map(|s| s["length"].as_u64().expect("length"))
                    .sum();
                assert_eq!(covered as i64, width, "{name}");
                // The weights file holds exactly the snapshot's tensors.
                let weights =
                    tch::Tensor::read_safetensors(out.join("policy.safetensors")).expect("weights");
                assert!(
                    weights
                        .iter()
                        .all(|(n, t)| n.starts_with("actor/") && t.kind() == tch::Kind::Float)
                );
                for layer in spec["network"]["mlps"]["head"].as_array().expect("head") {
                    let l = layer.as_str().expect("name");
                    assert!(
                        weights.iter().any(|(n, _)| *n == format!("{l}/weight")),
                        "{l}"
                    );
                }
                // TorchScript, fed the reference's rows one by one and all at once,
                // gives the learner's actions.
                let module = tch::CModule::load(out.join("policy.pt")).expect("load policy.pt");
                let reference: Value = serde_json::from_str(
                    &fs::read_to_string(out.join("reference.json")).expect("reference"),
                )
                .expect("reference");
                let steps = reference["steps"].as_array().expect("steps");
                let mut rows = Vec::new();
                let mut want = Vec::new();
                for s in steps {
                    let row = floats(&s["input"]);
                    assert_eq!(row.len() as i64, width, "{name}");
                    rows.extend(row);
                    want.extend(floats(&s["action"]));
                }
                let x = tch::Tensor::from_slice(&rows).view([steps.len() as i64, width]);
                let got: Vec<f32> = module
                    .forward_ts(&[x])
                    .expect("forward")
                    .flatten(0, -1)
                    .try_into()
                    .expect("floats");
                assert_eq!(got.len(), want.len(), "{name}");
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!((g - w).abs() <= 1e-5, "{name} value {i}: {g} vs {w}");
                }
                // Different inputs give different actions (the module is no constant).
                assert!(
                    want.windows(2).any(|w| (w[0] - w[1]).abs() > 1e-6),
                    "{name}: the actions vary"
                );
                let _ = fs::remove_dir_all(&dir);
            }
        }
    }

    #[test]
    fn a_missing_run_or_checkpoint_is_named() {
        let dir = run_dir("missing", Method::AugmentedMlp, Algo::Sac);
        let args = |run: PathBuf, checkpoint| ExportArgs {
            run,
            checkpoint,
            out: dir.join("export"),
            reference_steps: 5,
            seed: 0,
        };
        let e = export(&args(dir.join("nope"), None)).expect_err("no run");
        assert!(e.to_string().contains("is not a run directory"), "{e}");
        let e = export(&args(dir.clone(), Some(123))).expect_err("no such checkpoint");
        assert!(
            e.to_string()
                .contains("no checkpoint at env step 123 (it has: 500)"),
            "{e}"
        );
        assert!(!dir.join("export").exists(), "nothing written");
        let _ = fs::remove_dir_all(&dir);
    }
}
