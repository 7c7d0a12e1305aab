//! The plan: what guidance publishes — per node the time, reference mean, planned
//! covariance P_k and feedback gain K_k = U_k P_k^-1 (the paper's (36), (45)), and the
//! chaser's state — with the summaries of the orbit correction and of the SDP solve.
//! All in normalized units (LU, TU, VU; [`Plan::units`] converts).

use serde::{Deserialize, Serialize};

use crate::dynamics::orbit::OrbitSummary;
use crate::linalg::{flatvec, rowmajor, Mat36, Mat6, Vec3, Vec6};
use crate::units::Units;

/// One reference node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanNode {
    /// Node index, 0..N-1.
    pub k: usize,
    /// Time, TU.
    #[serde(rename = "t_tu")]
    pub t: f64,
    /// Reference mean (on the corrected orbit).
    #[serde(with = "flatvec")]
    pub mean: Vec6,
    /// Planned covariance P_k (row-major in JSON).
    #[serde(with = "rowmajor")]
    pub cov: Mat6,
    /// Feedback gain K_k = U_k P_k^-1: control u = K_k (x - mean) (row-major 3x6).
    #[serde(with = "rowmajor")]
    pub gain: Mat36,
}

/// How a plan's covariances and gains were made. Only solved SDPs become plans that
/// guidance publishes; the other values mark plans made for diagnostics and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PlanStatus {
    /// The SDP solved to clarabel's tolerances (its status `Solved`).
    Solved,
    /// Zero gains and the free covariance evolution, no SDP.
    #[serde(rename = "open-loop (zero gains, no SDP)")]
    OpenLoop,
    /// Made up by a test or a benchmark.
    #[serde(rename = "synthetic")]
    Synthetic,
}

impl PlanStatus {
    /// The name written in plan.json, report.json and the plan header.
    pub fn as_str(self) -> &'static str {
        match self {
            PlanStatus::Solved => "Solved",
            PlanStatus::OpenLoop => "open-loop (zero gains, no SDP)",
            PlanStatus::Synthetic => "synthetic",
        }
    }

    /// The status named `name` (the inverse of [`PlanStatus::as_str`]).
    pub fn from_name(name: &str) -> Option<Self> {
        [
            PlanStatus::Solved,
            PlanStatus::OpenLoop,
            PlanStatus::Synthetic,
        ]
        .into_iter()
        .find(|s| s.as_str() == name)
    }
}

impl std::fmt::Display for PlanStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The SDP solve ([`crate::steering::sdp`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SdpSummary {
    /// How the plan was made (`Solved` for every plan guidance publishes).
    pub status: PlanStatus,
    pub iterations: u32,
    /// Expected control energy, normalized units.
    pub objective: f64,
    /// max_k ||Y_k - U_k P_k^-1 U_k^T|| / ||Y_k||.
    pub relaxation_gap: f64,
    /// max_k ||P_k(recursion) - P_k(SDP)|| / ||P_k(SDP)||.
    pub recursion_consistency: f64,
    pub solve_seconds: f64,
    /// How far the planned covariances are from a solve at a tighter tolerance
    /// (absent when not measured: not written, so plans and reports without it keep
    /// their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_sensitivity: Option<PSensitivity>,
    /// Why a plan that guidance publishes has no `p_sensitivity`: the scenario turned
    /// the comparison solve off (`steering.p_sensitivity = false`), or that solve
    /// failed (its error). Absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_sensitivity_skipped: Option<String>,
}

/// The determinacy of the planned covariances: the optimum is flat in P_k (many
/// covariance sequences cost nearly the same energy), so P_k is known only to the
/// accuracy the interior-point solve reaches. Measured by a second solve of the same
/// problem at a tighter tolerance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PSensitivity {
    /// Gap and feasibility tolerance of the plan's solve.
    pub tolerance: f64,
    /// The tolerance of the comparison solve (tighter).
    pub compared_tolerance: f64,
    /// max_k ||P_k(compared) - P_k||_F / ||P_k||_F, position and velocity in units of
    /// P0*'s sigmas.
    pub max_rel_change: f64,
    /// The node where `max_rel_change` is reached.
    pub node: usize,
    /// max_k of the largest |eigenvalue| of P_k^-1/2 (P_k(compared) - P_k) P_k^-1/2:
    /// the change in units of the plan's own spread in every direction (KL between the
    /// two planned Gaussians is about n/4 times its square at most).
    pub max_whitened_change: f64,
    /// |J(compared) - J| / J for the control energy J.
    pub objective_rel_change: f64,
}

/// A complete plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub units: Units,
    /// CR3BP mass parameter.
    pub mu: f64,
    /// Diffusion intensity, normalized units (velocity random walk).
    pub sigma_n: f64,
    pub orbit: OrbitSummary,
    pub sdp: SdpSummary,
    pub nodes: Vec<PlanNode>,
    /// The chaser's state at each node time, rotating frame, position in LU and
    /// velocity in VU (multiply by `units.lu_km` / `units.vu_km_s` for km, km/s): one
    /// per node for a plan of a scenario, empty for a plan made without a chaser.
    /// The keep-out sphere of radius `Scenario::keep_out_lu` is centred on its
    /// position; [`Plan::chaser_positions`] gives those positions.
    #[serde(default)]
    pub chaser: Vec<Vec6>,
}

impl Plan {
    /// The chaser's position at each node, LU (rotating frame): what
    /// [`crate::verdict::Monitor::new`] and [`crate::montecarlo::run`] take.
    pub fn chaser_positions(&self) -> Vec<Vec3> {
        self.chaser
            .iter()
            .map(|c| c.fixed_rows::<3>(0).into_owned())
            .collect()
    }

    /// plan.json: the plan as pretty-printed JSON (matrices row-major), with the
    /// klguard that wrote it first under the key `klguard`
    /// ([`crate::version::BuildInfo`]); reading it back as a [`Plan`] ignores that key.
    pub fn to_json(&self) -> crate::error::Result<Vec<u8>> {
        #[derive(Serialize)]
        struct PlanFile<'a> {
            klguard: crate::version::BuildInfo,
            #[serde(flatten)]
            plan: &'a Plan,
        }
        let file = PlanFile {
            klguard: crate::version::BuildInfo::current(),
            plan: self,
        };
        serde_json::to_vec_pretty(&file)
            .map_err(|e| crate::error::Error::input("plan (JSON)", e.to_string()))
    }

    /// Compact binary form (bincode, standard configuration) for the other processes.
    /// Every optional field is written, present or not (bincode does not describe
    /// itself: a skipped field would shift everything after it).
    pub fn to_bincode(&self) -> Vec<u8> {
        let sdp = &self.sdp;
        let bin = BinPlan {
            units: self.units,
            mu: self.mu,
            sigma_n: self.sigma_n,
            orbit: self.orbit.clone(),
            sdp: BinSdp {
                status: sdp.status,
                iterations: sdp.iterations,
                objective: sdp.objective,
                relaxation_gap: sdp.relaxation_gap,
                recursion_consistency: sdp.recursion_consistency,
                solve_seconds: sdp.solve_seconds,
                p_sensitivity: sdp.p_sensitivity.clone(),
                p_sensitivity_skipped: sdp.p_sensitivity_skipped.clone(),
            },
            nodes: self.nodes.clone(),
            chaser: self.chaser.clone(),
        };
        bincode::serde::encode_to_vec(&bin, bincode::config::standard())
            .expect("a plan of finite numbers always encodes")
    }

    /// Decode the binary form.
    pub fn from_bincode(bytes: &[u8]) -> crate::error::Result<Self> {
        let (b, _): (BinPlan, usize) =
            bincode::serde::decode_from_slice(bytes, bincode::config::standard())
                .map_err(|e| crate::error::Error::input("plan (bincode)", e.to_string()))?;
        Ok(Plan {
            units: b.units,
            mu: b.mu,
            sigma_n: b.sigma_n,
            orbit: b.orbit,
            sdp: SdpSummary {
                status: b.sdp.status,
                iterations: b.sdp.iterations,
                objective: b.sdp.objective,
                relaxation_gap: b.sdp.relaxation_gap,
                recursion_consistency: b.sdp.recursion_consistency,
                solve_seconds: b.sdp.solve_seconds,
                p_sensitivity: b.sdp.p_sensitivity,
                p_sensitivity_skipped: b.sdp.p_sensitivity_skipped,
            },
            nodes: b.nodes,
            chaser: b.chaser,
        })
    }
}

/// [`Plan`] as bincode writes it: the same fields, none skipped.
#[derive(Serialize, Deserialize)]
struct BinPlan {
    units: Units,
    mu: f64,
    sigma_n: f64,
    orbit: OrbitSummary,
    sdp: BinSdp,
    nodes: Vec<PlanNode>,
    chaser: Vec<Vec6>,
}

/// [`SdpSummary`] as bincode writes it.
#[derive(Serialize, Deserialize)]
struct BinSdp {
    status: PlanStatus,
    iterations: u32,
    objective: f64,
    relaxation_gap: f64,
    recursion_consistency: f64,
    solve_seconds: f64,
    p_sensitivity: Option<PSensitivity>,
    p_sensitivity_skipped: Option<String>,
}
