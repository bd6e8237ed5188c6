//! RIEGL POQ, with the size known and as a stream; every record also as SMRMSG.
#![no_main]

mod common;

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::poq::PoqReader;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    for total_bytes in [Some(data.len() as u64), None] {
        let Ok(mut reader) =
            PoqReader::from_reader("fuzz.poq", Box::new(Cursor::new(data)), total_bytes)
        else {
            continue;
        };
        let mut chunk = Vec::new();
        while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
            if n == 0 {
                break;
            }
            for record in &chunk {
                let _ = record.to_smrmsg();
            }
        }
    }
});
