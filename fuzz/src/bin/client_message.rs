//! Client -> server: a frame read as a session reads it (size limit, decoder, input and mark
//! checks). The first byte picks the encoding.
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchwalker_proto::{Encoding, WireFrame};
use touchwalker_server::serve::untrusted::read_client_frame;

fuzz_target!(|data: &[u8]| {
    let Some((&pick, rest)) = data.split_first() else { return };
    let (frame, encoding) = if pick & 1 == 0 {
        (WireFrame::Text(String::from_utf8_lossy(rest).into_owned()), Encoding::Json)
    } else {
        (WireFrame::Binary(rest.to_vec()), Encoding::MessagePack)
    };
    let _ = read_client_frame(&frame, encoding, 16 * 1024);
});
