//! Generates the fairgne.v1 code with `protox`, a pure-Rust protobuf compiler, so a fresh
//! machine needs no `protoc`. The same descriptor set is written out for server reflection.

use protox::prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["fairgne/v1/coordinator.proto", "fairgne/v1/learner.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["."])?;
    // Reflection describes the coordinator's API (the learner's stream is not reflected).
    let served = protox::compile(["fairgne/v1/coordinator.proto"], ["."])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out_dir.join("fairgne_v1_descriptor.bin"),
        served.encode_to_vec(),
    )?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
