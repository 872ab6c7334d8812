//! A real motion server (the release binary with the shipped model) as a child process, for the
//! client's end-to-end tests.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, mpsc};
use std::time::Duration;

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Held by each test that runs a server, so they run one at a time: a realtime server measured
/// while another test's lockstep bot saturates both cores would skip ticks.
pub fn one_at_a_time() -> MutexGuard<'static, ()> {
    static TURN: Mutex<()> = Mutex::new(());
    TURN.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running `touchwalker-server serve`, killed on drop.
pub struct Server {
    child: Child,
    /// `127.0.0.1:port`.
    pub address: String,
}

impl Server {
    /// Starts the server on a free loopback port with extra `serve` flags and waits until it listens.
    pub fn start(extra: &[&str]) -> Server {
        let binary = server_binary();
        let mut child = Command::new(&binary)
            .current_dir(repo())
            .args(["serve", "--listen", "127.0.0.1:0", "--log-level", "info"])
            .args(extra)
            .env("NO_COLOR", "1")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", binary.display()));
        let stderr = child.stderr.take().expect("piped stderr");
        let (found, address) = mpsc::channel();
        std::thread::spawn(move || {
            let mut found = Some(found);
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(rest) = line.split("address=").nth(1)
                    && let Some(sender) = found.take()
                {
                    let _ = sender.send(rest.split_whitespace().next().unwrap_or_default().to_owned());
                }
                eprintln!("[server] {line}");
            }
        });
        let address = address.recv_timeout(Duration::from_secs(60)).expect("the server starts listening within 60 s");
        Server { child, address }
    }

    /// The session URL.
    pub fn ws_url(&self) -> String {
        format!("ws://{}/ws", self.address)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The server binary beside this test's (`target/<profile>/`), or `TOUCHWALKER_SERVER`.
fn server_binary() -> PathBuf {
    if let Some(path) = std::env::var_os("TOUCHWALKER_SERVER") {
        return PathBuf::from(path);
    }
    let exe = std::env::current_exe().expect("the test's own path");
    let profile_dir = exe.parent().and_then(Path::parent).expect("target/<profile>/deps/<test>");
    let binary = profile_dir.join("touchwalker-server");
    assert!(
        binary.exists(),
        "{} not found: build it first (`cargo build --release -p touchwalker-server`) or set TOUCHWALKER_SERVER",
        binary.display()
    );
    binary
}
