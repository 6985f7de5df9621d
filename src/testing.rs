//! What the unit tests share across modules: the bundled real capture. (Outside `core`, so
//! the core never names the BVH reader, even in its tests.)

/// The unit tests' real capture: the bundled CMU take (tests/data/cmu_131_01.bvh).
pub(crate) fn cmu_take() -> crate::bvh::Motion {
    crate::bvh::read_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/cmu_131_01.bvh"
    ))
    .unwrap()
}
