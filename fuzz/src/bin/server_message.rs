//! Server -> client: frames fed in order to the protocol client (the one the bot and the browser
//! run) after its hello, so a fuzzed server hello leads on to poses and events. The first byte
//! picks the encoding; frames are separated by 0xFF.
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchwalker_client::protocol::{ClientConfig, ProtocolClient};
use touchwalker_proto::{Encoding, WireFrame};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, rest)) = data.split_first() else { return };
    let encoding = if pick & 1 == 0 { Encoding::Json } else { Encoding::MessagePack };
    let mut client = ProtocolClient::new(ClientConfig { encoding, ..ClientConfig::new("fuzz") });
    let _ = client.hello_frame();
    for (i, part) in rest.split(|&b| b == 0xFF).enumerate() {
        let frame = match encoding {
            Encoding::Json => WireFrame::Text(String::from_utf8_lossy(part).into_owned()),
            Encoding::MessagePack => WireFrame::Binary(part.to_vec()),
        };
        let _ = client.receive(frame, i as f64 * 33.0);
        if client.can_resume() {
            let _ = client.hello_frame();
        }
    }
});
