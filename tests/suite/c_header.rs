//! The C header of the IPC contract (`ipc/include/klguard.h`) agrees with the Rust
//! crate `klguard-ipc`, as C11 and as C++17: the Python layout test's twin.
//!
//! A program generated from the Rust layouts includes the header and prints, for every
//! payload struct, its size and alignment and each Rust field's offset, size and type
//! (the element type found by `_Generic` in C and by overloading in C++, the element
//! count from the sizes), and the iceoryx2 type name (the macro in C, the struct's
//! `IOX2_TYPE_NAME` member in C++, which is what iceoryx2's C++ binding reads); then
//! every constant of the header. It is compiled with the system compilers (`cc`, `c++`,
//! warnings as errors), run, and its JSON compared with the Rust crate by the same
//! checks as the Python mirror's (`layouts`). A field the header lacks does not compile;
//! one it has in excess changes a size.

use std::process::Command;

use iceoryx2::prelude::ZeroCopySend;
use klguard_ipc::launch::truth_cmd;
use klguard_ipc::messages::{self, type_names};
use klguard_ipc::services::{leaf, service_name};
use klguard_ipc::{validate, ExitStatus, RunId};
use serde_json::{json, Value};

use crate::layouts::{check_constants, check_layouts_of, rust_layouts, shard_layouts};

/// Everything but the per-struct part: type helpers, and the constants as JSON in the
/// keys of the Python mirror's `layout()`.
const PRELUDE: &str = r#"
#include "klguard.h"
#include <stdio.h>
#ifdef __cplusplus
static const char* kl_ty(const uint8_t*) { return "u8"; }
static const char* kl_ty(const uint64_t*) { return "u64"; }
static const char* kl_ty(const double*) { return "f64"; }
#define KL_TY(x) kl_ty(&(x))
#define KL_ALIGN(T) alignof(T)
#define KL_TYPE_NAME(T, macro) T::IOX2_TYPE_NAME
#else
#define KL_TY(x) _Generic((x), uint8_t: "u8", uint64_t: "u64", double: "f64")
#define KL_ALIGN(T) _Alignof(T)
#define KL_TYPE_NAME(T, macro) macro
#endif

static void name(const char* key, const char* fmt, const char* a, const char* b, int last) {
    char buf[256];
    snprintf(buf, sizeof buf, fmt, a, b);
    printf("\"%s\": \"%s\"%s", key, buf, last ? "" : ", ");
}

static void constants(void) {
    printf("\"qos\": {\"PLAN_HISTORY\": %d, \"PLAN_BUFFER\": %d, \"STREAM_DEPTH\": %d, "
           "\"END_DEPTH\": %d, \"SNAPSHOT_DEPTH\": %d, \"CONTROL_DEPTH\": %d, "
           "\"MAX_PUBLISHERS\": %d, \"MAX_SUBSCRIBERS\": %d, \"MAX_NODES\": %d, "
           "\"RUN_WIDE_SUBSCRIBERS\": %d, \"RUN_WIDE_NODES\": %d, "
           "\"MAX_NOTIFIERS\": %d, \"MAX_LISTENERS\": %d, \"BACKPRESSURE_TIMEOUT_S\": %.3f, "
           "\"LIVENESS_PERIOD_S\": %.3f, \"REANNOUNCE_S\": %.3f}, ",
           KLGUARD_QOS_PLAN_HISTORY, KLGUARD_QOS_PLAN_BUFFER, KLGUARD_QOS_STREAM_DEPTH,
           KLGUARD_QOS_END_DEPTH, KLGUARD_QOS_SNAPSHOT_DEPTH, KLGUARD_QOS_CONTROL_DEPTH,
           KLGUARD_QOS_MAX_PUBLISHERS, KLGUARD_QOS_MAX_SUBSCRIBERS, KLGUARD_QOS_MAX_NODES,
           KLGUARD_QOS_RUN_WIDE_SUBSCRIBERS, KLGUARD_QOS_RUN_WIDE_NODES,
           KLGUARD_QOS_MAX_NOTIFIERS, KLGUARD_QOS_MAX_LISTENERS,
           KLGUARD_QOS_BACKPRESSURE_TIMEOUT_MS / 1000.0, KLGUARD_QOS_LIVENESS_PERIOD_MS / 1000.0,
           KLGUARD_QOS_REANNOUNCE_MS / 1000.0);
    printf("\"events\": {\"PLAN_PUBLISHED\": %d, \"PLAN_REQUEST\": %d, \"STATS_SUBSCRIBED\": %d, "
           "\"STATS\": %d, \"END_OF_STREAM\": %d, \"VERDICT\": %d, \"RUN_OVER\": %d, "
           "\"PEER_DIED\": %d, \"GUIDANCE_FAILED\": %d, \"TRUTH_FAILED\": %d, "
           "\"MONITOR_FAILED\": %d, \"MAX\": %d}, ",
           KLGUARD_EVENT_PLAN_PUBLISHED, KLGUARD_EVENT_PLAN_REQUEST, KLGUARD_EVENT_STATS_SUBSCRIBED,
           KLGUARD_EVENT_STATS, KLGUARD_EVENT_END_OF_STREAM, KLGUARD_EVENT_VERDICT,
           KLGUARD_EVENT_RUN_OVER, KLGUARD_EVENT_PEER_DIED, KLGUARD_EVENT_GUIDANCE_FAILED,
           KLGUARD_EVENT_TRUTH_FAILED, KLGUARD_EVENT_MONITOR_FAILED, KLGUARD_EVENT_ID_MAX);
    printf("\"run_id_bytes\": %d, \"run_id_max\": %d, \"max_gammas\": %d, \"max_snapshots\": %d, "
           "\"status_bytes\": %d, \"min_count\": %d, ",
           KLGUARD_RUN_ID_BYTES, KLGUARD_RUN_ID_MAX, KLGUARD_MAX_GAMMAS, KLGUARD_MAX_SNAPSHOTS,
           KLGUARD_STATUS_BYTES, KLGUARD_MIN_COUNT);
    printf("\"eos\": {\"complete\": %d, \"aborted\": %d}, ", KLGUARD_EOS_COMPLETE,
           KLGUARD_EOS_ABORTED);
    printf("\"flag_bits\": {\"surrogate_exceeds_bound\": %llu, "
           "\"robust_bound_exceeds_tolerance\": %llu, \"nominal_exceeds_tolerance\": %llu, "
           "\"surrogate_risk_exceeds_nominal\": %llu, \"empirical_risk_exceeds_nominal\": %llu, "
           "\"empirical_exceeds_tolerance\": %llu, \"truth_estimate_exceeds_bound\": %llu, "
           "\"bound_nearly_tight\": %llu}, ",
           (unsigned long long) KLGUARD_FLAG_SURROGATE_EXCEEDS_BOUND,
           (unsigned long long) KLGUARD_FLAG_ROBUST_BOUND_EXCEEDS_TOLERANCE,
           (unsigned long long) KLGUARD_FLAG_NOMINAL_EXCEEDS_TOLERANCE,
           (unsigned long long) KLGUARD_FLAG_SURROGATE_RISK_EXCEEDS_NOMINAL,
           (unsigned long long) KLGUARD_FLAG_EMPIRICAL_RISK_EXCEEDS_NOMINAL,
           (unsigned long long) KLGUARD_FLAG_EMPIRICAL_EXCEEDS_TOLERANCE,
           (unsigned long long) KLGUARD_FLAG_TRUTH_ESTIMATE_EXCEEDS_BOUND,
           (unsigned long long) KLGUARD_FLAG_BOUND_NEARLY_TIGHT);
    printf("\"control\": {\"RUN_OVER\": %d, \"roles\": {\"guidance\": %d, \"truth\": %d, "
           "\"monitor\": %d, \"launcher\": %d}}, ",
           KLGUARD_CONTROL_RUN_OVER, KLGUARD_ROLE_CODE_GUIDANCE, KLGUARD_ROLE_CODE_TRUTH,
           KLGUARD_ROLE_CODE_MONITOR, KLGUARD_ROLE_CODE_LAUNCHER);
    printf("\"service_names\": {");
    name(KLGUARD_LEAF_PLAN, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_PLAN, 0);
    name(KLGUARD_LEAF_STATS, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_STATS, 0);
    name(KLGUARD_LEAF_END, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_END, 0);
    name(KLGUARD_LEAF_VERDICT, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_VERDICT, 0);
    name(KLGUARD_LEAF_SNAPSHOT, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_SNAPSHOT, 0);
    name(KLGUARD_LEAF_CONTROL, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_CONTROL, 0);
    name(KLGUARD_LEAF_EVENTS, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_EVENTS, 1);
    printf("}, \"claim_names\": {");
    name(KLGUARD_ROLE_GUIDANCE, KLGUARD_CLAIM_FMT, "RUN", KLGUARD_ROLE_GUIDANCE, 0);
    name(KLGUARD_ROLE_TRUTH, KLGUARD_CLAIM_FMT, "RUN", KLGUARD_ROLE_TRUTH, 0);
    name(KLGUARD_ROLE_MONITOR, KLGUARD_CLAIM_FMT, "RUN", KLGUARD_ROLE_MONITOR, 0);
    name(KLGUARD_ROLE_LAUNCHER, KLGUARD_CLAIM_FMT, "RUN", KLGUARD_ROLE_LAUNCHER, 1);
    printf("}, \"node_names\": {");
    name(KLGUARD_ROLE_GUIDANCE, KLGUARD_NODE_FMT, "RUN", KLGUARD_ROLE_GUIDANCE, 0);
    name(KLGUARD_ROLE_TRUTH, KLGUARD_NODE_FMT, "RUN", KLGUARD_ROLE_TRUTH, 0);
    name(KLGUARD_ROLE_MONITOR, KLGUARD_NODE_FMT, "RUN", KLGUARD_ROLE_MONITOR, 0);
    name(KLGUARD_ROLE_LAUNCHER, KLGUARD_NODE_FMT, "RUN", KLGUARD_ROLE_LAUNCHER, 1);
    printf("}, \"shards\": {\"frac_bits\": %d, \"outer\": %d, \"max_shards\": %d, ",
           KLGUARD_SUMS_FRAC_BITS, KLGUARD_SUMS_OUTER, KLGUARD_MAX_SHARDS);
    name(KLGUARD_LEAF_SHARD_SUMS, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_SHARD_SUMS, 0);
    name(KLGUARD_LEAF_SHARD_END, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_SHARD_END, 0);
    name(KLGUARD_LEAF_SHARD_SNAPSHOT, KLGUARD_SERVICE_FMT, "RUN", KLGUARD_LEAF_SHARD_SNAPSHOT, 1);
    printf("}, \"c_only\": {\"contract_version\": %d, \"max_nodes\": %d, "
           "\"max_replans\": %d, \"no_user_header\": \"%s\", \"exit\": [%d, %d, %d, %d, %d, %d, %d, %d, %d, %d], "
           "\"env\": [\"%s\", \"%s\", \"%s\", \"%s\"]}",
           KLGUARD_CONTRACT_VERSION, KLGUARD_MAX_NODES, KLGUARD_MAX_REPLANS,
           KLGUARD_NO_USER_HEADER_TYPE_NAME,
           KLGUARD_EXIT_OK, KLGUARD_EXIT_FAILURE, KLGUARD_EXIT_USAGE, KLGUARD_EXIT_PEER_DIED,
           KLGUARD_EXIT_TIMEOUT, KLGUARD_EXIT_INCOMPLETE, KLGUARD_EXIT_IN_USE,
           KLGUARD_EXIT_HUNG_UP, KLGUARD_EXIT_INTERRUPTED, KLGUARD_EXIT_TERMINATED,
           KLGUARD_ENV_RUN_ID, KLGUARD_ENV_RUN_TOKEN, KLGUARD_ENV_SCENARIO, KLGUARD_ENV_OUT);
}
"#;

/// The macro of the header that holds a payload's type name (`PlanHeader` ->
/// `KLGUARD_PLAN_HEADER_TYPE_NAME`).
fn type_name_macro(rust: &str) -> String {
    let mut snake = String::new();
    for (i, c) in rust.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            snake.push('_');
        }
        snake.push(c.to_ascii_uppercase());
    }
    format!("KLGUARD_{snake}_TYPE_NAME")
}

/// Every payload the header declares: the contract's and the shards' `ShardSums`.
fn header_layouts() -> Vec<(&'static str, Value, String)> {
    let mut all = rust_layouts();
    all.extend(shard_layouts());
    all
}

/// The program: PRELUDE, then `main` printing every struct of the Rust layouts.
fn program() -> String {
    let mut out = String::from(PRELUDE);
    out.push_str("int main(void) {\n    printf(\"{\\\"types\\\": {\");\n");
    let layouts = header_layouts();
    for (i, (name, rust, _)) in layouts.iter().enumerate() {
        let c = format!("Klguard{name}");
        out.push_str(&format!(
            "    {{\n        static {c} v;\n        printf(\"\\\"{name}\\\": {{\\\"type_name\\\": \
             \\\"%s\\\", \\\"size\\\": %zu, \\\"align\\\": %zu, \\\"fields\\\": [\", \
             KL_TYPE_NAME({c}, {}), sizeof v, (size_t) KL_ALIGN({c}));\n",
            type_name_macro(name)
        ));
        let fields = rust["fields"].as_array().unwrap();
        for (j, f) in fields.iter().enumerate() {
            let field = f["name"].as_str().unwrap();
            let array = f["type"].as_str().unwrap().starts_with('[');
            let comma = if j + 1 < fields.len() { ", " } else { "" };
            let (ty_fmt, ty_args) = if array {
                (
                    "[%s; %zu]",
                    format!("KL_TY(v.{field}[0]), sizeof v.{field} / sizeof v.{field}[0]"),
                )
            } else {
                ("%s", format!("KL_TY(v.{field})"))
            };
            out.push_str(&format!(
                "        printf(\"{{\\\"name\\\": \\\"{field}\\\", \\\"offset\\\": %zu, \
                 \\\"size\\\": %zu, \\\"type\\\": \\\"{ty_fmt}\\\"}}{comma}\", \
                 offsetof({c}, {field}), sizeof v.{field}, {ty_args});\n"
            ));
        }
        let comma = if i + 1 < layouts.len() { ", " } else { "" };
        out.push_str(&format!("        printf(\"]}}{comma}\");\n    }}\n"));
    }
    out.push_str(
        "    printf(\"}, \");\n    constants();\n    printf(\"}\\n\");\n    return 0;\n}\n",
    );
    out
}

/// Compile `program()` with `compiler` (`cc` or `c++`) for the standard `std`, run
/// it, its JSON.
fn view(compiler: &str, std: &str, ext: &str) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join(format!("layout.{ext}"));
    std::fs::write(&src, program()).unwrap();
    let exe = dir.path().join("layout");
    let include = crate::support::repo().join("ipc/include");
    let out = Command::new(compiler)
        .arg(format!("-std={std}"))
        .args(["-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(&include)
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run the compiler `{compiler}` ({e}); the C header test needs gcc and \
                 g++ (apt-get install -y g++)"
            )
        });
    assert!(
        out.status.success(),
        "{compiler} -std={std} rejects ipc/include/klguard.h with the generated program \
         {}:\n{}",
        src.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let run = Command::new(&exe).output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&run.stdout).unwrap_or_else(|e| {
        panic!(
            "the {compiler} program printed no JSON ({e}): {}",
            String::from_utf8_lossy(&run.stdout)
        )
    })
}

/// The constants only the header has: version, plan size limit, the name of "no user
/// header", exit statuses, the environment of `--truth-cmd`.
fn check_c_only(v: &Value, who: &str) {
    let version = v["c_only"]["contract_version"].as_u64().unwrap();
    // The end marker and the shards' sums have layout versions of their own.
    for name in [
        type_names::PLAN_HEADER,
        type_names::PLAN_NODE,
        type_names::NODE_STATS,
        type_names::VERDICT,
        type_names::SNAPSHOT_HEADER,
        type_names::SNAPSHOT_POINT,
        type_names::CONTROL,
    ] {
        assert!(
            name.ends_with(&format!("::v{version}")),
            "{who}: contract version {version}, type name {name}"
        );
    }
    // SAFETY: type_name only returns the static name.
    let unit = unsafe { <() as ZeroCopySend>::type_name() };
    assert_eq!(
        v["c_only"],
        json!({
            "contract_version": version,
            "max_nodes": validate::MAX_NODES,
            "max_replans": klguard_ipc::versions::MAX_REPLANS,
            "no_user_header": unit,
            "exit": [
                ExitStatus::Ok.code(), ExitStatus::Failure.code(), ExitStatus::Usage.code(),
                ExitStatus::PeerDied.code(), ExitStatus::Timeout.code(),
                ExitStatus::Incomplete.code(), ExitStatus::InUse.code(),
                ExitStatus::HungUp.code(), ExitStatus::Interrupted.code(),
                ExitStatus::Terminated.code()
            ],
            "env": truth_cmd::VARIABLES,
        }),
        "{who}: header-only constants"
    );
}

/// The constants of the shards' services and sums.
fn check_shards(v: &Value, who: &str) {
    let run = RunId::new("RUN").unwrap();
    let name = |l: &str| service_name(&run, l);
    assert_eq!(
        v["shards"],
        json!({
            "frac_bits": messages::SUMS_FRAC_BITS,
            "outer": messages::SUMS_OUTER,
            "max_shards": klguard_ipc::shard::MAX_SHARDS,
            leaf::SHARD_SUMS: name(leaf::SHARD_SUMS),
            leaf::SHARD_END: name(leaf::SHARD_END),
            leaf::SHARD_SNAPSHOT: name(leaf::SHARD_SNAPSHOT),
        }),
        "{who}: the shards' constants"
    );
}

fn check(compiler: &str, std: &str, ext: &str) {
    let who = format!("klguard.h as {std}");
    let v = view(compiler, std, ext);
    check_layouts_of(&v, &who, &header_layouts());
    check_constants(&v, &who);
    check_c_only(&v, &who);
    check_shards(&v, &who);
}

#[test]
fn the_c_header_agrees_with_the_rust_layouts_as_c11() {
    check("cc", "c11", "c");
}

#[test]
fn the_c_header_agrees_with_the_rust_layouts_as_cxx17() {
    check("c++", "c++17", "cpp");
}

/// The generated program really names every Rust field: a header without one of them
/// does not compile (so the test cannot pass on a header that lost a field).
#[test]
fn a_header_that_lost_a_field_does_not_compile() {
    let header =
        std::fs::read_to_string(crate::support::repo().join("ipc/include/klguard.h")).unwrap();
    let broken = header.replace("    uint64_t violations_halfspace;\n", "");
    assert_ne!(broken, header, "the field to remove is in the header");
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("klguard.h"), broken).unwrap();
    let src = dir.path().join("layout.c");
    std::fs::write(&src, program()).unwrap();
    let out = Command::new("cc")
        .args(["-std=c11", "-fsyntax-only", "-I"])
        .arg(dir.path())
        .arg(&src)
        .output()
        .unwrap();
    assert!(!out.status.success(), "compiled without the field");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("violations_halfspace"), "{err}");
}
