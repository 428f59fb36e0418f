//! The text-trajectory parser must never panic, whatever the model generates.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = std::str::from_utf8(data) {
        if let Ok(w) = maxv1_eval::text::parse_waypoints(s) {
            assert!(w.iter().flatten().all(|v| v.is_finite()));
        }
    }
});
