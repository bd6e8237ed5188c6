//! Optech CSD, with the size known and as a stream; every record also as pulses and a pose.
#![no_main]

mod common;

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::csd::CsdReader;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    for total_bytes in [Some(data.len() as u64), None] {
        let Ok(mut reader) =
            CsdReader::from_reader("fuzz.csd", Box::new(Cursor::new(data)), total_bytes)
        else {
            continue;
        };
        let _ = reader.header().boresight_rad();
        let _ = reader.header().calibration();
        let mut chunk = Vec::new();
        let mut pulses = Vec::new();
        while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
            if n == 0 {
                break;
            }
            for record in &chunk {
                pulses.clear();
                record.pulses(&mut pulses);
                let _ = record.echo_count();
                let _ = record.trajectory_sample();
            }
        }
    }
});
