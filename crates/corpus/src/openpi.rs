//! openpi's `norm_stats.json` for a corpus: one file per normalisation group (a dataset, an
//! embodiment tag or the whole corpus, as [`NormMode`] groups them), in the layout openpi's
//! `openpi.shared.normalize.load` reads from `<assets_dir>/<asset_id>/norm_stats.json`:
//! `{"norm_stats": {"actions": {mean, std, q01, q99}, "state": {...}}}`.
//!
//! The values are oxemix's, not recomputed: for `actions`, `mean`/`std` are the exact moments of
//! the group's valid action values (where `mask.action` is 1, merged from each dataset's
//! `meta/oxemix_stats.json`), and `q01`/`q99` are exactly the low and high the oxemix trainer
//! normalises that group with ([`Normalization`]), so openpi's quantile normalisation
//! `2 (x - q01) / (q99 - q01 + 1e-6) - 1` gives what `oxemix train` gives (without its clipping,
//! which openpi does not do). A slot no dataset of the group fills gets mean 0, std 1, q01 -1 and
//! q99 1, so its zero padding normalises to 0 under either of openpi's normalisations. `state` is
//! `observation.state` over every frame, merged across the group's datasets when they all have
//! the same state width, and left out (openpi then leaves state as it is) when they do not.

use std::collections::BTreeMap;
use std::path::Path;

use lerobot::stats::{DatasetAccumulators, NumericAccumulator};
use serde::Serialize;
use serde_json::{json, Value};

use crate::norm::{datasets_with_episodes, NormMode, Normalization};
use crate::space::{ACTION_DIM, VALID_ACTION};

/// The file openpi reads in each asset directory.
pub const NORM_STATS_FILE: &str = "norm_stats.json";

/// One normalisation group's file, and what went into it.
#[derive(Debug, Clone, Serialize)]
pub struct NormStatsAsset {
    /// The directory name under the output (openpi's `asset_id`).
    pub asset_id: String,
    pub datasets: Vec<String>,
    /// Frames whose statistics went into it.
    pub frames: u64,
    /// What `actions.q01`/`q99` hold: `q01/q99` or, for the datasets VLAFlow's per-embodiment
    /// normalisation scales by their range, `min/max`.
    pub actions_range: String,
    /// Action slots no dataset of the group fills (given identity statistics).
    pub unfilled_slots: Vec<usize>,
    /// The width of `state`; `None` when it was left out, `state_left_out` saying why.
    pub state_width: Option<usize>,
    pub state_left_out: Option<String>,
    /// The `norm_stats.json` to write.
    #[serde(skip)]
    pub json: Value,
}

/// The action statistics of a group: merged valid-value moments, the normalisation's range.
fn actions_json(valid: &NumericAccumulator, low: &[f64], high: &[f64]) -> (Value, Vec<usize>) {
    let mut mean = vec![0.0; ACTION_DIM];
    let mut std = vec![1.0; ACTION_DIM];
    let mut q01 = vec![-1.0; ACTION_DIM];
    let mut q99 = vec![1.0; ACTION_DIM];
    let mut unfilled = Vec::new();
    for d in 0..ACTION_DIM {
        let m = valid.moments.get(d).copied().unwrap_or_default();
        let (lo, hi) = (low[d], high[d]);
        if m.count == 0 || !lo.is_finite() || !hi.is_finite() {
            unfilled.push(d);
            continue;
        }
        mean[d] = m.mean;
        std[d] = m.std();
        q01[d] = lo;
        q99[d] = hi;
    }
    (
        json!({"mean": mean, "std": std, "q01": q01, "q99": q99}),
        unfilled,
    )
}

/// The `norm_stats.json` of every normalisation group of the built corpus at `corpus` under
/// `mode`, one per group, in group order.
pub fn norm_stats(corpus: &Path, mode: NormMode) -> Result<Vec<NormStatsAsset>, String> {
    let (manifest, manifest_path, listed) = datasets_with_episodes(corpus)?;
    let norm = Normalization::of(mode, &manifest, &manifest_path, &listed)?;
    let mut groups: BTreeMap<String, Vec<(&str, &Path)>> = BTreeMap::new();
    for (name, root, _) in &listed {
        let stats = norm
            .get(name)
            .ok_or_else(|| format!("{}: no statistics for '{name}'", manifest_path.display()))?;
        let asset = match mode {
            NormMode::Corpus => "corpus".to_string(),
            _ => stats.group.clone(),
        };
        groups.entry(asset).or_default().push((name, root));
    }
    let mut out = Vec::new();
    for (asset_id, members) in groups {
        let first = norm.get(members[0].0).expect("looked up above");
        let mut valid = NumericAccumulator::default();
        let mut state: Option<(NumericAccumulator, usize)> = None;
        let mut state_left_out: Option<String> = None;
        let mut frames = 0u64;
        for (name, root) in &members {
            let acc = DatasetAccumulators::load(root)?;
            let stats_path = root.join(lerobot::stats::ACCUMULATORS_PATH);
            let a = acc.numeric.get(VALID_ACTION).ok_or_else(|| {
                format!(
                    "{}: no '{VALID_ACTION}' (was it made by oxemix build?)",
                    stats_path.display()
                )
            })?;
            if a.moments.len() != ACTION_DIM || a.histograms.len() != ACTION_DIM {
                return Err(format!(
                    "{}: '{VALID_ACTION}' has {} dimensions, not {ACTION_DIM}",
                    stats_path.display(),
                    a.moments.len()
                ));
            }
            valid.merge(a);
            // Every frame adds one value to each dimension of its action.
            frames += acc
                .numeric
                .get("action")
                .and_then(|a| a.moments.first())
                .map_or(0, |m| m.count);
            if state_left_out.is_some() {
                continue;
            }
            match (acc.numeric.get("observation.state"), &mut state) {
                (None, _) => {
                    state_left_out = Some(format!("{name} has no observation.state statistics"))
                }
                (Some(s), _) if s.histograms.len() != s.moments.len() => {
                    return Err(format!(
                        "{}: observation.state's statistics are malformed",
                        stats_path.display()
                    ))
                }
                (Some(s), None) => state = Some((s.clone(), s.moments.len())),
                (Some(s), Some((merged, width))) if s.moments.len() == *width => merged.merge(s),
                (Some(s), Some((_, width))) => {
                    state_left_out = Some(format!(
                        "the datasets' states differ in width ({} has {width}, {name} {})",
                        members[0].0,
                        s.moments.len()
                    ))
                }
            }
        }
        if state_left_out.is_some() {
            state = None;
        }
        let (actions, unfilled_slots) = actions_json(&valid, &first.low, &first.high);
        let mut stats = serde_json::Map::new();
        stats.insert("actions".into(), actions);
        let state_width = state.map(|(acc, w)| {
            // The dataset statistics' own merge: exact moments, histogram quantiles.
            let st = acc.stats(frames);
            stats.insert(
                "state".into(),
                json!({"mean": st.mean, "std": st.std, "q01": st.get("q01"), "q99": st.get("q99")}),
            );
            w
        });
        out.push(NormStatsAsset {
            asset_id,
            datasets: members.iter().map(|(n, _)| n.to_string()).collect(),
            frames,
            actions_range: first.kind.clone(),
            unfilled_slots,
            state_width,
            state_left_out,
            json: json!({ "norm_stats": stats }),
        });
    }
    Ok(out)
}
