//! The README's client: fetch the newest policy from a learner and run it for one
//! episode. `cargo run --release -p delayrl-actor --example fetch_policy [HOST:PORT]`
use delayrl_actor::run::ActorSetup;
use delayrl_actor::{Actor, Policy};
use delayrl_proto::v1::{GetPolicyRequest, learner_client::LearnerClient};

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let addr = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "127.0.0.1:50051".into());
    let mut client = LearnerClient::connect(format!("http://{addr}"))
        .await?
        .max_decoding_message_size(256 << 20);
    let snap = client
        .get_policy(GetPolicyRequest::default())
        .await?
        .into_inner();
    // The network and its env, from the snapshot's typed spec alone.
    let (mut policy, setup) = ActorSetup::from_snapshot(&snap, 0, Some(7))?;
    let mut env = Actor::new(0, &setup.env, 1, 7, setup.history, setup.window)?; // same delay
    let episode = loop {
        let action = policy.act(&env.inputs(), true);
        if let Some(done) = env.step(&action, policy.version())?.finished.pop() {
            break done;
        }
    };
    println!(
        "policy v{}: return {:.1} in {} steps",
        snap.version, episode.ret, episode.length
    );
    Ok(())
}
