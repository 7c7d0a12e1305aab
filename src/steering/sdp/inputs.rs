//! The checks the SDP's inputs pass before anything is assembled: finite FOH
//! matrices, positive time steps, symmetric positive-definite boundary covariances.

use crate::error::{Error, Result};
use crate::linalg::Mat6;
use crate::steering::FohInterval;

fn check_matrix<const R: usize, const C: usize>(
    what: &str,
    m: &nalgebra::SMatrix<f64, R, C>,
) -> Result<()> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::input(what, "contains a non-finite entry"))
    }
}

/// A symmetric positive-definite covariance, or an error naming it.
fn check_spd(what: &str, p: &Mat6) -> Result<()> {
    check_matrix(what, p)?;
    let asym = (p - p.transpose()).abs().max();
    if asym > 1e-12 * p.abs().max() {
        return Err(Error::input(
            what,
            format!("not symmetric (max |P - P^T| = {asym:e})"),
        ));
    }
    if p.cholesky().is_none() {
        return Err(Error::input(what, "not positive definite"));
    }
    Ok(())
}

pub(super) fn check_inputs(intervals: &[FohInterval], p0: &Mat6, pn: &Mat6) -> Result<()> {
    if intervals.is_empty() {
        return Err(Error::input(
            "FOH intervals",
            "need at least one interval (two nodes)",
        ));
    }
    for (k, iv) in intervals.iter().enumerate() {
        if !(iv.dt.is_finite() && iv.dt > 0.0) {
            return Err(Error::input(
                format!("FOH interval {k} dt"),
                format!("{} is not > 0", iv.dt),
            ));
        }
        check_matrix(&format!("FOH interval {k} A"), &iv.a)?;
        check_matrix(&format!("FOH interval {k} B-"), &iv.bm)?;
        check_matrix(&format!("FOH interval {k} B+"), &iv.bp)?;
        check_matrix(&format!("FOH interval {k} Q"), &iv.q)?;
    }
    check_spd("P0* (initial covariance)", p0)?;
    check_spd("PN* (target covariance)", pn)
}
