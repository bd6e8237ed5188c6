//! Trajectory text exports. An input whose first line starts with `@` gives the options (the
//! `--trajectory-columns` / upload `columns` string, itself fuzzed) in the rest of that line,
//! and the file after it; any other input is a file read with the defaults (header-driven).
#![no_main]

mod common;

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::trajtext::{TrajTextOptions, TrajTextReader};

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    let (options, file) = match data.strip_prefix(b"@") {
        Some(rest) => {
            let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
            let Ok(text) = std::str::from_utf8(&rest[..end]) else {
                return;
            };
            let Ok(options) = text.parse::<TrajTextOptions>() else {
                return;
            };
            // what the options write must read back as the same options
            match options.to_string().parse::<TrajTextOptions>() {
                Ok(again) => assert_eq!(again, options, "options {text:?} do not read back"),
                Err(e) => panic!("options {text:?} do not read back: {e}"),
            }
            (options, &rest[(end + 1).min(rest.len())..])
        }
        None => (TrajTextOptions::default(), data),
    };
    let Ok(mut reader) =
        TrajTextReader::from_reader("fuzz.txt", Box::new(Cursor::new(file)), &options)
    else {
        return;
    };
    let _ = reader.layout();
    let _ = reader.gps_week();
    let mut chunk = Vec::new();
    while let Ok(n) = reader.read_chunk(&mut chunk, common::CHUNK) {
        if n == 0 {
            break;
        }
    }
});
