//! The relay with zenoh unreachable at start: a remote relay whose home endpoint has
//! nothing listening, and a home relay whose listen endpoint is taken, each exit 1 at
//! once with a message naming the endpoint (nothing waits for a timeout of its own).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const RELAY: &str = env!("CARGO_BIN_EXE_klguard-relay");

fn unique_run(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("z-{tag}-{}-{nanos}", std::process::id())
}

/// Run the relay to its end (at most 30 s): exit code, stderr, wall time.
fn relay(args: &[&str]) -> (Option<i32>, String, Duration) {
    let t0 = Instant::now();
    let mut child = Command::new(RELAY)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || std::io::read_to_string(err).unwrap_or_default());
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return (st.code(), reader.join().unwrap(), t0.elapsed());
        }
        if t0.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "the relay still runs after 30 s: {}",
                reader.join().unwrap()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_remote_relay_without_its_home_exits_naming_the_endpoint() {
    // A port nothing listens on: bound and released.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let run = unique_run("down");
    let (code, err, took) = relay(&[
        "remote",
        "--run-id",
        &run,
        "--shard",
        "1/2",
        "--connect",
        &endpoint,
        "--connect-timeout",
        "1",
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("cannot open the zenoh session"), "{err}");
    assert!(err.contains(&endpoint), "{err}");
    // The connect timeout (1 s) and start-up, not a wait of its own.
    assert!(took < Duration::from_secs(20), "{took:?}\n{err}");
}

#[test]
fn a_home_relay_whose_endpoint_is_taken_exits_naming_it() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let run = unique_run("taken");
    let (code, err, _) = relay(&["home", "--run-id", &run, "--listen", &endpoint]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("cannot open the zenoh session"), "{err}");
    assert!(err.contains(&endpoint), "{err}");
    drop(taken);
}
