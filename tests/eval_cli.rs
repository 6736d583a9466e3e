//! End to end: `placerec synth` writes a tiny synthetic dataset, `placerec eval` runs the protocol
//! on it and writes its reports.

use std::path::Path;
use std::process::{Command, Output};

fn placerec(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_placerec"))
        .args(args)
        .output()
        .expect("run placerec")
}

fn synth(dir: &Path, places: &str, conditions: &str) {
    let out = placerec(&[
        "synth",
        "--out",
        dir.to_str().unwrap(),
        "--places",
        places,
        "--conditions",
        conditions,
        "--size",
        "64x48",
        "--seed",
        "3",
    ]);
    assert!(
        out.status.success(),
        "synth failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn synth_then_eval_writes_reports_and_beats_chance() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let results = tmp.path().join("results");
    synth(&data, "20", "summer,autumn,winter");
    for cond in ["summer", "autumn", "winter"] {
        let frames = std::fs::read_dir(data.join(cond)).unwrap().count();
        assert_eq!(frames, 20, "{cond}");
    }
    assert!(data.join("summer").join("frame-00019.png").is_file());

    let out = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer,winter",
        "--query",
        "autumn",
        "--seq-len",
        "2",
        "--gamma",
        "0.5,1.0",
        "--tolerance",
        "1",
        "--out",
        results.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "eval failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for file in ["results.json", "results.md", "pr.svg", "gamma.svg"] {
        let path = results.join(file);
        assert!(
            path.is_file() && std::fs::metadata(&path).unwrap().len() > 100,
            "{file} missing or empty"
        );
    }
    let svg = std::fs::read_to_string(results.join("pr.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("recall"));

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(
        json["dataset"]["places"], 19,
        "20 frames hold 19 sequences of 2"
    );
    let methods = json["methods"].as_array().unwrap();
    let names: Vec<&str> = methods
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    for expected in [
        "LORS gamma=0.5",
        "LORS gamma=1",
        "single: summer",
        "single: winter",
        "all templates",
        "SeqSLAM (summer)",
    ] {
        assert!(names.contains(&expected), "missing {expected} in {names:?}");
    }
    let lors = &methods[names.iter().position(|n| *n == "LORS gamma=1").unwrap()];
    // Chance with +-1 tolerance is about 3 / 19.
    let recall = lors["metrics"]["recall_at_1"].as_f64().unwrap();
    assert!(
        recall >= 0.6,
        "LORS recall@1 {recall} is too close to chance"
    );
    let pr = lors["metrics"]["pr"].as_array().unwrap();
    assert!(!pr.is_empty());
    let last_recall = pr.last().unwrap()["recall"].as_f64().unwrap();
    assert!(
        (last_recall - recall).abs() < 1e-9,
        "accepting everything gives recall@1"
    );
    let kept = lors["templates_kept"].as_u64().unwrap();
    assert_eq!(kept, 38, "gamma = 1 keeps both scenes of every place");
}

#[test]
fn eval_reports_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, "4", "summer,fog");

    let missing = placerec(&[
        "eval",
        "--dataset",
        tmp.path().join("nope").to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
    ]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("does not exist"));

    let unknown = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "dusk",
    ]);
    assert!(!unknown.status.success());
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert!(
        stderr.contains("\"dusk\"") && stderr.contains("fog, summer"),
        "{stderr}"
    );

    let leak = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer,fog",
        "--query",
        "fog",
    ]);
    assert!(!leak.status.success());
    assert!(String::from_utf8_lossy(&leak.stderr).contains("also a training condition"));

    // Mismatched frame counts: cut to the shorter condition, with a warning.
    std::fs::remove_file(data.join("fog").join("frame-00003.png")).unwrap();
    let cut = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
    ]);
    assert!(
        cut.status.success(),
        "{}",
        String::from_utf8_lossy(&cut.stderr)
    );
    assert!(String::from_utf8_lossy(&cut.stderr).contains("different frame counts"));
    assert!(String::from_utf8_lossy(&cut.stdout).contains("3 places"));
}

#[test]
fn synth_rejects_unknown_conditions() {
    let tmp = tempfile::tempdir().unwrap();
    let out = placerec(&[
        "synth",
        "--out",
        tmp.path().to_str().unwrap(),
        "--places",
        "2",
        "--conditions",
        "summer,spring",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown condition \"spring\""));
}
