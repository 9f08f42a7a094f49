//! The README's client: fetch the newest policy from a learner and run it for one
//! episode.
//! `cargo run --release -p delayrl-actor --example fetch_policy [grpc[s]://HOST:PORT] [CA.pem]`
//! (`grpcs://` trusts `CA.pem`, else the system's roots; the token, if the learner
//! wants one, comes from `$DELAYRL_TOKEN`).
use delayrl_actor::run::ActorSetup;
use delayrl_actor::{Actor, Policy};
use delayrl_common::transport::{ClientTls, LearnerAddr, grpc};
use delayrl_proto::v1::GetPolicyRequest;

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let addr: LearnerAddr = args
        .next()
        .unwrap_or_else(|| "grpc://127.0.0.1:50051".into())
        .parse()?;
    let ca = args.next().map(std::path::PathBuf::from);
    let (host_port, tls) = match &addr {
        LearnerAddr::Grpc(hp) => (hp, None),
        LearnerAddr::Grpcs(hp) => (hp, Some(ClientTls::from_files(ca.as_deref(), None, None)?)),
        LearnerAddr::Shm(_) => return Err("fetch_policy speaks gRPC: grpc:// or grpcs://".into()),
    };
    // The token goes with every call, never in clear text beyond this host.
    let token = std::env::var("DELAYRL_TOKEN").ok();
    let mut client =
        grpc::learner_client(host_port, tls.as_ref(), token.as_deref().map(str::trim)).await?;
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
