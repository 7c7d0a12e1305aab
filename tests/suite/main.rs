//! The integration suite of klguard, one test binary (built and linked once): the real
//! binaries started as processes and joined over iceoryx2, and the Python peer of the
//! IPC contract. A module per domain; every test that starts processes does so through
//! [`harness`], one test at a time.
//!
//! `cargo test --release --test suite -- peers::` runs one domain.

mod harness;
mod layouts;
mod peer;
mod python;
mod support;

mod backpressure;
mod c_header;
mod clouds;
mod external;
mod identity;
mod isolation;
mod load;
mod messages;
mod orbits;
mod peers;
mod pipeline;
mod python_layout;
mod python_truth;
mod replan;
mod robust;
mod scenarios;
mod settings;
mod shards;
mod signals;
