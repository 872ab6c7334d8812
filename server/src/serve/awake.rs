//! Keeping the processors awake while the server is busy: a Linux PM QoS request (a zero CPU
//! wake-up latency written to `/dev/cpu_dma_latency`, held as long as the file stays open) taken
//! once a realtime tick steps `keep_awake_sessions` sessions or more, and given back when no tick
//! has for [`HOLD`]. Idle processors then poll instead of sleeping: on machines whose processors
//! come back from sleep slow (a virtual machine's halted vCPU, a deep C-state) every session-tick
//! costs a fifth less CPU (`docs/performance.md`, sixth round), at the price of the idle
//! processors' power. Where the file cannot be opened (no permission, not Linux) the server says
//! so once and goes on without.

use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use tracing::{info, warn};

/// The kernel's CPU latency request file.
pub const CPU_LATENCY_DEVICE: &str = "/dev/cpu_dma_latency";

/// How long the request is kept after the last busy tick: a pause in a study (everyone reading a
/// task card) does not let the processors sleep and wake again every few ticks.
pub const HOLD: Duration = Duration::from_secs(5);

/// The stepper's keeper of the request.
pub(crate) struct KeepAwake {
    /// Realtime sessions stepped in one tick from which the request is taken; 0: never.
    from_sessions: usize,
    device: PathBuf,
    request: Option<File>,
    last_busy: Option<Instant>,
    /// The device could not be opened: not tried again.
    unavailable: bool,
}

impl KeepAwake {
    /// A keeper that takes the request from `from_sessions` sessions a tick (0: never).
    pub fn new(from_sessions: usize) -> Self {
        Self::with_device(from_sessions, PathBuf::from(CPU_LATENCY_DEVICE))
    }

    /// The same with another request file (tests).
    pub fn with_device(from_sessions: usize, device: PathBuf) -> Self {
        Self { from_sessions, device, request: None, last_busy: None, unavailable: false }
    }

    /// Whether the request is held.
    pub fn is_held(&self) -> bool {
        self.request.is_some()
    }

    /// A realtime tick stepped `sessions` sessions at `now`.
    pub fn observe(&mut self, sessions: usize, now: Instant) {
        if self.from_sessions == 0 || self.unavailable {
            return;
        }
        if sessions >= self.from_sessions {
            self.last_busy = Some(now);
            if self.request.is_none() {
                self.take(sessions);
            }
        } else if self.request.is_some() && self.last_busy.is_none_or(|busy| now.duration_since(busy) >= HOLD) {
            self.request = None;
            info!(
                "fewer than {} sessions a tick for {} s: the processors may sleep again",
                self.from_sessions,
                HOLD.as_secs()
            );
        }
    }

    fn take(&mut self, sessions: usize) {
        let opened = File::options().write(true).open(&self.device);
        match opened.and_then(|mut file| file.write_all(&0_i32.to_ne_bytes()).map(|()| file)) {
            Ok(file) => {
                self.request = Some(file);
                info!(
                    "{sessions} sessions a tick: keeping the processors awake while the load lasts ({})",
                    self.device.display()
                );
            }
            Err(e) => {
                self.unavailable = true;
                warn!(
                    "cannot keep the processors awake under load ({}: {e}); each session then costs more CPU \
                     where idle processors sleep deeply (docs/performance.md; keep_awake_sessions = 0 turns this off)",
                    self.device.display()
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file standing in for the kernel's request file (what is written to it is checked).
    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("touchwalker-awake-{name}-{}", std::process::id()))
    }

    #[test]
    fn the_request_is_taken_under_load_and_given_back_after_the_hold() {
        let device = scratch("request");
        std::fs::write(&device, b"").unwrap();
        let mut awake = KeepAwake::with_device(64, device.clone());
        let start = Instant::now();
        awake.observe(63, start);
        assert!(!awake.is_held(), "below the threshold");
        awake.observe(64, start);
        assert!(awake.is_held());
        assert_eq!(std::fs::read(&device).unwrap(), 0_i32.to_ne_bytes(), "a zero latency written");
        awake.observe(0, start + HOLD / 2);
        assert!(awake.is_held(), "kept through a short lull");
        awake.observe(200, start + HOLD);
        awake.observe(3, start + HOLD + HOLD / 2);
        assert!(awake.is_held(), "the hold counts from the last busy tick");
        awake.observe(3, start + HOLD * 2);
        assert!(!awake.is_held(), "given back after the hold");
        let _ = std::fs::remove_file(&device);
    }

    #[test]
    fn a_device_that_cannot_be_opened_leaves_the_server_as_it_was() {
        let mut awake = KeepAwake::with_device(1, scratch("missing").join("cpu_dma_latency"));
        awake.observe(10, Instant::now());
        assert!(!awake.is_held());
        assert!(awake.unavailable, "not tried again every tick");
        let mut off = KeepAwake::with_device(0, scratch("never"));
        off.observe(10_000, Instant::now());
        assert!(!off.is_held(), "0 turns it off");
    }
}
