//! What every target shares: the allocation bound, the chunk size, and a file for the readers
//! that take a path.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::path::PathBuf;

/// Largest single allocation a reader may ask for, as `-malloc_limit_mb` says (libFuzzer
/// enforces that flag only under a sanitizer, so the targets enforce it themselves).
pub const MALLOC_LIMIT_BYTES: usize = 512 << 20;

/// Records asked for per `read_chunk`: small, so that records carry across chunks.
#[allow(dead_code)]
pub const CHUNK: usize = 7;

/// The system allocator, aborting (a crash libFuzzer saves) on an allocation over
/// [`MALLOC_LIMIT_BYTES`] after a line `run.sh` looks for.
pub struct Bounded;

fn over_limit(size: usize) -> ! {
    let mut line = [0u8; 128];
    let n = {
        let mut cursor = &mut line[..];
        let _ = writeln!(
            cursor,
            "==lidarmill-fuzz== over-limit allocation: {size} bytes asked for, more than the {} MiB bound",
            MALLOC_LIMIT_BYTES >> 20
        );
        128 - cursor.len()
    };
    let _ = std::io::stderr().write_all(&line[..n]);
    // where: the capture allocates, but far under the bound
    let _ = writeln!(
        std::io::stderr(),
        "{}",
        std::backtrace::Backtrace::force_capture()
    );
    std::process::abort()
}

unsafe impl GlobalAlloc for Bounded {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MALLOC_LIMIT_BYTES {
            over_limit(layout.size());
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MALLOC_LIMIT_BYTES {
            over_limit(layout.size());
        }
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MALLOC_LIMIT_BYTES {
            over_limit(new_size);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Writes `data` to a file of this process under /dev/shm (the system's temporary directory
/// where there is none) and returns its path, for the readers that take a path or a `File`.
#[allow(dead_code)]
pub fn input_file(target: &str, data: &[u8]) -> PathBuf {
    let dir = PathBuf::from("/dev/shm");
    let dir = if dir.is_dir() {
        dir
    } else {
        std::env::temp_dir()
    };
    let path = dir.join(format!(
        "lidarmill-fuzz-{target}-{}.bin",
        std::process::id()
    ));
    if let Err(e) = std::fs::write(&path, data) {
        panic!("cannot write the input to {}: {e}", path.display());
    }
    path
}
