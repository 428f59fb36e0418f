//! The point-cloud parser must reject any byte string of a bad length with an error, never panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use maxv1_data::pointcloud::{PointLayout, parse_points};

fuzz_target!(|data: &[u8]| {
    for layout in [PointLayout::NuScenes, PointLayout::Kitti] {
        match parse_points(data, layout, Path::new("fuzz")) {
            Ok(pc) => assert_eq!(pc.data.len() * 4, data.len()),
            Err(e) => assert!(data.len() % (4 * layout.fields()) != 0, "{e}"),
        }
    }
});
