//! Compiles `delayrl/v1/delayrl.proto` without a system `protoc`: protox parses it into
//! a file descriptor set, tonic-prost-build generates the messages and (with the `grpc`
//! feature) the service's client and server.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "delayrl/v1/delayrl.proto";
    println!("cargo::rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    let grpc = std::env::var_os("CARGO_FEATURE_GRPC").is_some();
    tonic_prost_build::configure()
        // prost's codec plus the decoded-size check of `limits` (src/codec.rs).
        .codec_path("crate::codec::BoundedCodec")
        .build_server(grpc)
        .build_client(grpc)
        .compile_fds(fds)?;
    Ok(())
}
