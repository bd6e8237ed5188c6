//! RINEX 2 to 4 and CRINEX, plain or gzip (`RinexScanner::from_reader` tells them apart): the
//! input as it is, then gzipped, so that the decompressed text is fuzzed through the gzip path
//! too; every epoch to the end or the first error.
#![no_main]

mod common;

use std::io::{Cursor, Write};

use flate2::Compression;
use flate2::write::GzEncoder;
use libfuzzer_sys::fuzz_target;
use lidarmill::formats::rinex::RinexScanner;

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

/// Epochs read at most (the input is small: this only stops a scanner that never ends).
const MAX_EPOCHS: usize = 100_000;

fn scan(bytes: &[u8]) {
    let Ok(mut scanner) = RinexScanner::from_reader("fuzz.obs", Box::new(Cursor::new(bytes)))
    else {
        return;
    };
    let _ = scanner.header();
    for _ in 0..MAX_EPOCHS {
        match scanner.next_epoch() {
            Ok(Some(epoch)) => {
                if let Some(time) = epoch.time {
                    let _ = time.gps_seconds();
                    let _ = time.to_iso();
                }
            }
            Ok(None) | Err(_) => return,
        }
    }
    panic!("more than {MAX_EPOCHS} epochs from {} bytes", bytes.len());
}

fuzz_target!(|data: &[u8]| {
    scan(data);
    if data.starts_with(&[0x1f, 0x8b]) {
        return;
    }
    let mut gz = GzEncoder::new(Vec::new(), Compression::fast());
    if gz.write_all(data).is_ok()
        && let Ok(compressed) = gz.finish()
    {
        scan(&compressed);
    }
});
