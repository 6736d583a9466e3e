//! The `placerec` command line: serve, eval, lors, synth, keys.

use clap::{Parser, Subcommand};
use placerec::cli;

#[derive(Parser)]
#[command(
    name = "placerec",
    version,
    about = "Long-term visual place recognition"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Solve one LORS problem from a d x s matrix file and print the solution as JSON.
    Lors(cli::lors::LorsArgs),
    /// Run the evaluation protocol on a folder dataset (one sub-folder per condition).
    Eval(cli::eval::EvalArgs),
    /// Write a synthetic multi-condition dataset (procedural places under several conditions).
    Synth(cli::synth::SynthArgs),
    /// Run the HTTP service.
    Serve(cli::serve::ServeArgs),
    /// Manage API keys in the data directory.
    Keys(cli::keys::KeysArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Lors(args) => cli::lors::run(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Synth(args) => cli::synth::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Keys(args) => cli::keys::run(args),
    }
}
