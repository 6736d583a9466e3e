//! `placerec keys`: manage API keys directly in the data directory (while the server is stopped: sled
//! allows one process per database; with the server running use `POST /v1/admin/keys`).

use std::path::PathBuf;

use anyhow::Context;

use crate::store::{Role, Store};

/// Arguments of `placerec keys`.
#[derive(Debug, clap::Args)]
pub struct KeysArgs {
    #[command(subcommand)]
    pub command: KeysCommand,
}

/// Key operations.
#[derive(Debug, clap::Subcommand)]
pub enum KeysCommand {
    /// Create a key and print it (once; only its hash is stored).
    Create {
        /// query, robot or admin.
        #[arg(long)]
        role: Role,
        #[arg(long, default_value = "")]
        label: String,
        #[arg(long, default_value = "./placerec-data")]
        data_dir: PathBuf,
    },
    /// List keys (ids, roles, labels; never the keys).
    List {
        #[arg(long, default_value = "./placerec-data")]
        data_dir: PathBuf,
    },
    /// Revoke a key by id.
    Revoke {
        id: u64,
        #[arg(long, default_value = "./placerec-data")]
        data_dir: PathBuf,
    },
}

fn open(dir: &PathBuf) -> anyhow::Result<Store> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Store::open(dir).with_context(|| {
        format!(
            "cannot open the database in {} (is `placerec serve` running on it?)",
            dir.display()
        )
    })
}

pub fn run(args: KeysArgs) -> anyhow::Result<()> {
    match args.command {
        KeysCommand::Create {
            role,
            label,
            data_dir,
        } => {
            let store = open(&data_dir)?;
            let (key, record) = store.create_key(role, &label)?;
            eprintln!(
                "created {} key {} (store it now; it is not shown again)",
                record.role, record.id
            );
            println!("{key}");
        }
        KeysCommand::List { data_dir } => {
            let store = open(&data_dir)?;
            let mut keys: Vec<_> = store.keys()?.into_iter().map(|(_, r)| r).collect();
            keys.sort_by_key(|r| r.id);
            for r in keys {
                println!(
                    "{}\t{}\t{}\t{}",
                    r.id,
                    r.role,
                    if r.revoked { "revoked" } else { "active" },
                    r.label
                );
            }
        }
        KeysCommand::Revoke { id, data_dir } => {
            let store = open(&data_dir)?;
            if !store.revoke_key(id)? {
                anyhow::bail!("no key with id {id}");
            }
            println!("revoked key {id}");
        }
    }
    Ok(())
}
