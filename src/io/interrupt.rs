//! Ctrl-C and SIGTERM for long commands: the first one raises a flag that the work checks at safe points
//! (after a training step, between test views), so the run stops with a checkpoint; a second one ends
//! the process at once. A command stopped so exits with 128 + the signal's number, as a shell reports a
//! process killed by it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use anyhow::{Context, Result};

/// The error of work that stopped because its interrupt flag was raised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interrupted {
    /// The signal that raised the flag (0 when raised another way).
    pub signal: i32,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.signal {
            signal_hook::consts::SIGINT => write!(f, "interrupted (Ctrl-C)"),
            signal_hook::consts::SIGTERM => write!(f, "interrupted (SIGTERM)"),
            0 => write!(f, "interrupted"),
            s => write!(f, "interrupted (signal {s})"),
        }
    }
}

impl std::error::Error for Interrupted {}

impl Interrupted {
    /// The process exit code of a command stopped by this interruption.
    pub fn exit_code(&self) -> i32 {
        if self.signal > 0 { 128 + self.signal } else { 130 }
    }
}

/// The flag Ctrl-C and SIGTERM raise, and which signal did.
pub struct InterruptFlag {
    pub raised: Arc<AtomicBool>,
    signal: Arc<AtomicUsize>,
}

impl InterruptFlag {
    /// Routes Ctrl-C and SIGTERM to a new flag (a second signal while it is raised ends the process).
    pub fn install() -> Result<InterruptFlag> {
        let raised = Arc::new(AtomicBool::new(false));
        let signal = Arc::new(AtomicUsize::new(0));
        for s in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            // Registered first, so it runs while the flag is still down for the first signal.
            signal_hook::flag::register_conditional_shutdown(s, 128 + s, raised.clone())
                .context("cannot install the Ctrl-C and SIGTERM handlers")?;
            signal_hook::flag::register_usize(s, signal.clone(), s as usize)
                .context("cannot install the Ctrl-C and SIGTERM handlers")?;
            signal_hook::flag::register(s, raised.clone())
                .context("cannot install the Ctrl-C and SIGTERM handlers")?;
        }
        Ok(InterruptFlag { raised, signal })
    }

    pub fn is_raised(&self) -> bool {
        self.raised.load(Ordering::SeqCst)
    }

    /// Blocks until the flag is raised (a server's main thread, waiting for Ctrl-C).
    pub fn wait(&self) {
        while !self.is_raised() {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }

    /// What stopped the work.
    pub fn interrupted(&self) -> Interrupted {
        Interrupted {
            signal: self.signal.load(Ordering::SeqCst) as i32,
        }
    }
}

/// `Err(Interrupted)` when `flag` is raised: for loops that stop between items.
pub fn check(flag: Option<&AtomicBool>) -> Result<()> {
    if flag.is_some_and(|f| f.load(Ordering::SeqCst)) {
        return Err(Interrupted { signal: 0 }.into());
    }
    Ok(())
}
