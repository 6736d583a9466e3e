//! A throwaway PostgreSQL database per test, on the server that `POSTGRES_TEST_CONNINFO` names
//! (e.g. `host=127.0.0.1 port=5432 user=postgres`; `bash .ci/with-postgres cargo test` starts one).
//! Without a server the PostgreSQL half of a test is skipped with a message, unless
//! `POSTGRES_TEST_REQUIRED` is set (as `.ci/with-postgres` sets it), when it fails.
#![allow(dead_code)]

use std::sync::atomic::{AtomicUsize, Ordering};

use placerec::store::{PostgresConfig, Store, StoreError};

/// The server's connection string without a database, if the PostgreSQL half runs.
pub fn postgres_server() -> Option<String> {
    match std::env::var("POSTGRES_TEST_CONNINFO") {
        Ok(conninfo) if !conninfo.trim().is_empty() => Some(conninfo),
        _ => {
            assert!(
                std::env::var_os("POSTGRES_TEST_REQUIRED").is_none(),
                "POSTGRES_TEST_REQUIRED is set but POSTGRES_TEST_CONNINFO names no server"
            );
            eprintln!(
                "POSTGRES_TEST_CONNINFO is not set, so the PostgreSQL half of this test is skipped \
                 (run `bash .ci/with-postgres cargo test` for both backends)"
            );
            None
        }
    }
}

/// A fresh, empty PostgreSQL database, dropped with the value.
pub struct TestDatabase {
    pub server: String,
    pub name: String,
}

impl TestDatabase {
    pub fn create(server: &str) -> Result<Self, postgres::Error> {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let name = format!(
            "placerec_conformance_{}_{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        );
        // Each in its own statement: several in one string would run as one transaction,
        // which PostgreSQL refuses for database DDL.
        administer(
            server,
            &[
                format!("DROP DATABASE IF EXISTS {name}"),
                format!("CREATE DATABASE {name}"),
            ],
        )?;
        Ok(TestDatabase {
            server: server.to_string(),
            name,
        })
    }

    pub fn conninfo(&self) -> String {
        format!("{} dbname={}", self.server, self.name)
    }

    pub fn config(&self) -> PostgresConfig {
        PostgresConfig {
            url: self.conninfo(),
            ..PostgresConfig::default()
        }
    }

    pub fn open(&self) -> Result<Store, StoreError> {
        Store::open_postgres(&self.config())
    }
}

impl Drop for TestDatabase {
    fn drop(&mut self) {
        let drop_it = format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name);
        if let Err(e) = administer(&self.server, &[drop_it]) {
            eprintln!("could not drop test database {}: {e}", self.name);
        }
    }
}

/// Runs `statements` in the server's maintenance database, on a thread of its own: the
/// synchronous client must not run inside an async test's runtime.
fn administer(server: &str, statements: &[String]) -> Result<(), postgres::Error> {
    std::thread::scope(|scope| {
        scope
            .spawn(|| {
                let mut admin = postgres::Client::connect(
                    &format!("{server} dbname=postgres"),
                    postgres::NoTls,
                )?;
                for statement in statements {
                    admin.batch_execute(statement)?;
                }
                Ok(())
            })
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}
