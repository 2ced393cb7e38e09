//! Episode filters: which episodes a build leaves out, and why.
//!
//! A source manifest says where its dataset records success (`[filters] success`: DROID's
//! `/success/` in `episode_metadata/file_path`, kuka's episode-level `success`, bc_z's per-step
//! `episode_success`); a mixture says which filters it applies (`filters = ["success",
//! "instruction"]`, `min_length = N`). Every filtered episode is recorded with its reason in the
//! dataset's `meta/oxemix_filtered.jsonl` and counted per reason in the build summary and
//! `oxemix.json`: nothing is dropped silently.

use ingest::rlds::{RldsEpisode, TfData};
use lerobot::Episode;
use serde::{Deserialize, Serialize};

use crate::KeyRef;

/// Where a dataset records an episode's success.
#[derive(Debug, Clone, PartialEq)]
pub struct SuccessRule {
    /// A boolean or number (success where it is >= 0.5; a per-step value counts at the last
    /// step), or with `contains` a text value.
    pub key: KeyRef,
    /// Success where the text value contains this (DROID: `/success/`).
    pub contains: Option<String>,
}

/// The filters a mixture, or one of its entries, applies (none by default).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeFilters {
    /// Leave out episodes a dataset records as unsuccessful (datasets that record nothing keep
    /// every episode).
    pub success: bool,
    /// Leave out episodes without an instruction on any frame.
    pub instruction: bool,
    /// Leave out episodes shorter than this many frames (after `drop_first`).
    pub min_length: Option<u64>,
}

/// The names `filters = [...]` takes.
pub const FILTER_NAMES: [&str; 2] = ["success", "instruction"];

impl EpisodeFilters {
    pub fn any(&self) -> bool {
        self.success || self.instruction || self.min_length.is_some()
    }

    /// Both sets of filters at once (the longer `min_length` where both give one).
    pub fn union(&self, other: &EpisodeFilters) -> EpisodeFilters {
        EpisodeFilters {
            success: self.success || other.success,
            instruction: self.instruction || other.instruction,
            min_length: self.min_length.max(other.min_length),
        }
    }
}

/// Why an episode was left out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FilterReason {
    Unsuccessful,
    NoInstruction,
    TooShort,
}

impl FilterReason {
    /// The name counts are kept under (`oxemix.json`, the summary, the report).
    pub fn as_str(self) -> &'static str {
        match self {
            FilterReason::Unsuccessful => "unsuccessful",
            FilterReason::NoInstruction => "no_instruction",
            FilterReason::TooShort => "too_short",
        }
    }
}

/// Whether the episode succeeded by `rule`, read from its raw values.
pub fn success_of(rule: &SuccessRule, ep: &RldsEpisode) -> Result<bool, String> {
    let k = &rule.key;
    let t = ep
        .values
        .get(&k.key)
        .ok_or_else(|| format!("success key '{}': no such feature in the episode", k.key))?;
    match (&t.data, &rule.contains) {
        (TfData::Bytes(b), Some(needle)) => {
            let last = b
                .last()
                .ok_or_else(|| format!("success key '{}' is empty", k.key))?;
            Ok(String::from_utf8_lossy(last).contains(needle.as_str()))
        }
        (TfData::Bytes(_), None) => {
            Err(format!("success key '{}' is text: give `contains`", k.key))
        }
        (_, Some(_)) => Err(format!(
            "success key '{}' is not text, so `contains` cannot apply",
            k.key
        )),
        (data, None) => {
            let v = match data {
                TfData::F32(v) => v.last().map(|&x| f64::from(x)),
                TfData::F64(v) => v.last().copied(),
                TfData::I64(v) => v.last().map(|&x| x as f64),
                TfData::U8(v) => v.last().map(|&x| f64::from(x)),
                TfData::Bytes(_) => unreachable!("matched above"),
            };
            let v = v.ok_or_else(|| format!("success key '{}' is empty", k.key))?;
            if !v.is_finite() {
                return Err(format!("success key '{}' is {v}", k.key));
            }
            Ok(v >= 0.5)
        }
    }
}

/// Why `filters` leave out the mapped episode `ep` (`success`: what its dataset records, if
/// anything), or `None` to keep it. The first reason that applies, in the order success,
/// instruction, length.
pub fn verdict(
    filters: &EpisodeFilters,
    success: Option<bool>,
    ep: &Episode,
) -> Option<FilterReason> {
    if filters.success && success == Some(false) {
        return Some(FilterReason::Unsuccessful);
    }
    if filters.instruction && ep.tasks.iter().all(|t| t.trim().is_empty()) {
        return Some(FilterReason::NoInstruction);
    }
    if filters.min_length.is_some_and(|m| (ep.length as u64) < m) {
        return Some(FilterReason::TooShort);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use ingest::rlds::tfds::TfDtype;
    use ingest::rlds::TfTensor;

    fn episode(key: &str, dtype: TfDtype, data: TfData) -> RldsEpisode {
        RldsEpisode {
            shard: "s".into(),
            offset: 0,
            index_in_shard: 0,
            steps: 3,
            values: [(
                key.to_string(),
                TfTensor {
                    dtype,
                    shape: vec![3],
                    data,
                },
            )]
            .into(),
        }
    }

    #[test]
    fn success_reads_text_booleans_and_the_last_step_of_a_per_step_value() {
        let rule = |key: &str, contains: Option<&str>| SuccessRule {
            key: KeyRef::whole(key),
            contains: contains.map(String::from),
        };
        let path = |p: &str| episode("f", TfDtype::String, TfData::Bytes(vec![p.into()]));
        let droid = rule("f", Some("/success/"));
        assert!(success_of(&droid, &path("/droid/success/2023/ep.h5")).unwrap());
        assert!(!success_of(&droid, &path("/droid/failure/2023/ep.h5")).unwrap());
        let kuka = rule("success", None);
        let b = |v: i64| episode("success", TfDtype::Bool, TfData::I64(vec![v]));
        assert!(success_of(&kuka, &b(1)).unwrap());
        assert!(!success_of(&kuka, &b(0)).unwrap());
        // bc_z: per step, read at the last step.
        let bcz = rule("e", None);
        let f = |v: Vec<f32>| episode("e", TfDtype::Float32, TfData::F32(v));
        assert!(success_of(&bcz, &f(vec![0.0, 0.0, 1.0])).unwrap());
        assert!(!success_of(&bcz, &f(vec![1.0, 1.0, 0.0])).unwrap());
        assert!(success_of(&bcz, &f(vec![f32::NAN])).is_err());
        assert!(success_of(&rule("e", Some("x")), &f(vec![1.0])).is_err());
        assert!(success_of(&rule("f", None), &path("x")).is_err());
        assert!(success_of(&rule("missing", None), &b(1)).is_err());
    }

    #[test]
    fn the_verdict_names_the_first_filter_that_applies() {
        let ep = |tasks: &[&str], length: usize| Episode {
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
            length,
            ..Episode::default()
        };
        let all = EpisodeFilters {
            success: true,
            instruction: true,
            min_length: Some(5),
        };
        assert_eq!(
            verdict(&all, Some(false), &ep(&[""], 2)),
            Some(FilterReason::Unsuccessful)
        );
        assert_eq!(
            verdict(&all, None, &ep(&["", " "], 2)),
            Some(FilterReason::NoInstruction)
        );
        assert_eq!(
            verdict(&all, Some(true), &ep(&["pick"], 4)),
            Some(FilterReason::TooShort)
        );
        assert_eq!(verdict(&all, Some(true), &ep(&["pick"], 5)), None);
        // Off, nothing is left out.
        let none = EpisodeFilters::default();
        assert!(!none.any());
        assert_eq!(verdict(&none, Some(false), &ep(&[""], 1)), None);
    }
}
