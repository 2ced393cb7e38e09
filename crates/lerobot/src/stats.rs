//! LeRobot statistics: min, max, mean, std, count and the q01/q10/q50/q90/q99 quantiles.
//!
//! Per episode everything is exact (the episode is in memory: quantiles come from sorting).
//! Per dataset, moments merge exactly (Chan's parallel formula) and quantiles come from a
//! [`GridHistogram`] per dimension: bins of width 2^k on a grid aligned to multiples of 2^k, with
//! k the smallest exponent for which the data's range fits in [`GRID_BINS`] bins. That makes the
//! bin width below 2R/(GRID_BINS-2) for a range R, so every quantile is within 6.2e-5 R of the
//! exact (numpy "linear") value, and merging histograms in any order or grouping gives the same
//! histogram, which is what makes sharded builds equal single-machine ones. Camera pixels are
//! bytes: a 256-count histogram per channel keeps their statistics exact.

use serde_json::{json, Value};

/// The quantiles LeRobot stores, as (probability, key).
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// Bins per dimension of a [`GridHistogram`].
pub const GRID_BINS: usize = 1 << 15;

/// The numpy-default ("linear", type 7) quantile of sorted data.
pub fn exact_quantile(sorted: &[f64], q: f64) -> f64 {
    debug_assert!(!sorted.is_empty());
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (pos - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Count, mean, sum of squared deviations, min and max of one dimension; merges exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Moments {
    pub count: u64,
    pub mean: f64,
    pub m2: f64,
    pub min: f64,
    pub max: f64,
}

impl Default for Moments {
    fn default() -> Self {
        Moments {
            count: 0,
            mean: 0.0,
            m2: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }
}

impl Moments {
    /// Two-pass moments of a slice.
    pub fn of(values: &[f64]) -> Moments {
        if values.is_empty() {
            return Moments::default();
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let m2 = values.iter().map(|v| (v - mean) * (v - mean)).sum();
        let (min, max) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        Moments {
            count: values.len() as u64,
            mean,
            m2,
            min,
            max,
        }
    }

    pub fn merge(&mut self, other: &Moments) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let n = (self.count + other.count) as f64;
        let delta = other.mean - self.mean;
        self.mean += delta * other.count as f64 / n;
        self.m2 += other.m2 + delta * delta * self.count as f64 * other.count as f64 / n;
        self.count += other.count;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Population standard deviation (numpy's default, ddof = 0), as LeRobot uses.
    pub fn std(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            (self.m2 / self.count as f64).max(0.0).sqrt()
        }
    }
}

/// A fixed-size histogram on a power-of-two grid; see the module documentation for its bound.
#[derive(Clone)]
pub struct GridHistogram {
    state: GridState,
}

impl std::fmt::Debug for GridHistogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (kind, k, first, value, bins) = self.canonical();
        let used = bins.iter().filter(|&&c| c > 0).count();
        write!(f, "GridHistogram {{ kind: {kind}, k: {k}, first: {first}, value: {value}, span: {}, used: {used}, count: {} }}", bins.len(), self.count())
    }
}

#[derive(Debug, Clone, PartialEq)]
enum GridState {
    Empty,
    /// Every value so far was this one.
    Constant {
        value: f64,
        count: u64,
    },
    Grid {
        /// Bin width is 2^k.
        k: i32,
        /// Grid index of `bins[0]`: bin j covers [(offset+j) 2^k, (offset+j+1) 2^k).
        offset: i64,
        bins: Vec<u64>,
    },
}

impl Default for GridHistogram {
    fn default() -> Self {
        GridHistogram {
            state: GridState::Empty,
        }
    }
}

/// Two histograms are equal when they hold the same counts on the same grid, wherever their
/// bin arrays happen to start.
impl PartialEq for GridHistogram {
    fn eq(&self, other: &Self) -> bool {
        self.canonical() == other.canonical()
    }
}

fn grid_index(x: f64, k: i32) -> f64 {
    (x * (-k as f64).exp2()).floor()
}

impl GridHistogram {
    fn canonical(&self) -> (u8, i32, i64, f64, &[u64]) {
        match &self.state {
            GridState::Empty => (0, 0, 0, 0.0, &[]),
            GridState::Constant { value, count } => (1, 0, *count as i64, *value, &[]),
            GridState::Grid { k, offset, bins } => {
                let (a, b) = (first_used(bins), last_used(bins));
                (2, *k, *offset + a as i64, 0.0, &bins[a..=b])
            }
        }
    }

    pub fn count(&self) -> u64 {
        match &self.state {
            GridState::Empty => 0,
            GridState::Constant { count, .. } => *count,
            GridState::Grid { bins, .. } => bins.iter().sum(),
        }
    }

    /// Adds a batch of finite values.
    pub fn insert(&mut self, values: &[f64]) {
        let Some((lo, hi)) = min_max(values) else {
            return;
        };
        if self.state == GridState::Empty {
            self.state = GridState::Constant {
                value: lo,
                count: 0,
            };
        }
        self.cover(lo, hi, i32::MIN);
        match &mut self.state {
            GridState::Empty => unreachable!("set above"),
            GridState::Constant { count, .. } => *count += values.len() as u64,
            GridState::Grid { k, offset, bins } => {
                let scale = (-*k as f64).exp2();
                for &v in values {
                    let j = (v * scale).floor() as i64 - *offset;
                    bins[j as usize] += 1;
                }
            }
        }
    }

    /// Adds `count` copies of `value`.
    fn insert_repeated(&mut self, value: f64, count: u64) {
        self.cover(value, value, i32::MIN);
        match &mut self.state {
            GridState::Empty => self.state = GridState::Constant { value, count },
            GridState::Constant { count: c, .. } => *c += count,
            GridState::Grid { k, offset, bins } => {
                bins[(grid_index(value, *k) as i64 - *offset) as usize] += count;
            }
        }
    }

    /// Adds every value of `other`.
    pub fn merge(&mut self, other: &GridHistogram) {
        match &other.state {
            GridState::Empty => {}
            GridState::Constant { value, count } => self.insert_repeated(*value, *count),
            GridState::Grid { k, offset, bins } => match self.state.clone() {
                GridState::Empty => self.state = other.state.clone(),
                GridState::Constant { value, count } => {
                    self.state = other.state.clone();
                    self.insert_repeated(value, count);
                }
                GridState::Grid { .. } => {
                    let width = (*k as f64).exp2();
                    let lo = (*offset + first_used(bins) as i64) as f64 * width;
                    let hi = (*offset + last_used(bins) as i64) as f64 * width;
                    // At exponents >= other's, grids nest: covering other's bin edges is covering
                    // its values, so the result is the grid sequential insertion would build.
                    self.cover(lo, hi, *k);
                    if let GridState::Grid {
                        k: mk,
                        offset: mo,
                        bins: mb,
                    } = &mut self.state
                    {
                        let shift = (*mk - *k) as u32;
                        for (j, &c) in bins.iter().enumerate() {
                            if c > 0 {
                                let g = (*offset + j as i64) >> shift;
                                mb[(g - *mo) as usize] += c;
                            }
                        }
                    }
                }
            },
        }
    }

    /// Makes the grid cover [lo, hi] (and all it held) with bin exponent at least `min_k`,
    /// coarsening as little as possible.
    fn cover(&mut self, lo: f64, hi: f64, min_k: i32) {
        match &mut self.state {
            GridState::Empty => {}
            GridState::Constant { value, count } => {
                if lo == *value && hi == *value {
                    return;
                }
                let (v, c) = (*value, *count);
                let (lo, hi) = (lo.min(v), hi.max(v));
                // The smallest k for which the span fits is at least this (span > 4N below it).
                let mut k = ((hi - lo) / GRID_BINS as f64).log2().floor() as i32 - 2;
                while !fits(lo, hi, k) {
                    k += 1;
                }
                let offset = grid_index(lo, k) as i64;
                let mut bins = vec![0u64; GRID_BINS];
                bins[(grid_index(v, k) as i64 - offset) as usize] += c;
                self.state = GridState::Grid { k, offset, bins };
            }
            GridState::Grid { k, offset, bins } => {
                let used_lo = *offset + first_used(bins) as i64;
                let used_hi = *offset + last_used(bins) as i64;
                let mut nk = (*k).max(min_k);
                let span = |nk: i32| {
                    let s = nk - *k;
                    let a = (grid_index(lo, nk) as i64).min(used_lo >> s);
                    let b = (grid_index(hi, nk) as i64).max(used_hi >> s);
                    (a, b)
                };
                while {
                    let (a, b) = span(nk);
                    b - a + 1 > GRID_BINS as i64 || !fits(lo, hi, nk)
                } {
                    nk += 1;
                }
                let (a, b) = span(nk);
                let shift = (nk - *k) as u32;
                let new_offset =
                    if a >= *offset >> shift && b < (*offset >> shift) + GRID_BINS as i64 {
                        *offset >> shift
                    } else {
                        a
                    };
                if shift == 0 && new_offset == *offset {
                    return;
                }
                let mut nb = vec![0u64; GRID_BINS];
                for (j, &c) in bins.iter().enumerate() {
                    if c > 0 {
                        let g = (*offset + j as i64) >> shift;
                        nb[(g - new_offset) as usize] += c;
                    }
                }
                *k = nk;
                *offset = new_offset;
                *bins = nb;
            }
        }
    }

    /// The estimated quantile `q`, clamped to the exact [min, max] given.
    pub fn quantile(&self, q: f64, min: f64, max: f64) -> f64 {
        match &self.state {
            GridState::Empty => f64::NAN,
            GridState::Constant { value, .. } => *value,
            GridState::Grid { k, offset, bins } => {
                let n: u64 = bins.iter().sum();
                let width = (*k as f64).exp2();
                let pos = q * (n - 1) as f64;
                let r = pos.floor() as u64;
                let frac = pos - r as f64;
                let at_rank = |rank: u64| {
                    let mut before = 0u64;
                    for (j, &c) in bins.iter().enumerate() {
                        if rank < before + c {
                            let inside = (rank - before) as f64 + 0.5;
                            let v = ((*offset + j as i64) as f64 + inside / c as f64) * width;
                            return v.clamp(min, max);
                        }
                        before += c;
                    }
                    max
                };
                let a = at_rank(r);
                if frac == 0.0 {
                    a
                } else {
                    a + frac * (at_rank((r + 1).min(n - 1)) - a)
                }
            }
        }
    }
}

fn fits(lo: f64, hi: f64, k: i32) -> bool {
    let (a, b) = (grid_index(lo, k), grid_index(hi, k));
    // Keep grid indices well inside i64.
    a.abs() < 4e18 && b.abs() < 4e18 && b - a + 1.0 <= GRID_BINS as f64
}

fn first_used(bins: &[u64]) -> usize {
    bins.iter().position(|&c| c > 0).unwrap_or(0)
}

fn last_used(bins: &[u64]) -> usize {
    bins.iter().rposition(|&c| c > 0).unwrap_or(0)
}

fn min_max(values: &[f64]) -> Option<(f64, f64)> {
    let first = *values.first()?;
    Some(
        values
            .iter()
            .fold((first, first), |(a, b), &v| (a.min(v), b.max(v))),
    )
}

/// Statistics of one feature, in LeRobot's layout: one value per dimension (per channel for
/// cameras, which LeRobot stores with shape (3, 1, 1)).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// One vector per entry of [`QUANTILES`].
    pub quantiles: Vec<Vec<f64>>,
    /// Camera statistics: each value is written as `[[v]]`.
    pub per_channel: bool,
}

impl FeatureStats {
    fn wrap(&self, v: &[f64]) -> Value {
        if self.per_channel {
            Value::Array(v.iter().map(|x| json!([[x]])).collect())
        } else {
            json!(v)
        }
    }

    /// The JSON object LeRobot's `stats.json` holds for one feature.
    pub fn to_json(&self) -> Value {
        let mut m = serde_json::Map::new();
        m.insert("min".into(), self.wrap(&self.min));
        m.insert("max".into(), self.wrap(&self.max));
        m.insert("mean".into(), self.wrap(&self.mean));
        m.insert("std".into(), self.wrap(&self.std));
        m.insert("count".into(), json!([self.count]));
        for ((_, key), q) in QUANTILES.iter().zip(&self.quantiles) {
            m.insert((*key).into(), self.wrap(q));
        }
        Value::Object(m)
    }

    /// The statistic names in the order LeRobot's episodes parquet lists them.
    pub fn names() -> impl Iterator<Item = &'static str> {
        ["min", "max", "mean", "std", "count"]
            .into_iter()
            .chain(QUANTILES.iter().map(|(_, k)| *k))
    }

    /// One named statistic as a vector (count becomes a one-element vector).
    pub fn get(&self, name: &str) -> Option<Vec<f64>> {
        Some(match name {
            "min" => self.min.clone(),
            "max" => self.max.clone(),
            "mean" => self.mean.clone(),
            "std" => self.std.clone(),
            "count" => vec![self.count as f64],
            q => {
                let i = QUANTILES.iter().position(|(_, k)| *k == q)?;
                self.quantiles.get(i)?.clone()
            }
        })
    }
}

/// Exact statistics of a numeric feature over one episode: `values` frame-major, `width` per frame.
/// Also returns the per-dimension moments and the columns, for the dataset accumulator.
pub fn numeric_episode_stats(
    values: &[f64],
    width: usize,
) -> (FeatureStats, Vec<Moments>, Vec<Vec<f64>>) {
    let frames = values.len() / width.max(1);
    let mut columns: Vec<Vec<f64>> = (0..width).map(|_| Vec::with_capacity(frames)).collect();
    for row in values.chunks_exact(width) {
        for (d, &v) in row.iter().enumerate() {
            columns[d].push(v);
        }
    }
    let moments: Vec<Moments> = columns.iter().map(|c| Moments::of(c)).collect();
    let mut quantiles = vec![Vec::with_capacity(width); QUANTILES.len()];
    for col in &columns {
        let mut sorted = col.clone();
        sorted.sort_by(f64::total_cmp);
        for (qi, (q, _)) in QUANTILES.iter().enumerate() {
            quantiles[qi].push(exact_quantile(&sorted, *q));
        }
    }
    let stats = FeatureStats {
        min: moments.iter().map(|m| m.min).collect(),
        max: moments.iter().map(|m| m.max).collect(),
        mean: moments.iter().map(|m| m.mean).collect(),
        std: moments.iter().map(Moments::std).collect(),
        count: frames as u64,
        quantiles,
        per_channel: false,
    };
    (stats, moments, columns)
}

/// Per-channel counts of each byte value of an RGB stream; statistics from it are exact.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelCounts {
    pub counts: [[u64; 256]; 3],
    /// Frames counted (LeRobot's `count` for a camera is its number of frames).
    pub frames: u64,
}

impl Default for ChannelCounts {
    fn default() -> Self {
        ChannelCounts {
            counts: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ChannelCounts {
    pub fn of(pixels: &[u8], frames: usize) -> ChannelCounts {
        let mut c = ChannelCounts {
            frames: frames as u64,
            ..ChannelCounts::default()
        };
        for px in pixels.chunks_exact(3) {
            c.counts[0][px[0] as usize] += 1;
            c.counts[1][px[1] as usize] += 1;
            c.counts[2][px[2] as usize] += 1;
        }
        c
    }

    pub fn merge(&mut self, other: &ChannelCounts) {
        for ch in 0..3 {
            for v in 0..256 {
                self.counts[ch][v] += other.counts[ch][v];
            }
        }
        self.frames += other.frames;
    }

    /// Statistics in [0, 1] (pixels / 255), as LeRobot normalises camera stats.
    pub fn stats(&self) -> FeatureStats {
        let mut s = FeatureStats {
            min: vec![],
            max: vec![],
            mean: vec![],
            std: vec![],
            count: self.frames,
            quantiles: vec![vec![]; QUANTILES.len()],
            per_channel: true,
        };
        for counts in &self.counts {
            let n: u64 = counts.iter().sum();
            let val = |v: usize| v as f64 / 255.0;
            if n == 0 {
                for q in s.quantiles.iter_mut() {
                    q.push(0.0);
                }
                s.min.push(0.0);
                s.max.push(0.0);
                s.mean.push(0.0);
                s.std.push(0.0);
                continue;
            }
            let mean = counts
                .iter()
                .enumerate()
                .map(|(v, &c)| val(v) * c as f64)
                .sum::<f64>()
                / n as f64;
            let var = counts
                .iter()
                .enumerate()
                .map(|(v, &c)| (val(v) - mean).powi(2) * c as f64)
                .sum::<f64>()
                / n as f64;
            let at_rank = |rank: u64| {
                let mut before = 0;
                for (v, &c) in counts.iter().enumerate() {
                    before += c;
                    if rank < before {
                        return val(v);
                    }
                }
                1.0
            };
            s.min
                .push(val(counts.iter().position(|&c| c > 0).unwrap_or(0)));
            s.max
                .push(val(counts.iter().rposition(|&c| c > 0).unwrap_or(0)));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (qi, (q, _)) in QUANTILES.iter().enumerate() {
                let pos = q * (n - 1) as f64;
                let r = pos.floor() as u64;
                let a = at_rank(r);
                let b = at_rank((r + 1).min(n - 1));
                s.quantiles[qi].push(a + (pos - r as f64) * (b - a));
            }
        }
        s
    }
}

/// Dataset-wide statistics of a numeric feature, merged episode by episode.
#[derive(Debug, Clone, Default)]
pub struct NumericAccumulator {
    pub moments: Vec<Moments>,
    pub histograms: Vec<GridHistogram>,
}

impl NumericAccumulator {
    pub fn add_episode(&mut self, moments: &[Moments], columns: &[Vec<f64>]) {
        if self.moments.is_empty() {
            self.moments = vec![Moments::default(); moments.len()];
            self.histograms = vec![GridHistogram::default(); moments.len()];
        }
        for (d, m) in moments.iter().enumerate() {
            self.moments[d].merge(m);
            self.histograms[d].insert(&columns[d]);
        }
    }

    pub fn merge(&mut self, other: &NumericAccumulator) {
        if self.moments.is_empty() {
            *self = other.clone();
            return;
        }
        for d in 0..self.moments.len() {
            self.moments[d].merge(&other.moments[d]);
            self.histograms[d].merge(&other.histograms[d]);
        }
    }

    /// `frames`: LeRobot's `count` (frames, not values).
    pub fn stats(&self, frames: u64) -> FeatureStats {
        let m = &self.moments;
        FeatureStats {
            min: m.iter().map(|m| m.min).collect(),
            max: m.iter().map(|m| m.max).collect(),
            mean: m.iter().map(|m| m.mean).collect(),
            std: m.iter().map(Moments::std).collect(),
            count: frames,
            quantiles: QUANTILES
                .iter()
                .map(|(q, _)| {
                    m.iter()
                        .zip(&self.histograms)
                        .map(|(m, h)| h.quantile(*q, m.min, m.max))
                        .collect()
                })
                .collect(),
            per_channel: false,
        }
    }
}

/// Where a dataset keeps the mergeable state behind its `meta/stats.json`.
pub const ACCUMULATORS_PATH: &str = "meta/oxemix_stats.json";

fn f64_json(v: f64) -> Value {
    // JSON has no infinities; an empty dimension's min/max are +-inf.
    if v.is_finite() {
        json!(v)
    } else if v > 0.0 {
        json!("inf")
    } else {
        json!("-inf")
    }
}

fn json_f64(v: &Value) -> Option<f64> {
    match v {
        Value::String(s) if s == "inf" => Some(f64::INFINITY),
        Value::String(s) if s == "-inf" => Some(f64::NEG_INFINITY),
        v => v.as_f64(),
    }
}

impl Moments {
    pub fn to_json(&self) -> Value {
        json!({"count": self.count, "mean": self.mean, "m2": self.m2,
               "min": f64_json(self.min), "max": f64_json(self.max)})
    }

    pub fn from_json(v: &Value) -> Option<Moments> {
        Some(Moments {
            count: v.get("count")?.as_u64()?,
            mean: v.get("mean")?.as_f64()?,
            m2: v.get("m2")?.as_f64()?,
            min: json_f64(v.get("min")?)?,
            max: json_f64(v.get("max")?)?,
        })
    }
}

impl GridHistogram {
    /// The histogram as JSON: its grid (bin width 2^k, first bin's grid index) and the non-empty
    /// bins as `[bin, count]` pairs.
    pub fn to_json(&self) -> Value {
        match &self.state {
            GridState::Empty => json!({"kind": "empty"}),
            GridState::Constant { value, count } => {
                json!({"kind": "constant", "value": value, "count": count})
            }
            GridState::Grid { k, offset, bins } => {
                let used: Vec<[u64; 2]> = bins
                    .iter()
                    .enumerate()
                    .filter(|(_, &c)| c > 0)
                    .map(|(j, &c)| [j as u64, c])
                    .collect();
                json!({"kind": "grid", "k": k, "offset": offset, "bins": used})
            }
        }
    }

    pub fn from_json(v: &Value) -> Option<GridHistogram> {
        let state = match v.get("kind")?.as_str()? {
            "empty" => GridState::Empty,
            "constant" => GridState::Constant {
                value: v.get("value")?.as_f64()?,
                count: v.get("count")?.as_u64()?,
            },
            "grid" => {
                let mut bins = vec![0u64; GRID_BINS];
                for pair in v.get("bins")?.as_array()? {
                    let j = pair.get(0)?.as_u64()? as usize;
                    *bins.get_mut(j)? = pair.get(1)?.as_u64()?;
                }
                GridState::Grid {
                    k: i32::try_from(v.get("k")?.as_i64()?).ok()?,
                    offset: v.get("offset")?.as_i64()?,
                    bins,
                }
            }
            _ => return None,
        };
        Some(GridHistogram { state })
    }
}

impl NumericAccumulator {
    pub fn to_json(&self) -> Value {
        json!({
            "moments": self.moments.iter().map(Moments::to_json).collect::<Vec<_>>(),
            "histograms": self.histograms.iter().map(GridHistogram::to_json).collect::<Vec<_>>(),
        })
    }

    pub fn from_json(v: &Value) -> Option<NumericAccumulator> {
        let moments = v
            .get("moments")?
            .as_array()?
            .iter()
            .map(Moments::from_json)
            .collect::<Option<Vec<_>>>()?;
        let histograms = v
            .get("histograms")?
            .as_array()?
            .iter()
            .map(GridHistogram::from_json)
            .collect::<Option<Vec<_>>>()?;
        (moments.len() == histograms.len()).then_some(NumericAccumulator {
            moments,
            histograms,
        })
    }
}

impl ChannelCounts {
    pub fn to_json(&self) -> Value {
        json!({"frames": self.frames, "counts": self.counts.iter().map(|c| c.to_vec()).collect::<Vec<_>>()})
    }

    pub fn from_json(v: &Value) -> Option<ChannelCounts> {
        let mut c = ChannelCounts {
            frames: v.get("frames")?.as_u64()?,
            ..ChannelCounts::default()
        };
        let chans = v.get("counts")?.as_array()?;
        if chans.len() != 3 {
            return None;
        }
        for (ch, counts) in chans.iter().enumerate() {
            let counts = counts.as_array()?;
            if counts.len() != 256 {
                return None;
            }
            for (i, n) in counts.iter().enumerate() {
                c.counts[ch][i] = n.as_u64()?;
            }
        }
        Some(c)
    }
}

/// A dataset's mergeable statistics state (`meta/oxemix_stats.json`): what `meta/stats.json` is
/// computed from, kept so that shards can be merged and corpus-wide quantiles taken without
/// reading the data again.
#[derive(Debug, Clone, Default)]
pub struct DatasetAccumulators {
    pub numeric: std::collections::BTreeMap<String, NumericAccumulator>,
    pub cameras: std::collections::BTreeMap<String, ChannelCounts>,
}

impl DatasetAccumulators {
    pub fn to_json(&self) -> Value {
        json!({
            "format": "oxemix-stats/1",
            "numeric": self.numeric.iter().map(|(k, a)| (k.clone(), a.to_json())).collect::<serde_json::Map<_, _>>(),
            "cameras": self.cameras.iter().map(|(k, c)| (k.clone(), c.to_json())).collect::<serde_json::Map<_, _>>(),
        })
    }

    /// Reads `meta/oxemix_stats.json` of the dataset at `root`.
    pub fn load(root: &std::path::Path) -> Result<DatasetAccumulators, String> {
        let path = root.join(ACCUMULATORS_PATH);
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
        let bad = |what: &str| format!("{}: {what} is malformed", path.display());
        let mut out = DatasetAccumulators::default();
        for (k, a) in v
            .get("numeric")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("'numeric'"))?
        {
            out.numeric.insert(
                k.clone(),
                NumericAccumulator::from_json(a).ok_or_else(|| bad(&format!("feature '{k}'")))?,
            );
        }
        for (k, c) in v
            .get("cameras")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("'cameras'"))?
        {
            out.cameras.insert(
                k.clone(),
                ChannelCounts::from_json(c).ok_or_else(|| bad(&format!("camera '{k}'")))?,
            );
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic, skewed sample with repeats and gaps: a small LCG, squared, plus outliers.
    fn sample(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..n)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (s >> 11) as f64 / (1u64 << 53) as f64;
                if i % 97 == 0 {
                    250.0 + u
                } else {
                    (u * u * 10.0 - 3.0).round() / 4.0 + u * 1e-3
                }
            })
            .collect()
    }

    fn exact(values: &[f64], q: f64) -> f64 {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        exact_quantile(&v, q)
    }

    #[test]
    fn exact_quantile_matches_numpy_linear() {
        // numpy.quantile([1, 2, 4, 8], [0.01, 0.5, 0.99]) = [1.03, 3.0, 7.88]
        let v = [1.0, 2.0, 4.0, 8.0];
        assert!((exact_quantile(&v, 0.01) - 1.03).abs() < 1e-12);
        assert_eq!(exact_quantile(&v, 0.5), 3.0);
        assert!((exact_quantile(&v, 0.99) - 7.88).abs() < 1e-12);
    }

    #[test]
    fn histogram_quantiles_are_within_the_stated_bound_of_exact() {
        let values = sample(50_000, 7);
        let mut h = GridHistogram::default();
        for chunk in values.chunks(777) {
            h.insert(chunk);
        }
        let m = Moments::of(&values);
        let range = m.max - m.min;
        for (q, _) in QUANTILES {
            let err = (h.quantile(q, m.min, m.max) - exact(&values, q)).abs();
            assert!(
                err <= 2.0 * range / (GRID_BINS as f64 - 2.0),
                "q{q}: error {err}, range {range}"
            );
            assert!(err <= 1e-4 * range);
        }
    }

    #[test]
    fn merged_histograms_equal_one_built_sequentially_in_any_grouping() {
        let values = sample(20_000, 3);
        let mut whole = GridHistogram::default();
        for chunk in values.chunks(1000) {
            whole.insert(chunk);
        }
        // Three shards, merged in two different orders.
        let parts: Vec<GridHistogram> = values
            .chunks(7000)
            .map(|c| {
                let mut h = GridHistogram::default();
                for chunk in c.chunks(500) {
                    h.insert(chunk);
                }
                h
            })
            .collect();
        let mut a = GridHistogram::default();
        for p in &parts {
            a.merge(p);
        }
        let mut b = parts[2].clone();
        b.merge(&parts[0]);
        b.merge(&parts[1]);
        assert_eq!(a, whole);
        assert_eq!(b, whole);
    }

    #[test]
    fn constant_values_then_a_range_keep_every_count() {
        let mut h = GridHistogram::default();
        h.insert(&[2.0; 10]);
        assert_eq!(h.quantile(0.5, 2.0, 2.0), 2.0);
        let mut other = GridHistogram::default();
        other.insert(&[-1.0, 5.0]);
        h.merge(&other);
        assert_eq!(h.count(), 12);
        assert!((h.quantile(0.5, -1.0, 5.0) - 2.0).abs() < 1e-3);
    }

    #[test]
    fn moments_merge_equals_moments_of_the_union() {
        let a = sample(1000, 1);
        let b = sample(333, 2);
        let mut m = Moments::of(&a);
        m.merge(&Moments::of(&b));
        let all: Vec<f64> = a.iter().chain(&b).copied().collect();
        let u = Moments::of(&all);
        assert_eq!(m.count, u.count);
        assert!((m.mean - u.mean).abs() < 1e-12);
        assert!((m.std() - u.std()).abs() < 1e-9);
        assert_eq!((m.min, m.max), (u.min, u.max));
    }

    #[test]
    fn channel_counts_give_exact_camera_stats() {
        // Two frames of two pixels: R = {0, 255, 51, 51}, G = {10, 10, 10, 10}, B = {0, 0, 0, 255}.
        let px = [0, 10, 0, 255, 10, 0, 51, 10, 0, 51, 10, 255];
        let s = ChannelCounts::of(&px, 2).stats();
        assert_eq!(s.count, 2);
        assert_eq!(s.min, vec![0.0, 10.0 / 255.0, 0.0]);
        assert_eq!(s.max, vec![1.0, 10.0 / 255.0, 1.0]);
        let r: Vec<f64> = [0.0, 255.0, 51.0, 51.0].iter().map(|v| v / 255.0).collect();
        assert!((s.mean[0] - Moments::of(&r).mean).abs() < 1e-12);
        assert!((s.std[0] - Moments::of(&r).std()).abs() < 1e-12);
        for (qi, (q, _)) in QUANTILES.iter().enumerate() {
            assert!((s.quantiles[qi][0] - exact(&r, *q)).abs() < 1e-12);
        }
        let j = s.to_json();
        assert_eq!(j["mean"][1], json!([[10.0 / 255.0]]));
        assert_eq!(j["count"], json!([2]));
    }
}
