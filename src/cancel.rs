//! Cooperative cancellation for long-running numerical loops.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A cheap, clonable flag checked inside long loops (Lanczos, EM, refinement).
///
/// A server sets it when a client disconnects, a deadline passes or a job is cancelled; the
/// loop that sees it returns a `Cancelled` error at its next check.
#[derive(Clone, Debug, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}
