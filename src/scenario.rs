//! The scenario file (TOML) and its validation; the paper's case in code
//! ([`Scenario::paper`], its Table I).
//!
//! A scenario carries every number of a run: the system, the reference orbit, the
//! steering boundary conditions, the noise, the chaser's conjunction, the risk
//! tolerance and gammas, and the Monte Carlo settings. Inputs are in km, km/s and s
//! (the reference state is already normalized, as the paper gives it); the helpers
//! here convert to CR3BP normalized units. Validation names the bad field and value,
//! never a derived quantity: what the conversions make of the inputs (normalized
//! sigmas, the diffusion in normalized units, the keep-out radius in LU) is checked
//! here too, and a failure names the inputs it came from.
//!
//! # Limits
//!
//! The documented limits of a run, checked once, before anything is planned or
//! started (the IPC contract repeats the ones that travel): [`MIN_PARTICLES`] to
//! [`MAX_PARTICLES`] particles, at most [`MAX_NODES`] nodes, [`MAX_SUBSTEPS`]
//! substeps, [`MAX_THREADS`] threads, [`MAX_GAMMAS`] gammas, [`MAX_SNAPSHOT_NODES`] snapshot nodes, a period of
//! at most [`MAX_PERIOD_TU`], a scenario file of at most [`MAX_SCENARIO_BYTES`]; and the
//! memory a run would take ([`Scenario::memory_estimate`]) within what the machine has
//! ([`Scenario::check_memory`]).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::dynamics::correction::{Correction, FreeVariable, Method, MAX_SEGMENTS};
use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use crate::steering::nodes::NodeSpacing;
use crate::units::Units;

/// Fewest particles: a nonsingular 6x6 sample covariance needs 7.
pub const MIN_PARTICLES: usize = 7;
/// Most particles of a run (the statistics and the surrogate's null law are tested up
/// to it).
pub const MAX_PARTICLES: usize = 1_000_000_000;
/// Most nodes of a plan.
pub const MAX_NODES: usize = 100_000;
/// Most integration steps per interval (four are converged for the paper's runs).
pub const MAX_SUBSTEPS: usize = 10_000;
/// Most gammas (the contract carries 16).
pub const MAX_GAMMAS: usize = 16;
/// Most snapshot nodes (the contract carries 8).
pub const MAX_SNAPSHOT_NODES: usize = 8;
/// Longest reference period, TU (about 12 years in Earth–Moon units): the orbit
/// correction integrates it, and beyond this it would run for minutes.
pub const MAX_PERIOD_TU: f64 = 1000.0;
/// Largest scenario file, bytes.
pub const MAX_SCENARIO_BYTES: u64 = 1 << 20;
/// Most worker threads of the Monte Carlo (results do not depend on the count).
pub const MAX_THREADS: usize = 256;
/// Longest scenario name, characters (it names runs and files).
pub const MAX_NAME_CHARS: usize = 128;

/// Memory estimates of [`Scenario::memory_estimate`] (measured peaks, rounded up:
/// `klguard plan` grew by 97 KB per node from 1500 to 6000 nodes (155 to 592 MB); the
/// Monte Carlo took 123 MB at 1e6 particles, two random streams each; one substep's
/// RK4 stages are 4 x 312 bytes).
pub const PLAN_BYTES_PER_NODE: f64 = 100_000.0;
pub const MC_BYTES_PER_PARTICLE: f64 = 130.0;
pub const MC_BYTES_PER_SUBSTEP: f64 = 1_250.0;

/// Check a particle count (from a scenario or a command line): `field` names it.
pub fn check_particles(field: &str, n: u64) -> Result<()> {
    if (MIN_PARTICLES as u64..=MAX_PARTICLES as u64).contains(&n) {
        Ok(())
    } else {
        Err(bad(
            field,
            n,
            &format!(
                "must be from {MIN_PARTICLES} (a nonsingular 6x6 sample covariance) to {MAX_PARTICLES}"
            ),
        ))
    }
}

/// Check a substep count (from a scenario or a command line).
pub fn check_substeps(field: &str, n: u64) -> Result<()> {
    if (1..=MAX_SUBSTEPS as u64).contains(&n) {
        Ok(())
    } else {
        Err(bad(
            field,
            n,
            &format!("must be from 1 to {MAX_SUBSTEPS} (4 are converged for the paper's runs)"),
        ))
    }
}

/// Check a worker thread count (command line).
pub fn check_threads(field: &str, n: u64) -> Result<()> {
    if (1..=MAX_THREADS as u64).contains(&n) {
        Ok(())
    } else {
        Err(bad(field, n, &format!("must be from 1 to {MAX_THREADS}")))
    }
}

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
    /// KL-robust planning; absent: the Gaussian plan (and the same digest as before
    /// the section existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<Robust>,
    /// Re-planning online when a node's verdict passes a margin; absent: never (and
    /// the same digest as before the section existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replan: Option<Replan>,
}

/// Re-planning online ([`crate::steering::replan`]): when the robust keep-out bound
/// (at the `[robust]` section's gamma and tolerance, or the largest gamma and
/// `risk.tolerance`) exceeds `margin` times the tolerance at a node, or the truth
/// estimate exceeds `kld_margin` times the KLD bound there, guidance plans the rest of
/// the horizon again from the state measured at that node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Replan {
    /// Re-plan; `false` keeps the section but never re-plans.
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// Share of the tolerance the robust bound may reach, in (0, 1].
    #[serde(default = "default_replan_margin")]
    pub margin: f64,
    /// Multiple of the KLD bound the truth estimate may reach (absent: not watched).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kld_margin: Option<f64>,
    /// Re-plans at most, 1..=8 (the contract's limit).
    #[serde(default = "default_max_replans")]
    pub max_replans: usize,
}

fn default_replan_margin() -> f64 {
    1.0
}

fn default_max_replans() -> usize {
    2
}

/// Most re-plans of one run (the process contract's limit as well).
pub const MAX_REPLANS: usize = 8;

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
/// ([`crate::dynamics::orbit`], [`crate::dynamics::correction`]).
///
/// The optional fields keep the paper's meaning when absent (and are left out of the
/// digest then): the xz-symmetric correction, its default free variables, one
/// revolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrbitGuess {
    /// Initial state [x, y, z, vx, vy, vz], normalized; for the xz-symmetric
    /// correction it must cross the xz plane perpendicularly (y = vx = vz = 0).
    #[serde(deserialize_with = "exact_array")]
    pub initial_state: [f64; 6],
    /// Period guess, TU (held when `period` is not among the free variables).
    pub period_tu: f64,
    /// Correct the orbit (differential correction, `method`).
    #[serde(default = "default_true")]
    pub correct: bool,
    /// "xz_symmetric" (half-period, the default), "single_shooting" (full period) or
    /// "multiple_shooting" (`segments` segments of the period).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<Method>,
    /// The unknowns of the correction among "x0", "y0", "z0", "vx0", "vy0", "vz0" and
    /// "period"; the others are held. Default: vy0 and period (plus z0 when z0 != 0)
    /// for the symmetric method, everything for single shooting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free: Option<Vec<FreeVariable>>,
    /// Number of periods in the planning horizon (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub revolutions: Option<u32>,
    /// Segments of the multiple-shooting correction (default
    /// [`DEFAULT_SEGMENTS`](crate::dynamics::shooting::DEFAULT_SEGMENTS); only with
    /// `method = "multiple_shooting"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segments: Option<usize>,
}

impl OrbitGuess {
    /// The correction this section asks for.
    pub fn correction(&self) -> Correction {
        let method = self.method.unwrap_or_default();
        let guess = Vec6::from_column_slice(&self.initial_state);
        let mut c = Correction::default_for(method, &guess);
        if let Some(free) = &self.free {
            c.free = free.clone();
        }
        if method == Method::MultipleShooting {
            c.segments = self.segments.or(c.segments);
        }
        c
    }

    /// Periods in the horizon.
    pub fn revolutions(&self) -> u32 {
        self.revolutions.unwrap_or(1)
    }
}

/// Covariance-steering boundary conditions and grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Steering {
    /// Number of nodes N (N - 1 intervals) over the horizon.
    /// `montecarlo.snapshot_nodes` counts in these nodes: change N with
    /// [`Scenario::set_nodes`], which keeps them valid.
    pub nodes: usize,
    /// How the nodes are spread: `{ kind = "uniform" }` (the default) or
    /// `{ kind = "sundman", exponent = a }` (dt ∝ distance-to-Moon^a, denser near
    /// perilune; see `steering::nodes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spacing: Option<NodeSpacing>,
    /// Initial 1-sigma position per axis, km.
    pub initial_sigma_pos_km: f64,
    /// Initial 1-sigma velocity per axis, km/s.
    pub initial_sigma_vel_km_s: f64,
    /// Target 1-sigma position per axis at the final node, km.
    pub target_sigma_pos_km: f64,
    /// Target 1-sigma velocity per axis at the final node, km/s.
    pub target_sigma_vel_km_s: f64,
    /// Measure the determinacy of the planned covariances by a second SDP solve at a
    /// tighter tolerance (plan.json `sdp.p_sensitivity`; default true). It runs beside
    /// the plan's own solve and costs about as much CPU; `false` skips it, and
    /// plan.json says so (`sdp.p_sensitivity_skipped`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_sensitivity: Option<bool>,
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
/// (For a velocity with a z component the frame is the 3-D one of
/// `dynamics::chaser::local_frame`.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chaser {
    /// Conjunction time as a fraction of the horizon (`revolutions` periods), in [0, 1].
    pub conjunction_fraction: f64,
    /// Miss vector [t, n, z], km.
    #[serde(deserialize_with = "exact_array")]
    pub miss_km: [f64; 3],
    /// Relative velocity [t, n, z], km/s.
    #[serde(deserialize_with = "exact_array")]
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

/// KL-robust planning ([`crate::steering::robust`]): the planner keeps the
/// robust keep-out bound at the design gamma at or below a tolerance at a set of nodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robust {
    /// Plan robustly; `false` keeps the section but plans the Gaussian way.
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// The design gamma of the relative-entropy bound: one of `risk.gammas`, so that
    /// the monitor reports the bound the plan was designed for.
    pub gamma: f64,
    /// Tolerance delta on the robust bound (default: `risk.tolerance`), below 1/2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    /// Which risk the bound is on.
    #[serde(default)]
    pub constraint: RobustConstraint,
    /// The interior nodes the constraint applies to.
    #[serde(default)]
    pub nodes: RobustNodes,
    /// Radius, in standard deviations, of the conjunction window (`nodes = "window"`).
    #[serde(default = "default_window_sigma")]
    pub window_sigma: f64,
    /// Outer iterations (SDP solves after the Gaussian one) at most.
    #[serde(default = "default_max_iterations")]
    pub max_iterations: usize,
    /// Converged when the control energy changes by less than this, relatively,
    /// between iterations (and every constrained node meets the tolerance).
    #[serde(default = "default_convergence")]
    pub convergence: f64,
    /// Keep the independent blocks of the dynamics (the out-of-plane motion of a planar
    /// orbit apart from the in-plane one): the constraint directions are projected onto
    /// them, a conservative restriction that keeps the SDP's small cones (about 3x
    /// faster; on the paper scenario 2 % more control energy than the coupled plan).
    #[serde(default = "default_true")]
    pub keep_blocks: bool,
}

/// The risk a robust constraint bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobustConstraint {
    /// The tangent half-space of the keep-out ball (the paper's linearization).
    #[default]
    Halfspace,
    /// The keep-out ball itself, through a Gaussian density bound.
    Ball,
}

impl RobustConstraint {
    /// The name in scenario files and plan.json.
    pub fn as_str(self) -> &'static str {
        match self {
            RobustConstraint::Halfspace => "halfspace",
            RobustConstraint::Ball => "ball",
        }
    }
}

/// The nodes of a robust constraint, interior ones only (the boundary covariances are
/// given): `"window"` (the conjunction window), `"all"`, or an inclusive range
/// `[first, last]` of node indices.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RobustNodes {
    Named(NodeSet),
    Range([usize; 2]),
}

/// The named node sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NodeSet {
    /// The nodes where the Gaussian plan's position uncertainty reaches the keep-out
    /// ball: Mahalanobis distance from the mean to the ball at most `window_sigma`.
    Window,
    /// Every interior node.
    All,
}

impl Default for RobustNodes {
    fn default() -> Self {
        RobustNodes::Named(NodeSet::Window)
    }
}

impl Robust {
    /// The tolerance delta (the section's, else the scenario's).
    pub fn delta(&self, risk: &RiskSettings) -> f64 {
        self.tolerance.unwrap_or(risk.tolerance)
    }
}

fn default_window_sigma() -> f64 {
    8.0
}

fn default_max_iterations() -> usize {
    30
}

fn default_convergence() -> f64 {
    1e-4
}

/// A fixed-length array that refuses extra (or missing) elements: serde's own array
/// impl stops reading after N elements, and TOML then ignores the rest.
fn exact_array<'de, D, const N: usize>(d: D) -> std::result::Result<[f64; N], D::Error>
where
    D: serde::Deserializer<'de>,
{
    let v = Vec::<f64>::deserialize(d)?;
    let n = v.len();
    v.try_into().map_err(|_| {
        serde::de::Error::invalid_length(n, &format!("an array of exactly {N} numbers").as_str())
    })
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

/// A number as a message shows it: shortest round-trip digits, in scientific form
/// when very large or small (so 1e100 is not printed with a hundred digits).
pub fn num(v: f64) -> String {
    let a = v.abs();
    if v != 0.0 && a.is_finite() && !(1e-5..1e16).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// At most `max` characters of `text`, marked when cut (messages never echo a huge
/// line).
pub fn clip(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        None => text.to_string(),
        Some((i, _)) => format!("{}… ({} more bytes)", &text[..i], text.len() - i),
    }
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
        Err(bad(field, num(v), "must be a finite number"))
    }
}

fn positive(field: &str, v: f64) -> Result<()> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, num(v), "must be > 0"))
    }
}

/// A count in `lo..=hi`.
fn count_in(field: &str, v: usize, lo: usize, hi: usize, why: &str) -> Result<()> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, v, &format!("must be from {lo} to {hi} ({why})")))
    }
}

/// A quantity derived from input fields must be a normal positive number (neither
/// zero by underflow nor infinite by overflow); the error names the inputs.
fn derived(fields: &str, value: f64, what: &str) -> Result<()> {
    if value.is_normal() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::Scenario {
            field: fields.to_string(),
            value: String::from("(as given)"),
            reason: format!(
                "{what} comes out as {} in normalized units: the values are too large or \
                 too small for double precision",
                num(value)
            ),
        })
    }
}

/// Bytes, for messages: "1.25e15 bytes (1.1 PiB)".
pub fn bytes_text(b: f64) -> String {
    const UNITS: [&str; 6] = ["KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = b;
    let mut unit = "bytes";
    for u in UNITS {
        if v < 1024.0 {
            break;
        }
        v /= 1024.0;
        unit = u;
    }
    if unit == "bytes" {
        format!("{b:.0} bytes")
    } else {
        // Three significant digits: 1.25e15.
        let e = b.log10().floor();
        let m = (b / 10f64.powf(e) * 100.0).round() / 100.0;
        format!("{m}e{e} bytes ({v:.1} {unit})")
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
                    let snippet = clip(text.lines().nth(line - 1).unwrap_or("").trim(), 120);
                    (line, snippet)
                }
                None => (0, String::new()),
            };
            Error::Scenario {
                field: format!("{origin}:{line}"),
                value: format!("`{snippet}`"),
                reason: clip(e.message(), 300),
            }
        })?;
        s.validate()?;
        Ok(s)
    }

    /// Read, parse and validate a scenario file: a regular file (never a device or a
    /// FIFO, which could block or never end) of at most [`MAX_SCENARIO_BYTES`].
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        use std::io::Read;
        let refuse = |reason: String| Error::Scenario {
            field: path.display().to_string(),
            value: String::from("(file)"),
            reason,
        };
        // stat, not open: opening a FIFO blocks until a writer comes.
        let meta = std::fs::metadata(path).map_err(|e| refuse(format!("cannot read: {e}")))?;
        if !meta.is_file() {
            return Err(refuse(
                "is not a regular file (a scenario is a TOML file)".to_string(),
            ));
        }
        let mut bytes = Vec::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(MAX_SCENARIO_BYTES + 1).read_to_end(&mut bytes))
            .map_err(|e| refuse(format!("cannot read: {e}")))?;
        if bytes.len() as u64 > MAX_SCENARIO_BYTES {
            return Err(refuse(format!(
                "is larger than {} (a scenario is a short TOML file)",
                bytes_text(MAX_SCENARIO_BYTES as f64)
            )));
        }
        let text = String::from_utf8(bytes).map_err(|e| {
            refuse(format!(
                "is not UTF-8 text (byte {})",
                e.utf8_error().valid_up_to()
            ))
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Check every value's range, and what the conversions make of them. The first bad
    /// field is reported.
    pub fn validate(&self) -> Result<()> {
        if self.name.trim().is_empty() {
            return Err(bad("name", "\"\"", "must not be empty"));
        }
        if self.name.chars().count() > MAX_NAME_CHARS {
            return Err(bad(
                "name",
                format!("\"{}\"", clip(&self.name, 40)),
                &format!("must be at most {MAX_NAME_CHARS} characters"),
            ));
        }
        let sy = &self.system;
        finite("system.mu", sy.mu)?;
        if !(sy.mu > 0.0 && sy.mu < 0.5) {
            return Err(bad("system.mu", num(sy.mu), "must be in (0, 0.5)"));
        }
        positive("system.lu_km", sy.lu_km)?;
        positive("system.gm_km3_s2", sy.gm_km3_s2)?;
        let u = self.units();
        derived("system.lu_km, system.gm_km3_s2", u.tu_s, "the time unit")?;
        derived(
            "system.lu_km, system.gm_km3_s2",
            u.vu_km_s,
            "the velocity unit",
        )?;

        let r = &self.reference;
        for (i, v) in r.initial_state.iter().enumerate() {
            finite(&format!("reference.initial_state[{i}]"), *v)?;
        }
        positive("reference.period_tu", r.period_tu)?;
        if r.period_tu > MAX_PERIOD_TU {
            return Err(bad(
                "reference.period_tu",
                num(r.period_tu),
                &format!("must be at most {MAX_PERIOD_TU} TU"),
            ));
        }
        if let Some(n) = r.revolutions {
            if !(1..=100).contains(&n) {
                return Err(bad("reference.revolutions", n, "must be in 1..=100"));
            }
        }
        if let Some(n) = r.segments {
            if r.method != Some(Method::MultipleShooting) {
                return Err(bad(
                    "reference.segments",
                    n,
                    "applies only to method = \"multiple_shooting\"",
                ));
            }
            if !(1..=MAX_SEGMENTS).contains(&n) {
                return Err(bad(
                    "reference.segments",
                    n,
                    &format!("must be in 1..={MAX_SEGMENTS}"),
                ));
            }
        }
        if let Some(free) = &r.free {
            if free.is_empty() {
                return Err(bad(
                    "reference.free",
                    "[]",
                    "must name at least one variable",
                ));
            }
        }

        let st = &self.steering;
        count_in(
            "steering.nodes",
            st.nodes,
            2,
            MAX_NODES,
            "N - 1 intervals over the horizon",
        )?;
        if let Some(sp) = &st.spacing {
            sp.validate()
                .map_err(|reason| bad("steering.spacing", format!("{sp:?}"), &reason))?;
        }
        positive("steering.initial_sigma_pos_km", st.initial_sigma_pos_km)?;
        positive("steering.initial_sigma_vel_km_s", st.initial_sigma_vel_km_s)?;
        positive("steering.target_sigma_pos_km", st.target_sigma_pos_km)?;
        positive("steering.target_sigma_vel_km_s", st.target_sigma_vel_km_s)?;
        for (field, p) in [
            ("steering.initial_sigma_pos_km", self.p0()[(0, 0)]),
            ("steering.initial_sigma_vel_km_s", self.p0()[(3, 3)]),
            ("steering.target_sigma_pos_km", self.pn()[(0, 0)]),
            ("steering.target_sigma_vel_km_s", self.pn()[(3, 3)]),
        ] {
            derived(field, p, "its variance")?;
        }

        positive("noise.sigma_km_s32", self.noise.sigma_km_s32)?;
        derived(
            "noise.sigma_km_s32",
            self.sigma_n(),
            "the diffusion intensity",
        )?;
        // The bound's rate divides by sigma_n^2.
        derived(
            "noise.sigma_km_s32",
            self.sigma_n() * self.sigma_n(),
            "the diffusion intensity squared",
        )?;

        let c = &self.chaser;
        finite("chaser.conjunction_fraction", c.conjunction_fraction)?;
        if !(0.0..=1.0).contains(&c.conjunction_fraction) {
            return Err(bad(
                "chaser.conjunction_fraction",
                num(c.conjunction_fraction),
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
        derived(
            "chaser.keep_out_km",
            self.keep_out_lu(),
            "the keep-out radius",
        )?;

        let rk = &self.risk;
        finite("risk.tolerance", rk.tolerance)?;
        if !(rk.tolerance > 0.0 && rk.tolerance < 1.0) {
            return Err(bad(
                "risk.tolerance",
                num(rk.tolerance),
                "must be in (0, 1)",
            ));
        }
        if rk.gammas.is_empty() {
            return Err(bad("risk.gammas", "[]", "must list at least one gamma"));
        }
        if rk.gammas.len() > MAX_GAMMAS {
            return Err(bad(
                "risk.gammas",
                format!("{} values", rk.gammas.len()),
                &format!("at most {MAX_GAMMAS} gammas"),
            ));
        }
        for (i, g) in rk.gammas.iter().enumerate() {
            positive(&format!("risk.gammas[{i}]"), *g)?;
        }
        finite("risk.r0", rk.r0)?;
        if rk.r0 < 0.0 {
            return Err(bad("risk.r0", num(rk.r0), "must be >= 0"));
        }

        let mc = &self.montecarlo;
        check_particles("montecarlo.particles", mc.particles as u64)?;
        check_substeps("montecarlo.substeps", mc.substeps as u64)?;
        if mc.snapshot_nodes.len() > MAX_SNAPSHOT_NODES {
            return Err(bad(
                "montecarlo.snapshot_nodes",
                format!("{} nodes", mc.snapshot_nodes.len()),
                &format!("at most {MAX_SNAPSHOT_NODES} snapshot nodes"),
            ));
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
            return Err(bad("monitor.false_alarm", num(fa), "must be in (0, 0.5)"));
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
        if let Some(rb) = &self.robust {
            self.validate_robust(rb)?;
        }
        if let Some(rp) = &self.replan {
            finite("replan.margin", rp.margin)?;
            if !(rp.margin > 0.0 && rp.margin <= 1.0) {
                return Err(bad("replan.margin", rp.margin, "must be in (0, 1]"));
            }
            if let Some(m) = rp.kld_margin {
                positive("replan.kld_margin", m)?;
            }
            if rp.max_replans == 0 || rp.max_replans > MAX_REPLANS {
                return Err(bad(
                    "replan.max_replans",
                    rp.max_replans,
                    &format!("must be in 1..={MAX_REPLANS}"),
                ));
            }
        }
        Ok(())
    }

    fn validate_robust(&self, rb: &Robust) -> Result<()> {
        positive("robust.gamma", rb.gamma)?;
        if !self.risk.gammas.contains(&rb.gamma) {
            return Err(bad(
                "robust.gamma",
                rb.gamma,
                &format!(
                    "must be one of risk.gammas = {:?} (the monitor reports the bound at those)",
                    self.risk.gammas
                ),
            ));
        }
        if let Some(d) = rb.tolerance {
            finite("robust.tolerance", d)?;
            if !(d > 0.0 && d < 0.5) {
                return Err(bad("robust.tolerance", d, "must be in (0, 0.5)"));
            }
        } else if self.risk.tolerance >= 0.5 {
            return Err(bad(
                "risk.tolerance",
                self.risk.tolerance,
                "must be below 0.5 for robust planning (or set robust.tolerance)",
            ));
        }
        positive("robust.window_sigma", rb.window_sigma)?;
        if rb.max_iterations == 0 || rb.max_iterations > 1000 {
            return Err(bad(
                "robust.max_iterations",
                rb.max_iterations,
                "must be in 1..=1000",
            ));
        }
        finite("robust.convergence", rb.convergence)?;
        if !(rb.convergence > 0.0 && rb.convergence < 1.0) {
            return Err(bad(
                "robust.convergence",
                rb.convergence,
                "must be in (0, 1)",
            ));
        }
        if let RobustNodes::Range([a, b]) = rb.nodes {
            if a == 0 || a > b || b + 1 >= self.steering.nodes {
                return Err(bad(
                    "robust.nodes",
                    format!("[{a}, {b}]"),
                    &format!(
                        "must be [first, last] with 1 <= first <= last <= {} (interior \
                         nodes: the boundary covariances are given, not planned)",
                        self.steering.nodes - 2
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The memory a run of this scenario would take, by the setting that drives it,
    /// in bytes: `(field, bytes)`, the largest first. `particles` and `substeps`
    /// override the scenario's (as `klguard run --particles` does). The figures are
    /// the main allocations of each process (measured peaks in the README): the plan
    /// (the SDP, per node), the Monte Carlo (per particle; the RK4 stages, per
    /// substep) and the monitor (per node).
    pub fn memory_estimate(&self, particles: u64, substeps: u64) -> Vec<(&'static str, f64)> {
        let nodes = self.steering.nodes as f64;
        let mut v = vec![
            ("steering.nodes", nodes * PLAN_BYTES_PER_NODE),
            (
                "montecarlo.particles",
                particles as f64 * MC_BYTES_PER_PARTICLE,
            ),
            (
                "montecarlo.substeps",
                substeps as f64 * MC_BYTES_PER_SUBSTEP,
            ),
        ];
        v.sort_by(|a, b| b.1.total_cmp(&a.1));
        v
    }

    /// Refuse a run whose estimated memory exceeds `available` bytes, naming the
    /// setting that drives it and the estimate.
    pub fn check_memory(&self, particles: u64, substeps: u64, available: f64) -> Result<()> {
        let est = self.memory_estimate(particles, substeps);
        let total: f64 = est.iter().map(|e| e.1).sum();
        if total <= available {
            return Ok(());
        }
        let (field, bytes) = est[0];
        let value = match field {
            "steering.nodes" => self.steering.nodes.to_string(),
            "montecarlo.particles" => particles.to_string(),
            _ => substeps.to_string(),
        };
        Err(bad(
            field,
            value,
            &format!(
                "the run would need about {} of memory ({} for this setting); the machine \
                 has {} available",
                bytes_text(total),
                bytes_text(bytes),
                bytes_text(available)
            ),
        ))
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

    /// The limits, each named by field: particles 2 to 6 and beyond the maximum,
    /// substeps, more snapshot nodes than the contract carries, extra array elements,
    /// a period the correction would integrate for minutes, a too long name.
    #[test]
    fn out_of_range_counts_and_extra_elements_are_named() {
        let cases = [
            ("particles = 4000", "particles = 6", "montecarlo.particles"),
            ("particles = 4000", "particles = 2", "montecarlo.particles"),
            (
                "particles = 4000",
                "particles = 10000000000000000",
                "montecarlo.particles",
            ),
            (
                "substeps = 4",
                "substeps = 1000000000000",
                "montecarlo.substeps",
            ),
            (
                "snapshot_nodes = [0, 74, 127]",
                "snapshot_nodes = [0, 1, 2, 3, 4, 5, 6, 7, 8]",
                "montecarlo.snapshot_nodes",
            ),
            (
                "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0]",
                "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0, 1.0, 2.0]",
                "initial_state",
            ),
            (
                "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0]",
                "initial_state = [0.77819, 0.0]",
                "initial_state",
            ),
            (
                "miss_km = [0.0, 1500.0, 0.0]",
                "miss_km = [0.0, 1500.0, 0.0, 4.0]",
                "miss_km",
            ),
            (
                "period_tu = 3.7247",
                "period_tu = 1e9",
                "reference.period_tu",
            ),
            (
                "name = \"paper-sigma5e-6\"",
                &format!("name = \"{}\"", "x".repeat(200)),
                "name",
            ),
        ];
        for (from, to, field) in cases {
            assert!(PAPER.contains(from), "fixture lacks {from}");
            let text = PAPER.replace(from, to);
            let err = Scenario::from_toml(&text, "t").unwrap_err().to_string();
            assert!(err.contains(field), "{to}: `{err}` does not name {field}");
            assert!(err.len() < 600, "{to}: a long message: {err}");
        }
        let s = Scenario::from_toml(PAPER, "t").unwrap();
        assert_eq!(s.reference.initial_state[4], 0.55593);
        check_particles("--particles", MIN_PARTICLES as u64).unwrap();
        check_particles("--particles", MAX_PARTICLES as u64).unwrap();
        assert!(check_threads("--threads", 1_000_000)
            .unwrap_err()
            .to_string()
            .contains("--threads"));
    }

    /// Values whose conversion to normalized units overflows or underflows are named
    /// by the input field, not by what they become (sigma_n, P0*).
    #[test]
    fn derived_quantities_are_named_by_their_inputs() {
        let cases = [
            (
                "sigma_km_s32 = 5e-6",
                "sigma_km_s32 = 1e-300",
                "noise.sigma_km_s32",
            ),
            (
                "sigma_km_s32 = 5e-6",
                "sigma_km_s32 = 1e300",
                "noise.sigma_km_s32",
            ),
            (
                "initial_sigma_pos_km = 600.0",
                "initial_sigma_pos_km = 1e-200",
                "steering.initial_sigma_pos_km",
            ),
            (
                "target_sigma_vel_km_s = 6e-3",
                "target_sigma_vel_km_s = 1e200",
                "steering.target_sigma_vel_km_s",
            ),
            (
                "keep_out_km = 100.0",
                "keep_out_km = 1e-320",
                "chaser.keep_out_km",
            ),
            ("lu_km = 384400.0", "lu_km = 1e300", "system.lu_km"),
        ];
        for (from, to, field) in cases {
            assert!(PAPER.contains(from), "fixture lacks {from}");
            let err = Scenario::from_toml(&PAPER.replace(from, to), "t")
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{to}: `{err}` does not name {field}");
            assert!(!err.contains("sigma_n") && !err.contains("P0"), "{err}");
        }
    }

    /// The memory estimate grows with the setting that drives it; a run beyond the
    /// machine's memory is refused naming that setting and the estimate.
    #[test]
    fn a_run_beyond_the_machines_memory_is_refused_with_the_estimate() {
        let s = Scenario::from_toml(PAPER, "t").unwrap();
        let gib = 1024.0 * 1024.0 * 1024.0;
        s.check_memory(4000, 4, 8.0 * gib).unwrap();
        let e = s
            .check_memory(4000, 1_000_000_000_000, 8.0 * gib)
            .unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains("montecarlo.substeps") && e.contains("1.25e15"),
            "{e}"
        );
        let e = s
            .check_memory(500_000_000, 4, 8.0 * gib)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("montecarlo.particles") && e.contains("5e10"),
            "{e}"
        );
        let mut big = s.clone();
        big.steering.nodes = 100_000;
        let e = big
            .check_memory(4000, 4, 8.0 * gib)
            .unwrap_err()
            .to_string();
        assert!(e.contains("steering.nodes") && e.contains("1e10"), "{e}");
        assert!(e.contains("8.59e9 bytes (8.0 GiB) available"), "{e}");
    }

    /// Only a regular file of bounded size is read: a device that never ends, a FIFO
    /// that would block, a file past the limit are refused by name; a huge line is
    /// never echoed whole.
    #[test]
    fn only_a_bounded_regular_file_is_read() {
        for dev in ["/dev/zero", "/dev/null"] {
            let e = Scenario::from_file(std::path::Path::new(dev))
                .unwrap_err()
                .to_string();
            assert!(e.contains(dev) && e.contains("not a regular file"), "{e}");
        }
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap();
        assert!(made.success());
        let e = Scenario::from_file(&fifo).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let big = dir.path().join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_SCENARIO_BYTES as usize + 1]).unwrap();
        let e = Scenario::from_file(&big).unwrap_err().to_string();
        assert!(e.contains("larger than"), "{e}");
        // A 200 KB value on one line: the error names the place, cut short.
        let long = PAPER.replace(
            "nodes = 150",
            &format!("nodes = \"{}\"", "9".repeat(200_000)),
        );
        let e = Scenario::from_toml(&long, "t").unwrap_err().to_string();
        assert!(e.contains("t:") && e.len() < 1000, "{} bytes", e.len());
        assert_eq!(num(1e100), "1e100");
        assert_eq!(num(600.0), "600");
        assert_eq!(num(5e-6), "5e-6");
    }

    #[test]
    fn robust_section_is_optional_and_validated() {
        let plain = Scenario::from_toml(PAPER, "p").unwrap();
        assert_eq!(plain.robust, None);
        // Absent, it leaves the canonical form (and so the digest) as it was.
        assert!(!serde_json::to_string(&plain).unwrap().contains("robust"));
        let with = |body: &str| format!("{PAPER}\n[robust]\n{body}\n");
        let s = Scenario::from_toml(&with("gamma = 2.0"), "r").unwrap();
        let rb = s.robust.clone().unwrap();
        assert!(rb.enabled);
        assert_eq!(rb.constraint, RobustConstraint::Halfspace);
        assert_eq!(rb.nodes, RobustNodes::Named(NodeSet::Window));
        assert_eq!(rb.delta(&s.risk), 0.01);
        assert_ne!(s.digest(), plain.digest());
        let s = Scenario::from_toml(
            &with("gamma = 10.0\ntolerance = 1e-3\nconstraint = \"ball\"\nnodes = [100, 148]"),
            "r",
        )
        .unwrap();
        let rb = s.robust.unwrap();
        assert_eq!(rb.constraint, RobustConstraint::Ball);
        assert_eq!(rb.nodes, RobustNodes::Range([100, 148]));
        assert_eq!(rb.delta(&s.risk), 1e-3);
        let s = Scenario::from_toml(&with("gamma = 2.0\nnodes = \"all\""), "r").unwrap();
        assert_eq!(s.robust.unwrap().nodes, RobustNodes::Named(NodeSet::All));
        for (body, field) in [
            ("gamma = 3.0", "robust.gamma"),
            ("gamma = 2.0\ntolerance = 0.5", "robust.tolerance"),
            ("gamma = 2.0\nnodes = [10, 149]", "robust.nodes"),
            ("gamma = 2.0\nnodes = [0, 10]", "robust.nodes"),
            ("gamma = 2.0\nnodes = [20, 10]", "robust.nodes"),
            ("gamma = 2.0\nmax_iterations = 0", "robust.max_iterations"),
            ("gamma = 2.0\nwindow_sigma = -1.0", "robust.window_sigma"),
            ("gamma = 2.0\nconstraint = \"sphere\"", "constraint"),
            ("gamma = 2.0\nnodes = \"some\"", "nodes"),
            ("gamma = 2.0\ndelta = 0.1", "delta"),
        ] {
            let err = Scenario::from_toml(&with(body), "r")
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{body}: `{err}` does not name {field}");
        }
    }

    #[test]
    fn digest_ignores_formatting() {
        let a = Scenario::from_toml(PAPER, "a").unwrap();
        let b = Scenario::from_toml(&PAPER.replace(" = ", "="), "b").unwrap();
        assert_eq!(a.digest(), b.digest());
    }
}
