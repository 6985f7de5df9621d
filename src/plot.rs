//! SVG figures in the manner of the paper's figures 3–6: one joint's raw and filtered speed
//! over time, with its key frames (genga) and wall frames marked.
//!
//! Owns: drawing only. It takes curves and frame lists already computed by the core and
//! writes an SVG file through `plotters`; it computes nothing about motion itself.

use std::path::Path;

use plotters::prelude::*;

/// What one speed figure shows.
pub struct SpeedFigure<'a> {
    pub title: String,
    pub frame_time: f64,
    pub unit: &'a str,
    pub raw: &'a [f64],
    pub filtered: &'a [f64],
    pub keys: &'a [usize],
    pub walls: &'a [usize],
}

/// Writes the figure as an SVG file.
pub fn speed_svg(path: &Path, fig: &SpeedFigure) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (1200, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = fig.raw.len().max(fig.filtered.len()).max(2);
    let t_end = (n - 1) as f64 * fig.frame_time;
    let y_max = fig
        .raw
        .iter()
        .chain(fig.filtered)
        .cloned()
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-6)
        * 1.05;
    let mut chart = ChartBuilder::on(&root)
        .caption(&fig.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, 0.0..y_max)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(format!("speed ({})", fig.unit))
        .draw()?;
    let t = |i: usize| i as f64 * fig.frame_time;
    chart
        .draw_series(LineSeries::new(
            fig.raw.iter().enumerate().map(|(i, &v)| (t(i), v)),
            RGBColor(170, 170, 170).stroke_width(1),
        ))?
        .label("raw speed")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(170, 170, 170)));
    chart
        .draw_series(LineSeries::new(
            fig.filtered.iter().enumerate().map(|(i, &v)| (t(i), v)),
            BLUE.stroke_width(2),
        ))?
        .label("filtered speed")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    let at = |i: usize| fig.filtered.get(i).copied().unwrap_or(0.0);
    chart
        .draw_series(
            fig.keys
                .iter()
                .map(|&k| Circle::new((t(k), at(k)), 5, RED.filled())),
        )?
        .label(format!("key frames ({})", fig.keys.len()))
        .legend(|(x, y)| Circle::new((x + 10, y), 5, RED.filled()));
    chart
        .draw_series(
            fig.walls
                .iter()
                .map(|&w| TriangleMarker::new((t(w), at(w)), 6, RGBColor(0, 150, 0).filled())),
        )?
        .label(format!("wall frames ({})", fig.walls.len()))
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, RGBColor(0, 150, 0).filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
