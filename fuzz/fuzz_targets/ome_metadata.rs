//! Any bytes as an OME-Zarr group's attributes: if they are a JSON object, every scale's
//! multiscales metadata is read (axes, datasets, coordinate transformations). Errors, never a
//! panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(serde_json::Value::Object(attrs)) = serde_json::from_slice::<serde_json::Value>(data) {
        for scale in 0..3 {
            let _ = freevoxel::model::volume::read_multiscales(&attrs, scale);
        }
    }
});
