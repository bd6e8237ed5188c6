//! Delivered LAS/LAZ lines: the input written to a file, opened as the pipelines open it, every
//! point read, the times scanned, and the whole file validated as an upload (CRS included).
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::las_lines::LasLineReader;
use lidarmill::formats::validate::{ValidateOptions, validate_las_file};

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    let path = common::input_file("las_lines", data);
    if let Ok(mut reader) = LasLineReader::open_named(&path, "fuzz.las") {
        let _ = reader.summary();
        let layout = reader.layout();
        let mut chunk = reader.new_chunk();
        while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
            if n == 0 {
                break;
            }
            for record in chunk.raw_bytes().chunks_exact(layout.record_len) {
                let _ = layout.xyz_raw(record);
                let _ = layout.intensity(record);
                let _ = layout.returns(record);
                let _ = layout.scan_angle_deg(record);
                let _ = layout.point_source_id(record);
                let _ = layout.gps_time_s(record);
            }
        }
    }
    if let Ok(reader) = LasLineReader::open_named(&path, "fuzz.las") {
        let _ = reader.scan_times();
    }
    let _ = validate_las_file(&path, "fuzz.las", &ValidateOptions::default());
});
