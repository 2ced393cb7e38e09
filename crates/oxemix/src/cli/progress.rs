//! The binary's observers of a running stage (`oxemix::corpus::progress`): a bar on a terminal
//! (one for the whole stage and one for each of the few datasets in flight), lines every so
//! often for logs, as text or as JSON (`docs/PROGRESS.md`, schema `oxemix-progress/1`), or
//! only what must be read (quarantined episodes, notices). Whatever the mode, a stage's last
//! line is printed when it ends.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use oxemix::corpus::progress::{Event, Observer, Part, Report, Start};
use serde_json::{json, Value};

/// The version of the JSON progress lines (`docs/PROGRESS.md`).
pub(crate) const SCHEMA: &str = "oxemix-progress/1";

/// How a command shows its progress on stderr.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Mode {
    /// Only quarantined episodes and notices.
    Off,
    /// Bars (a terminal).
    Bar,
    /// A line every `every`, and one when each stage ends; JSON objects with `json`.
    Lines { every: Duration, json: bool },
}

/// The report a command's library call makes to the observer of `mode`.
pub(crate) fn report(mode: Mode) -> Report {
    match mode {
        Mode::Off => Report::to(Arc::new(Notices)),
        Mode::Bar => Report::to(Arc::new(Bars::default())),
        Mode::Lines { every, json } => Report::to(Arc::new(Lines::new(every, json))),
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Prints what must be read, and nothing else.
struct Notices;

impl Observer for Notices {
    fn event(&self, event: Event<'_>) {
        if let Some(text) = notice_text(&event) {
            eprintln!("{text}");
        }
    }
}

/// A quarantined episode or a notice, as a line of text.
fn notice_text(event: &Event<'_>) -> Option<String> {
    match event {
        Event::Quarantined { origin, reason, .. } => {
            Some(format!("quarantined {origin}: {reason}"))
        }
        Event::Notice { text } => Some(text.to_string()),
        _ => None,
    }
}

/// A stage's counts, as the line observer keeps them.
struct Counts {
    start: Start,
    began: Instant,
    done: u64,
    frames: u64,
    quarantined: u64,
    message: String,
}

impl Counts {
    fn new(start: &Start) -> Counts {
        Counts {
            start: start.clone(),
            began: Instant::now(),
            done: start.done,
            frames: 0,
            quarantined: 0,
            message: String::new(),
        }
    }

    fn count(&mut self, event: &Event<'_>) {
        match *event {
            Event::Advance { n, frames, .. } => {
                self.done = self.done.saturating_add(n);
                self.frames = self.frames.saturating_add(frames);
            }
            Event::Position { done } => self.done = done,
            Event::Quarantined { .. } => self.quarantined += 1,
            Event::Message { text } => self.message = text.to_string(),
            _ => {}
        }
    }

    /// The stage's line at `elapsed`: text, or (`json`) one object of the schema, `event` being
    /// `progress` or `finish`.
    fn line(&self, elapsed: Duration, json: bool, event: &str) -> String {
        let s = &self.start;
        let secs = elapsed.as_secs_f64().max(1e-9);
        // The rate of this run: what a resumed stage had done before does not count.
        let rate = self.done.saturating_sub(s.done) as f64 / secs;
        let fps = self.frames as f64 / secs;
        let eta = (rate > 0.0 && self.done < s.total && s.total > 0)
            .then(|| ((s.total - self.done) as f64 / rate).round() as u64);
        if json {
            let mut v: Value = json!({"schema": SCHEMA, "event": event, "command": s.command,
                "stage": s.stage, "unit": s.unit, "done": self.done, "total": s.total,
                "per_second": rate, "frames": self.frames, "frames_per_second": fps,
                "quarantined": self.quarantined, "elapsed_s": elapsed.as_secs(), "eta_s": eta});
            if !self.message.is_empty() {
                v["message"] = json!(self.message);
            }
            return v.to_string();
        }
        let stage = if s.stage == s.command {
            String::new()
        } else {
            format!("{} ", s.stage)
        };
        let mut extra = String::new();
        if self.frames > 0 {
            extra += &format!(", {fps:.0} frames/s");
        }
        if self.quarantined > 0 {
            extra += &format!(", {} quarantined", self.quarantined);
        }
        // A stage that does not know its total before it reads (an RLDS convert) counts alone.
        let of = if s.total == 0 && self.done > 0 {
            format!(" {}", s.unit)
        } else {
            format!(
                "/{} {} ({:.0}%)",
                s.total,
                s.unit,
                100.0 * self.done as f64 / s.total.max(1) as f64
            )
        };
        format!(
            "oxemix {}: {stage}{}{of}, {rate:.1} {}/s{extra}, elapsed {}{}{}",
            s.command,
            self.done,
            s.unit,
            clock(elapsed.as_secs()),
            eta.map_or(String::new(), |e| format!(", ETA {}", clock(e))),
            if self.message.is_empty() {
                String::new()
            } else {
                format!(", {}", self.message)
            }
        )
    }
}

/// `1h02m03s`.
pub(crate) fn clock(s: u64) -> String {
    format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
}

/// A line every `every` while a stage runs, and its last when it ends.
struct Lines {
    every: Duration,
    json: bool,
    counts: Arc<Mutex<Option<Counts>>>,
    stop: Arc<AtomicBool>,
    printer: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Lines {
    fn new(every: Duration, json: bool) -> Lines {
        Lines {
            every,
            json,
            counts: Arc::new(Mutex::new(None)),
            stop: Arc::new(AtomicBool::new(false)),
            printer: Mutex::new(None),
        }
    }

    /// Stops the running stage's printer and prints its last line.
    fn finish(&self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(p) = lock(&self.printer).take() {
            let _ = p.join();
        }
        if let Some(c) = lock(&self.counts).take() {
            eprintln!("{}", c.line(c.began.elapsed(), self.json, "finish"));
        }
    }
}

impl Observer for Lines {
    fn event(&self, event: Event<'_>) {
        match event {
            Event::Start(start) => {
                self.finish();
                *lock(&self.counts) = Some(Counts::new(start));
                self.stop.store(false, Ordering::Relaxed);
                let (counts, stop) = (self.counts.clone(), self.stop.clone());
                let (every, json) = (self.every, self.json);
                *lock(&self.printer) = Some(std::thread::spawn(move || {
                    let mut last = Instant::now();
                    while !stop.load(Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(20).min(every));
                        if last.elapsed() >= every {
                            last = Instant::now();
                            if let Some(c) = lock(&counts).as_ref() {
                                eprintln!("{}", c.line(c.began.elapsed(), json, "progress"));
                            }
                        }
                    }
                }));
            }
            Event::Finish => self.finish(),
            other => {
                if let Some(c) = lock(&self.counts).as_mut() {
                    c.count(&other);
                }
                if let Some(text) = notice_text(&other) {
                    if self.json {
                        eprintln!("{}", notice_json(&other, &text));
                    } else {
                        eprintln!("{text}");
                    }
                }
            }
        }
    }
}

/// A quarantined episode or a notice as one JSON object of the schema.
fn notice_json(event: &Event<'_>, text: &str) -> Value {
    match event {
        Event::Quarantined { origin, reason, .. } => {
            json!({"schema": SCHEMA, "event": "quarantined", "origin": origin, "reason": reason})
        }
        _ => json!({"schema": SCHEMA, "event": "notice", "text": text}),
    }
}

/// How many datasets in flight get a bar of their own beside the stage's.
const PART_BARS: usize = 4;

/// Bars on a terminal: one for the stage, and one for each of the first few datasets in flight.
#[derive(Default)]
struct Bars {
    state: Mutex<Option<BarState>>,
}

struct BarState {
    multi: MultiProgress,
    overall: ProgressBar,
    counts: Counts,
    /// The stage's parts, each with what it has done so far.
    parts: Vec<Part>,
    in_flight: BTreeMap<usize, ProgressBar>,
}

fn style(unit: &str) -> ProgressStyle {
    let template = format!(
        "{{prefix:>22}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} {{elapsed}} ETA {{eta}}"
    );
    ProgressStyle::with_template(&template)
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ")
}

impl BarState {
    fn new(start: &Start, target: ProgressDrawTarget) -> BarState {
        let multi = MultiProgress::with_draw_target(target);
        let overall = multi.add(ProgressBar::new(start.total));
        overall.set_style(style(start.unit));
        overall.set_prefix(if start.stage == start.command {
            start.command.to_string()
        } else {
            format!("{} {}", start.command, start.stage)
        });
        overall.set_position(start.done);
        BarState {
            multi,
            overall,
            counts: Counts::new(start),
            parts: start.parts.clone(),
            in_flight: BTreeMap::new(),
        }
    }

    /// Part `p` advanced: its bar appears while it is in flight (room permitting) and goes when
    /// it is done.
    fn part(&mut self, p: usize, n: u64) {
        let Some(part) = self.parts.get_mut(p) else {
            return;
        };
        part.done = part.done.saturating_add(n);
        let (total, done) = (part.total, part.done);
        if done >= total {
            if let Some(bar) = self.in_flight.remove(&p) {
                bar.finish_and_clear();
                self.multi.remove(&bar);
            }
        } else if let Some(bar) = self.in_flight.get(&p) {
            bar.set_position(done);
        } else if self.in_flight.len() < PART_BARS {
            let bar = self
                .multi
                .insert_before(&self.overall, ProgressBar::new(total));
            bar.set_style(style(self.counts.start.unit));
            bar.set_prefix(self.parts[p].name.clone());
            bar.set_position(done);
            self.in_flight.insert(p, bar);
        }
    }

    fn message(&self) -> String {
        let c = &self.counts;
        let secs = c.began.elapsed().as_secs_f64().max(1e-9);
        let mut parts = Vec::new();
        if c.frames > 0 {
            parts.push(format!("{:.0} frames/s", c.frames as f64 / secs));
        }
        if c.quarantined > 0 {
            parts.push(format!("{} quarantined", c.quarantined));
        }
        if !c.message.is_empty() {
            parts.push(c.message.clone());
        }
        parts.join(", ")
    }

    fn clear(self) {
        for bar in self.in_flight.values() {
            bar.finish_and_clear();
        }
        self.overall.finish_and_clear();
    }
}

impl Observer for Bars {
    fn event(&self, event: Event<'_>) {
        let mut state = lock(&self.state);
        match event {
            Event::Start(start) => {
                if let Some(old) = state.take() {
                    old.clear();
                }
                *state = Some(BarState::new(start, ProgressDrawTarget::stderr()));
            }
            Event::Finish => {
                if let Some(old) = state.take() {
                    old.clear();
                }
            }
            other => {
                if let Some(text) = notice_text(&other) {
                    match state.as_ref() {
                        Some(s) => s.multi.suspend(|| eprintln!("{text}")),
                        None => eprintln!("{text}"),
                    }
                }
                let Some(s) = state.as_mut() else {
                    return;
                };
                s.counts.count(&other);
                match other {
                    Event::Advance { part, n, .. } => {
                        s.overall.inc(n);
                        if let Some(p) = part {
                            s.part(p, n);
                        }
                    }
                    Event::Position { done } => s.overall.set_position(done),
                    _ => {}
                }
                let message = s.message();
                s.overall.set_message(message);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start() -> Start {
        Start {
            command: "build",
            stage: "prepare",
            unit: "episodes",
            total: 40,
            done: 4,
            parts: Vec::new(),
        }
    }

    #[test]
    fn lines_say_how_far_how_fast_and_how_long_to_go() {
        let mut c = Counts::new(&start());
        c.count(&Event::Advance {
            part: None,
            n: 6,
            frames: 300,
        });
        let text = c.line(Duration::from_secs(5), false, "progress");
        assert_eq!(
            text,
            "oxemix build: prepare 10/40 episodes (25%), 1.2 episodes/s, 60 frames/s, elapsed 0h00m05s, ETA 0h00m25s"
        );
        let v: Value = serde_json::from_str(&c.line(Duration::from_secs(5), true, "finish"))
            .unwrap_or_default();
        assert_eq!(v["schema"], SCHEMA);
        assert_eq!(v["event"], "finish");
        assert_eq!(
            (v["done"].as_u64(), v["total"].as_u64()),
            (Some(10), Some(40))
        );
        assert_eq!(v["eta_s"], 25);
        c.count(&Event::Position { done: 40 });
        assert!(!c
            .line(Duration::from_secs(5), false, "progress")
            .contains("ETA"));
        let merge = Counts::new(&Start {
            command: "merge",
            stage: "merge",
            ..start()
        });
        assert!(merge
            .line(Duration::from_secs(1), false, "progress")
            .starts_with("oxemix merge: 4/40 episodes (10%)"));
    }

    #[test]
    fn bars_are_one_for_the_stage_and_a_few_for_the_datasets_in_flight() {
        let parts: Vec<oxemix::corpus::progress::Part> = (0..40)
            .map(|i| oxemix::corpus::progress::Part {
                name: format!("dataset_{i}"),
                total: 3,
                done: u64::from(i == 7) * 3,
            })
            .collect();
        let mut s = BarState::new(
            &Start {
                total: 120,
                done: 3,
                parts,
                ..start()
            },
            ProgressDrawTarget::hidden(),
        );
        // Ten datasets start: four get a bar.
        for p in 0..10 {
            s.part(p, 1);
        }
        assert_eq!(
            s.in_flight.keys().copied().collect::<Vec<_>>(),
            [0, 1, 2, 3]
        );
        // Two finish: their bars go, and the next datasets to advance take their places.
        s.part(0, 2);
        s.part(1, 2);
        s.part(8, 1);
        s.part(9, 1);
        assert_eq!(
            s.in_flight.keys().copied().collect::<Vec<_>>(),
            [2, 3, 8, 9]
        );
        // A part the resume had finished, or one that does not exist, draws nothing.
        s.part(7, 1);
        s.part(99, 1);
        assert_eq!(s.in_flight.len(), 4);
    }
}
