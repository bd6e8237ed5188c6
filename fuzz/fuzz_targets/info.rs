//! The upload validator and `lidarmill info`: the kind told from the bytes, the input
//! validated as a stream of every upload kind, and described as a file.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use lidarmill::formats::info::{detect_kind, info};
use lidarmill::formats::validate::{FileKind, ValidateOptions, validate_stream};

#[global_allocator]
static ALLOC: common::Bounded = common::Bounded;

fuzz_target!(|data: &[u8]| {
    let _ = detect_kind(data, data.len() as u64);
    let options = ValidateOptions::default();
    for kind in FileKind::ALL {
        let _ = validate_stream(kind, "upload", &mut &data[..], &options);
    }
    let path = common::input_file("info", data);
    let _ = info(&path, &options);
});
