//! The figures of `fairgne report`, drawn with plotters into PNG files. Text uses the
//! DejaVu Sans font embedded in the binary (`cli/assets/`), so no system font or font
//! library is needed.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context as _, anyhow};
use plotters::prelude::*;

use crate::rundata::{Metric, RowData, RunData};
use crate::stats::{mean, std};
use fairgne_learner::trainer::EvalMetrics;

const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() -> anyhow::Result<()> {
    static ONCE: Once = Once::new();
    let mut result = Ok(());
    ONCE.call_once(|| {
        result = plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
            .map_err(|_| anyhow!("the embedded font does not load"));
    });
    result
}

/// Tableau's ten colours: distinct for up to ten rows, then they repeat.
const PALETTE: [RGBColor; 10] = [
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

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// One metric of a row over its seeds, evaluation by evaluation (as far as every seed got).
struct Curve {
    x: Vec<f64>,
    mean: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
}

fn curve(runs: &[RunData], f: fn(&EvalMetrics) -> f64) -> Curve {
    let n = runs.iter().map(|r| r.evals.len()).min().unwrap_or(0);
    let mut c = Curve {
        x: Vec::with_capacity(n),
        mean: Vec::with_capacity(n),
        lo: Vec::with_capacity(n),
        hi: Vec::with_capacity(n),
    };
    for k in 0..n {
        let ys: Vec<f64> = runs.iter().map(|r| f(&r.evals[k])).collect();
        c.x.push(mean(
            &runs
                .iter()
                .map(|r| r.evals[k].env_steps as f64)
                .collect::<Vec<_>>(),
        ));
        c.mean.push(mean(&ys));
        c.lo.push(ys.iter().copied().fold(f64::INFINITY, f64::min));
        c.hi.push(ys.iter().copied().fold(f64::NEG_INFINITY, f64::max));
    }
    c
}

const CURVE_METRICS: [Metric; 4] = [
    ("success rate", |m| m.success),
    ("JFI F(w_T)", |m| m.jfi),
    ("λ", |m| m.lambda),
    ("constraint satisfaction", crate::rundata::constraint_sat),
];

/// Learning curves: success, JFI, λ and constraint satisfaction against env steps, the
/// mean over seeds as a line and the min–max over seeds as a band, one colour per row.
pub fn curves(rows: &[RowData], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let rows: Vec<(usize, &RowData)> = rows
        .iter()
        .enumerate()
        .filter(|(_, r)| !r.runs.is_empty())
        .collect();
    let x_max = rows
        .iter()
        .flat_map(|(_, r)| r.runs.iter().map(|x| x.last().env_steps))
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let root = BitMapBackend::new(path, (1800, 1250)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (top, legend) = root.split_vertically(1080);
    let panels = top.split_evenly((2, 2));
    for (panel, (name, f)) in panels.iter().zip(CURVE_METRICS) {
        let curves: Vec<(usize, &RowData, Curve)> = rows
            .iter()
            .map(|&(i, r)| (i, r, curve(&r.runs, f)))
            .collect();
        let y_max = curves
            .iter()
            .flat_map(|(_, _, c)| c.hi.iter().copied())
            .fold(1.0f64, f64::max)
            * 1.05;
        let mut chart = ChartBuilder::on(panel)
            .caption(name, (FONT, 30))
            .margin(18)
            .x_label_area_size(55)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..x_max, 0.0..y_max)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("env steps")
            .x_label_formatter(&|x| format!("{:.0}k", x / 1000.0))
            .y_label_formatter(&|y| format!("{y:.1}"))
            .label_style((FONT, 20))
            .axis_desc_style((FONT, 22))
            .light_line_style(WHITE.mix(0.0))
            .bold_line_style(BLACK.mix(0.12))
            .draw()
            .map_err(draw_err)?;
        for (i, _, c) in &curves {
            let col = colour(*i);
            let band: Vec<(f64, f64)> =
                c.x.iter()
                    .zip(&c.hi)
                    .map(|(&x, &y)| (x, y))
                    .chain(c.x.iter().zip(&c.lo).rev().map(|(&x, &y)| (x, y)))
                    .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(band, col.mix(0.15).filled())))
                .map_err(draw_err)?;
            chart
                .draw_series(LineSeries::new(
                    c.x.iter().copied().zip(c.mean.iter().copied()),
                    col.stroke_width(3),
                ))
                .map_err(draw_err)?;
        }
    }
    draw_legend(&legend, &rows)?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))
}

/// The row colours with their labels, in up to three columns under the panels.
fn draw_legend(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    rows: &[(usize, &RowData)],
) -> anyhow::Result<()> {
    let (w, _) = area.dim_in_pixel();
    let cols = 3usize;
    let cell = (w as i32 - 80) / cols as i32;
    for (k, &(i, r)) in rows.iter().enumerate() {
        let (cx, cy) = (40 + (k % cols) as i32 * cell, 20 + (k / cols) as i32 * 40);
        let col = colour(i);
        area.draw(&Rectangle::new(
            [(cx, cy + 8), (cx + 40, cy + 16)],
            col.filled(),
        ))
        .map_err(draw_err)?;
        let seeds = format!("{} ({} seeds)", r.label, r.runs.len());
        area.draw(&Text::new(
            seeds,
            (cx + 52, cy),
            (FONT, 24).into_font().color(&BLACK),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

/// Fairness against efficiency: final success against final JFI per row, ours (filled,
/// ± one std over seeds as whiskers) and the paper's (hollow diamond, same colour).
pub fn tradeoff(rows: &[RowData], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let root = BitMapBackend::new(path, (1400, 1060)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (plot, note) = root.split_vertically(1010);
    let mut chart = ChartBuilder::on(&plot)
        .caption("Fairness against efficiency (final evaluation)", (FONT, 32))
        .margin(25)
        .x_label_area_size(65)
        .y_label_area_size(80)
        .build_cartesian_2d(0.0..1.05f64, 0.0..1.05f64)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("JFI F(w_T)")
        .y_desc("success rate")
        .label_style((FONT, 22))
        .axis_desc_style((FONT, 24))
        .light_line_style(WHITE.mix(0.0))
        .bold_line_style(BLACK.mix(0.12))
        .draw()
        .map_err(draw_err)?;
    for (i, r) in rows.iter().enumerate().filter(|(_, r)| !r.runs.is_empty()) {
        let col = colour(i);
        let jfi: Vec<f64> = r.runs.iter().map(|x| x.last().jfi).collect();
        let succ: Vec<f64> = r.runs.iter().map(|x| x.last().success).collect();
        let (mx, my, sx, sy) = (mean(&jfi), mean(&succ), std(&jfi), std(&succ));
        let whiskers = [
            vec![(mx - sx, my), (mx + sx, my)],
            vec![(mx, my - sy), (mx, my + sy)],
        ];
        chart
            .draw_series(
                whiskers
                    .into_iter()
                    .map(|p| PathElement::new(p, col.stroke_width(2))),
            )
            .map_err(draw_err)?;
        chart
            .draw_series(std::iter::once(Circle::new((mx, my), 11, col.filled())))
            .map_err(draw_err)?
            .label(format!("{} (ours)", r.label))
            .legend(move |(x, y)| Circle::new((x + 10, y), 8, col.filled()));
        if let Some(p) = &r.paper {
            let (px, py) = (p.jfi.0, p.success.0);
            let diamond = move |x: f64, y: f64, s: f64| {
                vec![(x - s, y), (x, y + s), (x + s, y), (x, y - s), (x - s, y)]
            };
            chart
                .draw_series(std::iter::once(PathElement::new(
                    diamond(px, py, 0.018),
                    col.stroke_width(3),
                )))
                .map_err(draw_err)?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(mx, my), (px, py)],
                    col.mix(0.35).stroke_width(1),
                )))
                .map_err(draw_err)?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .label_font((FONT, 20))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    note.draw(&Text::new(
        "filled: ours (mean, whiskers ± std over seeds); hollow diamond: the paper's Table 1, joined to ours",
        (90, 10),
        (FONT, 20).into_font().color(&BLACK),
    ))
    .map_err(draw_err)?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))
}

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e:?}")
}
