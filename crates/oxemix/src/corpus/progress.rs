//! Progress of a long stage on stderr: a bar on a terminal or, for logs (a cluster job, a pipe),
//! a line every so often, as text or as JSON. A stage counts on an indicatif bar, drawn or
//! hidden; the lines are read off that bar by a thread of their own, so counting costs the same
//! either way.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;

/// Progress as lines, for stderr that is not a terminal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProgressLines {
    pub every: Duration,
    /// One JSON object a line instead of text.
    pub json: bool,
}

/// How a stage shows its progress.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Progress {
    #[default]
    Off,
    /// A bar on stderr (a terminal).
    Bar,
    /// A line every so often, and one at the end.
    Lines(ProgressLines),
}

/// A stage's progress: count on it as on a [`ProgressBar`]. Dropped, it clears its bar, or
/// prints its last line.
pub struct Stage {
    bar: ProgressBar,
    stop: Arc<AtomicBool>,
    printer: Option<std::thread::JoinHandle<()>>,
}

impl Stage {
    /// The progress of `what` (the command: "latents"), counting `total` `unit`s ("episodes");
    /// `template` is the bar's indicatif template.
    pub fn new(
        progress: Progress,
        what: &'static str,
        unit: &'static str,
        total: u64,
        template: &str,
    ) -> Stage {
        let target = if progress == Progress::Bar {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(total), target);
        if let Ok(style) = ProgressStyle::with_template(template) {
            bar.set_style(style.progress_chars("=> "));
        }
        let stop = Arc::new(AtomicBool::new(false));
        let printer = match progress {
            Progress::Lines(lines) => {
                let (bar, stop) = (bar.clone(), stop.clone());
                let start = Instant::now();
                Some(std::thread::spawn(move || {
                    let mut last = Instant::now();
                    loop {
                        let stopping = stop.load(Ordering::Relaxed);
                        if stopping || last.elapsed() >= lines.every {
                            last = Instant::now();
                            eprintln!("{}", line(what, unit, &bar, start.elapsed(), lines.json));
                        }
                        if stopping {
                            return;
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                }))
            }
            _ => None,
        };
        Stage { bar, stop, printer }
    }
}

impl std::ops::Deref for Stage {
    type Target = ProgressBar;

    fn deref(&self) -> &ProgressBar {
        &self.bar
    }
}

impl Drop for Stage {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(p) = self.printer.take() {
            let _ = p.join();
        }
        self.bar.finish_and_clear();
    }
}

/// `1h02m03s`.
pub fn clock(s: u64) -> String {
    format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
}

/// One progress line of `bar`, `elapsed` into the stage:
/// `oxemix latents: 12/40 episodes (30%), 2.4 episodes/s, elapsed 0h00m05s, ETA 0h00m12s`, or
/// the same as a JSON object.
pub fn line(what: &str, unit: &str, bar: &ProgressBar, elapsed: Duration, json: bool) -> String {
    let (done, total) = (bar.position(), bar.length().unwrap_or(0));
    let rate = done as f64 / elapsed.as_secs_f64().max(1e-9);
    let eta = (done > 0 && done < total).then(|| ((total - done) as f64 / rate).round() as u64);
    // What the stage says besides its count (the trainer: its loss).
    let message = bar.message();
    if json {
        let mut v = json!({"stage": what, "done": done, "total": total, "unit": unit,
            "per_second": rate, "elapsed_s": elapsed.as_secs(), "eta_s": eta});
        if !message.is_empty() {
            v["message"] = json!(message);
        }
        return v.to_string();
    }
    format!(
        "oxemix {what}: {done}/{total} {unit} ({:.0}%), {rate:.1} {unit}/s, elapsed {}{}{}",
        100.0 * done as f64 / total.max(1) as f64,
        clock(elapsed.as_secs()),
        eta.map_or(String::new(), |e| format!(", ETA {}", clock(e))),
        if message.is_empty() {
            String::new()
        } else {
            format!(", {message}")
        }
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_say_how_far_how_fast_and_how_long_to_go() {
        let bar = ProgressBar::hidden();
        bar.set_length(40);
        bar.set_position(10);
        let text = line("latents", "episodes", &bar, Duration::from_secs(5), false);
        assert_eq!(
            text,
            "oxemix latents: 10/40 episodes (25%), 2.0 episodes/s, elapsed 0h00m05s, ETA 0h00m15s"
        );
        let v: serde_json::Value = serde_json::from_str(&line(
            "merge",
            "episodes",
            &bar,
            Duration::from_secs(5),
            true,
        ))
        .unwrap_or_default();
        assert_eq!(v["stage"], "merge");
        assert_eq!(v["done"], 10);
        assert_eq!(v["eta_s"], 15);
        bar.set_position(40);
        assert!(!line("x", "steps", &bar, Duration::from_secs(5), false).contains("ETA"));
    }
}
