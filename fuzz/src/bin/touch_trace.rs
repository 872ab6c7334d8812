//! The touch-trace reader (JSON Lines): parsed, and what parses sampled and written back.
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchwalker_client::trace::TouchTrace;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(trace) = TouchTrace::parse(&text) {
        let _ = trace.sample(trace.duration_secs() / 2.0);
        let _ = trace.region();
        let _ = trace.to_jsonl();
    }
});
