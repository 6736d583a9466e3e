//! `placerec keys` (under construction).

#[derive(Debug, clap::Args)]
pub struct KeysArgs {}

pub fn run(_args: KeysArgs) -> anyhow::Result<()> {
    anyhow::bail!("`placerec keys` is not built yet")
}
