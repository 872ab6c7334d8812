//! What every layer of the server takes from the operating system and the standard library the
//! same way: the wall clock ([`now_ms`], [`wall_ms`] with its fraction), random bytes ([`random_hex`], which stops the process
//! rather than hand out guessable ids or tokens), and a mutex whose holder panicked ([`lock`]).

use std::sync::{Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

/// The server's clock, ms since the Unix epoch (0 for a clock before it).
pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX)).unwrap_or(0)
}

/// The server's clock, ms since the Unix epoch with its fraction (0 for a clock before it).
pub fn wall_ms() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

/// `bytes` random bytes from the operating system, as lowercase hex.
///
/// # Panics
/// If the operating system's random source fails: a server that hands out bearer tokens cannot
/// go on in any meaningful way, and must not issue guessable ones.
pub fn random_hex(bytes: usize) -> String {
    let mut buf = vec![0u8; bytes];
    if let Err(e) = getrandom::fill(&mut buf) {
        panic!("the operating system's random source failed: {e}");
    }
    buf.iter().map(|b| format!("{b:02x}")).collect()
}

/// Locks a mutex, taking the data even if a holder panicked (the server's critical sections
/// leave their data consistent: each is a plain assignment or a whole-value update).
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_hex_is_lowercase_hex_of_the_length_asked_and_differs() {
        let (a, b) = (random_hex(16), random_hex(16));
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()), "{a}");
        assert_ne!(a, b);
    }

    #[test]
    fn a_poisoned_lock_still_gives_its_data() {
        let m = std::sync::Arc::new(Mutex::new(1));
        let held = std::sync::Arc::clone(&m);
        let _ = std::thread::spawn(move || {
            let _guard = held.lock().unwrap();
            panic!("a holder panics");
        })
        .join();
        assert!(m.is_poisoned());
        assert_eq!(*lock(&m), 1);
    }
}
