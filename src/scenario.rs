//! The scenario file (TOML) and its validation; the paper's case in code
//! ([`Scenario::paper`], its Table I).
//!
//! A scenario carries every number of a run: the system, the reference orbit, the
//! steering boundary conditions, the noise, the chaser's conjunction, the risk
//! tolerance and gammas, and the Monte Carlo settings. Inputs are in km, km/s and s
//! (the reference state is already normalized, as the paper gives it); the helpers
//! here convert to CR3BP normalized units. Validation names the bad field and value.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use crate::units::Units;

/// A whole scenario, as read from TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name, used in reports and run ids.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    pub system: System,
    pub reference: OrbitGuess,
    pub steering: Steering,
    pub noise: Noise,
    pub chaser: Chaser,
    pub risk: RiskSettings,
    pub montecarlo: MonteCarlo,
    #[serde(default)]
    pub monitor: MonitorSettings,
}

/// The three-body system and its units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct System {
    /// Mass parameter m2 / (m1 + m2).
    pub mu: f64,
    /// Length unit, km.
    pub lu_km: f64,
    /// G (m1 + m2), km^3/s^2.
    pub gm_km3_s2: f64,
}

/// The reference orbit guess (normalized units), corrected before use
/// ([`crate::dynamics::orbit`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrbitGuess {
    /// Initial state [x, y, z, vx, vy, vz], normalized; for the symmetric correction
    /// it must cross the x axis perpendicularly (y = z = vx = vz = 0).
    pub initial_state: [f64; 6],
    /// Period guess, TU.
    pub period_tu: f64,
    /// Correct the orbit (symmetric half-period differential correction).
    #[serde(default = "default_true")]
    pub correct: bool,
}

/// Covariance-steering boundary conditions and grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Steering {
    /// Number of nodes N (N - 1 intervals), uniform over one period.
    /// `montecarlo.snapshot_nodes` counts in these nodes: change N with
    /// [`Scenario::set_nodes`], which keeps them valid.
    pub nodes: usize,
    /// Initial 1-sigma position per axis, km.
    pub initial_sigma_pos_km: f64,
    /// Initial 1-sigma velocity per axis, km/s.
    pub initial_sigma_vel_km_s: f64,
    /// Target 1-sigma position per axis at the final node, km.
    pub target_sigma_pos_km: f64,
    /// Target 1-sigma velocity per axis at the final node, km/s.
    pub target_sigma_vel_km_s: f64,
}

/// Process noise: a velocity random walk G dW, G = [0; sigma I3].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Noise {
    /// Velocity random-walk intensity, km/s^(3/2).
    pub sigma_km_s32: f64,
}

/// The chaser, defined by its conjunction with the reference
/// ([`crate::dynamics::chaser`]).
///
/// Offsets are given in the local frame of the reference at t_c:
/// t = v/|v| (along track), n = z × v / |z × v| (in-plane normal), z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chaser {
    /// Conjunction time as a fraction of the period, in [0, 1].
    pub conjunction_fraction: f64,
    /// Miss vector [t, n, z], km.
    pub miss_km: [f64; 3],
    /// Relative velocity [t, n, z], km/s.
    pub rel_velocity_km_s: [f64; 3],
    /// Keep-out radius r_min, km.
    pub keep_out_km: f64,
}

/// Risk settings: the chance constraint and the relative-entropy bound's inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskSettings {
    /// Chance-constraint tolerance eps: P\[violation\] <= eps.
    pub tolerance: f64,
    /// Heuristic factors gamma (each > 0) of the relative-entropy bound.
    pub gammas: Vec<f64>,
    /// Initial relative entropy R0 (0 when the initial distribution is Gaussian).
    #[serde(default)]
    pub r0: f64,
}

/// Monte Carlo truth settings ([`crate::montecarlo::McConfig::from_scenario`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonteCarlo {
    /// Number of particles.
    pub particles: usize,
    /// Seed of the particles' random streams.
    pub seed: u64,
    /// Fixed integration steps per interval.
    pub substeps: usize,
    /// Nodes at which particle positions are kept for the figures: indices below
    /// `steering.nodes` (validation says so; [`Scenario::set_nodes`] moves them with
    /// the node count).
    #[serde(default)]
    pub snapshot_nodes: Vec<usize>,
}

/// Monitor settings: the noise-aware tests of [`crate::verdict`] and the k-NN estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonitorSettings {
    /// Per-node false-alarm probability of the monitor's noise-aware tests.
    #[serde(default = "default_false_alarm")]
    pub false_alarm: f64,
    /// Particles per node in the k-NN estimate of the non-Gaussian part (the first
    /// ones by index; all of them when there are fewer); 0 turns the estimate off.
    #[serde(default = "default_knn_points")]
    pub knn_points: usize,
    /// The k of the k-NN estimate.
    #[serde(default = "default_knn_k")]
    pub knn_k: usize,
    /// `bound_nearly_tight` is raised where the truth estimate's upper confidence
    /// limit reaches this fraction of the smallest bound.
    #[serde(default = "default_tight_fraction")]
    pub tight_fraction: f64,
}

impl Default for MonitorSettings {
    fn default() -> Self {
        MonitorSettings {
            false_alarm: default_false_alarm(),
            knn_points: default_knn_points(),
            knn_k: default_knn_k(),
            tight_fraction: default_tight_fraction(),
        }
    }
}

impl MonitorSettings {
    /// Particles of the k-NN estimate for a run of `particles` particles.
    pub fn knn_cloud(&self, particles: usize) -> usize {
        self.knn_points.min(particles)
    }
}

fn default_knn_points() -> usize {
    16384
}

fn default_knn_k() -> usize {
    5
}

fn default_tight_fraction() -> f64 {
    0.8
}

fn default_true() -> bool {
    true
}

fn default_false_alarm() -> f64 {
    1e-3
}

fn bad(field: &str, value: impl std::fmt::Display, reason: &str) -> Error {
    Error::Scenario {
        field: field.to_string(),
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

fn finite(field: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(bad(field, v, "must be a finite number"))
    }
}

fn positive(field: &str, v: f64) -> Result<()> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be > 0"))
    }
}

impl Scenario {
    /// Parse and validate a scenario from TOML text. `origin` (a path) names the
    /// source in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let s: Scenario = toml::from_str(text).map_err(|e| {
            // Name the place: file:line and the offending line's text (which holds the key).
            let (line, snippet) = match e.span() {
                Some(sp) => {
                    let line = text[..sp.start.min(text.len())].matches('\n').count() + 1;
                    let snippet = text.lines().nth(line - 1).unwrap_or("").trim().to_string();
                    (line, snippet)
                }
                None => (0, String::new()),
            };
            Error::Scenario {
                field: format!("{origin}:{line}"),
                value: format!("`{snippet}`"),
                reason: e.message().to_string(),
            }
        })?;
        s.validate()?;
        Ok(s)
    }

    /// Read, parse and validate a scenario file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Scenario {
            field: path.display().to_string(),
            value: String::from("(file)"),
            reason: format!("cannot read: {e}"),
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Check every value's range. The first bad field is reported.
    pub fn validate(&self) -> Result<()> {
        if self.name.trim().is_empty() {
            return Err(bad("name", "\"\"", "must not be empty"));
        }
        let sy = &self.system;
        finite("system.mu", sy.mu)?;
        if !(sy.mu > 0.0 && sy.mu < 0.5) {
            return Err(bad("system.mu", sy.mu, "must be in (0, 0.5)"));
        }
        positive("system.lu_km", sy.lu_km)?;
        positive("system.gm_km3_s2", sy.gm_km3_s2)?;

        let r = &self.reference;
        for (i, v) in r.initial_state.iter().enumerate() {
            finite(&format!("reference.initial_state[{i}]"), *v)?;
        }
        positive("reference.period_tu", r.period_tu)?;

        let st = &self.steering;
        if st.nodes < 2 {
            return Err(bad("steering.nodes", st.nodes, "must be at least 2"));
        }
        if st.nodes > 100_000 {
            return Err(bad("steering.nodes", st.nodes, "must be at most 100000"));
        }
        positive("steering.initial_sigma_pos_km", st.initial_sigma_pos_km)?;
        positive("steering.initial_sigma_vel_km_s", st.initial_sigma_vel_km_s)?;
        positive("steering.target_sigma_pos_km", st.target_sigma_pos_km)?;
        positive("steering.target_sigma_vel_km_s", st.target_sigma_vel_km_s)?;

        positive("noise.sigma_km_s32", self.noise.sigma_km_s32)?;

        let c = &self.chaser;
        finite("chaser.conjunction_fraction", c.conjunction_fraction)?;
        if !(0.0..=1.0).contains(&c.conjunction_fraction) {
            return Err(bad(
                "chaser.conjunction_fraction",
                c.conjunction_fraction,
                "must be in [0, 1]",
            ));
        }
        for (i, v) in c.miss_km.iter().enumerate() {
            finite(&format!("chaser.miss_km[{i}]"), *v)?;
        }
        for (i, v) in c.rel_velocity_km_s.iter().enumerate() {
            finite(&format!("chaser.rel_velocity_km_s[{i}]"), *v)?;
        }
        positive("chaser.keep_out_km", c.keep_out_km)?;

        let rk = &self.risk;
        finite("risk.tolerance", rk.tolerance)?;
        if !(rk.tolerance > 0.0 && rk.tolerance < 1.0) {
            return Err(bad("risk.tolerance", rk.tolerance, "must be in (0, 1)"));
        }
        if rk.gammas.is_empty() {
            return Err(bad("risk.gammas", "[]", "must list at least one gamma"));
        }
        if rk.gammas.len() > 16 {
            return Err(bad("risk.gammas", rk.gammas.len(), "at most 16 gammas"));
        }
        for (i, g) in rk.gammas.iter().enumerate() {
            positive(&format!("risk.gammas[{i}]"), *g)?;
        }
        finite("risk.r0", rk.r0)?;
        if rk.r0 < 0.0 {
            return Err(bad("risk.r0", rk.r0, "must be >= 0"));
        }

        let mc = &self.montecarlo;
        if mc.particles < 2 {
            return Err(bad(
                "montecarlo.particles",
                mc.particles,
                "must be at least 2",
            ));
        }
        if mc.substeps == 0 {
            return Err(bad("montecarlo.substeps", 0, "must be at least 1"));
        }
        for (i, k) in mc.snapshot_nodes.iter().enumerate() {
            if *k >= st.nodes {
                return Err(bad(
                    &format!("montecarlo.snapshot_nodes[{i}]"),
                    k,
                    &format!("must be a node index below steering.nodes = {}", st.nodes),
                ));
            }
        }

        let fa = self.monitor.false_alarm;
        finite("monitor.false_alarm", fa)?;
        if !(fa > 0.0 && fa < 0.5) {
            return Err(bad("monitor.false_alarm", fa, "must be in (0, 0.5)"));
        }
        let mo = &self.monitor;
        if !(1..=crate::entropy::knn::MAX_K).contains(&mo.knn_k) {
            return Err(bad(
                "monitor.knn_k",
                mo.knn_k,
                &format!("must be in 1..={}", crate::entropy::knn::MAX_K),
            ));
        }
        let least = crate::entropy::knn::min_points(mo.knn_k);
        if mo.knn_points != 0
            && !(least..=crate::entropy::knn_table::MAX_POINTS).contains(&mo.knn_points)
        {
            return Err(bad(
                "monitor.knn_points",
                mo.knn_points,
                &format!(
                    "must be 0 (no estimate) or in {least}..={} (the calibrated range for knn_k = {})",
                    crate::entropy::knn_table::MAX_POINTS,
                    mo.knn_k
                ),
            ));
        }
        finite("monitor.tight_fraction", mo.tight_fraction)?;
        if !(mo.tight_fraction > 0.0 && mo.tight_fraction <= 1.0) {
            return Err(bad(
                "monitor.tight_fraction",
                mo.tight_fraction,
                "must be in (0, 1]",
            ));
        }
        Ok(())
    }

    /// The normalized units of this system.
    pub fn units(&self) -> Units {
        Units::from_lu_gm(self.system.lu_km, self.system.gm_km3_s2)
    }

    /// Diffusion intensity in normalized units.
    pub fn sigma_n(&self) -> f64 {
        self.units().sigma_to_normalized(self.noise.sigma_km_s32)
    }

    /// Initial covariance P0* in normalized units.
    pub fn p0(&self) -> Mat6 {
        let st = &self.steering;
        self.diag_cov(st.initial_sigma_pos_km, st.initial_sigma_vel_km_s)
    }

    /// Target covariance PN* in normalized units.
    pub fn pn(&self) -> Mat6 {
        let st = &self.steering;
        self.diag_cov(st.target_sigma_pos_km, st.target_sigma_vel_km_s)
    }

    fn diag_cov(&self, sr_km: f64, sv_km_s: f64) -> Mat6 {
        let u = self.units();
        let sr = sr_km / u.lu_km;
        let sv = sv_km_s / u.vu_km_s;
        Mat6::from_diagonal(&Vec6::new(
            sr * sr,
            sr * sr,
            sr * sr,
            sv * sv,
            sv * sv,
            sv * sv,
        ))
    }

    /// Keep-out radius in LU.
    pub fn keep_out_lu(&self) -> f64 {
        self.chaser.keep_out_km / self.units().lu_km
    }

    /// SHA-256 of the canonical (re-serialized) scenario: the same numbers give the
    /// same digest whatever the file's formatting.
    pub fn digest(&self) -> [u8; 32] {
        let canon = serde_json::to_vec(self).unwrap_or_default();
        Sha256::digest(&canon).into()
    }
}

/// The paper's two cases (its Table I), which differ only in the diffusion sigma.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaperCase {
    /// sigma = 5e-6 km/s^(3/2): `scenarios/paper-sigma5e-6.toml`.
    Sigma5e6,
    /// sigma = 1e-6 km/s^(3/2): `scenarios/paper-sigma1e-6.toml`.
    Sigma1e6,
}

impl Scenario {
    /// The paper's scenario, the same numbers as the repository's scenario file of
    /// that case (the file is compiled in): a planar DRO about the Moon, 150 nodes over
    /// one revolution, 600 km and 6 m/s boundary sigmas, a 100 km keep-out sphere
    /// about a chaser met at 0.85 T, 4000 particles with 4 substeps per interval.
    /// Edit its fields in code, then [`Scenario::validate`]; change the node count
    /// with [`Scenario::set_nodes`].
    ///
    /// ```
    /// use klguard::scenario::{PaperCase, Scenario};
    /// let mut s = Scenario::paper(PaperCase::Sigma1e6);
    /// assert_eq!(s.noise.sigma_km_s32, 1e-6);
    /// s.montecarlo.particles = 500;
    /// s.set_nodes(40);
    /// assert_eq!(s.montecarlo.snapshot_nodes, [0, 19, 33]);
    /// s.validate()?;
    /// # Ok::<(), klguard::Error>(())
    /// ```
    pub fn paper(case: PaperCase) -> Scenario {
        let (text, origin) = match case {
            PaperCase::Sigma5e6 => (
                include_str!("../scenarios/paper-sigma5e-6.toml"),
                "scenarios/paper-sigma5e-6.toml",
            ),
            PaperCase::Sigma1e6 => (
                include_str!("../scenarios/paper-sigma1e-6.toml"),
                "scenarios/paper-sigma1e-6.toml",
            ),
        };
        // Tested below: the repository's paper files are valid.
        Scenario::from_toml(text, origin).expect("the paper scenario files are valid")
    }

    /// Change the node count N (`steering.nodes`) and keep the fields that count in
    /// nodes valid: each of `montecarlo.snapshot_nodes` moves to the node at the same
    /// fraction k / (N - 1) of the node range (rounded, sorted, repeats removed). Nothing
    /// else in a scenario depends on N.
    pub fn set_nodes(&mut self, nodes: usize) {
        let old = self.steering.nodes.max(2) - 1;
        let new = nodes.max(2) - 1;
        let mut snaps: Vec<usize> = self
            .montecarlo
            .snapshot_nodes
            .iter()
            .map(|&k| ((k.min(old) * new) as f64 / old as f64).round() as usize)
            .collect();
        snaps.sort_unstable();
        snaps.dedup();
        self.montecarlo.snapshot_nodes = snaps;
        self.steering.nodes = nodes;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_constructor_is_the_scenario_files() {
        for (case, file) in [
            (PaperCase::Sigma5e6, "paper-sigma5e-6.toml"),
            (PaperCase::Sigma1e6, "paper-sigma1e-6.toml"),
        ] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("scenarios")
                .join(file);
            assert_eq!(Scenario::paper(case), Scenario::from_file(&path).unwrap());
        }
    }

    #[test]
    fn changing_the_node_count_keeps_the_snapshot_times() {
        let mut s = Scenario::paper(PaperCase::Sigma5e6);
        assert_eq!(s.montecarlo.snapshot_nodes, [0, 74, 127]);
        s.set_nodes(299);
        // 74/149 and 127/149 of the range on a grid twice as fine.
        assert_eq!(s.montecarlo.snapshot_nodes, [0, 148, 254]);
        s.validate().unwrap();
        s.set_nodes(2);
        assert_eq!(s.montecarlo.snapshot_nodes, [0, 1]);
        s.validate().unwrap();
        s.set_nodes(150);
        assert_eq!(s.montecarlo.snapshot_nodes, [0, 149]);
    }

    pub(crate) const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

    #[test]
    fn paper_scenario_parses_and_converts() {
        let s = Scenario::from_toml(PAPER, "paper").unwrap();
        let u = s.units();
        // 600 km in LU, squared, on the position diagonal.
        let sr = 600.0 / u.lu_km;
        assert!((s.p0()[(0, 0)] - sr * sr).abs() < 1e-20);
        let sv = 6e-3 / u.vu_km_s;
        assert!((s.pn()[(5, 5)] - sv * sv).abs() < 1e-20);
        assert_eq!(s.steering.nodes, 150);
    }

    #[test]
    fn bad_fields_are_named() {
        let cases = [
            (
                "sigma_km_s32 = 5e-6",
                "sigma_km_s32 = -1.0",
                "noise.sigma_km_s32",
            ),
            ("nodes = 150", "nodes = 1", "steering.nodes"),
            (
                "keep_out_km = 100.0",
                "keep_out_km = 0.0",
                "chaser.keep_out_km",
            ),
            (
                "gammas = [1.5, 2.0, 5.0, 10.0]",
                "gammas = [1.5, -2.0]",
                "risk.gammas[1]",
            ),
            ("tolerance = 0.01", "tolerance = 1.5", "risk.tolerance"),
        ];
        for (from, to, field) in cases {
            assert!(PAPER.contains(from), "fixture lacks {from}");
            let text = PAPER.replace(from, to);
            let err = Scenario::from_toml(&text, "t").unwrap_err().to_string();
            assert!(
                err.contains(field),
                "{to}: error `{err}` does not name {field}"
            );
        }
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_rejected() {
        let text = PAPER.replace("[noise]", "[noise]\nsigmaa = 3.0");
        let err = Scenario::from_toml(&text, "t").unwrap_err().to_string();
        assert!(err.contains("sigmaa"), "{err}");
        let text = PAPER.replace("nodes = 150", "nodes = \"many\"");
        let err = Scenario::from_toml(&text, "t").unwrap_err().to_string();
        assert!(err.contains("nodes"), "{err}");
    }

    #[test]
    fn digest_ignores_formatting() {
        let a = Scenario::from_toml(PAPER, "a").unwrap();
        let b = Scenario::from_toml(&PAPER.replace(" = ", "="), "b").unwrap();
        assert_eq!(a.digest(), b.digest());
    }
}
