//! Step-by-step parity with Gymnasium's own `*-v4` implementations.
//!
//! For every task, both sides start from the same `qpos/qvel` (Gymnasium's
//! `set_state` after `reset`) and take the same seeded random actions, at least
//! 1000 steps or until the episode ends. Observations, rewards, `info` terms and
//! both flags must agree to within [`REL_TOL`] relative. Both sides call the very
//! same `libmujoco.so` (the one in the `mujoco` wheel), so the physics is
//! identical; the rewards are summed in NumPy's order.

use std::fs;
use std::path::PathBuf;

use delayrl_common::env::{self, PhysicsState};
use delayrl_common::rollout::{self, ActionLine, RolloutSpec};
use delayrl_common::spec::EnvSpec;
use delayrl_tests::oracle;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde_json::Value;

/// The agreement asked for: `|a − b| ≤ REL_TOL · max(|a|, |b|)`, with an absolute
/// floor of `REL_TOL · 1e-3` so values that are zero on one side and a rounding
/// residue on the other (e.g. a velocity of 1e-17) do not count as disagreement.
const REL_TOL: f64 = 1e-9;

/// How a case must end.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ending {
    Terminated,
    Truncated,
    /// Either way; the case is there for its length.
    Either,
}

struct Case {
    id: &'static str,
    seed: u64,
    /// Scales the uniform random actions (1.0: the whole action space).
    action_scale: f64,
    /// Added to the initial `qvel` after the reset noise.
    qvel_kick: Option<(usize, f64)>,
    ending: Ending,
}

fn cases() -> Vec<Case> {
    let case = |id, seed, ending| Case {
        id,
        seed,
        action_scale: 1.0,
        qvel_kick: None,
        ending,
    };
    vec![
        case("InvertedPendulum-v4", 1, Ending::Terminated),
        case("HalfCheetah-v4", 3, Ending::Truncated),
        case("Hopper-v4", 4, Ending::Terminated),
        case("Walker2d-v4", 5, Ending::Terminated),
        case("Ant-v4", 6, Ending::Terminated),
        // A calm Ant walks the whole episode.
        Case {
            action_scale: 0.2,
            ..case("Ant-v4", 7, Ending::Truncated)
        },
        // An upward kick lifts the torso above 1.0: Ant's other way to terminate.
        Case {
            qvel_kick: Some((2, 6.0)),
            ..case("Ant-v4", 8, Ending::Terminated)
        },
        case("Humanoid-v4", 9, Ending::Terminated),
        // Gentler actions make longer episodes for the tasks that fall quickly.
        Case {
            action_scale: 0.1,
            ..case("Hopper-v4", 10, Ending::Either)
        },
        Case {
            action_scale: 0.1,
            ..case("Walker2d-v4", 11, Ending::Either)
        },
        Case {
            action_scale: 0.1,
            ..case("Humanoid-v4", 12, Ending::Either)
        },
    ]
}

fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= REL_TOL * a.abs().max(b.abs()).max(1e-3)
}

fn number(v: &Value, what: &str) -> f64 {
    // `null` stands for a non-finite number on both sides.
    v.as_f64()
        .unwrap_or_else(|| panic!("{what}: expected a number, got {v}"))
}

/// The largest relative difference seen, and where.
#[derive(Debug, Default)]
struct Worst {
    rel: f64,
    field: String,
}

impl Worst {
    fn merge(&mut self, other: Worst) {
        if other.rel > self.rel {
            *self = other;
        }
    }
}

/// Compares two JSON lines; returns the largest relative difference seen.
fn compare(ours: &Value, gym: &Value, at: &str) -> Worst {
    let mut worst = Worst::default();
    let mut check = |a: f64, b: f64, what: String| {
        assert!(close(a, b), "{at} {what}: delayrl {a:e} vs gymnasium {b:e}");
        let rel = if a == b {
            0.0
        } else {
            (a - b).abs() / a.abs().max(b.abs())
        };
        if rel > worst.rel {
            worst = Worst { rel, field: what };
        }
    };
    for key in ["t", "terminated", "truncated"] {
        assert_eq!(ours[key], gym[key], "{at} {key}");
    }
    check(
        number(&ours["reward"], "reward"),
        number(&gym["reward"], "reward"),
        "reward".into(),
    );
    let (o, g) = (
        ours["obs"].as_array().expect("obs array"),
        gym["obs"].as_array().expect("obs array"),
    );
    assert_eq!(o.len(), g.len(), "{at} obs width");
    for (i, (a, b)) in o.iter().zip(g).enumerate() {
        check(number(a, "obs"), number(b, "obs"), format!("obs[{i}]"));
    }
    match (ours.get("info"), gym.get("info")) {
        (None, None) => {}
        (Some(Value::Object(a)), Some(Value::Object(b))) => {
            let (ka, kb): (Vec<_>, Vec<_>) = (a.keys().collect(), b.keys().collect());
            assert_eq!(ka, kb, "{at} info keys");
            for (k, va) in a {
                check(number(va, k), number(&b[k], k), format!("info.{k}"));
            }
        }
        (a, b) => panic!("{at} info: delayrl {a:?} vs gymnasium {b:?}"),
    }
    worst
}

fn scratch_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("parity");
    fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn run_case(case: &Case) -> (usize, Worst) {
    let name = format!("{}-{}", case.id, case.seed);
    // The whole delayed stack with no delay and no noise: it must be the bare task.
    let mut ours = EnvSpec::plain(case.id)
        .expect("valid id")
        .build(0)
        .expect("task builds");

    // The initial state: delayrl's own seeded reset, optionally kicked.
    ours.reset(Some(case.seed)).expect("reset");
    let mut state: PhysicsState = ours.physics_state().expect("a MuJoCo task has a state");
    if let Some((i, dv)) = case.qvel_kick {
        state.qvel[i] += dv;
    }
    let space = ours.action_space().clone();
    let mut rng = Pcg64::seed_from_u64(case.seed);
    let actions: Vec<ActionLine> = (0..1000)
        .map(|i| ActionLine {
            line: i + 1,
            values: space
                .sample(&mut rng)
                .into_iter()
                .map(|a| a * case.action_scale)
                .collect(),
        })
        .collect();

    let dir = scratch_dir();
    let state_path = dir.join(format!("{name}.state.json"));
    let actions_path = dir.join(format!("{name}.actions.csv"));
    fs::write(&state_path, serde_json::to_string(&state).expect("json")).expect("write");
    let csv: String = actions
        .iter()
        .map(|a| {
            let fields: Vec<String> = a.values.iter().map(|v| format!("{v:?}")).collect();
            fields.join(",") + "\n"
        })
        .collect();
    fs::write(&actions_path, csv).expect("write");
    // What delayrl reads back must be exactly what it wrote.
    let read_back = rollout::read_actions(&actions_path).expect("actions parse");
    assert_eq!(read_back, actions, "{name}: CSV round trip");

    let spec = RolloutSpec {
        seed: case.seed,
        init_state: Some(state),
        actions,
        steps: Some(1000),
        actions_path: actions_path.clone(),
    };
    let mut lines = Vec::new();
    rollout::rollout(&mut ours, &spec, |line| {
        lines.push(serde_json::to_value(line).expect("json"));
        Ok(())
    })
    .expect("delayrl rollout");
    let gym = oracle::gym_rollout(
        case.id,
        case.seed,
        Some(&state_path),
        &actions_path,
        Some(1000),
    )
    .expect("gymnasium rollout");

    assert_eq!(lines.len(), gym.len(), "{name}: episode lengths differ");
    let mut worst = Worst::default();
    for (ours, gym) in lines.iter().zip(&gym) {
        let at = format!("{name} t={}", ours["t"]);
        worst.merge(compare(ours, gym, &at));
        // Undelayed: the agent sees the true state, which arrives as this step's packet.
        assert_eq!(ours["delay"], 0, "{at}");
        assert_eq!(ours["true_obs"], ours["obs"], "{at}");
        let packets = ours["packets"].as_array().expect("packets");
        assert_eq!(packets.len(), 1, "{at}");
        assert_eq!(packets[0]["origin_step"], ours["t"], "{at}");
        assert_eq!(packets[0]["obs"], ours["obs"], "{at}");
    }
    let last = lines.last().expect("at least the reset line");
    let ended = match case.ending {
        Ending::Terminated => last["terminated"] == true,
        Ending::Truncated => last["truncated"] == true && last["t"] == 1000,
        Ending::Either => last["terminated"] == true || last["truncated"] == true,
    };
    assert!(
        ended,
        "{name}: expected the episode to end {:?}, it ended at t={} terminated={} truncated={}",
        case.ending, last["t"], last["terminated"], last["truncated"]
    );
    (lines.len() - 1, worst)
}

#[test]
fn every_task_matches_gymnasium_step_by_step() {
    let mut covered = std::collections::BTreeSet::new();
    for case in cases() {
        let (steps, worst) = run_case(&case);
        eprintln!(
            "parity {:<20} seed {:>2}: {steps:>4} steps, {:?}, max relative difference {:e} ({})",
            case.id, case.seed, case.ending, worst.rel, worst.field
        );
        covered.insert(case.id);
    }
    assert_eq!(
        covered.len(),
        env::TASKS.len(),
        "every task has a parity case"
    );
}
