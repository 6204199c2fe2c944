//! Generates the transport benchmark's `fairgne.bench.v1` code with `protox` (no `protoc`).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "fairgne/bench/v1/bench.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
