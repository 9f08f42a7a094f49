//! Property tests of the delayed-observation MDP on the real MuJoCo tasks: random
//! tasks, seeds, delay bounds, start policies and action sequences.

use delayrl_common::delay::{DelayKind, DelayedStep, StartPolicy};
use delayrl_common::env::{self, Env};
use delayrl_common::spec::{DelaySpec, EnvSpec};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_pcg::Pcg64;

/// What an agent sees at one step: `õ_t`, `δ_t`, and the packets (origin, obs).
type AgentView = (Vec<f64>, u32, Vec<(u64, Vec<f64>)>);

/// One episode of a spec, to its end (the 1000-step limit bounds it).
struct Episode {
    /// Index 0 is the reset.
    steps: Vec<DelayedStep>,
    actions: Vec<Vec<f64>>,
}

fn spec(id: &str, kind: DelayKind, max: u32, start: StartPolicy) -> EnvSpec {
    EnvSpec {
        delay: DelaySpec { kind, max },
        start,
        ..EnvSpec::plain(id).expect("registered id")
    }
    .validated()
    .expect("valid spec")
}

fn actions(space: &env::BoxSpace, seed: u64, scale: f64, n: usize) -> Vec<Vec<f64>> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            space
                .sample(&mut rng)
                .into_iter()
                .map(|a| a * scale)
                .collect()
        })
        .collect()
}

fn run(spec: &EnvSpec, wrapper_seed: u64, env_seed: u64, action_seed: u64, scale: f64) -> Episode {
    let mut env = spec.build(wrapper_seed).expect("stack builds");
    let actions = actions(env.action_space(), action_seed, scale, 1000);
    let mut steps = vec![env.reset(Some(env_seed)).expect("reset")];
    for action in &actions {
        let step = env.step(action).expect("step");
        let done = step.done();
        steps.push(step);
        if done {
            break;
        }
    }
    assert!(
        steps.last().expect("steps").done(),
        "the time limit ends every episode"
    );
    let taken = steps.len() - 1;
    Episode {
        steps,
        actions: actions[..taken].to_vec(),
    }
}

fn task_id() -> impl Strategy<Value = &'static str> {
    prop::sample::select(env::TASKS.iter().map(|t| t.id).collect::<Vec<_>>())
}

fn start_policy() -> impl Strategy<Value = StartPolicy> {
    prop_oneof![Just(StartPolicy::RepeatFirst), Just(StartPolicy::Zeros)]
}

/// What the start policy shows, from the reset's true state.
fn start_obs(ep: &Episode, start: StartPolicy) -> Vec<f64> {
    let s0 = &ep.steps[0].diagnostic().true_obs;
    match start {
        StartPolicy::RepeatFirst => s0.clone(),
        StartPolicy::Zeros => vec![0.0; s0.len()],
    }
}

/// Checks what holds for both delay models: in-order, exactly-once delivery with the
/// right contents; `õ_t` is the state `δ_t` steps old (or the start policy's).
fn check_delivery(ep: &Episode, max: u32, start: StartPolicy) {
    let truth: Vec<&Vec<f64>> = ep.steps.iter().map(|s| &s.diagnostic().true_obs).collect();
    let rewards: Vec<f64> = ep.steps.iter().map(|s| s.diagnostic().reward).collect();
    let start = start_obs(ep, start);
    let mut next_origin = 0u64;
    let mut last_sensed = 0u64;
    for (t, step) in ep.steps.iter().enumerate() {
        assert!(step.delay <= max, "t={t}: δ={} > T={max}", step.delay);
        let t64 = t as u64;
        for p in &step.packets {
            assert_eq!(
                p.origin_step, next_origin,
                "t={t}: reordered, repeated or lost packet"
            );
            assert!(p.origin_step <= t64, "t={t}: a packet from the future");
            assert_eq!(&p.obs, truth[p.origin_step as usize], "t={t}: packet obs");
            assert_eq!(
                p.reward, rewards[p.origin_step as usize],
                "t={t}: packet reward"
            );
            assert!(p.sensed_at >= last_sensed, "t={t}: sensed_at goes back");
            last_sensed = p.sensed_at;
            next_origin += 1;
        }
        let expected = match t64.checked_sub(u64::from(step.delay)) {
            Some(origin) => truth[origin as usize].clone(),
            None => start.clone(),
        };
        assert_eq!(
            step.obs, expected,
            "t={t}: õ_t is not the state δ_t={} old",
            step.delay
        );
        if !step.done() {
            // Held = delivered so far: everything up to t − δ_t, nothing newer.
            let held = (t64 + 1).saturating_sub(u64::from(step.delay));
            assert_eq!(next_origin, held, "t={t}: packets held");
        }
    }
    assert_eq!(
        next_origin,
        ep.steps.len() as u64,
        "every sensed state is delivered exactly once by the episode's end"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn fixed_delay_shows_the_state_t_steps_old(
        id in task_id(), max in 0u32..=8, start in start_policy(),
        env_seed in any::<u64>(), action_seed in any::<u64>(), scale in prop_oneof![Just(1.0), Just(0.1)],
    ) {
        let ep = run(&spec(id, DelayKind::Fixed, max, start), 0, env_seed, action_seed, scale);
        check_delivery(&ep, max, start);
        let start_view = start_obs(&ep, start);
        for (t, step) in ep.steps.iter().enumerate() {
            prop_assert_eq!(step.delay, max);
            if t >= max as usize {
                prop_assert_eq!(&step.obs, &ep.steps[t - max as usize].diagnostic().true_obs);
            } else {
                prop_assert_eq!(&step.obs, &start_view);
            }
        }
    }

    #[test]
    fn unfixed_delay_is_an_in_order_walk(
        id in task_id(), max in 0u32..=8, start in start_policy(), wrapper_seed in any::<u64>(),
        env_seed in any::<u64>(), action_seed in any::<u64>(), scale in prop_oneof![Just(1.0), Just(0.1)],
    ) {
        let ep = run(&spec(id, DelayKind::Unfixed, max, start), wrapper_seed, env_seed, action_seed, scale);
        check_delivery(&ep, max, start);
        prop_assert_eq!(ep.steps[0].delay, max, "δ_0 = T");
        for w in ep.steps.windows(2) {
            prop_assert!(w[0].delay.abs_diff(w[1].delay) <= 1, "δ changes by at most 1");
        }
    }

    #[test]
    fn zero_delay_is_the_bare_env(id in task_id(), env_seed in any::<u64>(), action_seed in any::<u64>()) {
        let kind = if env_seed % 2 == 0 { DelayKind::Fixed } else { DelayKind::Unfixed };
        let ep = run(&spec(id, kind, 0, StartPolicy::Zeros), 3, env_seed, action_seed, 1.0);
        let mut bare = env::make(id).expect("task");
        let (obs, _) = bare.reset(Some(env_seed)).expect("reset");
        prop_assert_eq!(&ep.steps[0].obs, &obs);
        for (step, action) in ep.steps[1..].iter().zip(&ep.actions) {
            let b = bare.step(action).expect("step");
            prop_assert_eq!(&step.obs, &b.obs);
            prop_assert_eq!(step.delay, 0);
            prop_assert_eq!(step.diagnostic().reward, b.reward);
            prop_assert_eq!(&step.diagnostic().info, &b.info);
            prop_assert_eq!((step.terminated, step.truncated), (b.terminated, b.truncated));
        }
    }

    #[test]
    fn action_delay_applies_the_action_issued_k_steps_ago(
        id in task_id(), k in 1u32..=4, env_seed in any::<u64>(), action_seed in any::<u64>(),
    ) {
        let spec = EnvSpec { action_delay: k, ..spec(id, DelayKind::Fixed, 0, StartPolicy::RepeatFirst) };
        let ep = run(&spec.validated().expect("valid"), 0, env_seed, action_seed, 0.5);
        // The bare env, fed k default (zero) actions and then the issued ones.
        let mut bare = env::make(id).expect("task");
        bare.reset(Some(env_seed)).expect("reset");
        let zeros = vec![0.0; bare.action_space().dim()];
        let applied = std::iter::repeat_n(&zeros, k as usize).chain(&ep.actions);
        for (step, action) in ep.steps[1..].iter().zip(applied) {
            let b = bare.step(action).expect("step");
            prop_assert_eq!(&step.diagnostic().true_obs, &b.obs);
            prop_assert_eq!(step.diagnostic().reward, b.reward);
        }
    }

    #[test]
    fn the_stack_is_deterministic_under_its_seeds(
        id in task_id(), max in 0u32..=6, wrapper_seed in any::<u64>(), env_seed in any::<u64>(),
        action_seed in any::<u64>(),
    ) {
        let noisy = EnvSpec {
            obs_noise: 0.1,
            noisy_action: 0.3,
            sticky_action: 0.3,
            action_delay: 1,
            ..spec(id, DelayKind::Unfixed, max, StartPolicy::RepeatFirst)
        }
        .validated()
        .expect("valid");
        let view = |ep: &Episode| -> Vec<AgentView> {
            ep.steps
                .iter()
                .map(|s| {
                    let packets = s.packets.iter().map(|p| (p.origin_step, p.obs.clone())).collect();
                    (s.obs.clone(), s.delay, packets)
                })
                .collect()
        };
        let a = run(&noisy, wrapper_seed, env_seed, action_seed, 1.0);
        let b = run(&noisy, wrapper_seed, env_seed, action_seed, 1.0);
        prop_assert_eq!(view(&a), view(&b));
        check_delivery(&a, max, StartPolicy::RepeatFirst);
        let c = run(&noisy, wrapper_seed ^ 1, env_seed, action_seed, 1.0);
        prop_assert_ne!(view(&a), view(&c), "another wrapper seed, another stream");
    }
}

#[test]
fn worked_example_of_the_docs() {
    // Fixed T = 2, repeat-first: the table in README.md and `delay.rs`.
    let mut env = spec("Hopper-v4", DelayKind::Fixed, 2, StartPolicy::RepeatFirst)
        .build(0)
        .expect("stack");
    let reset = env.reset(Some(0)).expect("reset");
    let s0 = reset.diagnostic().true_obs.clone();
    assert_eq!((reset.delay, reset.packets.len()), (2, 0));
    assert_eq!(reset.obs, s0);
    let zeros = [0.0; 3];
    let s1 = env.step(&zeros).expect("step");
    assert!(s1.packets.is_empty());
    assert_eq!(s1.obs, s0);
    let s2 = env.step(&zeros).expect("step");
    let origins = |s: &DelayedStep| s.packets.iter().map(|p| p.origin_step).collect::<Vec<_>>();
    assert_eq!(origins(&s2), [0]);
    assert_eq!(s2.obs, s0);
    let s3 = env.step(&zeros).expect("step");
    assert_eq!(origins(&s3), [1]);
    assert_eq!(s3.obs, s1.diagnostic().true_obs);
}

#[test]
fn the_final_step_flushes_what_is_in_flight() {
    let mut env = spec("Hopper-v4", DelayKind::Fixed, 5, StartPolicy::RepeatFirst)
        .build(0)
        .expect("stack");
    env.reset(Some(1)).expect("reset");
    let mut t = 0u64;
    loop {
        let step = env.step(&[1.0, -1.0, 1.0]).expect("step");
        t += 1;
        if step.done() {
            let origins: Vec<u64> = step.packets.iter().map(|p| p.origin_step).collect();
            let first = t.saturating_sub(5);
            assert_eq!(origins, (first..=t).collect::<Vec<_>>(), "flush at t={t}");
            assert_eq!(step.delay, 5, "the final obs is still the delayed one");
            break;
        }
        assert!(t < 1000);
    }
    assert!(
        env.step(&[0.0; 3]).is_err(),
        "stepping a finished episode fails"
    );
}
