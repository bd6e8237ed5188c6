//! Applanix SBET: the record reader, with the size known and as a stream, and the trajectory
//! reader that tells an SBET from a text file.
#![no_main]

mod common;

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::sbet::SbetReader;
use lidarmill::formats::trajectory_file::TrajectoryReader;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    for total_bytes in [Some(data.len() as u64), None] {
        if let Ok(mut reader) =
            SbetReader::from_reader("fuzz.sbet", Box::new(Cursor::new(data)), total_bytes)
        {
            let mut chunk = Vec::new();
            while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
                if n == 0 {
                    break;
                }
            }
        }
    }
    if let Ok(mut reader) = TrajectoryReader::from_reader(
        "fuzz.sbet",
        Box::new(Cursor::new(data)),
        Some(data.len() as u64),
        None,
    ) {
        let mut chunk = Vec::new();
        while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
            if n == 0 {
                break;
            }
        }
    }
});
