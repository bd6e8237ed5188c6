//! Applanix SMRMSG, with the size known and as a stream.
#![no_main]

mod common;

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::smrmsg::SmrmsgReader;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    for total_bytes in [Some(data.len() as u64), None] {
        let Ok(mut reader) =
            SmrmsgReader::from_reader("fuzz.smrmsg", Box::new(Cursor::new(data)), total_bytes)
        else {
            continue;
        };
        let mut chunk = Vec::new();
        while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
            if n == 0 {
                break;
            }
        }
    }
});
