//! `calibration.json`; a calibration that reads must read back from what it writes.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::calibration::CalibrationFile;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(calibration) = CalibrationFile::from_json_str("calibration.json", text) {
        let written = calibration.to_json_pretty();
        if let Err(e) = CalibrationFile::from_json_str("written.json", &written) {
            panic!("a calibration.json that reads does not read back from what it writes: {e}");
        }
    }
});
