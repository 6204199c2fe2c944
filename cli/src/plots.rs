//! The figures of `fairgne report`, drawn with plotters into PNG files. Text uses the
//! DejaVu Sans font embedded in the binary (`cli/assets/`), so no system font or font
//! library is needed.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context as _, anyhow};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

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

/// The panels that carry a dashed line at each τ of their facet (JFI, constraint sat).
const TAU_PANELS: [bool; 4] = [false, true, false, true];

/// At most this many series in one panel: more do not read.
const MAX_SERIES: usize = 8;

const PANEL: (u32, u32) = (540, 430);
const LEGEND_LINE: i32 = 34;

/// One band of panels: a title and the rows drawn in it (at most `MAX_SERIES`).
struct Facet<'a> {
    title: String,
    rows: Vec<&'a RowData>,
}

/// Groups of `rows` by `key`, in order of first appearance.
fn group_by<K: PartialEq>(rows: Vec<&RowData>, key: impl Fn(&RowData) -> K) -> Vec<Vec<&RowData>> {
    let mut groups: Vec<(K, Vec<&RowData>)> = Vec::new();
    for r in rows {
        let k = key(r);
        match groups.iter_mut().find(|(g, _)| *g == k) {
            Some((_, g)) => g.push(r),
            None => groups.push((k, vec![r])),
        }
    }
    groups.into_iter().map(|(_, g)| g).collect()
}

/// The figure's facets: the rows with runs by backbone; a backbone with more than
/// `MAX_SERIES` rows split by τ, and a group still larger cut into parts.
fn facets(rows: &[RowData]) -> Vec<Facet<'_>> {
    let with_runs: Vec<&RowData> = rows.iter().filter(|r| !r.runs.is_empty()).collect();
    let mut out = Vec::new();
    for backbone in group_by(with_runs, |r| r.backbone) {
        let name = backbone[0].backbone.name().to_uppercase();
        if backbone.len() <= MAX_SERIES {
            out.push(Facet {
                title: name,
                rows: backbone,
            });
            continue;
        }
        for by_tau in group_by(backbone, |r| r.tau().map(f64::to_bits)) {
            let tau = by_tau[0].tau().map_or("?".into(), |t| t.to_string());
            let parts = by_tau.len().div_ceil(MAX_SERIES);
            for (k, part) in by_tau.chunks(MAX_SERIES).enumerate() {
                let title = if parts > 1 {
                    format!("{name}, τ = {tau} ({} of {parts})", k + 1)
                } else {
                    format!("{name}, τ = {tau}")
                };
                out.push(Facet {
                    title,
                    rows: part.to_vec(),
                });
            }
        }
    }
    out
}

/// What a row is called in a legend: its label and how many seeds its curves are over.
fn legend_label(r: &RowData) -> String {
    let n = r.runs.len();
    format!("{} ({n} seed{})", r.label, if n == 1 { "" } else { "s" })
}

/// The env-step tick labels: in steps, thousands or millions as the range asks, with as
/// many decimals as keep neighbouring ticks apart (a short run's 0, 500, 1000 stay three).
fn step_label(x_max: f64) -> impl Fn(&f64) -> String {
    let (unit, suffix) = match x_max {
        x if x >= 1e7 => (1e6, "M"),
        x if x >= 1e4 => (1e3, "k"),
        _ => (1.0, ""),
    };
    move |x| {
        if *x == 0.0 {
            return "0".into();
        }
        let t = format!("{:.3}", x / unit);
        let t = t.trim_end_matches('0').trim_end_matches('.');
        format!("{t}{suffix}")
    }
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Learning curves: success, JFI, λ and constraint satisfaction against env steps, the
/// mean over seeds as a line and the min–max over seeds as a band. One band of four
/// panels per facet (backbone, or backbone and τ), its legend to the right; a dashed line
/// at each τ of the facet on the JFI and constraint panels.
pub fn curves(rows: &[RowData], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let facets = facets(rows);
    let legend_w = legend_width(&facets)?;
    let (w, h) = (4 * PANEL.0 + legend_w, PANEL.1 * facets.len().max(1) as u32);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let bands = root.split_evenly((facets.len().max(1), 1));
    for (band, facet) in bands.iter().zip(&facets) {
        let (plots, legend) = band.split_horizontally(4 * PANEL.0);
        let x_max = facet
            .rows
            .iter()
            .flat_map(|r| r.runs.iter().map(|x| x.last().env_steps))
            .max()
            .unwrap_or(1)
            .max(1) as f64;
        for (k, panel) in plots.split_evenly((1, 4)).iter().enumerate() {
            draw_panel(panel, facet, k, x_max)?;
        }
        draw_legend(&legend, facet)?;
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))
}

/// How wide `text` is drawn in the embedded font at `size` pixels.
fn text_width(text: &str, size: u32) -> anyhow::Result<u32> {
    let mut buf = [0u8; 3];
    let probe = BitMapBackend::with_buffer(&mut buf, (1, 1)).into_drawing_area();
    let (w, _) = probe
        .estimate_text_size(text, &(FONT, size).into_text_style(&probe))
        .map_err(draw_err)?;
    Ok(w)
}

/// Wide enough for the longest legend line or facet title.
fn legend_width(facets: &[Facet<'_>]) -> anyhow::Result<u32> {
    let mut widest = 0;
    for f in facets {
        widest = widest.max(text_width(&f.title, 26)?);
        for r in &f.rows {
            widest = widest.max(56 + text_width(&legend_label(r), 22)?);
        }
    }
    Ok(widest + 50)
}

/// Panel `k` (a metric of `CURVE_METRICS`) of one facet.
fn draw_panel(panel: &Area<'_>, facet: &Facet<'_>, k: usize, x_max: f64) -> anyhow::Result<()> {
    let (name, f) = CURVE_METRICS[k];
    let curves: Vec<Curve> = facet.rows.iter().map(|r| curve(&r.runs, f)).collect();
    let y_max = curves
        .iter()
        .flat_map(|c| c.hi.iter().copied())
        .fold(1.0f64, f64::max)
        * 1.05;
    let mut chart = ChartBuilder::on(panel)
        .caption(name, (FONT, 26))
        .margin(14)
        .x_label_area_size(50)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, 0.0..y_max)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .x_labels(5)
        .y_labels(6)
        .x_label_formatter(&step_label(x_max))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .label_style((FONT, 18))
        .axis_desc_style((FONT, 20))
        .light_line_style(WHITE.mix(0.0))
        .bold_line_style(BLACK.mix(0.12))
        .draw()
        .map_err(draw_err)?;
    for (i, c) in curves.iter().enumerate() {
        let col = colour(i);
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
    if TAU_PANELS[k] {
        for tau in facet_taus(facet) {
            chart
                .draw_series(DashedLineSeries::new(
                    [(0.0, tau), (x_max, tau)],
                    10,
                    6,
                    BLACK.mix(0.7).stroke_width(2),
                ))
                .map_err(draw_err)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("τ = {tau}"),
                    (x_max * 0.99, tau),
                    (FONT, 16)
                        .into_font()
                        .color(&BLACK.mix(0.8))
                        .pos(Pos::new(HPos::Right, VPos::Bottom)),
                )))
                .map_err(draw_err)?;
        }
    }
    Ok(())
}

/// The distinct τ of a facet's rows.
fn facet_taus(facet: &Facet<'_>) -> Vec<f64> {
    let mut taus: Vec<f64> = facet.rows.iter().filter_map(|r| r.tau()).collect();
    taus.sort_by(f64::total_cmp);
    taus.dedup();
    taus
}

/// The facet's title and its rows' colours with their labels, one per line.
fn draw_legend(area: &Area<'_>, facet: &Facet<'_>) -> anyhow::Result<()> {
    area.draw(&Text::new(
        facet.title.clone(),
        (20, 24),
        (FONT, 26).into_font().color(&BLACK),
    ))
    .map_err(draw_err)?;
    for (i, r) in facet.rows.iter().enumerate() {
        let cy = 24 + LEGEND_LINE * (i as i32 + 1) + 8;
        area.draw(&Rectangle::new(
            [(20, cy + 8), (60, cy + 16)],
            colour(i).filled(),
        ))
        .map_err(draw_err)?;
        area.draw(&Text::new(
            legend_label(r),
            (72, cy),
            (FONT, 22).into_font().color(&BLACK),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

/// Fairness against efficiency: final success against final JFI per row, ours (filled,
/// ± one std over seeds as whiskers, numbered as in the legend beside the plot) and the
/// paper's (hollow diamond, same colour).
pub fn tradeoff(rows: &[RowData], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let rows: Vec<&RowData> = rows.iter().filter(|r| !r.runs.is_empty()).collect();
    let mut legend_w = 300;
    for (i, r) in rows.iter().enumerate() {
        legend_w = legend_w.max(80 + text_width(&format!("{}. {}", i + 1, legend_label(r)), 22)?);
    }
    let root = BitMapBackend::new(path, (1400 + legend_w, 1060)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (left, legend) = root.split_horizontally(1400);
    let (plot, note) = left.split_vertically(1010);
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
    for (i, r) in rows.iter().enumerate() {
        draw_tradeoff_row(&mut chart, i, r)?;
    }
    draw_tradeoff_legend(&legend, &rows)?;
    note.draw(&Text::new(
        "filled: ours (mean, whiskers ± std over seeds); hollow diamond: the paper's Table 1, joined to ours",
        (90, 10),
        (FONT, 20).into_font().color(&BLACK),
    ))
    .map_err(draw_err)?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))
}

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// Row `i`'s point (its legend number beside it), whiskers and the paper's diamond.
fn draw_tradeoff_row(chart: &mut Chart<'_, '_>, i: usize, r: &RowData) -> anyhow::Result<()> {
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
        .draw_series(std::iter::once(
            EmptyElement::at((mx, my))
                + Circle::new((0, 0), 11, col.filled())
                + Text::new(
                    (i + 1).to_string(),
                    (12, -26),
                    (FONT, 18).into_font().color(&BLACK),
                ),
        ))
        .map_err(draw_err)?;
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
    Ok(())
}

/// The rows, numbered as their points, one per line beside the plot.
fn draw_tradeoff_legend(area: &Area<'_>, rows: &[&RowData]) -> anyhow::Result<()> {
    let (_, h) = area.dim_in_pixel();
    let line = ((h as i32 - 60) / rows.len().max(1) as i32).min(32);
    let size = (line - 8).clamp(12, 22);
    for (i, r) in rows.iter().enumerate() {
        let cy = 50 + line * i as i32;
        area.draw(&Circle::new(
            (24, cy + size / 2),
            size / 3 + 2,
            colour(i).filled(),
        ))
        .map_err(draw_err)?;
        area.draw(&Text::new(
            format!("{}. {}", i + 1, legend_label(r)),
            (44, cy),
            (FONT, size).into_font().color(&BLACK),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e:?}")
}
