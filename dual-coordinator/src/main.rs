//! fairgne-dual-coordinator (skeleton: the service is built by a later issue).

fn main() -> std::process::ExitCode {
    eprintln!("fairgne-dual-coordinator: not built yet (see the open issues)");
    std::process::ExitCode::from(2)
}
