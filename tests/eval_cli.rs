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
    synth_sized(dir, places, conditions, "64x48");
}

fn synth_sized(dir: &Path, places: &str, conditions: &str, size: &str) {
    let out = placerec(&[
        "synth",
        "--out",
        dir.to_str().unwrap(),
        "--places",
        places,
        "--conditions",
        conditions,
        "--size",
        size,
        "--seed",
        "3",
    ]);
    assert!(
        out.status.success(),
        "synth failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `placerec eval --dataset <data> <args> --out <results>`, which must succeed: its stdout and
/// its `results.json`.
fn eval_ok(data: &Path, results: &Path, args: &[&str]) -> (String, serde_json::Value) {
    let mut all = vec!["eval", "--dataset", data.to_str().unwrap()];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--out", results.to_str().unwrap()]);
    let out = placerec(&all);
    assert!(
        out.status.success(),
        "eval failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json =
        serde_json::from_str(&std::fs::read_to_string(results.join("results.json")).unwrap())
            .unwrap();
    (String::from_utf8_lossy(&out.stdout).into_owned(), json)
}

/// A synthetic dataset of `places` in `conditions` (64x48) evaluated with `args` and summer and
/// winter as training conditions: the temporary folder (results in `results/`), stdout and
/// `results.json`.
fn eval_summer_winter(
    places: &str,
    conditions: &str,
    args: &[&str],
) -> (tempfile::TempDir, String, serde_json::Value) {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, places, conditions);
    let mut all = vec!["--train", "summer,winter"];
    all.extend_from_slice(args);
    let (stdout, json) = eval_ok(&data, &tmp.path().join("results"), &all);
    (tmp, stdout, json)
}

#[test]
fn synth_then_eval_writes_reports_and_beats_chance() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let results = tmp.path().join("results");
    synth(&data, "20", "summer,autumn,winter");
    for cond in ["summer", "autumn", "winter"] {
        let folder = data.join(cond);
        let frames = std::fs::read_dir(&folder)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "png")
            })
            .count();
        assert_eq!(frames, 20, "{cond}");
        // What the renderer knows: a label map per frame and the landmark boxes.
        assert_eq!(
            std::fs::read_dir(folder.join("labels")).unwrap().count(),
            20
        );
        assert!(folder.join("landmarks.json").is_file());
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

    // The service row: the server's default pipeline, with its calibration report.
    let service: Vec<&serde_json::Value> = methods
        .iter()
        .filter(|m| m["family"] == "service")
        .collect();
    assert_eq!(service.len(), 1, "exactly one service row");
    let service_recall = service[0]["metrics"]["recall_at_1"].as_f64().unwrap();
    assert!(service_recall >= 0.6, "service R@1 {service_recall}");
    let report = &json["service"];
    let fitted = report["fitted"].as_array().unwrap();
    // Single frames and full 2-frame bursts, each from leave-one-out samples of the map: 19
    // places keep at most 2 templates each, so at most 38 samples, below the 50 a fit needs.
    assert_eq!(fitted.len(), 2);
    for f in fitted {
        assert!(f["samples"].as_u64().unwrap() <= 38);
        assert!(f["fallback"].as_str().unwrap().contains("samples"), "{f}");
    }
    assert_eq!(
        report["calibrated"], false,
        "a fallback map is not calibrated"
    );
    let ece = report["ece"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&ece));
    // What a perfect confidence would show on these few queries: well above 0, below 1.
    let (floor, floor_p90) = (
        report["ece_floor_mean"].as_f64().unwrap(),
        report["ece_floor_p90"].as_f64().unwrap(),
    );
    assert!(
        0.0 < floor && floor <= floor_p90 && floor_p90 < 1.0,
        "{report}"
    );
    assert!(
        report["open_set"].is_null(),
        "19 places are too few to leave a block of 20 out"
    );
    assert_eq!(report["reliability"].as_array().unwrap().len(), 10);
    let svg = std::fs::read_to_string(results.join("reliability.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("perfect calibration"));
    // The study rows: each descriptor alone, the concatenation, centered and hub-corrected.
    let study = json["study"]["rows"].as_array().unwrap();
    for family in ["descriptor", "concat"] {
        assert!(study.iter().any(|r| r["family"] == family), "{family}");
    }
    let hog_alone = study
        .iter()
        .find(|r| {
            r["name"]
                .as_str()
                .is_some_and(|n| n.starts_with("hog alone, all, max cosine"))
        })
        .unwrap();
    let all = method_named(methods, "all templates");
    assert_eq!(
        hog_alone["metrics"]["recall_at_1"], all["metrics"]["recall_at_1"],
        "HOG alone over all templates is the all-templates row, computed another way"
    );
}

/// The service row's open-set measurement: a map without places 80..100 is queried from every
/// place; the queries of 81..100 (none of their neighbours held) have no right answer.
#[test]
fn the_service_row_says_unknown_to_places_the_map_does_not_hold() {
    let (tmp, _, json) = eval_summer_winter(
        "100",
        "summer,winter,autumn",
        &[
            "--query",
            "autumn",
            "--seq-len",
            "1",
            "--gamma",
            "1.0",
            "--tolerance",
            "1",
            "--no-study",
        ],
    );
    let open = &json["service"]["open_set"];
    let count = |k: &str| open[k].as_u64().unwrap_or_else(|| panic!("{k} in {open}"));
    assert_eq!(count("mapped_places"), 80, "{open}");
    assert_eq!(count("unmapped_queries"), 19, "{open}");
    let (accepted, right) = (count("mapped_accepted"), count("mapped_accepted_right"));
    let false_accepts = count("unmapped_accepted");
    assert!(right <= accepted && accepted <= 80);
    let rate = open["false_accept_rate"].as_f64().unwrap();
    assert!((rate - false_accepts as f64 / 19.0).abs() < 1e-12);
    // Mapped places are found and accepted; a place the map lacks is far less often accepted
    // (its best answer is a stranger, with no lead over the rest).
    assert!(right >= 40, "{open}");
    assert!(
        rate < 0.5 * accepted as f64 / 80.0,
        "unmapped queries accepted nearly as often as mapped ones: {open}"
    );
    let precision = open["precision_at_acceptance"].as_f64().unwrap();
    assert!((precision - right as f64 / (accepted + false_accepts) as f64).abs() < 1e-12);
    let md = std::fs::read_to_string(tmp.path().join("results/results.md")).unwrap();
    assert!(md.contains("Open set"), "{md}");
    // The transfer check: each training condition's leave-one-out samples under the curve of
    // the others, named, with the mean and worst of their ECEs.
    let fitted = json["service"]["fitted"].as_array().unwrap();
    assert!(fitted.iter().any(|f| f["fallback"].is_null()), "{fitted:?}");
    for f in fitted.iter().filter(|f| f["fallback"].is_null()) {
        let rows = f["transfer"].as_array().unwrap();
        assert!(rows.len() >= 2, "{f}");
        let eces: Vec<f64> = rows.iter().map(|r| r["ece"].as_f64().unwrap()).collect();
        for r in rows {
            let name = r["condition"].as_str().unwrap_or("");
            assert!(["summer", "winter", "autumn"].contains(&name), "{r}");
            assert!(r["samples"].as_u64().unwrap() >= 20, "{r}");
        }
        let mean = eces.iter().sum::<f64>() / eces.len() as f64;
        let worst = eces.iter().copied().fold(0.0, f64::max);
        assert!((f["transfer_ece_mean"].as_f64().unwrap() - mean).abs() < 1e-12);
        assert_eq!(f["transfer_ece_worst"].as_f64().unwrap(), worst);
    }
    assert!(md.contains("transfer check"), "{md}");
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

fn method_named<'a>(rows: &'a [serde_json::Value], name: &str) -> &'a serde_json::Value {
    rows.iter()
        .find(|r| r["name"] == name)
        .unwrap_or_else(|| panic!("no row {name}"))
}

#[test]
fn eval_two_stage_rows_match_exact_when_every_place_is_shortlisted() {
    let (_tmp, stdout, json) = eval_summer_winter(
        "16",
        "summer,autumn,winter",
        &[
            "--query",
            "autumn",
            "--seq-len",
            "2",
            "--gamma",
            "0.5",
            "--seqslam-reference",
            "none",
            "--two-stage",
            "32:int8,0:int8",
            "--shortlist",
            "2,50",
            "--two-stage-single-frame",
        ],
    );
    assert!(stdout.contains("Two-stage search") && stdout.contains("**exact** (f32)"));
    let places = json["dataset"]["places"].as_u64().unwrap();
    assert_eq!(places, 15);
    let methods = json["methods"].as_array().unwrap();
    let two_stage = &json["two_stage"];
    let rows = two_stage["rows"].as_array().unwrap();
    let single_exact = two_stage["single_frame_exact"].as_array().unwrap();
    // LORS gamma=0.5, single: summer, single: winter, all templates (and the service row, which
    // has no two-stage rows); x 2 configs x 2 shortlists x 2 query kinds.
    assert_eq!(methods.len(), 5);
    assert_eq!(methods[4]["family"], "service");
    assert_eq!(single_exact.len(), 4);
    assert_eq!(rows.len(), 4 * 2 * 2 * 2);

    let mut full_shortlists = 0;
    let mut truth_dropped = 0;
    for row in rows {
        let base = row["base"].as_str().unwrap();
        let exact = match row["query"].as_str().unwrap() {
            "sequence" => method_named(methods, base),
            "single_frame" => method_named(single_exact, &format!("{base} [single frame, exact]")),
            other => panic!("query kind {other}"),
        };
        let name = row["name"].as_str().unwrap();
        assert!(name.contains("two-stage"), "{name}");
        let stage_one = row["stage_one_bytes"].as_u64().unwrap();
        let exact_bytes = row["exact_bytes"].as_u64().unwrap();
        assert_eq!(exact_bytes, exact["bytes"].as_u64().unwrap(), "{name}");
        assert!(
            stage_one > 0 && stage_one < exact_bytes,
            "{name}: stage one {stage_one} B vs exact {exact_bytes} B"
        );
        let metric = |v: &serde_json::Value, key: &str| v["metrics"][key].as_f64().unwrap();
        let delta = row["delta_recall_at_1"].as_f64().unwrap();
        assert!(
            (metric(row, "recall_at_1") - metric(exact, "recall_at_1") - delta).abs() < 1e-12,
            "{name}: delta is two-stage minus exact"
        );
        if row["compact"]["shortlist"].as_u64().unwrap() >= places {
            // Every place is re-ranked exactly, so the two-stage answer is the exact one.
            full_shortlists += 1;
            for key in ["recall_at_1", "recall_at_5", "pr_auc", "max_f1"] {
                assert!(
                    (metric(row, key) - metric(exact, key)).abs() < 1e-12,
                    "{name}: {key} {} vs exact {}",
                    metric(row, key),
                    metric(exact, key)
                );
            }
            assert_eq!(row["truth_shortlisted"].as_f64().unwrap(), 1.0, "{name}");
        } else {
            // A shortlist of 2 holds at most 2 places: recall@5 cannot exceed the shortlist's
            // ceiling.
            let ceiling = row["truth_shortlisted"].as_f64().unwrap();
            assert!(metric(row, "recall_at_5") <= ceiling + 1e-12, "{name}");
            truth_dropped += usize::from(ceiling < 1.0);
        }
    }
    assert_eq!(full_shortlists, rows.len() / 2);
    assert!(
        truth_dropped > 0,
        "a 2-place shortlist out of 15 never dropped the truth: stage one is not restricting anything"
    );
    let lors = method_named(methods, "LORS gamma=0.5");
    assert!(
        lors["metrics"]["recall_at_1"].as_f64().unwrap() > 0.3,
        "the exact reference must beat chance for the comparison to mean anything"
    );
}

#[test]
fn eval_rejects_bad_two_stage_options() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, "4", "summer,fog");
    let base = [
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
    ];
    for (extra, message) in [
        (&["--two-stage", "0:f32"][..], "exact rows again"),
        (&["--two-stage", "512"][..], "DIM:KIND"),
        (
            &["--two-stage", "64:int8", "--shortlist", "1"][..],
            "below 2",
        ),
        (
            &["--two-stage", "64:int8", "--two-stage-single-frame"][..],
            "--seq-len > 1",
        ),
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let out = placerec(&args);
        assert!(!out.status.success(), "{extra:?} was accepted");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(message), "{extra:?}: {stderr}");
    }
}

#[test]
fn eval_rerank_rows_come_from_the_dataset_annotations() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let results = tmp.path().join("results");
    synth(&data, "12", "summer,winter,fog");
    let out = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer,winter",
        "--query",
        "fog",
        "--gamma",
        "1.0",
        "--no-study",
        "--seqslam-reference",
        "none",
        "--rerank",
        "halge,hierarchical",
        "--rerank-shortlist",
        "5",
        "--out",
        results.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "eval failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("results.json")).unwrap())
            .unwrap();
    let rows = json["methods"].as_array().unwrap();
    let family = |f: &str| rows.iter().filter(|m| m["family"] == f).count();
    // p = 1.5, p = 2, the sum, spatial edges, proposed cells, no landmarks, the paper's span.
    assert_eq!(family("halge"), 7);
    // Three label sources x (coarse, fine, n = 10, n = 15, first stage + fine).
    assert_eq!(family("hierarchical"), 15);
    let notes: Vec<&str> = json["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n.as_str())
        .collect();
    assert!(
        notes.iter().any(|n| n.contains("landmarks.json boxes")),
        "{notes:?}"
    );
    assert!(
        notes.iter().any(|n| n.contains("pixel classifier")),
        "{notes:?}"
    );
    // Every HALGE place got a model from its two conditions' boxes, and the re-ranked rows are
    // real rankings of the 12 places.
    assert!(
        notes
            .iter()
            .any(|n| n.contains("HALGE p=1.5, boxes: models for 12 of 12 places")),
        "{notes:?}"
    );
    for row in rows
        .iter()
        .filter(|m| m["family"] == "halge" || m["family"] == "hierarchical")
    {
        let r1 = row["metrics"]["recall_at_1"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&r1), "{}", row["name"]);
        assert_eq!(row["metrics"]["queries"], 12);
    }
    let bad = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
        "--rerank",
        "fomp",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("known: halge, hierarchical"));
}

#[test]
fn eval_verified_rows_verify_day_queries_and_say_when_frames_are_too_small() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |size: &str| -> serde_json::Value {
        let data = tmp.path().join(format!("data-{size}"));
        let results = tmp.path().join(format!("results-{size}"));
        synth_sized(&data, "12", "summer,winter,autumn", size);
        let out = placerec(&[
            "eval",
            "--dataset",
            data.to_str().unwrap(),
            "--train",
            "summer,winter",
            "--query",
            "autumn",
            "--gamma",
            "1.0",
            "--no-study",
            "--seqslam-reference",
            "none",
            "--verify",
            "--verify-top-n",
            "3",
            "--out",
            results.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "eval failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(&std::fs::read_to_string(results.join("results.json")).unwrap())
            .unwrap()
    };
    let notes = |json: &serde_json::Value| -> Vec<String> {
        json["notes"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|n| n.as_str().map(String::from))
            .collect()
    };
    let json = run("160x120");
    let rows = json["methods"].as_array().unwrap();
    let verified: Vec<_> = rows.iter().filter(|m| m["family"] == "verified").collect();
    assert_eq!(verified.len(), 1);
    assert_eq!(verified[0]["name"], "all templates + verified top 3");
    let baseline = method_named(rows, "all templates");
    let r1 = |row: &serde_json::Value| row["metrics"]["recall_at_1"].as_f64().unwrap();
    // Verified places only move ahead of unverified ones, and a day frame of the same place
    // verifies: the best place can only be right more often.
    assert!(
        r1(verified[0]) >= r1(baseline),
        "{verified:?} vs {baseline}"
    );
    let notes_160 = notes(&json);
    assert!(
        notes_160
            .iter()
            .any(|n| n.contains("24 of 24 template frames and 12 of 12 query frames have features")),
        "{notes_160:?}"
    );
    let counted = notes_160
        .iter()
        .find_map(|n| {
            n.strip_prefix("verified: ")
                .and_then(|n| n.split(" of 12 queries").next())
                .and_then(|n| n.parse::<usize>().ok())
        })
        .expect("a count of verified queries");
    assert!(counted >= 6, "{notes_160:?}");
    // 64x48 frames are below the detector's 64-pixel minimum: nothing verifies, and the rows
    // say so rather than pretend.
    let small = notes(&run("64x48"));
    assert!(
        small
            .iter()
            .any(|n| n.contains("0 of 24 template frames and 0 of 12 query frames have features")),
        "{small:?}"
    );
}

#[test]
fn eval_geo_rows_use_the_synthetic_positions_and_a_tight_fix_helps() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let results = tmp.path().join("results");
    synth(&data, "30", "summer,fog");
    let positions: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("positions.json")).unwrap())
            .unwrap();
    assert_eq!(positions["positions"].as_array().map(Vec::len), Some(30));
    assert_eq!(positions["metres_between_places"], 10.0);
    let out = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
        "--gamma",
        "1.0",
        "--no-study",
        "--seqslam-reference",
        "none",
        "--gps-noise-m",
        "2,500",
        "--out",
        results.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "eval failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("results.json")).unwrap())
            .unwrap();
    let rows = json["methods"].as_array().unwrap();
    assert_eq!(rows.iter().filter(|m| m["family"] == "geo").count(), 4);
    let r1 = |name: &str| {
        method_named(rows, name)["metrics"]["recall_at_1"]
            .as_f64()
            .unwrap()
    };
    // A 2 m fix among places 10 m apart all but names the place; 500 m says next to nothing
    // about 300 m of route (the filter drops only the few queries whose fix is off by more than
    // 3 sigma, and the prior barely moves the ranking).
    assert!(r1("all templates + geo filter, GPS sigma 2 m") >= 0.9);
    assert!(r1("all templates + geo prior, GPS sigma 2 m") >= 0.9);
    for mode in ["filter", "prior"] {
        let loose = r1(&format!("all templates + geo {mode}, GPS sigma 500 m"));
        assert!(
            (loose - r1("all templates")).abs() <= 0.1,
            "{mode}: {loose}"
        );
    }
    let bad = placerec(&[
        "eval",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "summer",
        "--query",
        "fog",
        "--gps-noise-m",
        "0",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("must be > 0"));
}
