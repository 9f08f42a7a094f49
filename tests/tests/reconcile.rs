//! Reconciler property tests against real actors on real tasks: the true state comes
//! only from packets, yet equals the env's (checked through the diagnostic channel
//! only here), every step of a complete episode comes out exactly once, and the
//! interleaving of records across envs changes nothing.

use std::collections::{BTreeMap, HashMap};

use delayrl_actor::Actor;
use delayrl_common::delay::{DelayKind, StartPolicy};
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_common::spec::{DelaySpec, EnvSpec};
use delayrl_learner::reconcile::{ReconciledStep, Reconciler};
use delayrl_learner::replay::{Replay, ReplayConfig};
use proptest::prelude::*;
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

type Truth = HashMap<(EpisodeKey, u64), Vec<f64>>;

/// What the actor fed its policy at one decision: õ, history, window (seen, actions).
type Seen = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

struct Run {
    records: Vec<StepRecord>,
    /// Per decision (episode, step): the policy inputs of that env.
    inputs: HashMap<(EpisodeKey, u64), Seen>,
    truth: Truth,
    /// Final step of every finished episode.
    ends: BTreeMap<EpisodeKey, u64>,
    /// Per (episode, step): the reward of the step that led there (diagnostic).
    rewards: HashMap<(EpisodeKey, u64), f64>,
}

fn run_actor(spec: &EnvSpec, num_envs: usize, steps: usize, seed: u64) -> Run {
    run_actor_with(spec, num_envs, steps, seed, 2, 0)
}

fn run_actor_with(
    spec: &EnvSpec,
    num_envs: usize,
    steps: usize,
    seed: u64,
    history: usize,
    window: usize,
) -> Run {
    let mut actor = Actor::new(0, spec, num_envs, seed, history, window).expect("actor");
    let mut inputs = HashMap::new();
    let mut truth: Truth = actor
        .record_truth(true)
        .into_iter()
        .map(|(k, t, s)| ((k, t), s))
        .collect();
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut records = Vec::new();
    let mut ends = BTreeMap::new();
    let mut rewards = HashMap::new();
    let dim = actor.action_dim() * num_envs;
    for _ in 0..steps {
        let actions: Vec<f64> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let before = actor.inputs();
        let out = actor.step(&actions, 1).expect("step");
        let split = |v: &[f64], i: usize| {
            let n = v.len() / num_envs;
            v[i * n..(i + 1) * n].to_vec()
        };
        for r in out.records.iter().filter(|r| r.action.is_some()) {
            let i = r.key.env_id as usize;
            inputs.insert(
                (r.key, r.step),
                (
                    split(&before.obs, i),
                    split(&before.history, i),
                    split(&before.window_seen, i),
                    split(&before.window_actions, i),
                ),
            );
        }
        for r in &out.records {
            for p in &r.packets {
                rewards.insert((r.key, p.origin_step), p.reward);
            }
        }
        records.extend(out.records);
        truth.extend(out.truth.into_iter().map(|(k, t, s)| ((k, t), s)));
        ends.extend(out.finished.iter().map(|e| (e.key, e.length)));
    }
    Run {
        records,
        inputs,
        truth,
        ends,
        rewards,
    }
}

/// Reorders records across envs at random, keeping each env's own order.
fn interleave(records: &[StepRecord], seed: u64) -> Vec<StepRecord> {
    let mut queues: BTreeMap<u32, std::collections::VecDeque<StepRecord>> = BTreeMap::new();
    for r in records {
        queues.entry(r.key.env_id).or_default().push_back(r.clone());
    }
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut out = Vec::with_capacity(records.len());
    while !queues.is_empty() {
        let envs: Vec<u32> = queues.keys().copied().collect();
        let env = *envs.choose(&mut rng).expect("non-empty");
        let q = queues.get_mut(&env).expect("exists");
        out.push(q.pop_front().expect("non-empty"));
        if q.is_empty() {
            queues.remove(&env);
        }
    }
    out
}

fn reconcile(
    records: Vec<StepRecord>,
    obs_dim: usize,
    act_dim: usize,
    max: u32,
    num_envs: usize,
) -> Vec<ReconciledStep> {
    let mut r = Reconciler::new(obs_dim, act_dim, max);
    let mut out = Vec::new();
    for record in records {
        r.push(record, &mut out);
        // Memory per env is bounded by T.
        assert!(
            r.buffered() <= num_envs * (2 * max as usize + 4),
            "buffered {}",
            r.buffered()
        );
    }
    let s = r.stats();
    assert_eq!((s.duplicates, s.gaps, s.malformed), (0, 0, 0), "{s:?}");
    out
}

fn task() -> impl Strategy<Value = &'static str> {
    prop::sample::select(vec![
        "InvertedPendulum-v4",
        "Hopper-v4",
        "HalfCheetah-v4",
        "Walker2d-v4",
    ])
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn reconciled_states_are_the_true_states(
        id in task(), unfixed in any::<bool>(), max in 0u32..=6, action_delay in 0u32..=2,
        num_envs in 1usize..=3, steps in 30usize..=300, seed in any::<u64>(), order_seed in any::<u64>(),
    ) {
        let kind = if unfixed { DelayKind::Unfixed } else { DelayKind::Fixed };
        let spec = EnvSpec {
            delay: DelaySpec { kind, max },
            action_delay,
            start: StartPolicy::RepeatFirst,
            ..EnvSpec::plain(id).expect("id")
        }
        .validated()
        .expect("spec");
        let run = run_actor(&spec, num_envs, steps, seed);
        let obs_dim = run.truth.values().next().expect("a state").len();
        let act_dim = run.records.iter().find_map(|r| r.action.as_ref()).expect("an action").len();

        let ordered = reconcile(run.records.clone(), obs_dim, act_dim, max, num_envs);
        let shuffled = reconcile(interleave(&run.records, order_seed), obs_dim, act_dim, max, num_envs);

        // Nothing twice; each step's state is the env's true state.
        let mut seen = std::collections::HashSet::new();
        for s in &ordered {
            prop_assert!(seen.insert((s.key, s.step)), "{:?} step {} emitted twice", s.key, s.step);
            prop_assert_eq!(&s.state, &run.truth[&(s.key, s.step)]);
            if !s.is_final() {
                prop_assert_eq!(s.reward, run.rewards[&(s.key, s.step + 1)]);
            }
        }
        // Every step of every complete episode exactly once, the final one last.
        for (key, end) in &run.ends {
            let steps: Vec<u64> = ordered.iter().filter(|s| s.key == *key).map(|s| s.step).collect();
            prop_assert_eq!(steps, (0..=*end).collect::<Vec<_>>());
            let last = ordered.iter().rfind(|s| s.key == *key).expect("final step");
            prop_assert!(last.is_final());
            let before = ordered.iter().find(|s| s.key == *key && s.step + 1 == *end).expect("step");
            prop_assert!(before.terminated || before.truncated, "end flags ride on the step before");
        }
        // Arrival order across envs does not change the result.
        let by_key = |v: &[ReconciledStep]| {
            let mut m: BTreeMap<(EpisodeKey, u64), ReconciledStep> = BTreeMap::new();
            for s in v {
                m.insert((s.key, s.step), s.clone());
            }
            m
        };
        prop_assert_eq!(by_key(&ordered), by_key(&shuffled));
        // Per episode, steps come out in order.
        for key in run.ends.keys() {
            let steps: Vec<u64> = shuffled.iter().filter(|s| s.key == *key).map(|s| s.step).collect();
            prop_assert!(steps.windows(2).all(|w| w[1] == w[0] + 1));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    /// Replay rows rebuild, from stored steps only, exactly what the actor saw and did:
    /// `õ_i` is the true state `δ_i` steps old (or `s_0`), the history is the actions
    /// issued, and the critic's state is the one `a_i` acted on.
    #[test]
    fn replay_rows_are_what_the_actor_saw(
        id in task(), max in 0u32..=4, action_delay in 0u32..=2, history in 0usize..=5,
        steps in 30usize..=200, seed in any::<u64>(), zeros in any::<bool>(),
    ) {
        let start = if zeros { StartPolicy::Zeros } else { StartPolicy::RepeatFirst };
        let spec = EnvSpec {
            delay: DelaySpec { kind: DelayKind::Unfixed, max },
            action_delay,
            start,
            ..EnvSpec::plain(id).expect("id")
        }
        .validated()
        .expect("spec");
        let window = history.max(1);
        let run = run_actor_with(&spec, 2, steps, seed, history, window);
        let obs_dim = run.truth.values().next().expect("a state").len();
        let act_dim = run.records.iter().find_map(|r| r.action.as_ref()).expect("action").len();
        let issued: HashMap<(EpisodeKey, u64), Vec<f64>> = run
            .records
            .iter()
            .filter_map(|r| r.action.clone().map(|a| ((r.key, r.step), a)))
            .collect();
        let steps = reconcile(run.records.clone(), obs_dim, act_dim, max, 2);
        let mut replay = Replay::new(ReplayConfig {
            capacity: steps.len() + 1,
            obs_dim,
            action_dim: act_dim,
            history,
            action_delay: action_delay as usize,
            window,
            start,
        });
        for s in &steps {
            replay.insert(s);
        }
        let f32s = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        let ta = u64::from(action_delay);
        let mut rows = 0;
        for (seq, s) in steps.iter().enumerate() {
            let Some(row) = replay.row(seq as u64) else {
                // Only decisions whose acted-on state or its successor is missing.
                let end = run.ends.get(&s.key).copied();
                prop_assert!(s.is_final() || end.is_none_or(|e| s.step + ta + 1 > e));
                continue;
            };
            rows += 1;
            let truth = |step: u64| f32s(&run.truth[&(s.key, step)]);
            prop_assert_eq!(&row.state, &truth(s.step + ta));
            prop_assert_eq!(&row.next_state, &truth(s.step + ta + 1));
            let seen = match (s.step >= u64::from(s.delay), start) {
                (true, _) => truth(s.step - u64::from(s.delay)),
                (false, StartPolicy::RepeatFirst) => truth(0),
                (false, StartPolicy::Zeros) => vec![0.0; obs_dim],
            };
            prop_assert_eq!(&row.seen, &seen);
            prop_assert_eq!(&row.action, &f32s(&issued[&(s.key, s.step)]));
            let mut expected = Vec::new();
            for k in (1..=history as u64).rev() {
                match s.step.checked_sub(k) {
                    Some(j) => expected.extend(f32s(&issued[&(s.key, j)])),
                    None => expected.extend(std::iter::repeat_n(0.0f32, act_dim)),
                }
            }
            prop_assert_eq!(&row.history, &expected);
            // Training sees exactly what the policy was fed when it acted.
            let (obs, hist, win_seen, win_actions) = &run.inputs[&(s.key, s.step)];
            prop_assert_eq!(&row.seen, &f32s(obs));
            prop_assert_eq!(&row.history, &f32s(hist));
            prop_assert_eq!(&row.window_seen, &f32s(win_seen));
            prop_assert_eq!(&row.window_actions, &f32s(win_actions));
            prop_assert_eq!(row.delay[0], s.delay as f32);
        }
        prop_assert!(rows > 0);
    }
}
