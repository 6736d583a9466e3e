//! `placerec lors` (under construction).

#[derive(Debug, clap::Args)]
pub struct LorsArgs {}

pub fn run(_args: LorsArgs) -> anyhow::Result<()> {
    anyhow::bail!("`placerec lors` is not built yet")
}
