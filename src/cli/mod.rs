//! Subcommands of the `placerec` binary, one file each. `main.rs` only parses and dispatches.

pub mod eval;
pub mod keys;
pub mod lors;
pub mod matrix_file;
pub mod serve;
pub mod synth;

/// A `PATH=VALUE` settings override of `flag` (`serve --set`, `eval --service-set`).
pub(crate) fn setting_pair(flag: &str, pair: &str) -> anyhow::Result<(String, String)> {
    let (path, value) = pair
        .split_once('=')
        .ok_or_else(|| anyhow::anyhow!("{flag} {pair:?} is not PATH=VALUE"))?;
    Ok((path.trim().to_string(), value.to_string()))
}
