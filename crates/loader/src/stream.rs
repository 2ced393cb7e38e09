//! Samples in a seeded order, made on several threads.
//!
//! An [`Order`] gives the frame of every position 0, 1, 2, ...: drawn from a generator keyed by
//! the seed and the position alone (so position p is the same frame however the positions are
//! split between threads, DataLoader workers or resumed runs), or the corpus's frames in turn.
//! A [`Stream`] takes the positions `start, start + step, start + 2 step, ...` (a worker `w` of
//! `n` takes `start + w` and step `n`), makes their samples on its threads, at most `prefetch`
//! ahead of the reader (however slow one sample is), and hands them out in position order; a
//! sample that fails is that position's error, and the stream goes on.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::{Corpus, Sample};

/// Which frame each position of a stream is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// Position p: a dataset drawn by the corpus's sampling probabilities ([`Corpus::weights`]),
    /// then one of its frames uniformly (episodes in proportion to their length), from a
    /// generator keyed by (seed, p). Without end.
    Sampled { seed: u64 },
    /// Position p is the corpus's frame p ([`Corpus::global`]); the stream ends after the last.
    Sequential,
}

/// SplitMix64 (Steele, Lea and Flood 2014): the draws of one position.
struct Draws(u64);

impl Draws {
    fn keyed(seed: u64, position: u64) -> Draws {
        let mut d = Draws(seed ^ 0x6a09_e667_f3bc_c909);
        d.0 = d.next().wrapping_add(position);
        Draws(d.next())
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in 0..n (n > 0), by Lemire's multiply-shift.
    fn below(&mut self, n: usize) -> usize {
        ((self.next() as u128 * n as u128) >> 64) as usize
    }
}

impl Order {
    /// The frame at `position`: (dataset, frame position in it); `None` past a sequential
    /// order's end, or for a corpus without frames.
    pub fn frame(&self, corpus: &Corpus, weights: &[f64], position: u64) -> Option<(usize, usize)> {
        match *self {
            Order::Sequential => corpus.global(position),
            Order::Sampled { seed } => {
                let total: f64 = weights.iter().sum();
                if total.is_nan() || total <= 0.0 {
                    return None;
                }
                let mut d = Draws::keyed(seed, position);
                let mut u = d.unit() * total;
                let mut pick = weights.iter().rposition(|&w| w > 0.0)?;
                for (i, &w) in weights.iter().enumerate() {
                    if w > 0.0 && u < w {
                        pick = i;
                        break;
                    }
                    u -= w;
                }
                let n = corpus.datasets[pick].frames.len();
                Some((pick, d.below(n)))
            }
        }
    }

    /// How many positions the order has (`None`: without end).
    pub fn len(&self, corpus: &Corpus) -> Option<u64> {
        match self {
            Order::Sequential => Some(corpus.len()),
            Order::Sampled { .. } => None,
        }
    }
}

/// Which positions a stream takes, and how it makes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// The first position, and the distance between consecutive ones (at least 1).
    pub start: u64,
    pub step: u64,
    /// At most this many samples (`None`: as many as the order has).
    pub count: Option<u64>,
    /// Threads making samples (at least 1).
    pub threads: usize,
    /// Samples made ahead of the reader, at most (at least 1).
    pub prefetch: usize,
}

impl Default for Plan {
    fn default() -> Plan {
        Plan {
            start: 0,
            step: 1,
            count: None,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            prefetch: 64,
        }
    }
}

type Made = (u64, Result<Sample, String>);

/// How far the reader has read: a worker makes position j only while j < handed + prefetch, so
/// no more than `prefetch` samples wait, however slow one of them is.
struct Gate {
    handed: Mutex<u64>,
    moved: Condvar,
}

/// Samples of an [`Order`] at a [`Plan`]'s positions, in order (see the module's docs).
pub struct Stream {
    rx: Option<Receiver<Made>>,
    waiting: BTreeMap<u64, Result<Sample, String>>,
    /// The next sample to hand out (counted from the plan's first position), and how many
    /// there are.
    next: u64,
    total: Option<u64>,
    /// Set once the workers are gone before the end: the error was handed out, nothing follows.
    broken: bool,
    stop: Arc<AtomicBool>,
    gate: Arc<Gate>,
    workers: Vec<JoinHandle<()>>,
}

/// Position `j`'s sample: its frame drawn, the sample made; a panic while making it becomes
/// that position's error, so the stream goes on (and the reader is told which one failed).
fn make(
    corpus: &Corpus,
    order: Order,
    weights: &[f64],
    plan: &Plan,
    step: u64,
    j: u64,
) -> Result<Sample, String> {
    let position = step
        .checked_mul(j)
        .and_then(|x| x.checked_add(plan.start))
        .ok_or_else(|| format!("position {} + {j} x {step} is past 2^64", plan.start))?;
    let made = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        match order.frame(corpus, weights, position) {
            Some((d, f)) => corpus.sample(d, f),
            None => Err(format!(
                "{}: no frame at position {position} (the corpus has {} frames)",
                corpus.options.corpus.display(),
                corpus.len()
            )),
        }
    }));
    made.unwrap_or_else(|_| {
        Err(format!(
            "{}: the loader failed on position {position} (a bug: please report it with the message above)",
            corpus.options.corpus.display()
        ))
    })
}

impl Stream {
    pub fn new(corpus: Arc<Corpus>, order: Order, plan: Plan) -> Stream {
        let step = plan.step.max(1);
        let prefetch = plan.prefetch.max(1);
        let total = {
            let left = order
                .len(&corpus)
                .map(|n| n.saturating_sub(plan.start).div_ceil(step));
            match (left, plan.count) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            }
        };
        // The gate keeps every position a worker makes below handed + prefetch, so at most
        // `prefetch` samples are ever sent and not yet handed out: a send never waits forever.
        let (tx, rx) = sync_channel::<Made>(prefetch);
        let claimed = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let gate = Arc::new(Gate {
            handed: Mutex::new(0),
            moved: Condvar::new(),
        });
        let weights = Arc::new(corpus.weights());
        let workers = (0..plan.threads.max(1))
            .map(|_| {
                let (corpus, tx, claimed, stop, gate, weights) = (
                    corpus.clone(),
                    tx.clone(),
                    claimed.clone(),
                    stop.clone(),
                    gate.clone(),
                    weights.clone(),
                );
                std::thread::spawn(move || loop {
                    let j = claimed.fetch_add(1, Ordering::Relaxed);
                    if total.is_some_and(|t| j >= t) {
                        return;
                    }
                    {
                        let mut handed = gate.handed.lock().unwrap_or_else(|p| p.into_inner());
                        while j >= handed.saturating_add(prefetch as u64)
                            && !stop.load(Ordering::Relaxed)
                        {
                            handed = gate.moved.wait(handed).unwrap_or_else(|p| p.into_inner());
                        }
                    }
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    let made = make(&corpus, order, &weights, &plan, step, j);
                    if tx.send((j, made)).is_err() {
                        return;
                    }
                })
            })
            .collect();
        Stream {
            rx: Some(rx),
            waiting: BTreeMap::new(),
            next: 0,
            total,
            broken: false,
            stop,
            gate,
            workers,
        }
    }

    /// How many samples are left (`None`: without end).
    pub fn remaining(&self) -> Option<u64> {
        self.total.map(|t| t - self.next.min(t))
    }
}

impl Iterator for Stream {
    type Item = Result<Sample, String>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.broken || self.total.is_some_and(|t| self.next >= t) {
            return None;
        }
        loop {
            if let Some(made) = self.waiting.remove(&self.next) {
                self.next += 1;
                *self.gate.handed.lock().unwrap_or_else(|p| p.into_inner()) = self.next;
                self.gate.moved.notify_all();
                return Some(made);
            }
            match self.rx.as_ref()?.recv() {
                Ok((j, made)) => {
                    self.waiting.insert(j, made);
                }
                Err(_) => {
                    // Every worker is gone and position `next` never came.
                    self.broken = true;
                    return Some(Err(format!(
                        "the loader's threads stopped before sample {} of the stream",
                        self.next
                    )));
                }
            }
        }
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // A worker waiting at the gate wakes and sees the stop; one waiting to send sees the
        // channel closed.
        {
            let _handed = self.gate.handed.lock().unwrap_or_else(|p| p.into_inner());
            self.gate.moved.notify_all();
        }
        self.rx = None;
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Draws;

    #[test]
    fn a_positions_draws_depend_on_the_seed_and_the_position_alone() {
        let a: Vec<u64> = (0..4).map(|p| Draws::keyed(7, p).next()).collect();
        let b: Vec<u64> = (0..4).rev().map(|p| Draws::keyed(7, p).next()).collect();
        assert_eq!(a, b.into_iter().rev().collect::<Vec<_>>());
        assert_ne!(Draws::keyed(7, 0).next(), Draws::keyed(8, 0).next());
        assert_ne!(a[0], a[1]);
        let mut d = Draws::keyed(1, 1);
        for _ in 0..1000 {
            let u = d.unit();
            assert!((0.0..1.0).contains(&u));
            assert!(d.below(3) < 3);
        }
    }
}
