//! Property tests of the text-trajectory parser: it never panics, it reads back what the text
//! baseline writes, and it never accepts fewer than 10 waypoints.

use maxv1_eval::text::{FailureKind, format_waypoints, parse_waypoints};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn never_panics_on_any_text(s in any::<String>()) {
        let _ = parse_waypoints(&s);
    }

    #[test]
    fn never_panics_on_bracket_soup(s in "[\\[\\]0-9., eE+\\-a-z]{0,200}") {
        if let Ok(w) = parse_waypoints(&s) {
            prop_assert!(w.iter().flatten().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn formatted_waypoints_parse_back(pts in prop::array::uniform10((-200.0f64..200.0, -200.0f64..200.0))) {
        let pts = pts.map(|(x, y)| [x, y]);
        let back = parse_waypoints(&format_waypoints(&pts)).unwrap();
        for (a, b) in pts.iter().zip(&back) {
            prop_assert!((a[0] - b[0]).abs() <= 0.005 + 1e-9 && (a[1] - b[1]).abs() <= 0.005 + 1e-9);
        }
    }

    #[test]
    fn fewer_than_ten_is_never_ok(n in 0usize..10, x in -50.0f64..50.0) {
        let text = format_waypoints(&vec![[x, -x]; n]);
        let e = parse_waypoints(&text).unwrap_err();
        prop_assert_eq!(e.kind, FailureKind::Incomplete);
        prop_assert_eq!(e.at, n);
    }

    #[test]
    fn a_bad_value_is_invalid_chars(k in 0usize..10, word in "[a-z]{1,8}") {
        prop_assume!(!word.chars().all(|c| c == 'e'));
        let mut parts: Vec<String> = (0..10).map(|i| format!("[{i}.0, 1.0]")).collect();
        parts[k] = format!("[{word}, 1.0]");
        let e = parse_waypoints(&parts.join(", ")).unwrap_err();
        prop_assert_eq!(e.kind, FailureKind::InvalidChars);
        prop_assert_eq!(e.at, k);
    }
}
