//! Writing a run's results: results.json (everything, PR curves thinned), results.md (tables),
//! pr.svg and gamma.svg.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::plots::{write_gamma_plot, write_pr_plot};
use super::protocol::{EvalError, EvalReport};
use super::reliability::write_reliability_plot;
use super::two_stage::{
    QueryKind, TwoStageReport, TwoStageResult, SINGLE_FRAME_SUFFIX, TWO_STAGE_PR_POINTS,
};
use crate::features::WhiteningConfig;
use crate::recognize::CompactConfig;

/// File names written into the output folder.
pub const RESULTS_JSON: &str = "results.json";
pub const RESULTS_MD: &str = "results.md";
pub const PR_SVG: &str = "pr.svg";
pub const GAMMA_SVG: &str = "gamma.svg";
pub const RELIABILITY_SVG: &str = "reliability.svg";
/// The FOMP view-weight heat strip (with `--fomp`).
pub const FOMP_VIEWS_SVG: &str = "fomp-views.svg";

fn human_bytes(bytes: usize) -> String {
    let b = bytes as f64;
    if b >= 1024.0 * 1024.0 {
        format!("{:.2} MiB", b / (1024.0 * 1024.0))
    } else if b >= 1024.0 {
        format!("{:.1} KiB", b / 1024.0)
    } else {
        format!("{bytes} B")
    }
}

/// A short title for plots: "<dataset>: train a,b -> query c, f = F".
pub fn run_title(report: &EvalReport) -> String {
    let name = report
        .options
        .dataset
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "{name}: train {} -> query {}, f = {}, lambda = {}",
        report.options.train.join(","),
        report.options.query,
        report.options.seq_len,
        report.options.lambda
    )
}

/// The markdown tables of a run (also embedded in docs).
pub fn markdown(report: &EvalReport) -> String {
    let o = &report.options;
    let d = &report.dataset;
    let mut md = String::new();
    let _ = writeln!(md, "# {}\n", run_title(report));
    let _ = writeln!(
        md,
        "Dataset `{}` ({} frames per condition, {}x{} px), {} places (stride {}), tolerance +-{} frames, \
         descriptors {} ({} values per frame, {} per template), pre-normalisation {}.\n",
        d.root.display(),
        d.frames,
        d.frame_size.0,
        d.frame_size.1,
        d.places,
        o.stride,
        o.tolerance,
        report.descriptor.kinds.join("+"),
        report.descriptor.frame_len,
        report.descriptor.template_len,
        report.descriptor.prenormalise.as_str()
    );
    if o.exact_rows != crate::recognize::RowPrecision::F32 {
        let _ = writeln!(
            md,
            "> Rows: every template method's index rows are scored as {} storage reads them back \
             (each frame on its own scale); the `service` row and the study keep f32.\n",
            o.exact_rows.label()
        );
    }
    if o.gray_decode {
        let _ = writeln!(
            md,
            "> Decode: frames decoded to gray as the service decodes gray-only queries (a JPEG's \
             luma plane alone).\n"
        );
    }
    for w in &d.warnings {
        let _ = writeln!(md, "> Warning: {w}\n");
    }
    for n in &report.notes {
        let _ = writeln!(md, "> Note: {n}\n");
    }
    let _ = writeln!(
        md,
        "| method | kept | kept % | bytes | R@1 | R@5 | PR-AUC | max F1 | R@100%P | train s (per place ms) | query us mean / p50 / p95 |"
    );
    let _ = writeln!(
        md,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for m in &report.methods {
        let _ = writeln!(
            md,
            "| {} | {} / {} | {:.1} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} ({:.3}) | {:.0} / {:.0} / {:.0} |",
            m.name,
            m.templates_kept,
            m.templates_total,
            m.kept_percent,
            human_bytes(m.bytes),
            m.metrics.recall_at_1,
            m.metrics.recall_at_5,
            m.metrics.pr_auc,
            m.metrics.max_f1,
            m.metrics.recall_at_100_precision,
            m.train_total_s,
            m.train_per_place_ms,
            m.latency.mean_us,
            m.latency.p50_us,
            m.latency.p95_us
        );
    }
    let dl = &report.descriptor.describe_frame_latency;
    let _ = writeln!(
        md,
        "\nQuery latency of the template methods is the score alone (`TemplateIndex::score_places`, one query at a \
         time); describing a frame adds {:.0} us mean / {:.0} p50 / {:.0} p95 per frame (x f frames per query). \
         SeqSLAM latency: difference columns, enhancement and line search from ready thumbnails. SeqSLAM line \
         length {} frames, velocities {:?}, enhancement window {}.\n",
        dl.mean_us, dl.p50_us, dl.p95_us, o.seqslam.seq_len, o.seqslam.velocities, o.seqslam.enhance_window
    );
    let l = &report.lors;
    let _ = writeln!(
        md,
        "LORS: lambda {}, s = {} scenes per place, mean {:.1} iterations, {:.1}% converged, solve time {:.3} s total.\n",
        l.lambda,
        l.scenes_per_place,
        l.mean_iterations,
        100.0 * l.converged_fraction,
        l.solve_total_s
    );
    let shares: Vec<String> = l
        .mean_rho_share_by_condition
        .iter()
        .map(|(c, v)| format!("{c} {:.3}", v))
        .collect();
    let _ = writeln!(
        md,
        "Mean share of rho per training condition: {}.\n",
        shares.join(", ")
    );
    let conditions: Vec<&String> = o.train.iter().collect();
    let _ = write!(
        md,
        "| gamma | templates per place (count of places keeping 0..s) |"
    );
    for c in &conditions {
        let _ = write!(md, " kept {c} |");
    }
    let _ = writeln!(md);
    let _ = write!(md, "|---:|---|");
    for _ in &conditions {
        let _ = write!(md, "---:|");
    }
    let _ = writeln!(md);
    for sel in &l.selections {
        let _ = write!(
            md,
            "| {} | {:?} |",
            sel.gamma, sel.templates_per_place_histogram
        );
        for c in &conditions {
            let _ = write!(
                md,
                " {} |",
                sel.kept_by_condition.get(*c).copied().unwrap_or(0)
            );
        }
        let _ = writeln!(md);
    }
    if let Some(service) = &report.service {
        service_markdown(&mut md, service);
    }
    if let Some(study) = &report.study {
        study_markdown(&mut md, study);
    }
    if let Some(ts) = &report.two_stage {
        two_stage_markdown(&mut md, report, ts);
    }
    if let Some(fomp) = &report.fomp {
        fomp_markdown(&mut md, report, fomp);
    }
    md
}

/// The FOMP rows with their heading errors, and the learned weights.
fn fomp_markdown(md: &mut String, report: &EvalReport, fomp: &super::fomp_rows::FompReport) {
    let _ = writeln!(
        md,
        "\n## FOMP (panoramas, {} views of {:.0} degrees, modalities {})\n\n\
         Weights learned on {} places ({} panoramas, {} features, one class per {}): {} iterations{}, objective {:.4} -> {:.4}, {:.1} s.\n",
        fomp.views,
        fomp.view_degrees,
        fomp.modalities.join(", "),
        fomp.fit.places,
        fomp.fit.samples,
        fomp.fit.features,
        match fomp.fit.targets {
            super::fomp_rows::FitTargets::Places => "place",
            super::fomp_rows::FitTargets::Conditions => "training condition",
        },
        fomp.fit.iterations,
        if fomp.fit.converged { "" } else { " (not converged)" },
        fomp.fit.objective_first,
        fomp.fit.objective_last,
        fomp.fit.seconds,
    );
    let _ = writeln!(
        md,
        "| method | R@1 | R@5 | PR-AUC | R@100%P | heading error median / p95 (deg) | query p50 ms |\n|---|---:|---:|---:|---:|---:|---:|"
    );
    for detail in &fomp.rows {
        let Some(row) = report
            .methods
            .iter()
            .find(|m| m.family == "fomp" && m.name == detail.name)
        else {
            continue;
        };
        let heading = match (
            detail.heading_error_median_deg,
            detail.heading_error_p95_deg,
        ) {
            (Some(median), Some(p95)) => {
                format!("{median:.1} / {p95:.1} (n={})", detail.headings_measured)
            }
            _ => "-".into(),
        };
        let _ = writeln!(
            md,
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {:.2} |",
            row.name,
            row.metrics.recall_at_1,
            row.metrics.recall_at_5,
            row.metrics.pr_auc,
            row.metrics.recall_at_100_precision,
            heading,
            row.latency.p50_us / 1000.0,
        );
    }
    let fmt = |w: &[f32]| {
        w.iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let _ = writeln!(
        md,
        "\nView weights w_A (views from -180 degrees, 0 = direction of travel): {}\n\nModality weights w_M ({}): {}",
        fmt(&fomp.view_weights),
        fomp.modalities.join(", "),
        fmt(&fomp.modality_weights),
    );
    for note in &fomp.notes {
        let _ = writeln!(md, "\n{note}");
    }
}

fn signed(delta: f64) -> String {
    // Rounded to the printed precision first, so that a tiny negative never prints as "-0.000".
    let rounded = (delta * 1000.0).round() / 1000.0;
    if rounded == 0.0 {
        "0.000".into()
    } else {
        format!("{rounded:+.3}")
    }
}

/// The two-stage table: per template method its exact row, then its two-stage rows.
fn service_markdown(md: &mut String, service: &super::service_row::ServiceReport) {
    let _ = writeln!(
        md,
        "\n## Service row: confidence and acceptance\n\nTemplates kept per condition: {:?}.\n",
        service.kept_by_condition
    );
    for f in &service.fitted {
        let _ = writeln!(
            md,
            "- calibration for {}-frame queries: {} leave-one-out samples, {} right ({}){}",
            f.frames,
            f.samples,
            f.correct,
            if f.two_stage {
                "two-stage scan"
            } else {
                "exact scan"
            },
            f.fallback
                .as_ref()
                .map(|r| format!("; fallback to threshold and margin: {r}"))
                .unwrap_or_default()
        );
        if let (Some(mean), Some(worst)) = (f.transfer_ece_mean, f.transfer_ece_worst) {
            let each: Vec<String> = f
                .transfer
                .iter()
                .map(|t| {
                    format!(
                        "{} ({} samples): confidence {:.2} for accuracy {:.2}, ECE {:.3}",
                        t.condition.as_deref().unwrap_or("unknown"),
                        t.samples,
                        t.mean_confidence,
                        t.accuracy,
                        t.ece
                    )
                })
                .collect();
            let _ = writeln!(
                md,
                "  - transfer check (each held-out condition under the curve of the others): ECE mean {mean:.3}, worst {worst:.3} ({})",
                each.join("; ")
            );
        }
    }
    let _ = writeln!(
        md,
        "\n| confidence | ECE | ECE of a perfect confidence here (mean / p90) | target precision | accepted | precision at acceptance | recall at acceptance | precision / target |\n|---|---:|---|---:|---:|---:|---:|---:|\n| {} | {:.3} | {:.3} / {:.3} | {:.2} | {} | {:.3} | {:.3} | {:.3} |",
        if service.calibrated { "calibrated" } else { "heuristic (no calibration)" },
        service.ece,
        service.ece_floor_mean,
        service.ece_floor_p90,
        service.target_precision,
        service.accepted,
        service.precision_at_acceptance,
        service.recall_at_acceptance,
        service.precision_over_target
    );
    match &service.open_set {
        Some(o) => {
            let _ = writeln!(
                md,
                "\nOpen set: the same pipeline on a map without every {}th block of {} places, queried from the places it holds and from those it lacks. \
                 A query of a left-out place with no held place near has no right answer.\n\n\
                 | mapped places | accepted | right | unmapped queries | accepted (false) | false-accept rate | precision over the stream | unmapped share | ECE over the stream |\n\
                 |---:|---:|---:|---:|---:|---:|---:|---:|---:|\n\
                 | {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                super::service_row::OPEN_SET_EVERY,
                super::service_row::OPEN_SET_BLOCK,
                o.mapped_places,
                o.mapped_accepted,
                o.mapped_accepted_right,
                o.unmapped_queries,
                o.unmapped_accepted,
                o.false_accept_rate,
                o.precision_at_acceptance,
                o.unmapped_share,
                o.ece
            );
        }
        None => {
            let _ = writeln!(
                md,
                "\nOpen set: not measured (too few places to leave a block out)."
            );
        }
    }
}

fn study_markdown(md: &mut String, study: &super::study::StudyReport) {
    let _ = writeln!(
        md,
        "\n## Recognition-quality study\n\nModalities {} ({} values per frame), each unit-normalised and weighted \
         by sqrt(omega) so a dot product is the fused score sum omega_m cos_m; centered = the map's mean block \
         subtracted per modality; whitened = PCA whitening with shrinkage of the weighted frame (the top {} \
         directions and an isotropic remainder, beta {}, fitted on at most {} training frames); hub-corrected = cos - (r_t + r_q)/2 with r the mean of the {} highest cosines.\n",
        study.modalities.join(", "),
        study.frame_len,
        WhiteningConfig::default().directions,
        WhiteningConfig::default().shrinkage,
        WhiteningConfig::default().max_samples,
        study.hub_k
    );
    let _ = writeln!(
        md,
        "| method | weights | kept % | R@1 | R@5 | PR-AUC | max F1 | R@100%P | LOO samples |\n|---|---|---:|---:|---:|---:|---:|---:|---:|"
    );
    for row in &study.rows {
        let weights: Vec<String> = row
            .weights
            .iter()
            .filter(|(_, w)| *w > 0.0)
            .map(|(k, w)| format!("{k} {w:.2}"))
            .collect();
        let m = &row.metrics;
        let _ = writeln!(
            md,
            "| {} | {} | {:.1} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} |",
            row.name,
            weights.join(", "),
            row.kept_percent,
            m.recall_at_1,
            m.recall_at_5,
            m.pr_auc,
            m.max_f1,
            m.recall_at_100_precision,
            row.loo_samples
        );
    }
    for note in &study.notes {
        let _ = writeln!(md, "\n{note}");
    }
}

fn two_stage_markdown(md: &mut String, report: &EvalReport, ts: &TwoStageReport) {
    let _ = writeln!(
        md,
        "\n## Two-stage search (compact stage one + exact re-ranking)\n\n\
         Rows marked **exact** scan every template in f32 (`TemplateIndex::score_places*`, as in the table above); \
         two-stage rows scan the compact rows (`stage one` = projection dim per compact row : storage, 0 = no \
         projection; centered, seed {:#x}), shortlist `shortlist` places and re-rank those exactly \
         (`TemplateIndex::score_places*_two_stage`). A place that is not shortlisted has no score and counts as never \
         retrieved (R@5 counts shortlisted places only; the PR sweep uses the best shortlisted place's exact score; \
         results.json keeps {} points of each two-stage PR curve). delta = two-stage - exact on the same templates and queries (negative = recall lost). `truth listed` = share \
         of queries with a correct place among the shortlisted ones (the recall ceiling). Bytes: what one query \
         streams (stage one: `compact_bytes()`; exact: `bytes()`; the two-stage re-ranking adds `shortlist` places' \
         f32 rows). Latency: the whole score call, one query at a time.\n",
        CompactConfig::default().seed,
        TWO_STAGE_PR_POINTS
    );
    if let Some(t) = ts.single_frame_tolerance {
        let _ = writeln!(
            md,
            "Single-frame rows: the query is the middle frame (index floor(f/2)) of each query window, scored against \
             the f-frame templates on its best alignment (`score_places_frames`, compact form built per frame with \
             `with_compact_frames`); a match is correct within +-{t} frames (the tolerance plus floor(f/2): every place \
             whose window holds the frame).\n"
        );
    }
    let _ = writeln!(
        md,
        "| method | query | stage one | shortlist | scanned bytes | R@1 | delta R@1 | R@5 | delta R@5 | PR-AUC | delta PR-AUC | truth listed | query us mean / p50 / p95 |"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    let exact_rows = report
        .methods
        .iter()
        .map(|m| (m, QueryKind::Sequence))
        .chain(
            ts.single_frame_exact
                .iter()
                .map(|m| (m, QueryKind::SingleFrame)),
        );
    for (exact, kind) in exact_rows {
        let base = match kind {
            QueryKind::Sequence => exact.name.as_str(),
            QueryKind::SingleFrame => exact
                .name
                .strip_suffix(SINGLE_FRAME_SUFFIX)
                .unwrap_or(&exact.name),
        };
        let rows: Vec<&TwoStageResult> = ts
            .rows
            .iter()
            .filter(|r| r.base == base && r.query == kind)
            .collect();
        if rows.is_empty() {
            continue;
        }
        let m = &exact.metrics;
        let _ = writeln!(
            md,
            "| {base} | {} | **exact** (f32) | all {} | {} | {:.3} | | {:.3} | | {:.3} | | | {:.0} / {:.0} / {:.0} |",
            kind.label(),
            rows[0].places,
            human_bytes(exact.bytes),
            m.recall_at_1,
            m.recall_at_5,
            m.pr_auc,
            exact.latency.mean_us,
            exact.latency.p50_us,
            exact.latency.p95_us
        );
        for r in rows {
            let _ = writeln!(
                md,
                "| {base} | {} | {} | {} | {} ({:.1}% of exact) | {:.3} | {} | {:.3} | {} | {:.3} | {} | {:.3} | {:.0} / {:.0} / {:.0} |",
                kind.label(),
                r.stage_one.label(),
                r.compact.shortlist,
                human_bytes(r.stage_one_bytes),
                100.0 * r.stage_one_bytes as f64 / r.exact_bytes.max(1) as f64,
                r.metrics.recall_at_1,
                signed(r.delta_recall_at_1),
                r.metrics.recall_at_5,
                signed(r.delta_recall_at_5),
                r.metrics.pr_auc,
                signed(r.delta_pr_auc),
                r.truth_shortlisted,
                r.latency.mean_us,
                r.latency.p50_us,
                r.latency.p95_us
            );
        }
    }
}

fn write_file(path: &Path, contents: &str) -> Result<(), EvalError> {
    std::fs::write(path, contents).map_err(|e| EvalError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes results.json, results.md, pr.svg and gamma.svg into `out` (created if needed) and
/// returns their paths.
pub fn write_outputs(report: &EvalReport, out: &Path) -> Result<Vec<PathBuf>, EvalError> {
    std::fs::create_dir_all(out).map_err(|e| EvalError::Write {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
    // Compact: the PR points of thousands of queries make pretty-printed files needlessly large.
    let json = serde_json::to_string(report).map_err(|e| EvalError::Write {
        path: out.join(RESULTS_JSON),
        message: e.to_string(),
    })?;
    let paths = [
        out.join(RESULTS_JSON),
        out.join(RESULTS_MD),
        out.join(PR_SVG),
        out.join(GAMMA_SVG),
    ];
    write_file(&paths[0], &json)?;
    write_file(&paths[1], &markdown(report))?;
    let title = run_title(report);
    write_pr_plot(report, &paths[2], &format!("PR curves - {title}"))?;
    write_gamma_plot(report, &paths[3], &format!("gamma sweep - {title}"))?;
    let mut written = paths.to_vec();
    if let Some(service) = &report.service {
        let path = out.join(RELIABILITY_SVG);
        let label = format!(
            "service ({}, ECE {:.3})",
            if service.calibrated {
                "calibrated"
            } else {
                "heuristic"
            },
            service.ece
        );
        write_reliability_plot(
            &[(label, service.reliability.clone())],
            &path,
            &format!("reliability - {title}"),
        )?;
        written.push(path);
    }
    if let Some(fomp) = &report.fomp {
        let path = out.join(FOMP_VIEWS_SVG);
        super::plots::write_view_weight_strip(
            &fomp.view_weights,
            &path,
            &format!("FOMP view weights - {title}"),
        )?;
        written.push(path);
    }
    Ok(written)
}
