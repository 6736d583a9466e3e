//! How much of what sled stores stays resident: writes `count` values of one scene's descriptors
//! (45,360 bytes: 3 HOG frames of 3780 f32) into a fresh database with `cache_capacity` set, then
//! reads them all back in a fresh process, printing each process's resident memory as it goes.
//!
//! `cargo run --release --example sled_resident -- 40000 256` (values, cache MB). Issue 12 needs
//! to know whether the store or the index fills memory at 100,000 places; loadtest/README.md
//! ("What the store keeps resident") has the figures.

use std::error::Error;

const SCENE_BYTES: usize = 45_360;

fn resident_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let [mode, dir, cache_mb] = args.as_slice() {
        if mode == "read" {
            return read_back(std::path::Path::new(dir), cache_mb.parse()?);
        }
    }
    let count: usize = args.first().map_or("40000", String::as_str).parse()?;
    let cache_mb: u64 = args.get(1).map_or("256", String::as_str).parse()?;
    let dir = tempfile::tempdir()?;
    println!("start: resident {:.0} MB", resident_mb());
    {
        let db = open(dir.path(), cache_mb)?;
        let tree = db.open_tree("frames")?;
        let mut value = vec![7u8; SCENE_BYTES];
        for i in 0..count {
            value[..8].copy_from_slice(&(i as u64).to_le_bytes());
            tree.insert((i as u64).to_be_bytes(), value.as_slice())?;
            if (i + 1) % (count / 4).max(1) == 0 {
                println!(
                    "wrote {} values ({:.0} MB): resident {:.0} MB",
                    i + 1,
                    ((i + 1) * SCENE_BYTES) as f64 / 1e6,
                    resident_mb()
                );
            }
        }
        db.flush()?;
    }
    // A fresh process reads them back, so nothing the writer's allocator kept is counted.
    let status = std::process::Command::new(std::env::current_exe()?)
        .arg("read")
        .arg(dir.path())
        .arg(cache_mb.to_string())
        .status()?;
    if !status.success() {
        return Err(format!("the reading process failed: {status}").into());
    }
    Ok(())
}

fn open(dir: &std::path::Path, cache_mb: u64) -> sled::Result<sled::Db> {
    sled::Config::new()
        .path(dir)
        .cache_capacity(cache_mb << 20)
        .open()
}

fn read_back(dir: &std::path::Path, cache_mb: u64) -> Result<(), Box<dyn Error>> {
    let db = open(dir, cache_mb)?;
    println!(
        "reader opened the database: resident {:.0} MB",
        resident_mb()
    );
    let tree = db.open_tree("frames")?;
    let mut read = 0usize;
    for entry in tree.iter() {
        read += entry?.1.len();
    }
    println!(
        "reader read {:.0} MB back with cache_capacity {cache_mb} MB: resident {:.0} MB",
        read as f64 / 1e6,
        resident_mb()
    );
    Ok(())
}
