//! DIR/nodes.csv: one row per node with every field of the verdict.
//!
//! The columns are those of [`Verdict::columns`] (the verdict's fields in report
//! order, per-gamma fields one column per gamma, `NAME_g<γ>`), with `t_days` (the
//! node time in days) right after `t_tu`. How each kind of field is written is said
//! in `verdict` (an unavailable number is an empty cell, an infinite lambda* is
//! `inf`, flags are their names joined by `;`). Written and read by the `csv` crate
//! (text that needs it is quoted); numbers in their shortest round-trip form
//! (scientific below 1e-5), so reading the file gives back the exact values.

use std::path::{Path, PathBuf};

use super::json::{check_report, write_atomic};
use super::{Report, NODES_CSV};
use crate::error::{Error, Result};
use crate::verdict::Verdict;

/// The column names for a list of gammas.
pub fn columns(gammas: &[f64]) -> Vec<String> {
    let mut c = Verdict::columns(gammas);
    let at = c.iter().position(|n| n == "t_tu").map_or(0, |i| i + 1);
    c.insert(at, "t_days".to_string());
    c
}

fn csv_err(origin: &str, e: impl std::fmt::Display) -> Error {
    Error::input(origin, e.to_string())
}

/// The whole CSV text of a report (header line, one line per node).
pub fn to_csv(report: &Report) -> Result<String> {
    check_report(report)?;
    let tu_days = report.plan.units.tu_days();
    let mut w = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    w.write_record(columns(&report.gammas))
        .map_err(|e| csv_err(NODES_CSV, e))?;
    for v in &report.nodes {
        let mut cells = v.cells();
        cells.insert(2, crate::verdict::number_text(v.t_tu * tu_days));
        w.write_record(&cells).map_err(|e| csv_err(NODES_CSV, e))?;
    }
    let bytes = w.into_inner().map_err(|e| csv_err(NODES_CSV, e))?;
    String::from_utf8(bytes).map_err(|e| csv_err(NODES_CSV, e))
}

/// Write DIR/nodes.csv; returns its path.
pub fn write_nodes_csv(dir: &Path, report: &Report) -> Result<PathBuf> {
    let text = to_csv(report)?;
    let path = dir.join(NODES_CSV);
    write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// Parse nodes.csv text back into verdicts; `gammas` are read from the header.
/// `origin` names the source in errors (with the line number).
pub fn from_csv(text: &str, origin: &str) -> Result<(Vec<f64>, Vec<Verdict>)> {
    let mut r = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(text.as_bytes());
    let mut records = r.records();
    let header = records
        .next()
        .ok_or_else(|| Error::input(origin, "is empty (no header line)"))?
        .map_err(|e| csv_err(&format!("{origin}:1"), e))?;
    let names: Vec<&str> = header.iter().collect();
    let gammas: Vec<f64> = names
        .iter()
        .filter_map(|n| n.strip_prefix("kld_bound_g"))
        .map(|g| {
            g.parse::<f64>()
                .map_err(|_| Error::input(format!("{origin}:1"), format!("bad gamma `{g}`")))
        })
        .collect::<Result<_>>()?;
    let expect = columns(&gammas);
    if names != expect {
        return Err(Error::input(
            format!("{origin}:1"),
            format!(
                "header does not match the expected {} columns",
                expect.len()
            ),
        ));
    }
    let days_at = expect.iter().position(|n| n == "t_days").unwrap_or(0);
    let mut out = Vec::new();
    for (i, rec) in records.enumerate() {
        let at = format!("{origin}:{}", i + 2);
        let rec = rec.map_err(|e| csv_err(&at, e))?;
        if rec.len() != expect.len() {
            return Err(Error::input(
                at,
                format!("{} fields, expected {}", rec.len(), expect.len()),
            ));
        }
        let cells: Vec<&str> = rec
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != days_at)
            .map(|(_, c)| c)
            .collect();
        out.push(Verdict::from_cells(&cells, &gammas).map_err(|e| Error::input(&at, e))?);
    }
    Ok((gammas, out))
}
