//! Server -> client: frames fed in order to the protocol client (the one the bot and the browser
//! run) after its hello, so a fuzzed server hello leads on to poses and events
//! (`touchwalker_client::protocol::feed_untrusted_frames`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| touchwalker_client::protocol::feed_untrusted_frames(data));
