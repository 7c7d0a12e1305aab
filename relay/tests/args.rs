//! The relay's command line, refused before anything is opened: a remote relay must be
//! told where its home is, and a duration must be a positive number of seconds.
//!
//! These being integration tests of this package is also what makes `cargo test
//! --workspace` build the `klguard-relay` executable beside the other binaries, where
//! the multi-process suite (tests/suite/shards.rs) starts it.

use std::process::{Command, Output};

fn relay(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_klguard-relay"))
        .args(args)
        .output()
        .expect("start klguard-relay")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_remote_relay_without_an_endpoint_is_a_usage_error_naming_the_flag() {
    let out = relay(&["remote", "--run-id", "relay-args", "--shard", "1/2"]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(
        err.contains("klguard-relay[remote]") && err.contains("--connect tcp/HOST:PORT"),
        "{err}"
    );
}

#[test]
fn a_duration_that_is_not_positive_seconds_is_refused_by_value() {
    for bad in ["0", "-3", "NaN", "inf", "ten"] {
        let out = relay(&[
            "home",
            "--run-id",
            "relay-args",
            "--listen",
            "tcp/127.0.0.1:0",
            &format!("--timeout={bad}"),
        ]);
        assert_eq!(out.status.code(), Some(2), "{bad}: {}", stderr(&out));
        assert!(
            stderr(&out).contains(&format!("`{bad}`")),
            "{bad}: {}",
            stderr(&out)
        );
    }
}

#[test]
fn a_shard_outside_its_count_is_refused() {
    for bad in ["2/2", "0/0", "1", "a/b"] {
        let out = relay(&[
            "remote",
            "--run-id",
            "relay-args",
            "--shard",
            bad,
            "--connect",
            "tcp/127.0.0.1:1",
        ]);
        assert_eq!(out.status.code(), Some(2), "{bad}: {}", stderr(&out));
        assert!(stderr(&out).contains("--shard"), "{bad}: {}", stderr(&out));
    }
}
