//! Subcommands of the `placerec` binary, one file each. `main.rs` only parses and dispatches.

pub mod eval;
pub mod keys;
pub mod lors;
pub mod matrix_file;
pub mod serve;
pub mod synth;
