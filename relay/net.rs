//! The zenoh side of the relay: the session (peer mode, endpoints given explicitly,
//! multicast scouting off unless asked) and the key expressions of a run.
//!
//! Keys of run `R`:
//!
//! | key | what | who puts / answers |
//! |---|---|---|
//! | `klguard/R/plan` | each plan version's frame (header + nodes), in version order | the home relay puts each and answers a query `?from=v` with one bundle of the versions from v on (a remote that joined late or missed a put asks) |
//! | `klguard/R/control` | the monitor's RUN_OVER | the home relay |
//! | `klguard/R/shard/<i>/data` | shard i's sums, snapshots, end marker, one frame each | the remote relay of shard i |
//! | `klguard/R/shard/<i>/cache` | every frame of shard i so far, as one bundle | the remote relay answers queries (the home relay asks on a gap) |
//! | `klguard/R/alive/home` | liveliness token of the home relay | |
//! | `klguard/R/alive/shard/<i>` | liveliness token of shard i's process, held by its remote relay while the process lives | |

use std::time::Duration;

use klguard_ipc::RunId;

/// Where a relay listens and connects.
#[derive(Debug, Clone)]
pub struct Net {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast: bool,
    /// How long to try the `connect` endpoints before giving up.
    pub connect_timeout: Duration,
}

fn json_list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", items.join(","))
}

/// Every put of the relays: wait for a full transmission queue to drain rather than
/// drop the frame (zenoh's default for puts drops; a dropped snapshot or end marker
/// has no later frame to reveal the gap).
pub const NO_DROP: zenoh::qos::CongestionControl = zenoh::qos::CongestionControl::Block;

/// Open the zenoh session: peer mode, only the given endpoints (no listening when
/// none is given), multicast scouting off unless asked; a `connect` endpoint that
/// cannot be reached within the timeout fails the open.
pub fn open(net: &Net) -> anyhow::Result<zenoh::Session> {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| anyhow::anyhow!("zenoh setting {k} = {v}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "listen/endpoints", &json_list(&net.listen))?;
    set(&mut c, "connect/endpoints", &json_list(&net.connect))?;
    set(
        &mut c,
        "connect/timeout_ms",
        &net.connect_timeout.as_millis().to_string(),
    )?;
    set(&mut c, "connect/exit_on_failure", "true")?;
    set(
        &mut c,
        "scouting/multicast/enabled",
        if net.multicast { "true" } else { "false" },
    )?;
    zenoh::open(c).wait().map_err(|e| {
        anyhow::anyhow!(
            "cannot open the zenoh session (listen {}, connect {}, within {:.0} s): {e} \
             (is the other host's relay running, and listening on that endpoint?)",
            json_list(&net.listen),
            json_list(&net.connect),
            net.connect_timeout.as_secs_f64()
        )
    })
}

pub fn plan(run: &RunId) -> String {
    format!("klguard/{run}/plan")
}

pub fn control(run: &RunId) -> String {
    format!("klguard/{run}/control")
}

pub fn data(run: &RunId, shard: u64) -> String {
    format!("klguard/{run}/shard/{shard}/data")
}

pub fn all_data(run: &RunId) -> String {
    format!("klguard/{run}/shard/*/data")
}

pub fn cache(run: &RunId, shard: u64) -> String {
    format!("klguard/{run}/shard/{shard}/cache")
}

pub fn alive_home(run: &RunId) -> String {
    format!("klguard/{run}/alive/home")
}

pub fn alive_shard(run: &RunId, shard: u64) -> String {
    format!("klguard/{run}/alive/shard/{shard}")
}

pub fn all_alive_shards(run: &RunId) -> String {
    format!("klguard/{run}/alive/shard/*")
}

/// The shard index in a key `klguard/R/<kind>/<i>/...` or `klguard/R/alive/shard/<i>`.
pub fn shard_of_key(key: &str) -> Option<u64> {
    let parts: Vec<&str> = key.split('/').collect();
    match parts.as_slice() {
        ["klguard", _, "shard", i, ..] => i.parse().ok(),
        ["klguard", _, "alive", "shard", i] => i.parse().ok(),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_name_the_run_and_the_shard() {
        let r = RunId::new("paper-1.2").unwrap();
        assert_eq!(data(&r, 3), "klguard/paper-1.2/shard/3/data");
        assert_eq!(shard_of_key(&data(&r, 3)), Some(3));
        assert_eq!(shard_of_key(&cache(&r, 12)), Some(12));
        assert_eq!(shard_of_key(&alive_shard(&r, 7)), Some(7));
        assert_eq!(shard_of_key(&plan(&r)), None);
        assert_eq!(
            json_list(&["tcp/127.0.0.1:7447".into()]),
            "[\"tcp/127.0.0.1:7447\"]"
        );
    }
}
