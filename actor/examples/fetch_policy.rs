//! The README's client: fetch the newest policy from a learner and run it for one
//! episode.
//! `cargo run --release -p delayrl-actor --example fetch_policy [grpc[s]://HOST:PORT] [CA.pem]`
//! (`grpcs://` trusts `CA.pem`, else the system's roots; the token, if the learner
//! wants one, comes from `$DELAYRL_TOKEN`).
use delayrl_actor::run::ActorSetup;
use delayrl_actor::{Actor, Policy};
use delayrl_common::transport::{ClientTls, LearnerAddr, grpc, tls};
use delayrl_proto::v1::{GetPolicyRequest, learner_client::LearnerClient};

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let addr: LearnerAddr = args
        .next()
        .unwrap_or_else(|| "grpc://127.0.0.1:50051".into())
        .parse()?;
    let ca = args.next().map(std::path::PathBuf::from);
    let (channel, tls, host_port) = match &addr {
        LearnerAddr::Grpc(hp) => (grpc::channel(hp).await?, false, hp),
        LearnerAddr::Grpcs(hp) => {
            let tls = ClientTls::from_files(ca.as_deref(), None, None)?;
            (grpc::channel_with(hp, Some(&tls)).await?, true, hp)
        }
        LearnerAddr::Shm(_) => return Err("fetch_policy speaks gRPC: grpc:// or grpcs://".into()),
    };
    let mut client = LearnerClient::new(channel).max_decoding_message_size(256 << 20);
    let mut req = tonic::Request::new(GetPolicyRequest::default());
    if let Ok(token) = std::env::var("DELAYRL_TOKEN") {
        // Never in clear text beyond this host.
        if !tls::token_allowed(host_port, tls) {
            return Err("$DELAYRL_TOKEN is sent only over grpcs:// or to loopback".into());
        }
        req.metadata_mut()
            .insert("authorization", format!("Bearer {}", token.trim()).parse()?);
    }
    let snap = client.get_policy(req).await?.into_inner();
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
