//! Shared helpers: where the corpus lives, loading files, comparing lists, running the daemon.

use std::path::PathBuf;
use std::sync::Arc;

use koma::bvh::{self, Motion};
use koma::daemon::config::Config;
use koma::daemon::metrics::Counters;
use koma::daemon::{self, Sockets};
use tokio_util::sync::CancellationToken;

/// `../shared/data` beside the repository.
pub fn shared_data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data")
}

/// Every BVH file of the shared corpus, sorted. Panics with a clear message when the corpus
/// is not beside the repository, since then the tests cannot say anything.
pub fn corpus() -> Vec<PathBuf> {
    let dir = shared_data().join("bvh");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("the corpus must be at {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "bvh"))
        .collect();
    v.sort();
    assert!(
        v.len() >= 12,
        "expected the 12-file corpus in {}",
        dir.display()
    );
    v
}

pub fn load(name: &str) -> Motion {
    let p = shared_data().join("bvh").join(name);
    bvh::read_file(&p).unwrap_or_else(|e| panic!("{e}"))
}

pub fn bundled() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/cmu_131_01.bvh")
}

/// Items of `a` with no item of `b` within `tol`.
pub fn unmatched(a: &[usize], b: &[usize], tol: usize) -> Vec<usize> {
    a.iter()
        .copied()
        .filter(|&x| !b.iter().any(|&y| x.abs_diff(y) <= tol))
        .collect()
}

/// Runs the daemon on `inputs` (and a control socket) in the current tokio runtime; cancel
/// the token to stop it, and the handle gives its counters.
pub async fn start(
    cfg: Config,
    inputs: Vec<std::net::UdpSocket>,
    control: Option<std::net::UdpSocket>,
) -> (CancellationToken, tokio::task::JoinHandle<Arc<Counters>>) {
    let token = CancellationToken::new();
    let t = token.clone();
    let h = tokio::spawn(async move {
        daemon::run(
            cfg,
            Sockets {
                siblings: Vec::new(),
                inputs,
                control,
                web: None,
            },
            t,
        )
        .await
        .unwrap()
    });
    (token, h)
}

/// Whether `check` succeeds; panics when peers are required (CI sets `KOMA_REQUIRE_PEERS`),
/// else says it skips.
pub fn have(what: &str, check: &mut std::process::Command) -> bool {
    use std::process::Stdio;
    let ok = check
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("KOMA_REQUIRE_PEERS").is_none(),
            "{what} is required (KOMA_REQUIRE_PEERS is set) but missing"
        );
        eprintln!("SKIPPED: {what} not installed");
    }
    ok
}

/// One `/VMC/Ext/Bone/Pos` message alone (a bone at rest, never a whole frame): what a
/// squatter sends to hold a stream slot without delivering frames.
pub fn lone_bone() -> Vec<u8> {
    rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/VMC/Ext/Bone/Pos".into(),
        args: std::iter::once(rosc::OscType::String("Hips".into()))
            .chain([0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0].map(rosc::OscType::Float))
            .collect(),
    }))
    .unwrap()
}
