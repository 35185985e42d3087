//! The tick before the slow system: while an agent's tick runs (a
//! latency-critical section), the slow system's threads hold back their
//! next op (CPU backend) or kernel launch (CUDA, with `FASTSLOW_SLOW_QUEUE`),
//! so the tick does not share the cores or the SMs with new slow work; what
//! the slow system was already running finishes, and work waits at most for
//! the tick in progress. Only while the ticks are paced (over the last ~8
//! ticks, the idle time between them at least as long as the ticks, as at
//! 50 ms ticks): in an unpaced loop of back-to-back ticks yielding would
//! starve the slow system, so it does not wait there. The agent owns one gate;
//! its slow-system worker threads are bound to it ([`yield_to`]); ops and
//! launches call [`yield_point`], a no-op on every other thread (the tick's
//! own, and the inline slow work of `Execution::Sync`).

use std::cell::RefCell;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

/// The latency-critical sections of one agent (its ticks), counted.
#[derive(Default)]
pub struct CriticalGate {
    state: Mutex<Sections>,
    closed: Condvar,
}

#[derive(Default)]
struct Sections {
    open: usize,
    /// Sections entered and closed so far.
    entered: u64,
    closed: u64,
    /// When the current run of open sections began, and when the last ended.
    opened_at: Option<Instant>,
    last_closed_at: Option<Instant>,
    /// Moving averages (the last ~8 ticks) of the idle time between ticks
    /// and of their length, in seconds: the duty cycle the slow system sees.
    mean_gap: f64,
    mean_len: f64,
}

/// Weight of the newest tick in the moving averages.
const RECENT: f64 = 1.0 / 8.0;

/// Moves `mean` toward the seconds from `since` to `now` (nothing before
/// the first `since`).
fn blend(mean: &mut f64, since: Option<Instant>, now: Instant) {
    if let Some(t) = since {
        *mean += RECENT * (now.saturating_duration_since(t).as_secs_f64() - *mean);
    }
}

impl Sections {
    /// Ticks leave, on average, at least as much time between them as they
    /// take: the slow system can catch up in the gaps, so it yields.
    /// Back-to-back ticks (an unpaced loop) would starve it: then it does not.
    fn paced(&self) -> bool {
        self.mean_gap >= self.mean_len
    }
}

/// An open section; closes on drop (on every path out of the tick).
pub struct Section<'a>(&'a CriticalGate);

impl CriticalGate {
    /// Opens a section (sections nest).
    pub fn enter(&self) -> Section<'_> {
        let mut s = self.state.lock().unwrap();
        if s.open == 0 {
            let now = Instant::now();
            let since = s.last_closed_at;
            blend(&mut s.mean_gap, since, now);
            s.opened_at = Some(now);
        }
        s.open += 1;
        s.entered += 1;
        Section(self)
    }

    /// Returns once every section open now has closed, or at once when the
    /// ticks are not paced (`Sections::paced`). Sections opened after the
    /// call do not hold it: the waiting work passes after at most the tick
    /// in progress.
    pub fn wait_for_open_sections(&self) {
        let mut s = self.state.lock().unwrap();
        if s.open == 0 || !s.paced() {
            return;
        }
        let target = s.entered;
        while s.closed < target {
            s = self.closed.wait(s).unwrap();
        }
    }
}

impl Drop for Section<'_> {
    fn drop(&mut self) {
        let mut s = self.0.state.lock().unwrap();
        s.open = s.open.saturating_sub(1);
        s.closed += 1;
        if s.open == 0 {
            let now = Instant::now();
            let since = s.opened_at;
            blend(&mut s.mean_len, since, now);
            s.last_closed_at = Some(now);
        }
        self.0.closed.notify_all();
    }
}

thread_local! {
    static YIELD_TO: RefCell<Option<Arc<CriticalGate>>> = const { RefCell::new(None) };
}

/// Binds the calling thread to `gate` (a slow-system thread), or unbinds it.
pub fn yield_to(gate: Option<Arc<CriticalGate>>) {
    YIELD_TO.with(|g| *g.borrow_mut() = gate);
}

/// Waits until the sections open now on the calling thread's gate have
/// closed (at most the tick in progress); returns at once on a thread bound
/// to none.
pub fn yield_point() {
    let gate = YIELD_TO.with(|g| g.borrow().clone());
    if let Some(gate) = gate {
        gate.wait_for_open_sections();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_bound_thread_waits_for_the_section_and_others_do_not() {
        let gate = Arc::new(CriticalGate::default());
        yield_point(); // unbound: returns at once
        let section = gate.enter();
        let g = gate.clone();
        let waiter = std::thread::spawn(move || {
            yield_to(Some(g));
            let t = Instant::now();
            yield_point();
            t.elapsed()
        });
        std::thread::sleep(Duration::from_millis(50));
        yield_point(); // this thread is not bound: no wait, no deadlock
        drop(section);
        let waited = waiter.join().unwrap();
        assert!(waited >= Duration::from_millis(40), "waited {waited:?}");
        // Closed: a bound thread passes straight through.
        yield_to(Some(gate.clone()));
        yield_point();
        yield_to(None);
    }

    #[test]
    fn back_to_back_sections_do_not_hold_the_slow_system() {
        let gate = Arc::new(CriticalGate::default());
        // 30 ms ticks one after the other: not paced.
        for _ in 0..4 {
            let s = gate.enter();
            std::thread::sleep(Duration::from_millis(30));
            drop(s);
        }
        let section = gate.enter();
        let g = gate.clone();
        let waited = std::thread::spawn(move || {
            yield_to(Some(g));
            let t = Instant::now();
            yield_point();
            t.elapsed()
        })
        .join()
        .unwrap();
        drop(section);
        assert!(waited < Duration::from_millis(20), "waited {waited:?}");
    }
}
