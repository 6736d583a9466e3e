//! Driving real `placerec` processes: their output line by line, their address, a clean stop.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command};
use std::sync::mpsc;
use std::time::Duration;

use serde_json::Value;

pub type TestResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;
pub type AnyError = Box<dyn std::error::Error + Send + Sync>;

pub const BIN: &str = env!("CARGO_BIN_EXE_placerec");

/// Forwards every line of a child's pipe to a channel (so reads can time out).
pub fn lines_of(pipe: impl std::io::Read + Send + 'static) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(pipe).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits for the first line for which `pick` returns something.
pub fn wait_for<T>(
    rx: &mpsc::Receiver<String>,
    seen: &mut Vec<String>,
    pick: impl Fn(&str) -> Option<T>,
) -> Result<T, AnyError> {
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .map_err(|e| format!("{e}; output so far:\n{}", seen.join("\n")))?;
        if let Some(found) = pick(&line) {
            return Ok(found);
        }
        seen.push(line);
    }
}

/// The address and the admin key that `placerec serve --demo` prints on stdout, in that order.
pub fn demo_base_and_key(
    stdout: &mpsc::Receiver<String>,
    seen: &mut Vec<String>,
) -> Result<(String, String), AnyError> {
    let base = wait_for(stdout, seen, |l| {
        l.strip_prefix("placerec demo is up on ")
            .map(str::to_string)
    })?;
    let key = wait_for(stdout, seen, |l| {
        l.strip_prefix("admin key (shown once): ")
            .map(str::to_string)
    })?;
    Ok((base, key))
}

pub fn listening_addr(line: &str) -> Option<String> {
    let v: Value = serde_json::from_str(line).ok()?;
    (v["message"] == "listening").then(|| v["addr"].as_str().map(str::to_string))?
}

/// SIGTERM through kill(1) (no libc dependency); waits for a clean exit.
pub fn terminate(mut child: Child) -> TestResult {
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()?;
    assert!(status.success());
    for _ in 0..200 {
        if let Some(exit) = child.try_wait()? {
            assert!(exit.success(), "serve exited with {exit}");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill()?;
    Err("serve did not stop within 10 s of SIGTERM".into())
}
