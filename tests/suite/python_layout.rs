//! The Python mirrors of the IPC contract (`examples/python_truth/klguard_contract.py`)
//! agree with the Rust crate `klguard-ipc`: iceoryx2 type names, sizes, alignments,
//! every field's offset, size and type, the byte image of a message filled field by
//! field on both sides, and the QoS constants, event ids and names that decide whether
//! a Python peer can open the Rust side's services at all.
//!
//! The Python side is run as a subprocess (`KLGUARD_PYTHON`, default `python3`, with
//! iceoryx2 0.10 and numpy) that prints its view as JSON.

use crate::layouts::{check_constants, check_layouts, rust_cloud_layouts};
use crate::python as python_support;

use std::process::Command;

use serde_json::Value;

/// The Python side fills each field with the same rule as [`Fill`], by name.
const PY_SNIPPET: &str = r#"
import ctypes, json, sys
sys.path.insert(0, sys.argv[1])
import klguard_contract as kc

def fill(obj, t):
    for fi, (name, ft) in enumerate(t._fields_):
        base = ft._type_ if issubclass(ft, ctypes.Array) else ft
        n = ft._length_ if issubclass(ft, ctypes.Array) else 1
        if base is ctypes.c_uint8:
            vals = [(fi * 7 + j) % 251 for j in range(n)]
        elif base is ctypes.c_uint64:
            vals = [(fi << 40) | (j << 8) | 0xA5 for j in range(n)]
        else:
            vals = [fi + j / 64.0 + 0.5 for j in range(n)]
        if n == 1:
            setattr(obj, name, vals[0])
        else:
            getattr(obj, name)[:] = vals

out = kc.layout()
images = {}
for t in kc.PAYLOADS:
    v = t()
    fill(v, t)
    images[t.__name__] = bytes(v).hex()
out["images"] = images
print(json.dumps(out))
"#;

fn python_view() -> Value {
    let py = python_support::require();
    let out = Command::new(&py)
        .arg("-c")
        .arg(PY_SNIPPET)
        .arg(python_support::example_dir())
        .output()
        .expect("run the Python layout snippet");
    assert!(
        out.status.success(),
        "the Python layout snippet failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the Python layout snippet printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// The Python view without the cloud service's types and constants (checked on their
/// own by [`python_and_rust_cloud_layouts_agree`]), for the checks shared with the C
/// header.
fn without_clouds(mut v: Value) -> Value {
    for (name, _, _) in rust_cloud_layouts() {
        v["types"].as_object_mut().unwrap().remove(name);
        v["images"].as_object_mut().unwrap().remove(name);
    }
    for key in ["CLOUD_DEPTH", "CLOUD_SUBSCRIBERS"] {
        v["qos"].as_object_mut().unwrap().remove(key);
    }
    v.as_object_mut().unwrap().remove("max_cloud_points");
    v["service_names"].as_object_mut().unwrap().remove("cloud");
    v
}

#[test]
fn python_and_rust_payload_layouts_agree() {
    check_layouts(&without_clouds(python_view()), "klguard_contract.py");
}

#[test]
fn python_and_rust_qos_names_and_constants_agree() {
    check_constants(&without_clouds(python_view()), "klguard_contract.py");
}

#[test]
fn python_and_rust_cloud_layouts_agree() {
    use klguard_ipc::messages::MAX_CLOUD_POINTS;
    use klguard_ipc::services::{leaf, qos, service_name};
    let py = python_view();
    for (name, rust, image) in rust_cloud_layouts() {
        let p = &py["types"][name];
        assert!(p.is_object(), "klguard_contract.py has no mirror of {name}");
        for key in ["type_name", "size", "align", "fields"] {
            assert_eq!(p[key], rust[key], "{name}: {key} differs (Python vs Rust)");
        }
        assert_eq!(
            py["images"][name].as_str(),
            Some(image.as_str()),
            "{name}: the byte image of a message filled field by field differs"
        );
    }
    assert_eq!(
        py["qos"]["CLOUD_DEPTH"],
        serde_json::json!(qos::CLOUD_DEPTH)
    );
    assert_eq!(
        py["qos"]["CLOUD_SUBSCRIBERS"],
        serde_json::json!(qos::CLOUD_SUBSCRIBERS)
    );
    assert_eq!(py["max_cloud_points"], serde_json::json!(MAX_CLOUD_POINTS));
    assert_eq!(
        py["max_replans"],
        serde_json::json!(klguard_ipc::versions::MAX_REPLANS)
    );
    let run = klguard_ipc::RunId::new("RUN").unwrap();
    assert_eq!(
        py["service_names"][leaf::CLOUD].as_str(),
        Some(service_name(&run, leaf::CLOUD).as_str())
    );
}
