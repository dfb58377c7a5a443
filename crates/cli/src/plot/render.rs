//! Drawing learning curves with `plotters`: one panel per group of runs, each with the seeds'
//! own curves (thin), their IQM (bold) inside its bootstrap band, the evaluation curve where the
//! runs have one, and the solve threshold. PNG (the bitmap backend) or SVG; text is drawn with
//! a font compiled into the binary (Ubuntu Light, from `epaint_default_fonts`), so a machine
//! without any fonts installed renders the same picture.

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::curves::{Band, Curve, XAxis};

/// The font family every text of a plot uses.
const FONT: &str = "sans-serif";

/// Line colours, one per series kind (matplotlib's tab10 blue, orange, green, red).
const TRAIN: RGBColor = RGBColor(31, 119, 180);
const EVAL: RGBColor = RGBColor(255, 127, 14);
const THRESHOLD: RGBColor = RGBColor(44, 160, 44);

/// What one panel shows.
#[derive(Debug, Clone)]
pub(crate) struct Panel {
    /// Its title.
    pub title: String,
    /// Each seed's training curve.
    pub seeds: Vec<Curve>,
    /// The IQM of the training curves with its band.
    pub train: Band,
    /// The IQM of the evaluation curves (empty without evaluations).
    pub eval: Band,
    /// The solve threshold, if the environment has one.
    pub threshold: Option<f64>,
}

/// Where a panel's IQM points landed in the image: `(data x, data y, pixel x, pixel y)`.
pub(crate) type Landmarks = Vec<(f64, f64, i32, i32)>;

/// Image size, pixels.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Size {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
}

fn register_font() -> Result<()> {
    static ONCE: Once = Once::new();
    let mut result = Ok(());
    ONCE.call_once(|| {
        result = plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
            .map_err(|_| anyhow!("the compiled-in font does not load"));
    });
    result
}

/// Draws `panels` (in a grid of up to three columns) into `out`: SVG when its extension is
/// `svg`, PNG otherwise. Returns each panel's IQM landmarks.
pub(crate) fn render(out: &Path, panels: &[Panel], x: XAxis, size: Size) -> Result<Vec<Landmarks>> {
    register_font()?;
    let dims = (size.width, size.height);
    let svg = out.extension().is_some_and(|e| e.eq_ignore_ascii_case("svg"));
    if svg {
        let root = SVGBackend::new(out, dims).into_drawing_area();
        draw(&root, panels, x)
    } else {
        let root = BitMapBackend::new(out, dims).into_drawing_area();
        draw(&root, panels, x)
    }
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing the plot: {e}")
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    panels: &[Panel],
    x: XAxis,
) -> Result<Vec<Landmarks>> {
    root.fill(&WHITE).map_err(err)?;
    let cols = panels.len().clamp(1, 3);
    let rows = panels.len().div_ceil(cols).max(1);
    let areas = root.split_evenly((rows, cols));
    let mut landmarks = Vec::new();
    for (area, panel) in areas.iter().zip(panels) {
        landmarks.push(draw_panel(area, panel, x)?);
    }
    root.present().map_err(err)?;
    Ok(landmarks)
}

/// The data ranges a panel spans: every seed, both bands and the threshold, with a margin.
fn ranges(panel: &Panel) -> ((f64, f64), (f64, f64)) {
    let xs = panel.seeds.iter().flat_map(|c| c.x.iter()).chain(&panel.eval.x).copied();
    let ys = panel
        .seeds
        .iter()
        .flat_map(|c| c.y.iter())
        .chain(&panel.train.lo)
        .chain(&panel.train.hi)
        .chain(&panel.eval.lo)
        .chain(&panel.eval.hi)
        .chain(panel.threshold.iter())
        .copied();
    let span = |it: &mut dyn Iterator<Item = f64>| {
        it.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
    };
    let (x0, x1) = span(&mut xs.into_iter());
    let (y0, y1) = span(&mut ys.into_iter());
    let (x0, x1) = if x0.is_finite() { (x0.min(0.0), x1.max(x0 + 1.0)) } else { (0.0, 1.0) };
    let (y0, y1) = if y0.is_finite() { (y0, y1.max(y0 + 1e-9)) } else { (0.0, 1.0) };
    let pad = 0.05 * (y1 - y0).max(1.0);
    ((x0, x1), (y0 - pad, y1 + pad))
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    x: XAxis,
) -> Result<Landmarks> {
    let ((x0, x1), (y0, y1)) = ranges(panel);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FONT, 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x.label())
        .y_desc("return (mean of the last 20 episodes)")
        .x_label_formatter(&|v| short_number(*v))
        .y_label_formatter(&|v| short_number(*v))
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    if let Some(t) = panel.threshold {
        chart
            .draw_series(DashedLineSeries::new([(x0, t), (x1, t)], 6, 4, THRESHOLD.stroke_width(1)))
            .map_err(err)?
            .label(format!("solve threshold {}", short_number(t)))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], THRESHOLD.stroke_width(2)));
    }
    for seed in &panel.seeds {
        let points = seed.x.iter().copied().zip(seed.y.iter().copied());
        chart.draw_series(LineSeries::new(points, TRAIN.mix(0.25).stroke_width(1))).map_err(err)?;
    }
    let n = panel.seeds.len();
    for (band, colour, name) in [
        (&panel.train, TRAIN, format!("training, IQM of {n} run{}", if n == 1 { "" } else { "s" })),
        (&panel.eval, EVAL, "evaluation, IQM".to_string()),
    ] {
        if band.x.is_empty() {
            continue;
        }
        if band.lo != band.hi {
            let outline: Vec<(f64, f64)> = band
                .x
                .iter()
                .copied()
                .zip(band.hi.iter().copied())
                .chain(band.x.iter().copied().zip(band.lo.iter().copied()).rev())
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(outline, colour.mix(0.18)))).map_err(err)?;
        }
        let points: Vec<(f64, f64)> = band.x.iter().copied().zip(band.iqm.iter().copied()).collect();
        chart
            .draw_series(LineSeries::new(points, colour.stroke_width(3)))
            .map_err(err)?
            .label(if band.lo != band.hi { format!("{name} (95 % CI)") } else { name })
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(200, 200, 200))
        .label_font((FONT, 13))
        .draw()
        .map_err(err)?;
    let train = &panel.train;
    Ok(train
        .x
        .iter()
        .zip(&train.iqm)
        .map(|(&x, &y)| {
            let (px, py) = chart.backend_coord(&(x, y));
            (x, y, px, py)
        })
        .collect())
}

/// 1200 → "1.2k", 3000000 → "3M", small numbers as they are.
fn short_number(v: f64) -> String {
    let a = v.abs();
    let (scaled, suffix) = if a >= 1e6 {
        (v / 1e6, "M")
    } else if a >= 1e3 {
        (v / 1e3, "k")
    } else {
        (v, "")
    };
    let s = format!("{scaled:.1}");
    let s = s.strip_suffix(".0").unwrap_or(&s);
    format!("{s}{suffix}")
}
