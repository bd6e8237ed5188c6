//! `targets.geojson`.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::targets::parse_targets;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = parse_targets("targets.geojson", text);
    }
});
