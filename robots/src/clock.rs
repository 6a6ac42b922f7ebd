//! The time a part of the command plane reads, in Unix milliseconds: the wall clock (real
//! arms, a driver rig such as franky-sim, a real camera), or the simulated cell's one clock,
//! which only the lockstep driver (`sim::lockstep`) moves. Stamps, deadlines and the planner's
//! timeouts all read the same clock, so a simulated cell runs on simulated time wherever it
//! would run on wall time on a real one.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Where the simulated cell's clock starts (ms): the same for every run, so that two runs of
/// one seeded scene stamp everything alike (1 s, so that a frame stamped at the start is still
/// "after" time zero).
pub const SIM_START_MS: u64 = 1_000;

/// Where the time comes from.
#[derive(Debug, Clone, Default)]
pub enum Clock {
    /// The system clock.
    #[default]
    Wall,
    /// Simulated time, moved by [`Clock::advance`].
    Simulated(Arc<AtomicU64>),
}

impl Clock {
    /// A simulated clock that starts at `start_ms`.
    pub fn simulated(start_ms: u64) -> Self {
        Self::Simulated(Arc::new(AtomicU64::new(start_ms)))
    }

    /// The time now (Unix ms).
    pub fn now_ms(&self) -> u64 {
        match self {
            Self::Wall => crate::plane::now_ms(),
            Self::Simulated(t) => t.load(Ordering::SeqCst),
        }
    }

    pub fn is_simulated(&self) -> bool {
        matches!(self, Self::Simulated(_))
    }

    /// Move a simulated clock on by `ms` and return the new time; the wall clock moves itself.
    pub fn advance(&self, ms: u64) -> u64 {
        match self {
            Self::Wall => crate::plane::now_ms(),
            Self::Simulated(t) => t.fetch_add(ms, Ordering::SeqCst) + ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_simulated_clock_moves_only_when_advanced_and_is_shared() {
        let clock = Clock::simulated(1_000);
        let copy = clock.clone();
        std::thread::sleep(std::time::Duration::from_millis(5));
        assert_eq!(clock.now_ms(), 1_000);
        assert_eq!(copy.advance(10), 1_010);
        assert_eq!(clock.now_ms(), 1_010);
        assert!(clock.is_simulated() && !Clock::Wall.is_simulated());
        assert!(Clock::Wall.now_ms() > 1_600_000_000_000);
    }
}
