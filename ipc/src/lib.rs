//! klguard-ipc: the message contract between guidance, truth and monitor.
//!
//! Filled in by the IPC issue; see `ipc/README.md`.
