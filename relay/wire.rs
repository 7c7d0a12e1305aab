//! The relay's frames on zenoh: the contract's own `#[repr(C)]` messages, byte for
//! byte (fixed sizes, no padding, little-endian), each behind a kind word, so what
//! crosses hosts is exactly what iceoryx2 carries inside one (ipc/README.md section
//! 4). A frame is `kind: u64` then the message; a plan is its header then its nodes,
//! a snapshot its header then its points. A bundle (a cache's reply) is a sequence of
//! `length: u64` + frame.

use klguard_ipc::messages::{
    Control, EndOfStream, PlanHeader, PlanNode, ShardSums, SnapshotHeader, SnapshotPoint,
};

#[cfg(not(target_endian = "little"))]
compile_error!("the relay's frames are the contract's little-endian layouts");

/// A message the relay carries as its bytes.
///
/// # Safety
/// Implementors are `#[repr(C)]` structs of integers, floats and arrays of them, with
/// no padding: every byte pattern of their size is a valid value.
pub unsafe trait Plain: Copy {
    fn zeroed() -> Self;
}

macro_rules! plain {
    ($($t:ty),*) => {$(
        // SAFETY: the contract's messages are repr(C) structs of u8/u64/f64 fields and
        // arrays without padding (asserted by klguard-ipc's layout tests).
        unsafe impl Plain for $t {
            fn zeroed() -> Self {
                <$t>::zeroed()
            }
        }
    )*};
}
plain!(
    PlanHeader,
    PlanNode,
    EndOfStream,
    ShardSums,
    SnapshotHeader,
    Control
);

// SAFETY: three f64.
unsafe impl Plain for SnapshotPoint {
    fn zeroed() -> Self {
        SnapshotPoint { r: [0.0; 3] }
    }
}

fn bytes_of<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: T is plain data of size_of::<T>() bytes without padding.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

fn read<T: Plain>(b: &[u8]) -> T {
    let mut v = T::zeroed();
    // SAFETY: b holds at least size_of::<T>() bytes (checked by the callers) and
    // every byte pattern is a valid T.
    unsafe {
        core::ptr::copy_nonoverlapping(b.as_ptr(), (&mut v as *mut T).cast::<u8>(), size_of::<T>())
    };
    v
}

/// What one frame holds.
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    Plan(PlanHeader, Vec<PlanNode>),
    Sums(ShardSums),
    End(EndOfStream),
    Snapshot(SnapshotHeader, Vec<SnapshotPoint>),
    Control(Control),
}

const PLAN: u64 = 1;
const SUMS: u64 = 2;
const END: u64 = 3;
const SNAPSHOT: u64 = 4;
const CONTROL: u64 = 5;

/// Why bytes are not a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("not a relay frame: {0}")]
pub struct BadFrame(pub String);

impl Frame {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let kind = match self {
            Frame::Plan(..) => PLAN,
            Frame::Sums(_) => SUMS,
            Frame::End(_) => END,
            Frame::Snapshot(..) => SNAPSHOT,
            Frame::Control(_) => CONTROL,
        };
        out.extend_from_slice(&kind.to_le_bytes());
        match self {
            Frame::Plan(h, nodes) => {
                out.extend_from_slice(bytes_of(h));
                nodes
                    .iter()
                    .for_each(|n| out.extend_from_slice(bytes_of(n)));
            }
            Frame::Sums(m) => out.extend_from_slice(bytes_of(m)),
            Frame::End(m) => out.extend_from_slice(bytes_of(m)),
            Frame::Snapshot(h, pts) => {
                out.extend_from_slice(bytes_of(h));
                pts.iter().for_each(|p| out.extend_from_slice(bytes_of(p)));
            }
            Frame::Control(m) => out.extend_from_slice(bytes_of(m)),
        }
        out
    }

    pub fn decode(b: &[u8]) -> Result<Frame, BadFrame> {
        if b.len() < 8 {
            return Err(BadFrame(format!("{} bytes", b.len())));
        }
        let kind = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
        let body = &b[8..];
        let exact = |n: usize, what: &str| {
            if body.len() == n {
                Ok(())
            } else {
                Err(BadFrame(format!(
                    "{what}: {} bytes, expected {n}",
                    body.len()
                )))
            }
        };
        // A header followed by `count` elements of E.
        fn seq<H: Plain, E: Plain>(
            body: &[u8],
            count: impl Fn(&H) -> u64,
            what: &str,
        ) -> Result<(H, Vec<E>), BadFrame> {
            let (hs, es) = (size_of::<H>(), size_of::<E>());
            if body.len() < hs {
                return Err(BadFrame(format!("{what}: {} bytes", body.len())));
            }
            let h: H = read(&body[..hs]);
            let n = count(&h);
            if (body.len() - hs) as u64 != n.saturating_mul(es as u64) {
                return Err(BadFrame(format!(
                    "{what}: {} bytes after the header for {n} elements of {es}",
                    body.len() - hs
                )));
            }
            let items = body[hs..].chunks_exact(es).map(read).collect();
            Ok((h, items))
        }
        match kind {
            PLAN => {
                // A re-plan's slice holds its nodes f..N-1, fewer than the header's
                // node_count N: the bytes say how many, at most N.
                let nodes = |h: &PlanHeader| {
                    let n = (body.len().saturating_sub(size_of::<PlanHeader>())
                        / size_of::<PlanNode>()) as u64;
                    if (1..=h.node_count).contains(&n) {
                        n
                    } else {
                        h.node_count
                    }
                };
                let (h, n) = seq::<PlanHeader, PlanNode>(body, nodes, "plan")?;
                Ok(Frame::Plan(h, n))
            }
            SUMS => {
                exact(size_of::<ShardSums>(), "sums")?;
                Ok(Frame::Sums(read(body)))
            }
            END => {
                exact(size_of::<EndOfStream>(), "end marker")?;
                Ok(Frame::End(read(body)))
            }
            SNAPSHOT => {
                let (h, p) = seq::<SnapshotHeader, SnapshotPoint>(body, |h| h.count, "snapshot")?;
                Ok(Frame::Snapshot(h, p))
            }
            CONTROL => {
                exact(size_of::<Control>(), "control")?;
                Ok(Frame::Control(read(body)))
            }
            k => Err(BadFrame(format!("kind {k}"))),
        }
    }
}

/// Frames one after the other, each behind its length.
pub fn bundle<'a>(frames: impl IntoIterator<Item = &'a Vec<u8>>) -> Vec<u8> {
    let mut out = Vec::new();
    for f in frames {
        out.extend_from_slice(&(f.len() as u64).to_le_bytes());
        out.extend_from_slice(f);
    }
    out
}

/// The frames of a bundle.
pub fn unbundle(mut b: &[u8]) -> Result<Vec<Frame>, BadFrame> {
    let mut out = Vec::new();
    while !b.is_empty() {
        if b.len() < 8 {
            return Err(BadFrame("a bundle's length word is cut".into()));
        }
        let n = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
        let n = usize::try_from(n)
            .ok()
            .filter(|&n| n <= b.len() - 8)
            .ok_or_else(|| BadFrame(format!("a bundle's frame of {n} bytes is cut")))?;
        out.push(Frame::decode(&b[8..8 + n])?);
        b = &b[8 + n..];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Frame {
        let mut h = PlanHeader::zeroed();
        h.node_count = 3;
        h.mu = 0.0121;
        h.run_token = 0xfeed;
        let nodes = (0..3)
            .map(|k| {
                let mut n = PlanNode::zeroed();
                n.k = k;
                n.cov[7] = k as f64 + 0.5;
                n.chaser[5] = -1.25;
                n
            })
            .collect();
        Frame::Plan(h, nodes)
    }

    /// Every kind survives the bytes unchanged; the sizes are the contract's.
    #[test]
    fn frames_round_trip_bit_for_bit() {
        let mut s = ShardSums::zeroed();
        s.sum[3] = u64::MAX;
        s.center[2] = -0.0;
        s.k = 149;
        let mut e = EndOfStream::zeroed();
        e.elapsed_seconds = 1.5;
        let mut sh = SnapshotHeader::zeroed();
        sh.count = 2;
        let pts = vec![
            SnapshotPoint { r: [1.0, 2.0, 3.0] },
            SnapshotPoint { r: [f64::MIN; 3] },
        ];
        let mut c = Control::zeroed();
        c.kind = 1;
        let frames = [
            plan(),
            Frame::Sums(s),
            Frame::End(e),
            Frame::Snapshot(sh, pts),
            Frame::Control(c),
        ];
        for f in &frames {
            let b = f.encode();
            assert_eq!(Frame::decode(&b).unwrap(), *f);
        }
        assert_eq!(Frame::Sums(s).encode().len(), 8 + 704);
        assert_eq!(plan().encode().len(), 8 + 592 + 3 * 624);
        let enc: Vec<Vec<u8>> = frames.iter().map(Frame::encode).collect();
        assert_eq!(unbundle(&bundle(&enc)).unwrap(), frames);
    }

    /// A re-plan's slice (nodes f..N-1 of a run of N) crosses as it is; more nodes
    /// than the run has, or none, do not.
    #[test]
    fn a_replan_slice_crosses_and_too_many_nodes_do_not() {
        let Frame::Plan(mut h, nodes) = plan() else {
            unreachable!()
        };
        h.node_count = 5;
        h.plan_version = 1;
        let tail = Frame::Plan(h, nodes.clone());
        assert_eq!(Frame::decode(&tail.encode()).unwrap(), tail);
        h.node_count = 2;
        assert!(Frame::decode(&Frame::Plan(h, nodes).encode()).is_err());
        assert!(Frame::decode(&Frame::Plan(h, Vec::new()).encode()).is_err());
    }

    #[test]
    fn cut_or_unknown_bytes_are_refused() {
        let b = plan().encode();
        assert!(Frame::decode(&b[..b.len() - 1]).is_err());
        assert!(Frame::decode(&b[..7]).is_err());
        let mut k = b.clone();
        k[0] = 9;
        assert!(Frame::decode(&k).is_err());
        let mut s = Frame::Sums(ShardSums::zeroed()).encode();
        s.push(0);
        assert!(Frame::decode(&s).is_err());
        let mut bun = bundle(&[b]);
        bun.truncate(bun.len() - 3);
        assert!(unbundle(&bun).is_err());
    }
}
