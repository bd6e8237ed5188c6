//! Check points CSV.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::checkpoints::parse_checkpoints_csv;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = parse_checkpoints_csv("checkpoints.csv", text);
    }
});
