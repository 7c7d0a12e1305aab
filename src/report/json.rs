//! DIR/report.json and DIR/figdata.json: writing and reading.
//!
//! The files are pretty-printed JSON. They are deterministic: the same report gives
//! the same bytes (struct fields in declaration order, maps are `BTreeMap`s, floats in
//! their shortest round-trip form), and reading gives back exactly the numbers
//! written (serde_json's `float_roundtrip`). JSON has no representation of NaN or
//! infinity (serde_json would silently write `null`), so every number is checked to
//! be finite before anything is written, and the first offender is named by node and
//! field. An infinite lambda* is `null` by design (`None`), not a number.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use super::figdata::FigureData;
use super::{Report, FIGDATA_JSON, PLAN_JSON, REPORT_JSON};
use crate::error::{Error, Result};
use crate::steering::Plan;
use crate::verdict::Verdict;

/// Serialize `value` as pretty JSON to `path`, atomically ([`write_atomic`]).
pub(crate) fn write_pretty<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::input(path.display().to_string(), format!("cannot encode: {e}")))?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

/// Write bytes to `path` so that a reader sees the old file or the whole new one:
/// a uniquely named temporary file in the same directory, synced to disk, then
/// renamed over `path` (`tempfile`'s persist).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io =
        |e: std::io::Error| Error::input(path.display().to_string(), format!("cannot write: {e}"));
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    fs::create_dir_all(parent).map_err(|e| {
        Error::input(
            parent.display().to_string(),
            format!("cannot create directory: {e}"),
        )
    })?;
    let mut tmp = tempfile::NamedTempFile::new_in(parent).map_err(io)?;
    tmp.write_all(bytes).map_err(io)?;
    tmp.as_file().sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

/// Read and decode a JSON file, naming the file (and line) on failure.
pub(crate) fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path)
        .map_err(|e| Error::input(path.display().to_string(), format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| {
        Error::input(
            path.display().to_string(),
            format!("not a valid file of this kind: {e}"),
        )
    })
}

fn check(what: impl FnOnce() -> String, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::input(
            what(),
            format!("{v} cannot be written to JSON"),
        ))
    }
}

/// Every number of a verdict must be finite (an infinite lambda* and an unavailable
/// estimate are `None`, written `null`).
pub fn check_verdict(v: &Verdict) -> Result<()> {
    v.check(v.kld_bound.len(), &format!("report.nodes[k={}]", v.k))
}

/// Check that every per-gamma vector has one entry per gamma, and all numbers are finite.
pub fn check_report(r: &Report) -> Result<()> {
    for (i, g) in r.gammas.iter().enumerate() {
        check(|| format!("report.gammas[{i}]"), *g)?;
    }
    for v in &r.nodes {
        v.check(r.gammas.len(), &format!("report.nodes[k={}]", v.k))?;
    }
    for (name, s) in &r.summary.stage_seconds {
        check(|| format!("report.summary.stage_seconds[{name}]"), *s)?;
    }
    Ok(())
}

/// Write DIR/report.json (validated first); returns its path.
pub fn write_report(dir: &Path, report: &Report) -> Result<PathBuf> {
    check_report(report)?;
    let path = dir.join(REPORT_JSON);
    write_pretty(&path, report)?;
    Ok(path)
}

/// Read DIR/report.json and check it as the writer does.
pub fn read_report(dir: &Path) -> Result<Report> {
    let path = dir.join(REPORT_JSON);
    let r: Report = read_json(&path)?;
    check_report(&r).map_err(|e| Error::input(path.display().to_string(), e.to_string()))?;
    Ok(r)
}

/// Write DIR/figdata.json (validated first); returns its path.
pub fn write_figdata(dir: &Path, data: &FigureData) -> Result<PathBuf> {
    data.validate()?;
    let path = dir.join(FIGDATA_JSON);
    write_pretty(&path, data)?;
    Ok(path)
}

/// Read DIR/figdata.json; without it, fall back to DIR/plan.json (the plan guidance
/// writes, with its chaser: the orbit figure then lacks only the particles) and the
/// re-plans beside it, DIR/plan-v1.json on, spliced into the plan flown
/// (`steering::replan::flown`); `Ok(None)` when neither exists.
pub fn read_figdata(dir: &Path) -> Result<Option<FigureData>> {
    let path = dir.join(FIGDATA_JSON);
    if !path.exists() {
        let plan_path = dir.join(PLAN_JSON);
        if !plan_path.exists() {
            return Ok(None);
        }
        let first: Plan = read_json(&plan_path)?;
        let mut tails: Vec<Plan> = Vec::new();
        loop {
            let [name, _] = crate::steering::replan::version_files(tails.len() + 1);
            let p = dir.join(name);
            if !p.exists() {
                break;
            }
            tails.push(read_json(&p)?);
        }
        let (plan, versions) = super::figdata::flown(&first, &tails)?;
        let d = FigureData {
            run_id: String::new(),
            run_token: String::new(),
            chaser: super::figdata::chaser_positions(&first.chaser),
            plan,
            versions,
            snapshots: Vec::new(),
        };
        d.validate()
            .map_err(|e| Error::input(plan_path.display().to_string(), e.to_string()))?;
        return Ok(Some(d));
    }
    let d: FigureData = read_json(&path)?;
    d.validate()
        .map_err(|e| Error::input(path.display().to_string(), e.to_string()))?;
    Ok(Some(d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_writes_replace_the_file_and_leave_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/report.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = fs::read_dir(p.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["report.json"]);
    }
}
