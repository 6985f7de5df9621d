//! Fuzzes the previs page's request guard: any `Host` and `Origin` header bytes (split at
//! the first NUL; no NUL: no `Origin`). It never panics, and what it lets through names the
//! page's port and, with an origin, exactly that host's own.
#![no_main]
use koma::daemon::previs::guard::Allowed;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let extra = vec!["stage-pc.local".to_string()];
    for bind in ["127.0.0.1:39544", "0.0.0.0:39544", "[::1]:39544"] {
        let a = Allowed::new(bind.parse().unwrap(), &extra);
        let (host, origin) = match data.iter().position(|&b| b == 0) {
            Some(i) => (&data[..i], Some(&data[i + 1..])),
            None => (data, None),
        };
        if a.check(Some(host), origin).is_ok() {
            let h = std::str::from_utf8(host).unwrap();
            assert!(h.ends_with(":39544"), "{h:?}");
            if let Some(o) = origin {
                let o = std::str::from_utf8(o).unwrap();
                assert!(o[7..].eq_ignore_ascii_case(h), "{o:?} for {h:?}");
            }
        }
    }
});
