//! Gymnasium-style env checks on every registered task, through the registry.

use delayrl_common::env::{self, Env, checker::check_env};

#[test]
fn every_task_passes_the_env_checker() {
    for task in env::TASKS {
        let report =
            check_env(|| env::make(task.id), 300).unwrap_or_else(|e| panic!("{}: {e}", task.id));
        assert_eq!(report.steps, 300);
    }
}

#[test]
fn registry_matches_the_models() {
    for task in env::TASKS {
        let mut env = env::make(task.id).expect("task builds");
        assert_eq!(env.id(), task.id);
        assert_eq!(env.action_space().dim(), task.action_dim, "{}", task.id);
        assert_eq!(env.observation_space().dim(), task.obs_dim, "{}", task.id);
        let (obs, _) = env.reset(Some(0)).expect("reset");
        assert_eq!(obs.len(), task.obs_dim, "{}", task.id);
        assert_eq!(env.max_episode_steps(), 1000);
    }
}

#[test]
fn unknown_id_lists_the_known_ones() {
    let err = env::make("HalfCheetah-v9").expect_err("unknown id");
    let msg = err.to_string();
    assert!(
        msg.contains("unknown environment 'HalfCheetah-v9'"),
        "{msg}"
    );
    for task in env::TASKS {
        assert!(msg.contains(task.id), "{msg}");
    }
}

#[test]
fn time_limit_truncates_at_1000_steps() {
    let mut env = env::make("HalfCheetah-v4").expect("task builds");
    env.reset(Some(1)).expect("reset");
    let zeros = vec![0.0; 6];
    for t in 1..=1000 {
        let step = env.step(&zeros).expect("step");
        assert!(!step.terminated);
        assert_eq!(step.truncated, t == 1000, "step {t}");
    }
    assert!(
        env.step(&zeros).is_err(),
        "stepping a finished episode must fail"
    );
    env.reset(None).expect("reset");
    assert!(env.step(&zeros).is_ok());
}
