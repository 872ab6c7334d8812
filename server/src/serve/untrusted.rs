//! The server's readers of bytes from outside, each as one function from bytes to a checked value
//! or the error a client or operator would see. The fuzz targets (`fuzz/`) and their regression
//! tests call these, so what is fuzzed is exactly what the server runs.

use std::path::Path;

use touchwalker_proto::{ClientMessage, Condition, Encoding, WireFrame};

use super::adapter::{InputCheck, input_from_wire, relocation_from_wire};
use super::config::{Config, ConfigError};

/// Reads a client frame as a session would: the size limit, the decoder, then the input checks
/// of both conditions (or the mark's, or the move's). `Ok` when a session would apply or record it.
pub fn read_client_frame(frame: &WireFrame, encoding: Encoding, max_message_bytes: usize) -> Result<(), String> {
    if frame.len() > max_message_bytes {
        return Err(format!("a message of {} bytes exceeds the limit of {max_message_bytes} bytes", frame.len()));
    }
    let message: ClientMessage = touchwalker_proto::decode(frame, encoding).map_err(|e| e.to_string())?;
    match message {
        ClientMessage::Input(input) => {
            let mut accepted = 0;
            for condition in [Condition::Touchwalker, Condition::Joystick] {
                let check = InputCheck { condition, last_seq: Some(3), latest_tick: 100, max_foot_distance_m: 1.5 };
                if input_from_wire(&input, check).is_ok() {
                    accepted += 1;
                }
            }
            if accepted == 0 { Err("refused in both conditions".into()) } else { Ok(()) }
        }
        ClientMessage::Mark(mark) => mark.validate(),
        ClientMessage::Move(wire) => relocation_from_wire(&wire).map(|_| ()).map_err(|e| e.message),
        ClientMessage::ClockEcho(echo) => echo.validate(),
        ClientMessage::Hello(_) | ClientMessage::Bye(_) => Ok(()),
    }
}

/// Reads a settings file's text as `serve --config` would (then checks the merged settings).
pub fn read_settings(text: &str) -> Result<Config, ConfigError> {
    Config::from_file_text(text, Path::new("fuzzed.toml"))
}
