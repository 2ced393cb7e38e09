//! `oxemix build --plan`: what a mixture resolves to on disk, before any work. The mixture is
//! resolved against the data root, every source opened and its manifest checked against the
//! dataset's features (exactly as a build starts), and the datasets listed per group with their
//! episodes, frames, hours and sampling probabilities, beside VLAFlow's own figures.
//!
//! LeRobot sources give exact frames from their episode metadata. RLDS metadata counts episodes
//! per shard but not steps, so an RLDS source's frames are unknown unless `count` reads its
//! records (decoding one per-step feature of each, for the step count, and nothing else). With
//! `count`, a dataset's episode filters (its mixture's and its entry's) are applied to the RLDS
//! records too, on the data without the cameras, and the episodes they leave out are counted per
//! reason; without it, and for LeRobot and MCAP sources, filters are counted by the build.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::sources::open_sources;
use super::{BuildError, Shard};
use crate::manifest::mixture::{sampling_probabilities, Mixture};

/// VLAFlow's README figures per source group ("OXEMix Pre-training Corpus"): (group, hours,
/// episodes). Its OpenX-Augmented row does not say whether an episode rendered onto 8 robots
/// counts once or 8 times; a plan counts every (dataset, robot) rendering as its own dataset,
/// which is what VLAFlow's sampler draws from.
pub const VLAFLOW_FIGURES: [(&str, f64, u64); 3] = [
    ("OpenX", 1365.1, 509_203),
    ("OpenX-Augmented", 3512.0, 1_010_536),
    ("RoboCOIN", 140.9, 16_870),
];

#[derive(Debug, Clone, Serialize)]
pub struct PlannedDataset {
    pub name: String,
    /// The mixture entry it comes from.
    pub entry: String,
    pub group: String,
    pub embodiment: String,
    pub format: &'static str,
    pub data: String,
    pub manifest: String,
    pub fps: f64,
    /// Episodes in the build's range (the whole dataset without `--shard`) that its filters
    /// keep, where counted (`--count`), else all of them.
    pub episodes: u64,
    /// Frames of those episodes (after the manifest's `drop_first`), where known.
    pub frames: Option<u64>,
    /// Episodes the filters leave out, per reason, where counted.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub filtered: BTreeMap<String, u64>,
    pub hours: Option<f64>,
    pub weight: f64,
    /// p_i ~ (w_i n_i)^alpha, where every dataset's frames are known.
    pub probability: Option<f64>,
    /// What building it would cost on this machine (`--estimate`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub estimate: Option<Estimate>,
}

/// What building a dataset (or all) would take, from its first episodes prepared here.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Estimate {
    /// The frames the estimate is for: the plan's where known, else the episodes times the
    /// calibrated episodes' mean length.
    pub frames: u64,
    /// Whether `frames` was itself estimated (an RLDS or MCAP source without `--count`).
    pub frames_estimated: bool,
    /// The dataset's bytes as written (video, data, metadata), estimated.
    pub bytes: u64,
    /// CPU-hours to prepare it (every thread, the encoder's included), estimated.
    pub cpu_hours: f64,
    /// The frames the rates were measured on.
    pub calibrated_frames: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlannedGroup {
    pub group: String,
    pub datasets: usize,
    pub episodes: u64,
    /// The sum over the group's datasets, where every one is known.
    pub frames: Option<u64>,
    pub hours: Option<f64>,
    pub probability: Option<f64>,
    /// VLAFlow's README figures for a group of that name: hours and episodes.
    pub vlaflow_hours: Option<f64>,
    pub vlaflow_episodes: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub mixture: String,
    pub manifest: String,
    pub manifest_hash: String,
    pub alpha: f64,
    pub shard: Shard,
    /// Whether RLDS frames were counted from the records (`--count`).
    pub counted: bool,
    pub datasets: Vec<PlannedDataset>,
    pub groups: Vec<PlannedGroup>,
    pub episodes: u64,
    pub frames: Option<u64>,
    pub hours: Option<f64>,
    /// Episodes left out by the filters, per reason, over the counted datasets.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub filtered: BTreeMap<String, u64>,
    /// The sum of the datasets' estimates (`--estimate`), where every dataset has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub estimate: Option<Estimate>,
}

/// Resolves and checks mixture `select` of `manifest` and lists what a build of `shard` would
/// read; with `count`, reads every RLDS record in range for its step count. What a source's
/// metadata says that the user should read goes to `report`.
pub fn plan(
    manifest: &Path,
    select: Option<&str>,
    data_root: Option<&Path>,
    shard: Shard,
    alpha: Option<f64>,
    count: bool,
    report: &super::progress::Report,
) -> Result<Plan, BuildError> {
    let mixture = Mixture::load(manifest, select, data_root)?;
    let alpha = alpha.unwrap_or(mixture.alpha);
    let sources = open_sources(&mixture, shard, report)?;
    let mut datasets = Vec::new();
    for src in &sources {
        let e = src.entry;
        let (from, to) = src.range;
        let format = src.data.format();
        let (episodes, frames, filtered) = match src.data.count(src, count)? {
            Some(c) => (c.episodes, Some(c.frames), c.filtered),
            None => (to - from, None, BTreeMap::new()),
        };
        let fps = e.manifest.fps.as_f64();
        datasets.push(PlannedDataset {
            name: e.name.clone(),
            entry: e.entry.clone(),
            group: e.group.clone(),
            embodiment: e.embodiment.clone(),
            format,
            data: e.source.clone(),
            manifest: e.manifest_path.display().to_string(),
            fps,
            episodes,
            frames,
            filtered,
            hours: frames.map(|f| f as f64 / fps / 3600.0),
            weight: e.weight,
            probability: None,
            estimate: None,
        });
    }
    let all_known: Option<Vec<u64>> = datasets.iter().map(|d| d.frames).collect();
    if let Some(frames) = &all_known {
        let weights: Vec<f64> = datasets.iter().map(|d| d.weight).collect();
        for (d, p) in datasets
            .iter_mut()
            .zip(sampling_probabilities(&weights, frames, alpha))
        {
            d.probability = Some(p);
        }
    }
    let mut groups: Vec<PlannedGroup> = Vec::new();
    for d in &datasets {
        let i = match groups.iter().position(|g| g.group == d.group) {
            Some(i) => i,
            None => {
                let vf = VLAFLOW_FIGURES.iter().find(|(g, ..)| *g == d.group);
                groups.push(PlannedGroup {
                    group: d.group.clone(),
                    datasets: 0,
                    episodes: 0,
                    frames: Some(0),
                    hours: Some(0.0),
                    probability: Some(0.0),
                    vlaflow_hours: vf.map(|v| v.1),
                    vlaflow_episodes: vf.map(|v| v.2),
                });
                groups.len() - 1
            }
        };
        let g = &mut groups[i];
        g.datasets += 1;
        g.episodes += d.episodes;
        g.frames = g.frames.zip(d.frames).map(|(a, b)| a + b);
        g.hours = g.hours.zip(d.hours).map(|(a, b)| a + b);
        g.probability = g.probability.zip(d.probability).map(|(a, b)| a + b);
    }
    let mut filtered = BTreeMap::new();
    for d in &datasets {
        for (reason, n) in &d.filtered {
            *filtered.entry(reason.clone()).or_default() += n;
        }
    }
    Ok(Plan {
        filtered,
        mixture: mixture.name.clone(),
        manifest: mixture.path.display().to_string(),
        manifest_hash: mixture.hash.clone(),
        alpha,
        shard,
        counted: count,
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        frames: all_known.as_ref().map(|f| f.iter().sum()),
        hours: datasets.iter().map(|d| d.hours).sum(),
        datasets,
        groups,
        estimate: None,
    })
}

/// How many episodes of each dataset `estimate` prepares to measure the rates.
pub const CALIBRATION_EPISODES: usize = 2;

/// Fills `plan` (made by [`plan`] from the same `manifest`, `select`, `data_root` and `shard`)
/// with what building each dataset would take on this machine: its first
/// [`CALIBRATION_EPISODES`] episodes are read, mapped, encoded with `writer` (every camera
/// encoded, as for a source whose video cannot be copied) and written as a LeRobot dataset in a
/// scratch directory under `scratch` (removed after), one at a time; their CPU time per frame
/// is scaled to the dataset's frames, and its bytes follow the line through the datasets of
/// the first episode and of all of them (a fixed part and a part per frame). Where a dataset's frames are not known (RLDS without `--count`, MCAP),
/// its episodes times the calibrated episodes' mean length stand in for them.
pub fn estimate(
    plan: &mut Plan,
    manifest: &Path,
    select: Option<&str>,
    data_root: Option<&Path>,
    writer: &lerobot::writer::WriterOptions,
    scratch: &Path,
) -> Result<(), BuildError> {
    let mixture = Mixture::load(manifest, select, data_root)?;
    let sources = open_sources(&mixture, plan.shard, &super::progress::Report::none())?;
    let work = scratch.join(format!(".oxemix-estimate-{}", std::process::id()));
    lerobot::files::create_dir_durably(&work)?;
    let measured: Result<Vec<Option<super::prepare::Calibration>>, BuildError> = sources
        .iter()
        .enumerate()
        .map(|(s, src)| super::prepare::calibrate(src, s, writer, &work, CALIBRATION_EPISODES))
        .collect();
    let _ = lerobot::files::remove_dir_within(scratch, &work);
    for (d, c) in plan.datasets.iter_mut().zip(measured?) {
        let Some(c) = c else { continue };
        let (frames, frames_estimated) = match d.frames {
            Some(f) => (f, false),
            None => {
                let mean =
                    c.frames as f64 / CALIBRATION_EPISODES.min(d.episodes as usize).max(1) as f64;
                ((mean * d.episodes as f64).round() as u64, true)
            }
        };
        d.estimate = Some(Estimate {
            frames,
            frames_estimated,
            bytes: c.bytes_for(frames),
            cpu_hours: c.cpu_s / c.frames.max(1) as f64 * frames as f64 / 3600.0,
            calibrated_frames: c.frames,
        });
    }
    let all: Option<Vec<Estimate>> = plan.datasets.iter().map(|d| d.estimate).collect();
    plan.estimate = all.map(|all| Estimate {
        frames: all.iter().map(|e| e.frames).sum(),
        frames_estimated: all.iter().any(|e| e.frames_estimated),
        bytes: all.iter().map(|e| e.bytes).sum(),
        cpu_hours: all.iter().map(|e| e.cpu_hours).sum(),
        calibrated_frames: all.iter().map(|e| e.calibrated_frames).sum(),
    });
    Ok(())
}

/// `12.5 CPU-h`, `3.2 CPU-min`, `0.4 CPU-s`.
fn cpu_text(hours: f64) -> String {
    if hours >= 1.0 {
        format!("{hours:.1} CPU-h")
    } else if hours * 60.0 >= 1.0 {
        format!("{:.1} CPU-min", hours * 60.0)
    } else {
        format!("{:.1} CPU-s", hours * 3600.0)
    }
}

/// `1.2 GB`, `340 MB`, `12 kB`.
fn size_text(bytes: u64) -> String {
    let b = bytes as f64;
    match b {
        b if b >= 1e12 => format!("{:.1} TB", b / 1e12),
        b if b >= 1e9 => format!("{:.1} GB", b / 1e9),
        b if b >= 1e6 => format!("{:.1} MB", b / 1e6),
        b if b >= 1e3 => format!("{:.0} kB", b / 1e3),
        b => format!("{b:.0} B"),
    }
}

/// "2 unsuccessful, 1 no_instruction".
fn reasons(counts: &BTreeMap<String, u64>) -> String {
    let parts: Vec<String> = counts.iter().map(|(r, n)| format!("{n} {r}")).collect();
    parts.join(", ")
}

/// The plan as a table, one row per dataset and one per group.
pub fn render(plan: &Plan) -> String {
    use std::fmt::Write;
    let opt_u = |v: Option<u64>| v.map_or("?".to_string(), |v| v.to_string());
    let opt_h = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{v:.2}"));
    let opt_p = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{:.4}", v));
    let mut s = String::new();
    let _ = writeln!(
        s,
        "mixture {} ({}), alpha {}, shard {}/{}",
        plan.mixture, plan.manifest, plan.alpha, plan.shard.index, plan.shard.count
    );
    for g in &plan.groups {
        let _ = writeln!(s, "\n{} ({} datasets)", g.group, g.datasets);
        let _ = writeln!(
            s,
            "  {:<52} {:>9} {:>11} {:>9} {:>7} {:>8}  embodiment",
            "dataset", "episodes", "frames", "hours", "weight", "p"
        );
        for d in plan.datasets.iter().filter(|d| d.group == g.group) {
            let _ = write!(
                s,
                "  {:<52} {:>9} {:>11} {:>9} {:>7} {:>8}  {}",
                d.name,
                d.episodes,
                opt_u(d.frames),
                opt_h(d.hours),
                d.weight,
                opt_p(d.probability),
                d.embodiment
            );
            if !d.filtered.is_empty() {
                let _ = write!(s, "  (filtered out: {})", reasons(&d.filtered));
            }
            let _ = writeln!(s);
        }
        let _ = write!(
            s,
            "  {:<52} {:>9} {:>11} {:>9} {:>7} {:>8}",
            "total",
            g.episodes,
            opt_u(g.frames),
            opt_h(g.hours),
            "",
            opt_p(g.probability)
        );
        if let (Some(h), Some(e)) = (g.vlaflow_hours, g.vlaflow_episodes) {
            let _ = write!(s, "  (VLAFlow: {h} h, {e} episodes)");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "\nall: {} datasets, {} episodes, {} frames, {} h",
        plan.datasets.len(),
        plan.episodes,
        opt_u(plan.frames),
        opt_h(plan.hours)
    );
    if !plan.filtered.is_empty() {
        let _ = writeln!(
            s,
            "filtered out: {} (episodes, frames and p are of the episodes kept)",
            reasons(&plan.filtered)
        );
    }
    let unknown = |format: &str| {
        plan.datasets
            .iter()
            .any(|d| d.format == format && d.frames.is_none())
    };
    if unknown("rlds") {
        let _ = writeln!(
            s,
            "?: RLDS metadata counts episodes, not steps; `--plan --count` reads the records for exact frames"
        );
    }
    if unknown("mcap") {
        let _ = writeln!(
            s,
            "?: an MCAP recording's frames are known once its clock topic is replayed, which the build does"
        );
    }
    if plan.datasets.iter().any(|d| d.estimate.is_some()) {
        let _ = writeln!(
            s,
            "\nestimate on this machine (from each dataset's first {CALIBRATION_EPISODES} episodes built here, every camera encoded):"
        );
        let line = |name: &str, e: &Estimate| {
            format!(
                "  {:<52} {:>11} frames{} {:>10} {:>14}",
                name,
                e.frames,
                if e.frames_estimated { "~" } else { " " },
                size_text(e.bytes),
                cpu_text(e.cpu_hours)
            )
        };
        for d in &plan.datasets {
            match &d.estimate {
                Some(e) => {
                    let _ = writeln!(s, "{}", line(&d.name, e));
                }
                None => {
                    let _ = writeln!(s, "  {:<52} (no episode could be prepared)", d.name);
                }
            }
        }
        if let Some(e) = &plan.estimate {
            let _ = writeln!(s, "{}", line("total", e));
            let _ = writeln!(
                s,
                "  (~: frames estimated from the mean episode length; CPU time is of all threads: on N cores the wall time is about a Nth of it)"
            );
        }
    }
    s
}
