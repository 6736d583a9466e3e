//! `placerec lors` end to end: the real binary on matrix files written to a temporary directory.

use std::path::Path;
use std::process::{Command, Output};

use npyz::WriterBuilder;
use placerec::solve::{gram_from_columns, lors_objective, select_templates};
use serde_json::Value;

const D: usize = 40;
const S: usize = 6;

/// Deterministic d x s data with scene 4 a near copy of scene 1 and scene 5 a near copy of 0.
fn data() -> Vec<Vec<f32>> {
    let mut columns: Vec<Vec<f32>> = (0..S)
        .map(|j| {
            (0..D)
                .map(|i| (((i * 7 + j * 13) % 17) as f32 / 17.0 - 0.5) + 0.1 * (j as f32))
                .collect()
        })
        .collect();
    let (first, second) = (columns[0].clone(), columns[1].clone());
    for (i, (a, b)) in first.iter().zip(&second).enumerate() {
        columns[4][i] = b + 0.01 * ((i % 5) as f32 - 2.0);
        columns[5][i] = a - 0.01 * ((i % 3) as f32 - 1.0);
    }
    for column in &mut columns {
        let n = column.iter().map(|v| v * v).sum::<f32>().sqrt();
        column.iter_mut().for_each(|v| *v /= n);
    }
    columns
}

fn write_npy_f32_c_order(path: &Path, columns: &[Vec<f32>]) {
    let mut bytes = Vec::new();
    {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[D as u64, S as u64])
            .writer(&mut bytes)
            .begin_nd()
            .unwrap();
        for i in 0..D {
            for column in columns {
                writer.push(&column[i]).unwrap();
            }
        }
        writer.finish().unwrap();
    }
    std::fs::write(path, bytes).unwrap();
}

fn write_npy_f64_fortran(path: &Path, columns: &[Vec<f32>]) {
    let mut bytes = Vec::new();
    {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .order(npyz::Order::Fortran)
            .shape(&[D as u64, S as u64])
            .writer(&mut bytes)
            .begin_nd()
            .unwrap();
        for column in columns {
            for &v in column {
                writer.push(&f64::from(v)).unwrap();
            }
        }
        writer.finish().unwrap();
    }
    std::fs::write(path, bytes).unwrap();
}

fn write_raw(path: &Path, columns: &[Vec<f32>]) {
    let mut bytes = (D as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&(S as u64).to_le_bytes());
    for i in 0..D {
        for column in columns {
            bytes.extend_from_slice(&f64::from(column[i]).to_le_bytes());
        }
    }
    std::fs::write(path, bytes).unwrap();
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_placerec"))
        .arg("lors")
        .args(args)
        .output()
        .expect("run placerec")
}

fn run_json(args: &[&str]) -> Value {
    let out = run(args);
    assert!(
        out.status.success(),
        "placerec lors {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

fn numbers(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect()
}

/// Shape, internal consistency and agreement with the library for one JSON answer.
fn check_solution(json: &Value, lambda: f64, gamma: f64, columns: &[Vec<f32>]) {
    let w: Vec<Vec<f64>> = json["W"].as_array().unwrap().iter().map(numbers).collect();
    assert_eq!(w.len(), S);
    assert!(w.iter().all(|row| row.len() == S));
    let rho = numbers(&json["rho"]);
    assert_eq!(rho.len(), S);
    for (row, r) in w.iter().zip(&rho) {
        let l1: f64 = row.iter().map(|v| v.abs()).sum();
        assert!((l1 - r).abs() <= 1e-12 * l1.max(1.0));
    }
    let kept: Vec<usize> = json["kept"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(kept, select_templates(&rho, gamma).unwrap());
    let refs: Vec<&[f32]> = columns.iter().map(|c| c.as_slice()).collect();
    let gram = gram_from_columns(&refs).unwrap();
    let objective = json["objective"].as_f64().unwrap();
    let recomputed = lors_objective(&gram, S, &w, lambda).unwrap();
    assert!(
        (objective - recomputed).abs() <= 1e-9 * recomputed,
        "{objective} vs {recomputed}"
    );
    let history = numbers(&json["objective_history"]);
    assert_eq!(history.last().copied(), Some(objective));
    assert!(json["iterations"].as_u64().is_some());
    assert!(json["solve_ms"].as_f64().unwrap() >= 0.0);
}

#[test]
fn npy_and_raw_inputs_give_the_same_checked_solution() {
    let dir = tempfile::tempdir().unwrap();
    let columns = data();
    let npy = dir.path().join("x.npy");
    let fortran = dir.path().join("x_fortran.npy");
    let raw = dir.path().join("x.bin");
    write_npy_f32_c_order(&npy, &columns);
    write_npy_f64_fortran(&fortran, &columns);
    write_raw(&raw, &columns);
    // 0.7 of the smallest lambda with W = 0, so that some but not all rows vanish.
    let refs: Vec<&[f32]> = columns.iter().map(|c| c.as_slice()).collect();
    let gram = gram_from_columns(&refs).unwrap();
    let lambda_zero = (0..S)
        .map(|i| {
            gram[i * S..(i + 1) * S]
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max)
        * 2.0;
    let (lambda, gamma) = (0.7 * lambda_zero, 0.9);
    let args = |p: &Path| {
        vec![
            "--input".to_string(),
            p.display().to_string(),
            "--lambda".to_string(),
            lambda.to_string(),
            "--gamma".to_string(),
            gamma.to_string(),
        ]
    };
    let mut objectives = Vec::new();
    for path in [&npy, &fortran, &raw] {
        let a = args(path);
        let a: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
        let json = run_json(&a);
        assert_eq!(json["method"], "fast");
        assert_eq!(json["converged"], true);
        check_solution(&json, lambda, gamma, &columns);
        objectives.push(json["objective"].as_f64().unwrap());
    }
    // The f32 file and the two f64 files hold the same numbers.
    for o in &objectives {
        assert!((o - objectives[0]).abs() <= 1e-12 * objectives[0]);
    }
    // Some rows vanish exactly, so fewer than all scenes are kept.
    let a = args(&npy);
    let a: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
    let json = run_json(&a);
    let rho = numbers(&json["rho"]);
    assert!(
        rho.contains(&0.0) && rho.iter().any(|&r| r > 0.0),
        "{rho:?}"
    );
    assert!(json["kept"].as_array().unwrap().len() < S);
}

#[test]
fn algorithm1_flag_reaches_the_same_objective_and_format_flag_overrides_extension() {
    let dir = tempfile::tempdir().unwrap();
    let columns = data();
    let raw_named_npy = dir.path().join("raw_data.npy");
    write_raw(&raw_named_npy, &columns);
    let path = raw_named_npy.display().to_string();
    let fast = run_json(&["--input", &path, "--format", "raw", "--lambda", "0.8"]);
    let alg1 = run_json(&[
        "--input",
        &path,
        "--format",
        "raw",
        "--lambda",
        "0.8",
        "--method",
        "algorithm1",
        "--max-iter",
        "20000",
        "--tol",
        "1e-15",
    ]);
    assert_eq!(alg1["method"], "algorithm1");
    check_solution(&alg1, 0.8, 0.9, &columns);
    let (f, a) = (
        fast["objective"].as_f64().unwrap(),
        alg1["objective"].as_f64().unwrap(),
    );
    assert!(
        f <= a * (1.0 + 1e-12) && (a - f) <= 1e-6 * f,
        "fast {f} alg1 {a}"
    );
}

#[test]
fn bad_inputs_fail_with_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = |args: &[&str]| {
        let out = run(args);
        assert!(!out.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let missing = dir.path().join("missing.npy").display().to_string();
    assert!(stderr(&["--input", &missing]).contains("cannot read matrix file"));

    let short = dir.path().join("short.bin");
    let mut bytes = 3u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(&2u64.to_le_bytes());
    bytes.extend_from_slice(&[0u8; 8 * 5]);
    std::fs::write(&short, bytes).unwrap();
    let message = stderr(&["--input", &short.display().to_string()]);
    assert!(message.contains("header says 3 x 2"), "{message}");

    let bad_npy = dir.path().join("bad.npy");
    std::fs::write(&bad_npy, b"definitely not numpy").unwrap();
    assert!(stderr(&["--input", &bad_npy.display().to_string()]).contains("bad .npy header"));

    let good = dir.path().join("good.bin");
    write_raw(&good, &data());
    let good = good.display().to_string();
    assert!(stderr(&["--input", &good, "--gamma", "1.5"]).contains("invalid gamma"));
    assert!(stderr(&["--input", &good, "--lambda=-1"]).contains("invalid lambda"));
}
