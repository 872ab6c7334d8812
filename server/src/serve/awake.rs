//! Keeping the processors awake while the server is busy: a Linux PM QoS request (a zero CPU
//! wake-up latency written to `/dev/cpu_dma_latency`, held as long as the file stays open) taken
//! once a realtime tick steps `keep_awake_sessions` sessions or more, and given back when no tick
//! has for [`HOLD`]. Idle processors then poll instead of sleeping: on machines whose processors
//! come back from sleep slow (a virtual machine's halted vCPU, a deep C-state) every session-tick
//! costs about a fifth less CPU (`docs/performance.md`), at the price of the idle
//! processors' power. Where the file cannot be opened (no permission, not Linux), or no cpuidle
//! driver runs the idle processors (the request would change nothing), the server says so once
//! and goes on without.

use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use tracing::{info, warn};

/// The kernel's CPU latency request file.
pub const CPU_LATENCY_DEVICE: &str = "/dev/cpu_dma_latency";

/// The kernel's idle driver: "none" (or no file) when idle processors halt whatever is requested.
pub const IDLE_DRIVER: &str = "/sys/devices/system/cpu/cpuidle/current_driver";

/// How long the request is kept after the last busy tick: a pause in a study (everyone reading a
/// task card) does not let the processors sleep and wake again every few ticks.
pub const HOLD: Duration = Duration::from_secs(5);

/// The stepper's keeper of the request.
pub(crate) struct KeepAwake {
    /// Realtime sessions stepped in one tick from which the request is taken; 0: never.
    from_sessions: usize,
    device: PathBuf,
    idle_driver: PathBuf,
    request: Option<File>,
    last_busy: Option<Instant>,
    /// The device could not be opened, or no cpuidle driver would heed it: not tried again.
    unavailable: bool,
}

impl KeepAwake {
    /// A keeper that takes the request from `from_sessions` sessions a tick (0: never).
    pub fn new(from_sessions: usize) -> Self {
        Self::with_files(from_sessions, PathBuf::from(CPU_LATENCY_DEVICE), PathBuf::from(IDLE_DRIVER))
    }

    /// The same with another request file and idle driver file (tests).
    pub fn with_files(from_sessions: usize, device: PathBuf, idle_driver: PathBuf) -> Self {
        Self { from_sessions, device, idle_driver, request: None, last_busy: None, unavailable: false }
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
        let driver = std::fs::read_to_string(&self.idle_driver).map(|d| d.trim().to_owned());
        if driver.as_deref().map_or(true, |d| d.is_empty() || d == "none") {
            self.unavailable = true;
            info!(
                "{sessions} sessions a tick: no cpuidle driver runs the idle processors ({}: {}), so a CPU latency \
                 request would change nothing; not taken",
                self.idle_driver.display(),
                driver.unwrap_or_else(|e| e.to_string())
            );
            return;
        }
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

    /// A file standing in for the kernel's idle driver file, reading `driver`.
    fn idle_driver(name: &str, driver: &str) -> PathBuf {
        let path = scratch(&format!("driver-{name}"));
        std::fs::write(&path, format!("{driver}\n")).unwrap();
        path
    }

    #[test]
    fn the_request_is_taken_under_load_and_given_back_after_the_hold() {
        let device = scratch("request");
        std::fs::write(&device, b"").unwrap();
        let mut awake = KeepAwake::with_files(64, device.clone(), idle_driver("request", "haltpoll"));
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
        let driver = idle_driver("missing", "acpi_idle");
        let mut awake = KeepAwake::with_files(1, scratch("missing").join("cpu_dma_latency"), driver.clone());
        awake.observe(10, Instant::now());
        assert!(!awake.is_held());
        assert!(awake.unavailable, "not tried again every tick");
        let mut off = KeepAwake::with_files(0, scratch("never"), driver);
        off.observe(10_000, Instant::now());
        assert!(!off.is_held(), "0 turns it off");
    }

    #[test]
    fn without_a_cpuidle_driver_the_request_is_not_taken() {
        let device = scratch("no-driver");
        std::fs::write(&device, b"").unwrap();
        for driver in [idle_driver("none", "none"), scratch("no-driver-file")] {
            let mut awake = KeepAwake::with_files(1, device.clone(), driver);
            awake.observe(10, Instant::now());
            assert!(!awake.is_held(), "the idle processors halt whatever is requested");
            assert!(awake.unavailable);
        }
        assert_eq!(std::fs::read(&device).unwrap(), b"", "nothing written");
        let _ = std::fs::remove_file(&device);
    }
}
