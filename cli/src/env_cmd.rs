//! `fairgne env ...` (to be written).

#[derive(Debug, clap::Args)]
pub struct EnvArgs {}

pub fn run(_args: EnvArgs) -> anyhow::Result<()> {
    anyhow::bail!("`fairgne env` is not built yet")
}
