//! SVG figures in the manner of the paper's figures 3–6: one joint's raw and filtered speed
//! over time, with its key frames (genga) and wall frames marked.
//!
//! Owns: drawing only. It takes curves and frame lists already computed by the core and
//! writes an SVG file through `plotters`; it computes nothing about motion itself.

use std::path::Path;

use plotters::prelude::*;

use crate::core::timing::{Drawing, DrawingKind};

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
    let mut svg = String::new();
    draw_speed(&mut svg, fig)?;
    write_svg(path, &svg)
}

/// The figure is drawn into memory and written in one step, so a file error reads as one
/// (`writing out.svg: No such file or directory`), without plotters' stacked prefixes.
fn write_svg(path: &Path, svg: &str) -> anyhow::Result<()> {
    crate::files::write(path, svg.as_bytes())
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

fn draw_speed(svg: &mut String, fig: &SpeedFigure) -> anyhow::Result<()> {
    let root = SVGBackend::with_string(svg, (1200, 480)).into_drawing_area();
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

/// What the timing view shows: one part's drawings over the speed curve, and a timing chart.
pub struct TimingFigure<'a> {
    pub title: String,
    pub frame_time: f64,
    pub grid_fps: f64,
    pub filtered: &'a [f64],
    pub drawings: &'a [Drawing],
    /// Only this span of source time, seconds (default the whole file).
    pub range_s: Option<(f64, f64)>,
}

/// Pixels per grid-frame cell of the timing strip: the figure widens with the range shown, so
/// a 30 s take is not 737 cells in 1,100 px (show less with `--from`/`--to`).
const CELL_PX: f64 = 10.0;

fn kind_style(k: DrawingKind) -> (RGBColor, &'static str) {
    match k {
        DrawingKind::Key => (RGBColor(220, 30, 30), "key (genga)"),
        DrawingKind::Inbetween => (RGBColor(30, 90, 220), "inbetween (nakawari)"),
        DrawingKind::First => (RGBColor(0, 0, 0), "first"),
        DrawingKind::Last => (RGBColor(130, 0, 170), "last"),
    }
}

/// Writes the timing view: the speed curve with each drawing's source time marked by kind
/// (as the paper's figure 6), and under it a timing-chart strip — one cell per grid frame,
/// a mark where the drawing changes, as on an animator's exposure sheet.
pub fn timing_svg(path: &Path, fig: &TimingFigure) -> anyhow::Result<()> {
    let mut svg = String::new();
    draw_timing(&mut svg, fig)?;
    write_svg(path, &svg)
}

fn draw_timing(svg: &mut String, fig: &TimingFigure) -> anyhow::Result<()> {
    let n = fig.filtered.len().max(2);
    let file_end = (n - 1) as f64 * fig.frame_time;
    let (t_start, t_end) = match fig.range_s {
        Some((a, b)) => (a.max(0.0), b.min(file_end)),
        None => (0.0, file_end),
    };
    anyhow::ensure!(
        t_end > t_start,
        "--from/--to: an empty range (the file lasts {file_end:.2} s)"
    );
    let g_start = (t_start * fig.grid_fps).floor();
    let g_end = (t_end * fig.grid_fps).floor() + 1.0;
    let width = ((g_end - g_start) * CELL_PX + 160.0).clamp(1200.0, 16000.0) as u32;
    let root = SVGBackend::with_string(svg, (width, 620)).into_drawing_area();
    root.fill(&WHITE)?;
    let (upper, lower) = root.split_vertically(450);
    let shown = |t: f64| t >= t_start - 1e-9 && t <= t_end + 1e-9;
    let y_max = fig
        .filtered
        .iter()
        .cloned()
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-6)
        // Headroom above the curve for the legend, so it covers no data.
        * 1.45;
    let mut chart = ChartBuilder::on(&upper)
        .caption(&fig.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(t_start..t_end, 0.0..y_max)?;
    chart
        .configure_mesh()
        .x_desc("source time (s)")
        .y_desc("filtered speed (rad/s)")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            fig.filtered
                .iter()
                .enumerate()
                .map(|(i, &v)| (i as f64 * fig.frame_time, v))
                .filter(|&(t, _)| shown(t)),
            RGBColor(120, 120, 120).stroke_width(1),
        ))?
        .label("filtered speed")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(120, 120, 120)));
    let at = |t: f64| {
        let i = ((t / fig.frame_time).round() as usize).min(fig.filtered.len().saturating_sub(1));
        fig.filtered.get(i).copied().unwrap_or(0.0)
    };
    for kind in [
        DrawingKind::Key,
        DrawingKind::Inbetween,
        DrawingKind::First,
        DrawingKind::Last,
    ] {
        let (color, label) = kind_style(kind);
        let pts: Vec<(f64, f64)> = fig
            .drawings
            .iter()
            .filter(|d| d.kind == kind && shown(d.source_time))
            .map(|d| (d.source_time, at(d.source_time)))
            .collect();
        if pts.is_empty() {
            continue;
        }
        let size = if kind == DrawingKind::Key { 6 } else { 3 };
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, size, color.filled())))?
            .label(format!("{label} ({})", pts.len()))
            .legend(move |(x, y)| Circle::new((x + 10, y), size, color.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;

    let mut strip = ChartBuilder::on(&lower)
        .caption(
            "timing chart: one cell per grid frame; a bar where the drawing changes",
            ("sans-serif", 15),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(g_start..g_end, 0.0..1.0)?;
    strip
        .configure_mesh()
        .disable_y_mesh()
        .disable_y_axis()
        .x_desc("grid frame")
        .draw()?;
    strip.draw_series((g_start as u64..g_end as u64).map(|g| {
        Rectangle::new(
            [(g as f64, 0.0), (g as f64 + 1.0, 0.15)],
            RGBColor(200, 200, 200).stroke_width(1),
        )
    }))?;
    let in_strip = |g: f64| g >= g_start && g < g_end;
    strip.draw_series(
        fig.drawings
            .iter()
            .filter(|d| in_strip(d.grid_frame as f64))
            .map(|d| {
                let (color, _) = kind_style(d.kind);
                let h = if d.kind == DrawingKind::Key { 1.0 } else { 0.6 };
                Rectangle::new(
                    [(d.grid_frame as f64, 0.0), (d.grid_frame as f64 + 0.8, h)],
                    color.filled(),
                )
            }),
    )?;
    root.present()?;
    Ok(())
}
