//! `sensor.json`; a configuration that reads must read back from what it writes.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::sensor::SensorConfig;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(config) = SensorConfig::from_json_str("sensor.json", text) {
        let _ = config.boresight_deg.to_rad();
        let written = config.to_json_pretty();
        if let Err(e) = SensorConfig::from_json_str("written.json", &written) {
            panic!("a sensor.json that reads does not read back from what it writes: {e}");
        }
    }
});
