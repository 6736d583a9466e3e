//! SVG reliability diagram: accuracy against mean confidence per confidence bin, one series per
//! calibration, with the diagonal of perfect calibration.

use std::path::Path;

use plotters::prelude::*;

use super::protocol::EvalError;
use crate::recognize::calibration::ReliabilityBin;

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn plot_error(path: &Path, e: impl std::fmt::Debug) -> EvalError {
    EvalError::Write {
        path: path.to_path_buf(),
        message: format!("reliability plot: {e:?}"),
    }
}

/// One chart: the dashed diagonal, and per series its non-empty bins as points (accuracy against
/// mean confidence) joined by lines, labelled with the series name.
pub fn write_reliability_plot(
    series: &[(String, Vec<ReliabilityBin>)],
    path: &Path,
    title: &str,
) -> Result<(), EvalError> {
    let root = SVGBackend::new(path, (640, 600)).into_drawing_area();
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
        .x_desc("mean confidence")
        .y_desc("accuracy")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let grey = RGBColor(127, 127, 127).stroke_width(1);
    chart
        .draw_series(DashedLineSeries::new(
            vec![(0.0, 0.0), (1.0, 1.0)],
            6,
            4,
            grey,
        ))
        .map_err(|e| plot_error(path, e))?
        .label("perfect calibration")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey));
    for (i, (name, bins)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let style = colour.stroke_width(2);
        let points: Vec<(f64, f64)> = bins
            .iter()
            .filter(|b| b.count > 0)
            .map(|b| (b.mean_confidence, b.accuracy))
            .collect();
        chart
            .draw_series(LineSeries::new(points.clone(), style))
            .map_err(|e| plot_error(path, e))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 4, colour.filled())))
            .map_err(|e| plot_error(path, e))?;
    }
    chart
        .configure_series_labels()
        // Over-confidence (the usual failure) puts points below the diagonal, so the upper left
        // is the emptiest corner.
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::calibration::reliability_bins;

    #[test]
    fn writes_an_svg_with_the_title_and_series() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("reliability.svg");
        let pairs: Vec<(f32, bool)> = (0..200).map(|i| (i as f32 / 200.0, i % 3 != 0)).collect();
        let series = vec![
            (
                "calibrated (ECE 0.012)".to_string(),
                reliability_bins(&pairs, 10),
            ),
            // Only empty bins: nothing to draw but the legend entry.
            ("no data".to_string(), reliability_bins(&[], 10)),
        ];
        write_reliability_plot(&series, &path, "Reliability on held-out conditions").unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.trim_start().starts_with("<svg") || svg.starts_with("<?xml"));
        assert!(svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("Reliability on held-out conditions"));
        assert!(svg.contains("perfect calibration"));
        assert!(svg.contains("calibrated (ECE 0.012)"));
    }

    #[test]
    fn an_unwritable_path_is_a_write_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("missing").join("reliability.svg");
        let result = write_reliability_plot(&[], &path, "t");
        assert!(matches!(result, Err(EvalError::Write { .. })), "{result:?}");
    }
}
