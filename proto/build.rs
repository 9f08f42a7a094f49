//! Compiles `delayrl/v1/delayrl.proto` without a system `protoc`: protox parses it into
//! a file descriptor set, tonic-prost-build generates the messages and services.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "delayrl/v1/delayrl.proto";
    println!("cargo::rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
