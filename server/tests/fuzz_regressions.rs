//! Every input the fuzzers ever failed on (`fuzz/regressions/<target>/`), and every seed
//! (`fuzz/seeds/<target>/`), fed to the same readers as the fuzz targets (`fuzz/src/bin/`): each
//! must return, with a value or an error, without panicking. A crash found by `scripts/fuzz.sh`
//! becomes a regression by copying its input from `fuzz/artifacts/<target>/` into
//! `fuzz/regressions/<target>/`.

use std::path::{Path, PathBuf};

use touchwalker_client::protocol::feed_untrusted_frames;
use touchwalker_client::trace::TouchTrace;
use touchwalker_motion::bvh::read_bvh_str;
use touchwalker_proto::{Encoding, WireFrame};
use touchwalker_server::serve::untrusted::{read_client_frame, read_settings};

fn client_message(data: &[u8]) {
    let Some((&pick, rest)) = data.split_first() else { return };
    let (frame, encoding) = if pick & 1 == 0 {
        (WireFrame::Text(String::from_utf8_lossy(rest).into_owned()), Encoding::Json)
    } else {
        (WireFrame::Binary(rest.to_vec()), Encoding::MessagePack)
    };
    let _ = read_client_frame(&frame, encoding, 16 * 1024);
}

fn bvh(data: &[u8]) {
    if let Ok(bvh) = read_bvh_str(&String::from_utf8_lossy(data), "fuzzed.bvh") {
        let _ = bvh.to_motion(0.01);
    }
}

fn touch_trace(data: &[u8]) {
    if let Ok(trace) = TouchTrace::parse(&String::from_utf8_lossy(data)) {
        let _ = trace.sample(trace.duration_secs() / 2.0);
        let _ = trace.to_jsonl();
    }
}

fn settings(data: &[u8]) {
    let _ = read_settings(&String::from_utf8_lossy(data));
}

/// A fuzz target's reader of one input.
type Reader = fn(&[u8]);

/// Each target's reader, by its fuzz target's name.
const TARGETS: &[(&str, Reader)] = &[
    ("client_message", client_message),
    ("server_message", feed_untrusted_frames),
    ("bvh", bvh),
    ("touch_trace", touch_trace),
    ("settings", settings),
];

fn inputs(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|entries| entries.flatten().map(|e| e.path()).filter(|p| p.is_file()).collect())
        .unwrap_or_default();
    files.sort();
    files
}

#[test]
fn every_target_with_regressions_has_a_reader_here() {
    let regressions = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions");
    for dir in inputs_or_dirs(&regressions) {
        let name = dir.file_name().and_then(|s| s.to_str()).unwrap_or_default().to_owned();
        assert!(TARGETS.iter().any(|(t, _)| *t == name), "fuzz/regressions/{name} has no reader in this test");
    }
}

fn inputs_or_dirs(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|entries| entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect())
        .unwrap_or_default()
}

#[test]
fn past_crashes_and_seeds_are_read_without_panicking() {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut read = 0;
    for (target, reader) in TARGETS {
        for kind in ["regressions", "seeds"] {
            for file in inputs(&fuzz.join(kind).join(target)) {
                let data = std::fs::read(&file).unwrap();
                let outcome = std::panic::catch_unwind(|| reader(&data));
                assert!(outcome.is_ok(), "{target} panicked on {}", file.display());
                read += 1;
            }
        }
    }
    assert!(read >= TARGETS.len(), "only {read} inputs: are fuzz/seeds/ there?");
}
