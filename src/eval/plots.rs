//! SVG plots of an evaluation run: PR curves of every method, and the gamma sweep (templates kept
//! and recognition quality against the representativeness threshold, like Fig. 5b / Table 1 of the
//! LORS paper).

use std::path::Path;

use plotters::element::DashedPathElement;
use plotters::prelude::*;

use super::metrics::PrPoint;
use super::protocol::{EvalError, EvalReport, MethodResult};

const COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Reads one metric of a method.
type MetricOf = fn(&MethodResult) -> f64;

fn plot_error(path: &Path, e: impl std::fmt::Debug) -> EvalError {
    EvalError::Write {
        path: path.to_path_buf(),
        message: format!("plot: {e:?}"),
    }
}

/// At most `max` points of a curve, always keeping the first and last.
fn thin(points: &[PrPoint], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max {
        return points.iter().map(|p| (p.recall, p.precision)).collect();
    }
    let step = points.len() as f64 / (max - 1) as f64;
    let mut out: Vec<(f64, f64)> = (0..max - 1)
        .map(|k| points[(k as f64 * step) as usize])
        .map(|p| (p.recall, p.precision))
        .collect();
    if let Some(last) = points.last() {
        out.push((last.recall, last.precision));
    }
    out
}

fn method_style(index: usize, method: &MethodResult) -> ShapeStyle {
    let colour = COLOURS[index % COLOURS.len()];
    let width = if method.family == "lors" { 2 } else { 1 };
    colour.stroke_width(width)
}

/// One chart, one PR curve per method.
pub fn write_pr_plot(report: &EvalReport, path: &Path, title: &str) -> Result<(), EvalError> {
    let root = SVGBackend::new(path, (820, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc("recall")
        .y_desc("precision")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    for (i, method) in report.methods.iter().enumerate() {
        let style = method_style(i, method);
        let points = thin(&method.metrics.pr, 400);
        let label = format!("{} (AUC {:.3})", method.name, method.metrics.pr_auc);
        if method.family == "seqslam" || method.family == "single" {
            chart
                .draw_series(DashedLineSeries::new(points, 6, 4, style))
                .map_err(|e| plot_error(path, e))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        } else {
            chart
                .draw_series(LineSeries::new(points, style))
                .map_err(|e| plot_error(path, e))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
    }
    chart
        .configure_series_labels()
        // Precision is never below recall, so the lower right triangle is always empty.
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}

/// Two panels against gamma: templates kept (%) and recall@1 / PR-AUC, with the all-templates and
/// best single-condition baselines as dashed horizontal lines.
pub fn write_gamma_plot(report: &EvalReport, path: &Path, title: &str) -> Result<(), EvalError> {
    let lors: Vec<&MethodResult> = report
        .methods
        .iter()
        .filter(|m| m.family == "lors")
        .collect();
    let gammas: Vec<f64> = lors.iter().filter_map(|m| m.gamma).collect();
    let g_lo = gammas.iter().copied().fold(1.0f64, f64::min).min(0.5) - 0.02;
    let g_hi = 1.02;
    let root = SVGBackend::new(path, (1000, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let root = root
        .titled(title, ("sans-serif", 18))
        .map_err(|e| plot_error(path, e))?;
    // The legend gets its own strip below the panels so it never hides a curve.
    let (charts, legend_strip) = root.split_vertically(410);
    let (left, right) = charts.split_horizontally(480);
    let mut legend: Vec<(String, ShapeStyle, bool)> = Vec::new();

    let mut kept = ChartBuilder::on(&left)
        .caption("templates kept (% of all scenes)", ("sans-serif", 15))
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(46)
        .build_cartesian_2d(g_lo..g_hi, 0f64..105f64)
        .map_err(|e| plot_error(path, e))?;
    kept.configure_mesh()
        .x_desc("gamma (representativeness threshold)")
        .y_desc("kept %")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let kept_points: Vec<(f64, f64)> = lors
        .iter()
        .filter_map(|m| m.gamma.map(|g| (g, m.kept_percent)))
        .collect();
    let blue = COLOURS[0].stroke_width(2);
    kept.draw_series(LineSeries::new(kept_points.clone(), blue))
        .map_err(|e| plot_error(path, e))?;
    kept.draw_series(
        kept_points
            .iter()
            .map(|&p| Circle::new(p, 4, COLOURS[0].filled())),
    )
    .map_err(|e| plot_error(path, e))?;

    let mut quality = ChartBuilder::on(&right)
        .caption(
            "recognition (query condition unseen in training)",
            ("sans-serif", 15),
        )
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(46)
        .build_cartesian_2d(g_lo..g_hi, 0f64..1.02f64)
        .map_err(|e| plot_error(path, e))?;
    quality
        .configure_mesh()
        .x_desc("gamma (representativeness threshold)")
        .y_desc("score")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let series: [(&str, MetricOf, RGBColor); 2] = [
        ("LORS recall@1", |m| m.metrics.recall_at_1, COLOURS[1]),
        ("LORS PR-AUC", |m| m.metrics.pr_auc, COLOURS[2]),
    ];
    for (label, value, colour) in series {
        let points: Vec<(f64, f64)> = lors
            .iter()
            .filter_map(|m| m.gamma.map(|g| (g, value(m))))
            .collect();
        let style = colour.stroke_width(2);
        quality
            .draw_series(LineSeries::new(points.clone(), style))
            .map_err(|e| plot_error(path, e))?;
        legend.push((label.to_string(), style, false));
        quality
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, colour.filled())))
            .map_err(|e| plot_error(path, e))?;
    }
    let all = report.methods.iter().find(|m| m.family == "all");
    let best_single = report
        .methods
        .iter()
        .filter(|m| m.family == "single")
        .max_by(|a, b| a.metrics.recall_at_1.total_cmp(&b.metrics.recall_at_1));
    let baselines = [
        all.map(|m| {
            (
                format!("all templates recall@1 ({:.3})", m.metrics.recall_at_1),
                m.metrics.recall_at_1,
                COLOURS[1],
            )
        }),
        all.map(|m| {
            (
                format!("all templates PR-AUC ({:.3})", m.metrics.pr_auc),
                m.metrics.pr_auc,
                COLOURS[2],
            )
        }),
        best_single.map(|m| {
            (
                format!("best {} recall@1 ({:.3})", m.name, m.metrics.recall_at_1),
                m.metrics.recall_at_1,
                COLOURS[7],
            )
        }),
    ];
    for (label, y, colour) in baselines.into_iter().flatten() {
        let style = colour.stroke_width(1);
        quality
            .draw_series(DashedLineSeries::new(
                vec![(g_lo, y), (g_hi, y)],
                6,
                4,
                style,
            ))
            .map_err(|e| plot_error(path, e))?;
        legend.push((label, style, true));
    }
    for (k, (label, style, dashed)) in legend.iter().enumerate() {
        let x = 60 + (k % 2) as i32 * 470;
        let y = 22 + (k / 2) as i32 * 20;
        let segment = vec![(x, y), (x + 30, y)];
        if *dashed {
            legend_strip
                .draw(&DashedPathElement::new(segment, 6, 4, *style))
                .map_err(|e| plot_error(path, e))?;
        } else {
            legend_strip
                .draw(&PathElement::new(segment, *style))
                .map_err(|e| plot_error(path, e))?;
        }
        legend_strip
            .draw(&Text::new(
                label.clone(),
                (x + 38, y - 7),
                ("sans-serif", 13),
            ))
            .map_err(|e| plot_error(path, e))?;
    }
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}

/// The learned view weights as a heat strip around the circle (the FOMP paper's Fig. 5a): one
/// cell per view from -180 to 180 degrees of azimuth (0 = the direction of travel), darker for a
/// larger weight, with the weight printed in the cell.
pub fn write_view_weight_strip(weights: &[f32], path: &Path, title: &str) -> Result<(), EvalError> {
    let views = weights.len().max(1);
    let width = 60 * views as u32 + 80;
    let root = SVGBackend::new(path, (width.max(400), 180)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .build_cartesian_2d(-180f64..180f64, 0f64..1f64)
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .disable_y_axis()
        .disable_y_mesh()
        .x_labels(views.min(19))
        .x_desc("azimuth of the view (degrees, 0 = direction of travel)")
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let top = weights.iter().copied().fold(0.0f32, f32::max);
    let step = 360.0 / views as f64;
    for (i, &w) in weights.iter().enumerate() {
        let level = if top > 0.0 { (w / top) as f64 } else { 0.0 };
        let shade = (255.0 * (1.0 - 0.85 * level)) as u8;
        let x0 = -180.0 + i as f64 * step;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x0, 0.0), (x0 + step, 1.0)],
                RGBColor(shade, shade, 255).filled(),
            )))
            .map_err(|e| plot_error(path, e))?;
        let colour = if level > 0.6 { WHITE } else { BLACK };
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{w:.3}"),
                (x0 + step * 0.1, 0.55),
                ("sans-serif", 11).into_font().color(&colour),
            )))
            .map_err(|e| plot_error(path, e))?;
    }
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}
