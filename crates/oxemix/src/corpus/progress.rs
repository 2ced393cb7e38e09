//! What a long job reports while it runs. The library reports and prints nothing: each stage
//! (a build's prepare and assemble, merge, verbalize, latents, the trainer's steps, a convert)
//! sends [`Event`]s to the [`Observer`] its caller chose, and the binary's observers draw them
//! as bars, lines or JSON (`crates/oxemix/src/cli/progress.rs`, the schema in
//! `docs/PROGRESS.md`). A library user passes its own observer, or none.
//!
//! Events come from the workers' threads, concurrently: an observer keeps its own counts.

use std::sync::Arc;

/// One thing a running stage tells its observer.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// A stage begins.
    Start(&'a Start),
    /// `n` more units of the stage are done (of part `part`, where the stage has parts), with
    /// `frames` frames.
    Advance {
        part: Option<usize>,
        n: u64,
        frames: u64,
    },
    /// The stage has done `done` units in all (a stage that counts steps, not items).
    Position { done: u64 },
    /// Episode `origin` (of part `part`) was quarantined, for `reason`.
    Quarantined {
        part: Option<usize>,
        origin: &'a str,
        reason: &'a str,
    },
    /// What the stage is doing besides counting: the trainer's loss.
    Message { text: &'a str },
    /// Something the user should read that is no error: a source's metadata the data
    /// contradicted, and which was believed.
    Notice { text: &'a str },
    /// The stage is over.
    Finish,
}

/// A stage as it begins.
#[derive(Debug, Clone)]
pub struct Start {
    /// The command it belongs to: `build`, `merge`, `verbalize`, `latents`, `train`, `convert`.
    pub command: &'static str,
    /// The stage: the command's name, or for a build `prepare` and `assemble`.
    pub stage: &'static str,
    /// What it counts: `episodes`, `datasets`, `data files`, `steps`.
    pub unit: &'static str,
    pub total: u64,
    /// Of `total`, what was done before this run (a resumed build).
    pub done: u64,
    /// The parts it is made of (a build's datasets), each with its total and what was done
    /// before; empty for a stage without parts.
    pub parts: Vec<Part>,
}

/// One part of a stage (a dataset of a build).
#[derive(Debug, Clone)]
pub struct Part {
    pub name: String,
    pub total: u64,
    pub done: u64,
}

/// Receives a running stage's events.
pub trait Observer: Send + Sync {
    fn event(&self, event: Event<'_>);
}

/// Where a job reports: nowhere (the default), or an observer its caller chose.
#[derive(Clone, Default)]
pub struct Report(Option<Arc<dyn Observer>>);

impl Report {
    /// Reports to `observer`.
    pub fn to(observer: Arc<dyn Observer>) -> Report {
        Report(Some(observer))
    }

    /// Reports nowhere.
    pub fn none() -> Report {
        Report(None)
    }

    /// Begins stage `start`: its events go to this report's observer until the handle drops.
    pub fn stage(&self, start: Start) -> Stage {
        self.send(Event::Start(&start));
        Stage {
            report: self.clone(),
        }
    }

    /// Something the user should read, outside any stage.
    pub fn notice(&self, text: &str) {
        self.send(Event::Notice { text });
    }

    fn send(&self, event: Event<'_>) {
        if let Some(o) = &self.0 {
            o.event(event);
        }
    }
}

impl std::fmt::Debug for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Report(observed)"
        } else {
            "Report(none)"
        })
    }
}

/// A running stage: what it counts goes to its observer; dropped, it reports its end.
pub struct Stage {
    report: Report,
}

impl Stage {
    /// `n` more units done.
    pub fn inc(&self, n: u64) {
        self.advance(None, n, 0);
    }

    /// `n` more units of part `part` done, with `frames` frames.
    pub fn advance(&self, part: Option<usize>, n: u64, frames: u64) {
        self.report.send(Event::Advance { part, n, frames });
    }

    /// `done` units done in all.
    pub fn set_position(&self, done: u64) {
        self.report.send(Event::Position { done });
    }

    pub fn quarantined(&self, part: Option<usize>, origin: &str, reason: &str) {
        self.report.send(Event::Quarantined {
            part,
            origin,
            reason,
        });
    }

    pub fn set_message(&self, text: &str) {
        self.report.send(Event::Message { text });
    }

    pub fn notice(&self, text: &str) {
        self.report.send(Event::Notice { text });
    }
}

impl Drop for Stage {
    fn drop(&mut self) {
        self.report.send(Event::Finish);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    struct Recorder(Mutex<Vec<String>>);

    impl Observer for Recorder {
        fn event(&self, event: Event<'_>) {
            let text = match event {
                Event::Start(s) => format!("start {} {} {}", s.stage, s.total, s.unit),
                Event::Advance { n, .. } => format!("advance {n}"),
                Event::Finish => "finish".into(),
                other => format!("{other:?}"),
            };
            self.0.lock().unwrap_or_else(|e| e.into_inner()).push(text);
        }
    }

    #[test]
    fn a_stage_reports_its_start_its_counts_and_its_end_to_the_observer() {
        let recorder = Arc::new(Recorder(Mutex::new(Vec::new())));
        let report = Report::to(recorder.clone());
        let stage = report.stage(Start {
            command: "merge",
            stage: "merge",
            unit: "episodes",
            total: 3,
            done: 0,
            parts: Vec::new(),
        });
        stage.inc(2);
        stage.inc(1);
        drop(stage);
        let seen = recorder.0.lock().map(|v| v.clone()).unwrap_or_default();
        assert_eq!(
            seen,
            ["start merge 3 episodes", "advance 2", "advance 1", "finish"]
        );
        // No observer: nothing to report to, and nothing fails.
        Report::none()
            .stage(Start {
                command: "x",
                stage: "x",
                unit: "steps",
                total: 1,
                done: 0,
                parts: Vec::new(),
            })
            .inc(1);
    }
}
