//! The contract's layouts and constants as the Rust crate `klguard-ipc` has them, in
//! the JSON form every mirror of the contract in another language prints (the Python
//! ctypes module, the C header): per payload its iceoryx2 type name, size, alignment
//! and every field's name, offset, size and type (Rust notation, `[f64; 36]`), a byte
//! image of a message filled field by field; the QoS, event ids, limits, flag bits,
//! control codes and names. [`check_layouts`] and [`check_constants`] compare a
//! mirror's view with them.

use std::mem::{align_of, offset_of, size_of, size_of_val};

use iceoryx2::prelude::ZeroCopySend;
use klguard_ipc::claim::claim_leaf;
use klguard_ipc::messages::{
    self, flag_bits, CloudHeader, CloudPoint, Control, EndOfStream, NodeStats, PlanHeader,
    PlanNode, ShardSums, SnapshotHeader, SnapshotPoint, Verdict,
};
use klguard_ipc::runid::{RUN_ID_BYTES, RUN_ID_MAX};
use klguard_ipc::services::{leaf, node_name, qos, service_name};
use klguard_ipc::{validate, Event, Role, RunId};
use serde_json::{json, Value};

/// A value that both sides can fill deterministically from (field index, element
/// index), so that equal byte images mean equal field placement.
trait Fill {
    fn fill(&mut self, field: usize, element: &mut usize);
}

impl Fill for u8 {
    fn fill(&mut self, field: usize, element: &mut usize) {
        *self = ((field * 7 + *element) % 251) as u8;
        *element += 1;
    }
}

impl Fill for u64 {
    fn fill(&mut self, field: usize, element: &mut usize) {
        *self = (field as u64) << 40 | (*element as u64) << 8 | 0xA5;
        *element += 1;
    }
}

impl Fill for f64 {
    fn fill(&mut self, field: usize, element: &mut usize) {
        *self = field as f64 + *element as f64 / 64.0 + 0.5;
        *element += 1;
    }
}

impl<T: Fill, const N: usize> Fill for [T; N] {
    fn fill(&mut self, field: usize, element: &mut usize) {
        for x in self.iter_mut() {
            x.fill(field, element);
        }
    }
}

fn type_of<T>(_: &T) -> &'static str {
    std::any::type_name::<T>()
}

fn bytes_of<T>(v: &T) -> String {
    // SAFETY: the payloads are repr(C) without padding (checked below: the field
    // sizes add up to the struct size), so every byte is initialized.
    let b = unsafe { std::slice::from_raw_parts(v as *const T as *const u8, size_of::<T>()) };
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The Rust view of one payload: type name, size, alignment, fields, filled image.
macro_rules! layout {
    ($t:ty; $($f:ident),+ $(,)?) => {{
        // SAFETY: every payload field is an integer, a float or an array of them, for
        // which all-zero bytes are a valid value.
        let mut z: $t = unsafe { core::mem::zeroed() };
        let mut fields = Vec::new();
        let mut index = 0usize;
        $(
            z.$f.fill(index, &mut 0);
            fields.push(json!({
                "name": stringify!($f),
                "offset": offset_of!($t, $f),
                "size": size_of_val(&z.$f),
                "type": type_of(&z.$f),
            }));
            index += 1;
        )+
        let _ = index;
        // SAFETY: type_name only returns the static name given in #[type_name].
        let name = unsafe { <$t as ZeroCopySend>::type_name() };
        let total: usize = fields.iter().map(|f| f["size"].as_u64().unwrap() as usize).sum();
        assert_eq!(
            total,
            size_of::<$t>(),
            "{}: the fields listed in this test do not cover the struct (a field was added?)",
            stringify!($t)
        );
        (
            stringify!($t),
            json!({
                "type_name": name,
                "size": size_of::<$t>(),
                "align": align_of::<$t>(),
                "fields": fields,
            }),
            bytes_of(&z),
        )
    }};
}

pub fn rust_layouts() -> Vec<(&'static str, Value, String)> {
    vec![
        layout!(PlanHeader; run_id, run_token, plan_version, scenario_digest, node_count, gamma_count, gammas, mu,
            sigma_n, lu_km, tu_s, vu_km_s, keep_out_lu, tolerance, r0, particles, seed,
            substeps, orbit_x0, orbit_vy0, orbit_period_tu, orbit_closure_error_uncorrected,
            orbit_closure_error, orbit_jacobi, sdp_status, sdp_iterations, sdp_objective,
            sdp_relaxation_gap, sdp_recursion_consistency, sdp_solve_seconds, plan_seconds,
            snapshot_count, snapshot_nodes, snapshot_cap),
        layout!(PlanNode; run_id, run_token, plan_version, k, t, mean, cov, gain, chaser),
        layout!(NodeStats; run_id, run_token, plan_version, producer_id, k, particles, count,
            violations_ball, violations_halfspace, mean, cov),
        layout!(EndOfStream; run_id, run_token, producer_id, nodes_sent, status,
            elapsed_seconds, nodes_undelivered, first_undelivered, last_undelivered),
        layout!(SnapshotHeader; run_id, run_token, plan_version, producer_id, k, count),
        layout!(SnapshotPoint; r),
        layout!(Verdict; run_id, run_token, plan_version, k, t, gamma_count, flags, kld_bound,
            kld_bound_fine, kld_surrogate, kld_floor, kld_threshold, kld_nongaussian,
            kld_nongaussian_se, kld_truth_estimate, kld_truth_estimate_se,
            risk_nominal_halfspace, risk_nominal_ball, risk_surrogate_ball, risk_empirical,
            risk_empirical_ci, risk_bound_ball, lambda_star_ball, risk_bound_halfspace,
            lambda_star_halfspace),
        layout!(Control; run_id, run_token, sender, kind, status, complete, nodes_expected,
            nodes_received),
    ]
}

/// The layouts of the sharded run's messages (`klguard-truth --shard`), which the C
/// header mirrors too (an outside simulator, the Python one among them, needs none).
pub fn shard_layouts() -> Vec<(&'static str, Value, String)> {
    vec![
        layout!(ShardSums; run_id, run_token, plan_version, producer_id, k, shard,
        shard_count, first, end, particles, count, diverged, violations_ball,
        violations_halfspace, frac_bits, center, scale, sum, sum_outer),
    ]
}

/// The particle-cloud payloads (the `cloud` service, ipc/README.md section 12).
pub fn rust_cloud_layouts() -> Vec<(&'static str, Value, String)> {
    vec![
        layout!(CloudHeader; run_id, run_token, plan_version, producer_id, k, count, twin),
        layout!(CloudPoint; x),
    ]
}

/// A mirror's `types` (and, when it has them, its byte `images`) against the Rust
/// layouts; `who` names the mirror in failures.
pub fn check_layouts(view: &Value, who: &str) {
    check_layouts_of(view, who, &rust_layouts());
}

/// [`check_layouts`] against the given Rust layouts.
pub fn check_layouts_of(view: &Value, who: &str, layouts: &[(&'static str, Value, String)]) {
    let py = view;
    assert_eq!(
        py["types"].as_object().unwrap().len(),
        layouts.len(),
        "{who} mirrors {:?}",
        py["types"].as_object().unwrap().keys().collect::<Vec<_>>()
    );
    for (name, rust, image) in layouts {
        let p = &py["types"][name];
        assert!(p.is_object(), "{who} has no mirror of {name}");
        for key in ["type_name", "size", "align"] {
            assert_eq!(p[key], rust[key], "{name}: {key} differs ({who} vs Rust)");
        }
        let (pf, rf) = (
            p["fields"].as_array().unwrap(),
            rust["fields"].as_array().unwrap(),
        );
        for (i, r) in rf.iter().enumerate() {
            assert_eq!(
                pf.get(i),
                Some(r),
                "{name}: field {i} differs ({who} vs Rust)"
            );
        }
        assert_eq!(
            pf.len(),
            rf.len(),
            "{name}: {who} has extra fields {:?}",
            &pf[rf.len()..]
        );
        if !py["images"].is_null() {
            assert_eq!(
                py["images"][name].as_str(),
                Some(image.as_str()),
                "{name}: the byte image of a message filled field by field differs ({who})"
            );
        }
    }
}

/// A mirror's constants (QoS, event ids, limits, flag bits, control codes, service,
/// claim and node names) against the Rust crate's.
pub fn check_constants(view: &Value, who: &str) {
    let py = view;
    let q = &py["qos"];
    let rust_qos = json!({
        "PLAN_HISTORY": qos::PLAN_HISTORY,
        "PLAN_BUFFER": qos::PLAN_BUFFER,
        "STREAM_DEPTH": qos::STREAM_DEPTH,
        "END_DEPTH": qos::END_DEPTH,
        "SNAPSHOT_DEPTH": qos::SNAPSHOT_DEPTH,
        "MAX_PUBLISHERS": qos::MAX_PUBLISHERS,
        "MAX_SUBSCRIBERS": qos::MAX_SUBSCRIBERS,
        "MAX_NODES": qos::MAX_NODES,
        "RUN_WIDE_SUBSCRIBERS": qos::RUN_WIDE_SUBSCRIBERS,
        "RUN_WIDE_NODES": qos::RUN_WIDE_NODES,
        "MAX_NOTIFIERS": qos::MAX_NOTIFIERS,
        "MAX_LISTENERS": qos::MAX_LISTENERS,
        "CONTROL_DEPTH": qos::CONTROL_DEPTH,
        "BACKPRESSURE_TIMEOUT_S": qos::BACKPRESSURE_TIMEOUT.as_secs_f64(),
        "LIVENESS_PERIOD_S": qos::LIVENESS_PERIOD.as_secs_f64(),
        "REANNOUNCE_S": qos::REANNOUNCE.as_secs_f64(),
    });
    assert_eq!(*q, rust_qos, "QoS differs ({who} vs Rust)");
    let mut rust_events: serde_json::Map<String, Value> = Event::ALL
        .iter()
        .map(|e| (e.name().to_string(), json!(*e as usize)))
        .collect();
    rust_events.insert("MAX".into(), json!(Event::MAX));
    let rust_events = Value::Object(rust_events);
    assert_eq!(
        py["events"], rust_events,
        "event ids differ ({who} vs Rust)"
    );
    assert_eq!(py["run_id_bytes"], json!(RUN_ID_BYTES));
    assert_eq!(py["run_id_max"], json!(RUN_ID_MAX));
    assert_eq!(py["max_gammas"], json!(messages::MAX_GAMMAS));
    assert_eq!(py["max_snapshots"], json!(messages::MAX_SNAPSHOTS));
    assert_eq!(py["status_bytes"], json!(messages::STATUS_BYTES));
    assert_eq!(py["min_count"], json!(validate::MIN_COUNT));
    assert_eq!(
        py["eos"],
        json!({"complete": messages::EOS_COMPLETE, "aborted": messages::EOS_ABORTED})
    );
    let flags: serde_json::Map<String, Value> = flag_bits::ALL
        .iter()
        .map(|(bit, name)| (name.to_string(), json!(bit)))
        .collect();
    assert_eq!(
        py["flag_bits"],
        Value::Object(flags),
        "flag bits differ ({who})"
    );
    assert_eq!(
        py["control"],
        json!({
            "RUN_OVER": messages::control_kind::RUN_OVER,
            "roles": {
                "guidance": Role::Guidance.code(),
                "truth": Role::Truth.code(),
                "monitor": Role::Monitor.code(),
                "launcher": Role::Launcher.code(),
            },
        }),
        "control kinds or role codes differ ({who})"
    );
    let run = RunId::new("RUN").unwrap();
    for l in [
        leaf::PLAN,
        leaf::STATS,
        leaf::END,
        leaf::VERDICT,
        leaf::SNAPSHOT,
        leaf::CONTROL,
        leaf::EVENTS,
    ] {
        assert_eq!(
            py["service_names"][l].as_str(),
            Some(service_name(&run, l).as_str()),
            "service name of `{l}`"
        );
    }
    for r in [Role::Guidance, Role::Truth, Role::Monitor, Role::Launcher] {
        assert_eq!(
            py["node_names"][r.as_str()].as_str(),
            Some(node_name(&run, r).as_str()),
            "node name of {r:?}"
        );
        assert_eq!(
            py["claim_names"][r.as_str()].as_str(),
            Some(service_name(&run, &claim_leaf(r)).as_str()),
            "claim service of {r:?}"
        );
    }
}
