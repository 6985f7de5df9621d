//! Fuzzes the BVH reader: any bytes give a motion or an error, never a panic; a motion read
//! writes back and reads again to the same thing; a small one bakes without a panic or a
//! memory bomb (extreme `Frame Time:` values, seeded from tests/fuzz_regressions).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = koma::bvh::parse_bytes(data, "fuzz.bvh") {
        let mut out = Vec::new();
        koma::bvh::write(&mut out, &m, koma::bvh::WriteOptions::default()).unwrap();
        let back = koma::bvh::parse_bytes(&out, "again.bvh").expect("what koma writes, koma reads");
        assert_eq!(back.skeleton, m.skeleton);
        assert_eq!(back.values, m.values);
        // Grids and histories are sized from the header: bake what is small enough to be
        // quick, so a header that sizes them absurdly shows up (-rss_limit_mb).
        if m.frames() > 0 && m.values.len() <= 4096 {
            let _ = koma::offline::bake::bake(&m, &Default::default());
        }
    }
});
