//! `placerec keys`: manage API keys directly in the database. On sled, while the server is stopped
//! (sled allows one process per database; with the server running use `POST /v1/admin/keys`); on
//! PostgreSQL (`--postgres-url`), at any time.

use std::path::PathBuf;

use anyhow::Context;

use crate::store::{PostgresConfig, Role, Store};

/// Which database the keys live in.
#[derive(Debug, clap::Args)]
pub struct KeyStore {
    /// The sled data directory (the embedded default).
    #[arg(long, default_value = "./placerec-data")]
    data_dir: PathBuf,
    /// A PostgreSQL connection string (`storage.postgres_url`); when given, the keys are kept
    /// there and `--data-dir` is not used.
    #[arg(long)]
    postgres_url: Option<String>,
}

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
        #[command(flatten)]
        store: KeyStore,
    },
    /// List keys (ids, roles, labels; never the keys).
    List {
        #[command(flatten)]
        store: KeyStore,
    },
    /// Revoke a key by id.
    Revoke {
        id: u64,
        #[command(flatten)]
        store: KeyStore,
    },
}

fn open(at: &KeyStore) -> anyhow::Result<Store> {
    if let Some(url) = &at.postgres_url {
        let config = PostgresConfig {
            url: url.clone(),
            ..PostgresConfig::default()
        };
        return Store::open_postgres(&config).context("cannot open the PostgreSQL database");
    }
    let dir = &at.data_dir;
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
        KeysCommand::Create { role, label, store } => {
            let store = open(&store)?;
            let (key, record) = store.create_key(role, &label)?;
            eprintln!(
                "created {} key {} (store it now; it is not shown again)",
                record.role, record.id
            );
            println!("{key}");
        }
        KeysCommand::List { store } => {
            let store = open(&store)?;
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
        KeysCommand::Revoke { id, store } => {
            let store = open(&store)?;
            if !store.revoke_key(id)? {
                anyhow::bail!("no key with id {id}");
            }
            println!("revoked key {id}");
        }
    }
    Ok(())
}
