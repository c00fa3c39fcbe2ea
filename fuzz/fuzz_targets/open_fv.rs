//! Any bytes given to the .fv reader: open (header, transfer function, index) and, if that
//! succeeds, decode every frame. It must return errors, never panic, hang or over-allocate.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(f) = freevoxel::store::reader::FvFile::from_bytes(Path::new("fuzz.fv"), Box::new(data.to_vec())) {
        let _ = f.verify();
    }
});
