//! The settings file (`serve --config`): TOML parsed, keys and values checked.
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchwalker_server::serve::untrusted::read_settings;

fuzz_target!(|data: &[u8]| {
    let _ = read_settings(&String::from_utf8_lossy(data));
});
