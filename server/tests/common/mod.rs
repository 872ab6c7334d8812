//! Helpers shared by the command-line and runtime tests: where the repository and the data are,
//! and fresh temporary directories.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A clip of the Bandai-Namco data beside the checkout (`../shared/data`).
pub fn data(name: &str) -> PathBuf {
    repo().join("../shared/data/bandai-namco-locomotion").join(name)
}

/// An empty directory of its own for one test.
pub fn tempdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("touchwalker-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temporary directory");
    dir
}
