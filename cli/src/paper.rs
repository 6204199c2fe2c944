//! The paper's Table 1, transcribed (`experiments/paper-table1.csv`): what a grid row's
//! `paper` names and what `fairgne report` sets beside each cell.

use anyhow::bail;

/// The paper's Table 1, transcribed (`experiments/paper-table1.csv`).
pub const PAPER_TABLE1: &str = include_str!("../../experiments/paper-table1.csv");

/// One row of the paper's Table 1 (None where the paper has "-").
#[derive(Debug, Clone, PartialEq)]
pub struct PaperRow {
    pub row: String,
    pub success: (f64, Option<f64>),
    pub lambda: (f64, Option<f64>),
    pub jfi: (f64, Option<f64>),
    pub constraint_sat: Option<f64>,
    pub kkt_sat: Option<f64>,
}

pub fn paper_rows() -> Vec<PaperRow> {
    let num = |s: &str| s.trim().parse::<f64>().ok();
    PAPER_TABLE1
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("row,") && !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let get = |i: usize| f.get(i).copied().unwrap_or("");
            PaperRow {
                row: get(0).to_string(),
                success: (num(get(3)).unwrap_or(f64::NAN), num(get(4))),
                lambda: (num(get(5)).unwrap_or(f64::NAN), num(get(6))),
                jfi: (num(get(7)).unwrap_or(f64::NAN), num(get(8))),
                constraint_sat: num(get(9)),
                kkt_sat: num(get(10)),
            }
        })
        .collect()
}

pub fn paper_row(name: &str) -> anyhow::Result<PaperRow> {
    let rows = paper_rows();
    match rows.iter().find(|r| r.row == name) {
        Some(r) => Ok(r.clone()),
        None => bail!(
            "no row `{name}` in the paper's Table 1; rows: {}",
            rows.iter()
                .map(|r| r.row.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}
