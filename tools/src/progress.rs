//! A progress line on stderr, with rate and ETA, drawn only on a terminal and only once a
//! run has lasted a second (short runs and pipes see nothing).

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// Runs shorter than this draw nothing.
const QUIET_FOR: Duration = Duration::from_secs(1);
/// Redraws at most this often.
const REDRAW: Duration = Duration::from_millis(100);

/// A progress line for `total` steps (or an unknown number).
pub struct Progress {
    label: String,
    total: Option<u64>,
    done: u64,
    start: Instant,
    last: Option<Instant>,
    terminal: bool,
}

impl Progress {
    /// A progress line labelled `label`; drawn only if stderr is a terminal.
    pub fn new(label: impl Into<String>, total: Option<u64>) -> Progress {
        Progress {
            label: label.into(),
            total,
            done: 0,
            start: Instant::now(),
            last: None,
            terminal: std::io::stderr().is_terminal(),
        }
    }

    /// Changes the label (a new phase of the same run).
    pub fn set_label(&mut self, label: impl Into<String>) {
        self.label = label.into();
    }

    /// One step done.
    pub fn tick(&mut self) {
        self.done += 1;
        let now = Instant::now();
        if should_draw(self.terminal, now - self.start, self.last.map(|l| now - l)) {
            self.last = Some(now);
            let line = render(&self.label, self.done, self.total, now - self.start);
            let mut e = std::io::stderr().lock();
            let _ = write!(e, "\r\x1b[2K{line}");
            let _ = e.flush();
        }
    }

    /// Erases the line if one is drawn (before printing something else); the next tick
    /// draws it again.
    pub fn clear(&mut self) {
        if self.last.take().is_some() {
            let mut e = std::io::stderr().lock();
            let _ = write!(e, "\r\x1b[2K");
            let _ = e.flush();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.clear();
    }
}

/// Whether to draw: on a terminal, after the first second, at most every 100 ms.
pub fn should_draw(terminal: bool, elapsed: Duration, since_last: Option<Duration>) -> bool {
    terminal && elapsed >= QUIET_FOR && since_last.is_none_or(|d| d >= REDRAW)
}

/// `label  12/100  3.4/s  ETA 26 s` (no total: no ETA).
pub fn render(label: &str, done: u64, total: Option<u64>, elapsed: Duration) -> String {
    let secs = elapsed.as_secs_f64().max(1e-9);
    let rate = done as f64 / secs;
    match total {
        Some(t) => {
            let left = t.saturating_sub(done) as f64 / rate.max(1e-9);
            format!("{label}  {done}/{t}  {rate:.1}/s  ETA {}", clock(left))
        }
        None => format!("{label}  {done}  {rate:.1}/s  {}", clock(secs)),
    }
}

/// Seconds as `42 s`, `3 min 05 s` or `2 h 07 min`.
fn clock(s: f64) -> String {
    let s = s.round() as u64;
    match s {
        0..=59 => format!("{s} s"),
        60..=3599 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_and_eta() {
        let line = render("calibrating", 25, Some(100), Duration::from_secs(5));
        assert_eq!(line, "calibrating  25/100  5.0/s  ETA 15 s");
        assert_eq!(render("x", 1, Some(61), Duration::from_secs(1)), "x  1/61  1.0/s  ETA 1 min 00 s");
        assert_eq!(render("runs", 10, None, Duration::from_secs(2)), "runs  10  5.0/s  2 s");
    }

    #[test]
    fn drawn_only_on_a_terminal_after_a_second() {
        let s = Duration::from_secs;
        assert!(!should_draw(false, s(10), None), "never when stderr is not a terminal");
        assert!(!should_draw(true, Duration::from_millis(999), None), "not in the first second");
        assert!(should_draw(true, s(1), None));
        assert!(!should_draw(true, s(2), Some(Duration::from_millis(50))), "throttled");
        assert!(should_draw(true, s(2), Some(Duration::from_millis(100))));
    }
}
