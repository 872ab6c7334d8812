//! The BVH reader: text parsed, and what parses turned into motion (as the dataset builder does).
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchwalker_motion::bvh::read_bvh_str;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(bvh) = read_bvh_str(&text, "fuzzed.bvh") {
        let _ = bvh.to_motion(0.01);
    }
});
