//! The manifests and the 14-D mapping: what a source dataset is and how its episodes become
//! LeRobot episodes in the unified action space.
//!
//! - here: source manifests, one declarative TOML file per source dataset saying which keys hold
//!   the cameras, state, language and action, and which named operations turn the action into
//!   the unified 14-D space (`docs/MANIFESTS.md`; every error names the manifest file and line);
//! - [`mixture`]: mixture manifests (which datasets, where, with which weights);
//! - [`mapping`]: the one generic mapper, a manifest applied to a source's episode;
//! - [`lerobot_source`], [`mcap_source`]: the adapters that give LeRobot and MCAP sources the
//!   mapper's form (RLDS needs none); [`inspect`]: what a source holds, for a manifest's author;
//! - [`init`]: a manifest to start from, written from what a source holds;
//! - [`filter`]: the episode filters; [`SourceKind`]: the kinds of source and what a manifest
//!   knows of each.
//!
//! Reads source files only, through `ingest` and `lerobot`; writes nothing. The `oxemix`
//! crate's stages use it (re-exported as `oxemix::manifest`); it uses none of them.

pub mod filter;
pub mod init;
pub mod inspect;
mod kind;
pub mod lerobot_source;
pub mod mapping;
pub mod mcap_source;
pub mod mixture;

pub use kind::SourceKind;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use corpus::slots::{Frame, Quantity, SlotSemantics, StepKind, Unit};
use corpus::space::ACTION_NAMES;
use ingest::rlds::tfds::{Leaf, TfdsFeature};
use serde::Deserialize;
use toml::Spanned;
use video::FrameRate;

/// A manifest problem, naming the file and the line (`line` 0: the file as a whole, shown
/// without a line number).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ManifestError {
    pub path: PathBuf,
    pub line: usize,
    pub reason: String,
}

impl std::fmt::Display for ManifestError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            0 => write!(f, "{}: {}", self.path.display(), self.reason),
            n => write!(f, "{}:{n}: {}", self.path.display(), self.reason),
        }
    }
}

/// The name of `names` closest to `wanted` by edit distance, if it is close enough to be the
/// one meant (at most a third of its length off): for "did you mean" hints.
pub fn closest<'a>(wanted: &str, names: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let distance = |a: &str, b: &str| {
        let b: Vec<char> = b.chars().collect();
        let mut row: Vec<usize> = (0..=b.len()).collect();
        for (i, ca) in a.chars().enumerate() {
            let mut prev = row[0];
            row[0] = i + 1;
            for (j, &cb) in b.iter().enumerate() {
                let cur = row[j + 1];
                row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
                prev = cur;
            }
        }
        row[b.len()]
    };
    names
        .into_iter()
        .map(|n| (distance(wanted, n), n))
        .filter(|&(d, n)| d > 0 && d * 3 <= n.chars().count().max(3))
        .min()
        .map(|(_, n)| n)
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSection {
    pub name: String,
    pub source: Spanned<String>,
    /// Frames per second: a whole number, or a decimal such as 3.75 (kept as an exact fraction).
    pub fps: Spanned<f64>,
    pub robot_type: Option<String>,
    /// The group a mixture entry of this dataset is in unless it says otherwise (`DROID`,
    /// `OXE`, `OXE-AugE`, `RoboCOIN`, ...); `OXE` by default.
    pub group: Option<String>,
    /// `physical` (metres/radians per step), `joint` or `unitless`: only physical actions get
    /// the natural-language description.
    pub units: Spanned<String>,
    /// The OpenVLA/Octo transform this manifest reproduces.
    pub reproduces: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageSection {
    pub key: Spanned<String>,
    /// The key holds Unicode code points (int32, NUL-padded), as language_table's does.
    #[serde(default)]
    pub codepoints: bool,
    /// Text keys tried in order where `key` is empty at a step (DROID's language_instruction_2,
    /// _3); a step empty in all of them has no instruction.
    #[serde(default)]
    pub fallback: Vec<Spanned<String>>,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct StateSection {
    pub keys: Vec<Spanned<String>>,
    #[serde(default)]
    pub names: Option<Spanned<Vec<String>>>,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSection {
    /// Steps dropped at the start (Bridge OXE's all-zero first action).
    #[serde(default)]
    pub drop_first: usize,
    /// MCAP sources: frames are this topic's messages (DROID's layout, where every timestep's
    /// messages share one log time) instead of a fixed grid at `fps`.
    #[serde(default)]
    pub clock: Option<Spanned<String>>,
    /// MCAP sources: a topic whose messages (any type) start episodes; a recording holds one
    /// episode per marker, from it to the next (the last to the end of the file).
    #[serde(default)]
    pub marker: Option<Spanned<String>>,
}

/// Where a group of action slots comes from.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum SlotSource {
    /// `"KEY[a:b]"`: the values as stored.
    Direct(String),
    Derived(Box<Derived>),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Derived {
    /// Per-step difference of consecutive values: `x[t+1] - x[t]` (the last step is masked).
    pub delta_of: Option<String>,
    /// Relative rotation `R_t^T R_{t+1}` of consecutive Euler angles (roll, pitch, yaw; extrinsic
    /// xyz), as roll/pitch/yaw wrapped to (-pi, pi] (the last step is masked).
    pub relative_rotation_of: Option<String>,
    /// The same of consecutive unit quaternions (4 values, in `quaternion_order`).
    pub relative_rotation_of_quaternion: Option<String>,
    /// The wrapped difference of consecutive Euler angles, `wrap(e[t+1] - e[t])` per angle into
    /// (-pi, pi] (what VLAFlow, OpenVLA's Bridge relabelling and GR00T's delta mode compute, VLAFlow
    /// without the wrap; the last step is masked).
    pub euler_difference_of: Option<String>,
    /// The same of consecutive quaternions (in `quaternion_order`), each first turned into
    /// extrinsic x-y-z Euler angles (scipy's `as_euler("xyz")`).
    pub euler_difference_of_quaternion: Option<String>,
    /// A normalised velocity command (3 values) as the step a controller takes for it: scaled
    /// down to norm 1 where longer, times `max_step` (DROID's IK controller,
    /// `cartesian_velocity_to_delta`: 0.075 m and 0.15 rad per step).
    pub unit_velocity_of: Option<String>,
    /// With `unit_velocity_of`: the step of a command of norm 1.
    pub max_step: Option<f64>,
    /// The values as stored times `scale`: a dataset that stores its actions scaled by a
    /// documented factor (taco_play, CALVIN-style: 1 unit = 0.02 m or 0.05 rad) in physical units.
    pub scaled_of: Option<String>,
    /// With `scaled_of`: the physical size of one stored unit.
    pub scale: Option<f64>,
    /// A quaternion per step (4 values) as its own roll/pitch/yaw (OpenVLA's
    /// `tft.euler.from_quaternion` of an absolute orientation target); every step is valid.
    pub rpy_of_quaternion: Option<String>,
    /// `xyzw` (the default: scipy, ROS, robosuite) or `wxyz` (MuJoCo, Eigen's coefficients order
    /// aside).
    pub quaternion_order: Option<String>,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ArmSection {
    pub translation: Option<Spanned<SlotSource>>,
    pub rotation: Option<Spanned<SlotSource>>,
    pub gripper: Option<Spanned<SlotSource>>,
    /// Operations on the gripper, in order: invert, clip01, binarize, rel2abs.
    #[serde(default)]
    pub gripper_ops: Vec<Spanned<String>>,
    /// The constants OpenVLA's transform writes where this arm records nothing (jaco_play's
    /// zero rotation, language_table's always-open gripper): masked by default, written as valid
    /// values under `oxemix build --openvla-padding`.
    #[serde(default)]
    pub padded: Option<PaddedSection>,
}

/// `padded = { translation = 0.0, rotation = 0.0, gripper = 1.0 }`: each given constant fills
/// the slots of its group that the arm does not map (a whole missing group, or the values past a
/// shorter key's width, language_table's z).
#[derive(Debug, Clone, Copy, Deserialize, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PaddedSection {
    pub translation: Option<f64>,
    pub rotation: Option<f64>,
    pub gripper: Option<f64>,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ArmsSection {
    pub left: Option<ArmSection>,
    pub right: Option<ArmSection>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestFile {
    dataset: DatasetSection,
    language: Option<LanguageSection>,
    #[serde(default)]
    cameras: std::collections::BTreeMap<String, Spanned<CameraKeys>>,
    #[serde(default)]
    state: StateSection,
    #[serde(default)]
    episode: EpisodeSection,
    #[serde(default)]
    filters: FiltersSection,
    #[serde(default)]
    action: ActionSection,
    arm: ArmsSection,
}

/// What the dataset's stored actions are, where the arms take them as stored (`"KEY[a:b]"`,
/// `scaled_of`): steps, rates or targets, and the frame they are in. An operation on poses
/// (`delta_of`, `relative_rotation_of`, ...) says this itself.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ActionSection {
    /// `delta`, `velocity`, `absolute` or `unknown` (the default).
    kind: Option<StepKind>,
    /// `base`, `end_effector` or `unknown` (the default).
    frame: Option<Frame>,
}

/// What the dataset records for the episode filters a mixture may apply.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct FiltersSection {
    /// `{ key = "KEY" }` (a boolean or number, success where >= 0.5, a per-step one at the last
    /// step) or `{ key = "KEY", contains = "TEXT" }` (a text value).
    success: Option<Spanned<SuccessSection>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SuccessSection {
    key: String,
    contains: Option<String>,
}

/// A camera role's feature, or the names it has in different releases of one dataset, tried in
/// order (RoboCOIN's Hub datasets call the head camera `cam_high_rgb`, the RoboCOIN_SUB copies
/// VLAFlow reads `cam_head_rgb`).
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum CameraKeys {
    One(String),
    FirstOf(Vec<String>),
}

/// The camera roles oxemix knows (SPEC section 3).
pub const CAMERA_ROLES: [&str; 6] = [
    "primary",
    "secondary",
    "wrist",
    "wrist_2",
    "wrist_left",
    "wrist_right",
];
/// The gripper operations (OpenVLA's data_utils.py names).
pub const GRIPPER_OPS: [&str; 4] = ["invert", "clip01", "binarize", "rel2abs"];

/// A parsed key reference `KEY[a:b]`, `KEY[i]`, `KEY[name]` or `KEY`.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyRef {
    pub key: String,
    pub start: usize,
    /// `None`: to the end of the value.
    pub end: Option<usize>,
    pub line: usize,
    /// `KEY[name]`: the one value the source's own column names call `name` (LeRobot's
    /// `names` in info.json), found when the manifest is fitted to a dataset
    /// ([`SourceManifest::fit`]); until then `start`/`end` mean nothing.
    pub name: Option<String>,
}

impl KeyRef {
    /// The whole of `key`.
    pub fn whole(key: &str) -> KeyRef {
        KeyRef {
            key: key.to_string(),
            start: 0,
            end: None,
            line: 0,
            name: None,
        }
    }

    pub fn width(&self, leaf_width: usize) -> usize {
        self.end.unwrap_or(leaf_width).saturating_sub(self.start)
    }
}

/// How one group of slots (3 translation, 3 rotation or 1 gripper) is filled.
#[derive(Debug, Clone, PartialEq)]
pub enum Slots {
    Direct(KeyRef),
    DeltaOf(KeyRef),
    RelativeRotationOf(KeyRef),
    /// Consecutive quaternions; `true` when stored w first (wxyz).
    RelativeRotationOfQuaternion(KeyRef, bool),
    /// Each step's quaternion as roll/pitch/yaw; `true` when stored w first.
    RpyOfQuaternion(KeyRef, bool),
    /// The wrapped difference of consecutive Euler angles.
    EulerDifferenceOf(KeyRef),
    /// The wrapped difference of consecutive quaternions' Euler angles; `true` when w first.
    EulerDifferenceOfQuaternion(KeyRef, bool),
    /// A velocity command clipped to norm 1 and scaled by the step of a unit command.
    UnitVelocityOf(KeyRef, f64),
    /// The values as stored times a documented scale.
    ScaledOf(KeyRef, f64),
}

/// How rotations derived from consecutive poses are expressed (`oxemix build --rotation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationDifference {
    /// As each manifest says; `relative_rotation_of*` is the relative rotation R_t^T R_{t+1}.
    #[default]
    Relative,
    /// Every `relative_rotation_of*` becomes the matching `euler_difference_of*`.
    EulerDifference,
}

impl Slots {
    pub fn key(&self) -> &KeyRef {
        match self {
            Slots::Direct(k)
            | Slots::DeltaOf(k)
            | Slots::RelativeRotationOf(k)
            | Slots::RelativeRotationOfQuaternion(k, _)
            | Slots::RpyOfQuaternion(k, _)
            | Slots::EulerDifferenceOf(k)
            | Slots::EulerDifferenceOfQuaternion(k, _)
            | Slots::UnitVelocityOf(k, _)
            | Slots::ScaledOf(k, _) => k,
        }
    }

    fn key_mut(&mut self) -> &mut KeyRef {
        match self {
            Slots::Direct(k)
            | Slots::DeltaOf(k)
            | Slots::RelativeRotationOf(k)
            | Slots::RelativeRotationOfQuaternion(k, _)
            | Slots::RpyOfQuaternion(k, _)
            | Slots::EulerDifferenceOf(k)
            | Slots::EulerDifferenceOfQuaternion(k, _)
            | Slots::UnitVelocityOf(k, _)
            | Slots::ScaledOf(k, _) => k,
        }
    }

    /// Whether the values are differences of consecutive steps (a step between two poses).
    pub fn from_consecutive_steps(&self) -> bool {
        matches!(
            self,
            Slots::DeltaOf(_)
                | Slots::RelativeRotationOf(_)
                | Slots::RelativeRotationOfQuaternion(..)
                | Slots::EulerDifferenceOf(_)
                | Slots::EulerDifferenceOfQuaternion(..)
        )
    }

    /// Whether it reads 4 values (a quaternion) per step.
    pub fn reads_quaternion(&self) -> bool {
        matches!(
            self,
            Slots::RelativeRotationOfQuaternion(..)
                | Slots::RpyOfQuaternion(..)
                | Slots::EulerDifferenceOfQuaternion(..)
        )
    }
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Arm {
    pub translation: Option<Slots>,
    pub rotation: Option<Slots>,
    pub gripper: Option<Slots>,
    pub gripper_ops: Vec<String>,
    /// OpenVLA's constants for the slots it pads (see [`PaddedSection`]).
    pub padded: PaddedSection,
}

/// A checked source manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceManifest {
    pub path: PathBuf,
    pub name: String,
    pub source: SourceKind,
    pub fps: FrameRate,
    pub robot_type: Option<String>,
    pub physical_units: bool,
    pub reproduces: String,
    pub language: Option<(KeyRef, bool)>,
    /// Text keys tried in order where the language key is empty.
    pub language_fallback: Vec<KeyRef>,
    /// (role, key) in role order.
    pub cameras: Vec<(String, KeyRef)>,
    /// (role, other names of its feature, tried in order after the one in `cameras`); empty once
    /// the manifest is fitted to a dataset.
    pub camera_alternatives: Vec<(String, Vec<KeyRef>)>,
    pub state: Vec<KeyRef>,
    pub state_names: Option<Vec<String>>,
    pub drop_first: usize,
    /// Write the arms' `padded` constants as valid values (`--openvla-padding`); masked otherwise.
    pub padding_valid: bool,
    /// MCAP sources: the topic whose messages are the frames (none: a grid at `fps`).
    pub clock: Option<String>,
    /// MCAP sources: the topic whose messages start episodes (none: an episode per file).
    pub marker: Option<String>,
    /// Index 0: left arm (slots 0..7), 1: right arm (slots 7..14).
    pub arms: [Option<Arm>; 2],
    /// Where the dataset records each episode's success (`[filters] success`).
    pub success: Option<filter::SuccessRule>,
    /// What stored actions are (`[action] kind`), where a slot takes them as stored.
    pub action_kind: StepKind,
    /// The frame their steps are in (`[action] frame`).
    pub action_frame: Frame,
}

pub(crate) fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

impl SourceManifest {
    /// Every key the manifest reads: cameras, language, state and the arms' slots. A source
    /// reader decodes these and nothing else.
    pub fn key_refs(&self) -> Vec<&KeyRef> {
        let mut out: Vec<&KeyRef> = self.cameras.iter().map(|(_, k)| k).collect();
        out.extend(self.language.iter().map(|(k, _)| k));
        out.extend(self.language_fallback.iter());
        out.extend(&self.state);
        for arm in self.arms.iter().flatten() {
            for s in [&arm.translation, &arm.rotation, &arm.gripper]
                .into_iter()
                .flatten()
            {
                out.push(s.key());
            }
        }
        out.extend(self.success.iter().map(|r| &r.key));
        out
    }

    pub fn load(path: &Path) -> Result<SourceManifest, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|e| ManifestError {
            path: path.to_path_buf(),
            line: 0,
            reason: e.to_string(),
        })?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<SourceManifest, ManifestError> {
        let err = |line: usize, reason: String| ManifestError {
            path: path.to_path_buf(),
            line,
            reason,
        };
        if let Some(at) = text.lines().position(|l| l.trim() == "[mixture]") {
            return Err(err(
                at + 1,
                "this is a mixture manifest (it names datasets); use it with `oxemix build \
                 --manifest`, and give `convert` a source manifest"
                    .into(),
            ));
        }
        let file: ManifestFile = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| line_of(text, s.start)).unwrap_or(0);
            err(line, e.message().to_string())
        })?;
        let line = |s: &std::ops::Range<usize>| line_of(text, s.start);
        let keyref = |s: &Spanned<String>| -> Result<KeyRef, ManifestError> {
            parse_keyref(s.get_ref(), line(&s.span())).map_err(|r| err(line(&s.span()), r))
        };
        let d = &file.dataset;
        let fps = FrameRate::from_f64(*d.fps.get_ref()).ok_or_else(|| {
            err(
                line(&d.fps.span()),
                format!("fps {} is not {}", d.fps.get_ref(), video::NOT_A_RATE),
            )
        })?;
        let source = SourceKind::from_name(d.source.get_ref()).ok_or_else(|| {
            let names: Vec<&str> = SourceKind::ALL.iter().map(|k| k.name()).collect();
            err(
                line(&d.source.span()),
                format!(
                    "unknown source '{}' (expected {} or {})",
                    d.source.get_ref(),
                    names[..names.len() - 1].join(", "),
                    names[names.len() - 1]
                ),
            )
        })?;
        let marked: Vec<SourceKind> = SourceKind::ALL
            .into_iter()
            .filter(|k| k.has_episode_markers())
            .collect();
        let marked_only = |v: &Option<Spanned<String>>, what: &str| match v {
            Some(c) if !source.has_episode_markers() => Err(err(
                line(&c.span()),
                format!(
                    "episode.{what} is for {} sources ({})",
                    marked
                        .iter()
                        .map(|k| k.label())
                        .collect::<Vec<_>>()
                        .join(" or "),
                    marked
                        .iter()
                        .map(|k| format!("source = \"{}\"", k.name()))
                        .collect::<Vec<_>>()
                        .join(" or ")
                ),
            )),
            Some(c) => Ok(Some(c.get_ref().clone())),
            None => Ok(None),
        };
        let physical_units = match d.units.get_ref().as_str() {
            "physical" => true,
            "joint" | "unitless" => false,
            other => {
                return Err(err(
                    line(&d.units.span()),
                    format!("unknown units '{other}' (physical, joint or unitless)"),
                ))
            }
        };
        let mut cameras = Vec::new();
        let mut camera_alternatives = Vec::new();
        for (role, keys) in &file.cameras {
            let l = line(&keys.span());
            if !CAMERA_ROLES.contains(&role.as_str()) {
                return Err(err(
                    l,
                    format!("unknown camera role '{role}' (expected one of {CAMERA_ROLES:?})"),
                ));
            }
            let names = match keys.get_ref() {
                CameraKeys::One(k) => vec![k.clone()],
                CameraKeys::FirstOf(ks) => ks.clone(),
            };
            let mut refs = Vec::new();
            for k in &names {
                let r = parse_keyref(k, l).map_err(|r| err(l, r))?;
                if r != (KeyRef {
                    line: l,
                    ..KeyRef::whole(&r.key)
                }) {
                    return Err(err(
                        l,
                        format!("camera '{role}': '{k}' is not a feature name"),
                    ));
                }
                refs.push(r);
            }
            let Some(first) = (!refs.is_empty()).then(|| refs.remove(0)) else {
                return Err(err(l, format!("camera '{role}' names no feature")));
            };
            cameras.push((role.clone(), first));
            if !refs.is_empty() {
                camera_alternatives.push((role.clone(), refs));
            }
        }
        cameras.sort_by_key(|(r, _)| CAMERA_ROLES.iter().position(|x| x == r));
        let slots = |s: &Option<Spanned<SlotSource>>| -> Result<Option<Slots>, ManifestError> {
            let Some(s) = s else { return Ok(None) };
            let l = line(&s.span());
            let key = |k: &str| parse_keyref(k, l).map_err(|r| err(l, r));
            Ok(Some(match s.get_ref() {
                SlotSource::Direct(k) => Slots::Direct(key(k)?),
                SlotSource::Derived(d) => {
                    let order_w_first = match d.quaternion_order.as_deref() {
                        None | Some("xyzw") => false,
                        Some("wxyz") => true,
                        Some(o) => {
                            return Err(err(
                                l,
                                format!("unknown quaternion_order '{o}' (xyzw or wxyz)"),
                            ))
                        }
                    };
                    // unit_velocity_of and scaled_of stand alone: no pose operation with them.
                    let others = d.delta_of.is_some()
                        || d.relative_rotation_of.is_some()
                        || d.relative_rotation_of_quaternion.is_some()
                        || d.rpy_of_quaternion.is_some()
                        || d.euler_difference_of.is_some()
                        || d.euler_difference_of_quaternion.is_some()
                        || d.quaternion_order.is_some();
                    if let Some(k) = &d.unit_velocity_of {
                        return match d.max_step {
                            Some(m) if m.is_finite() && m > 0.0 && !others => {
                                Ok(Some(Slots::UnitVelocityOf(key(k)?, m)))
                            }
                            _ => Err(err(
                                l,
                                "unit_velocity_of takes max_step (a number > 0) and no other operation".into(),
                            )),
                        };
                    }
                    if d.max_step.is_some() {
                        return Err(err(l, "max_step goes only with unit_velocity_of".into()));
                    }
                    if let Some(k) = &d.scaled_of {
                        return match d.scale {
                            Some(f) if f.is_finite() && f > 0.0 && !others => {
                                Ok(Some(Slots::ScaledOf(key(k)?, f)))
                            }
                            _ => Err(err(
                                l,
                                "scaled_of takes scale (a number > 0) and no other operation"
                                    .into(),
                            )),
                        };
                    }
                    if d.scale.is_some() {
                        return Err(err(l, "scale goes only with scaled_of".into()));
                    }
                    let plain = d.quaternion_order.is_none();
                    let given = [
                        &d.delta_of,
                        &d.relative_rotation_of,
                        &d.relative_rotation_of_quaternion,
                        &d.rpy_of_quaternion,
                        &d.euler_difference_of,
                        &d.euler_difference_of_quaternion,
                    ];
                    let one = given.iter().filter(|g| g.is_some()).count() == 1;
                    match given {
                        _ if !one => return Err(err(
                            l,
                            "a derived slot needs exactly one of delta_of, relative_rotation_of, relative_rotation_of_quaternion, rpy_of_quaternion, euler_difference_of, euler_difference_of_quaternion (quaternion_order only with the quaternion ones)".into(),
                        )),
                        [Some(k), ..] if plain => Slots::DeltaOf(key(k)?),
                        [_, Some(k), ..] if plain => Slots::RelativeRotationOf(key(k)?),
                        [_, _, Some(k), ..] => {
                            Slots::RelativeRotationOfQuaternion(key(k)?, order_w_first)
                        }
                        [_, _, _, Some(k), ..] => Slots::RpyOfQuaternion(key(k)?, order_w_first),
                        [_, _, _, _, Some(k), _] if plain => Slots::EulerDifferenceOf(key(k)?),
                        [.., Some(k)] => Slots::EulerDifferenceOfQuaternion(key(k)?, order_w_first),
                        _ => return Err(err(
                            l,
                            "quaternion_order goes only with the quaternion operations".into(),
                        )),
                    }
                }
            }))
        };
        let arm = |a: &Option<ArmSection>| -> Result<Option<Arm>, ManifestError> {
            let Some(a) = a else { return Ok(None) };
            for op in &a.gripper_ops {
                if !GRIPPER_OPS.contains(&op.get_ref().as_str()) {
                    return Err(err(
                        line(&op.span()),
                        format!(
                            "unknown gripper op '{}' (expected one of {GRIPPER_OPS:?})",
                            op.get_ref()
                        ),
                    ));
                }
            }
            Ok(Some(Arm {
                translation: slots(&a.translation)?,
                rotation: slots(&a.rotation)?,
                gripper: slots(&a.gripper)?,
                gripper_ops: a.gripper_ops.iter().map(|o| o.get_ref().clone()).collect(),
                padded: a.padded.unwrap_or_default(),
            }))
        };
        let arms = [arm(&file.arm.left)?, arm(&file.arm.right)?];
        if arms.iter().all(Option::is_none) {
            return Err(err(
                0,
                "the manifest maps no arm ([arm.right] for single-arm data)".into(),
            ));
        }
        Ok(SourceManifest {
            path: path.to_path_buf(),
            name: d.name.clone(),
            source,
            fps,
            robot_type: d.robot_type.clone(),
            physical_units,
            reproduces: d.reproduces.clone(),
            language: match &file.language {
                Some(l) => Some((keyref(&l.key)?, l.codepoints)),
                None => None,
            },
            language_fallback: match &file.language {
                Some(l) if l.codepoints && !l.fallback.is_empty() => {
                    return Err(err(
                        line(&l.fallback[0].span()),
                        "fallback keys go with text instructions, not code points".into(),
                    ))
                }
                Some(l) => l.fallback.iter().map(keyref).collect::<Result<_, _>>()?,
                None => Vec::new(),
            },
            cameras,
            camera_alternatives,
            state: file
                .state
                .keys
                .iter()
                .map(keyref)
                .collect::<Result<_, _>>()?,
            state_names: file.state.names.as_ref().map(|n| n.get_ref().clone()),
            drop_first: file.episode.drop_first,
            padding_valid: false,
            clock: marked_only(&file.episode.clock, "clock")?,
            marker: marked_only(&file.episode.marker, "marker")?,
            arms,
            success: match &file.filters.success {
                Some(r) => {
                    let l = line(&r.span());
                    Some(filter::SuccessRule {
                        key: parse_keyref(&r.get_ref().key, l).map_err(|e| err(l, e))?,
                        contains: r.get_ref().contains.clone(),
                    })
                }
                None => None,
            },
            action_kind: file.action.kind.unwrap_or(StepKind::Unknown),
            action_frame: file.action.frame.unwrap_or(Frame::Unknown),
        })
    }

    /// What each of the 14 slots holds (left arm 0..6, right 7..13), as `meta/oxemix.json`
    /// records it (`action.slots`): a slot no arm fills is `none` (with OpenVLA's constant
    /// under `--openvla-padding`); a filled one has its unit (m and rad for physical units),
    /// whether it is a step or a target, the frame of a step and how a rotation is written.
    /// A gripper is always a target in the corpus's convention, 1 open and 0 closed.
    pub fn slot_semantics(&self) -> Vec<SlotSemantics> {
        let (metre, radian) = if self.physical_units {
            (Unit::Metre, Unit::Radian)
        } else {
            (Unit::Unitless, Unit::Unitless)
        };
        let mut out = Vec::with_capacity(14);
        for arm in &self.arms {
            let empty = Arm::default();
            let arm = arm.as_ref().unwrap_or(&empty);
            let groups = [
                (
                    Quantity::Translation,
                    &arm.translation,
                    3,
                    arm.padded.translation,
                ),
                (Quantity::Rotation, &arm.rotation, 3, arm.padded.rotation),
                (Quantity::Gripper, &arm.gripper, 1, arm.padded.gripper),
            ];
            for (quantity, slots, n, padded) in groups {
                // A key narrower than its group (language_table's planar x, y) fills only its
                // first values; the others are padding.
                let filled = slots.as_ref().map_or(0, |s| match s.key().end {
                    Some(end) if !s.reads_quaternion() => end.saturating_sub(s.key().start).min(n),
                    _ => n,
                });
                for k in 0..n {
                    let none = SlotSemantics {
                        padded: padded.filter(|_| self.padding_valid),
                        ..SlotSemantics::unfilled(ACTION_NAMES[out.len()])
                    };
                    let slot = match slots {
                        Some(s) if k < filled => {
                            self.filled_slot(none, quantity, s, metre, radian, arm)
                        }
                        _ => none,
                    };
                    out.push(slot);
                }
            }
        }
        out
    }

    fn filled_slot(
        &self,
        none: SlotSemantics,
        quantity: Quantity,
        s: &Slots,
        metre: Unit,
        radian: Unit,
        arm: &Arm,
    ) -> SlotSemantics {
        let stored = |s: &Slots| match s {
            Slots::Direct(_) | Slots::ScaledOf(..) | Slots::RpyOfQuaternion(..) => self.action_kind,
            _ => StepKind::Delta,
        };
        let frame = match s {
            Slots::RelativeRotationOf(_) | Slots::RelativeRotationOfQuaternion(..) => {
                Frame::EndEffector
            }
            _ => self.action_frame,
        };
        let rotation = match s {
            Slots::RelativeRotationOf(_) | Slots::RelativeRotationOfQuaternion(..) => {
                "relative_rotation"
            }
            Slots::EulerDifferenceOf(_) | Slots::EulerDifferenceOfQuaternion(..) => {
                "euler_difference"
            }
            Slots::RpyOfQuaternion(..) => "rpy",
            _ => "as_stored",
        };
        let base = SlotSemantics {
            quantity,
            padded: None,
            ..none
        };
        match quantity {
            Quantity::Translation => SlotSemantics {
                unit: Some(metre),
                kind: Some(stored(s)),
                frame: Some(frame),
                ..base
            },
            Quantity::Rotation => SlotSemantics {
                unit: Some(radian),
                kind: Some(stored(s)),
                frame: Some(frame),
                representation: Some(rotation.into()),
                ..base
            },
            _ => {
                let binary = arm
                    .gripper_ops
                    .iter()
                    .any(|o| o == "binarize" || o == "rel2abs");
                SlotSemantics {
                    unit: Some(Unit::Unitless),
                    kind: Some(StepKind::Absolute),
                    representation: Some(if binary { "binary" } else { "continuous" }.into()),
                    convention: Some("1 = open, 0 = closed".into()),
                    ..base
                }
            }
        }
    }

    /// The 14-D slots whose values are differences of consecutive poses (left arm 0..6, right
    /// 7..13): what `meta/oxemix.json` records as `action.from_poses`, which the trainer's
    /// `--chunk-timing vlaflow` shifts.
    pub fn slots_from_poses(&self) -> Vec<usize> {
        let mut out = Vec::new();
        for (i, arm) in self.arms.iter().enumerate() {
            let Some(arm) = arm else { continue };
            let groups = [
                (&arm.translation, 0..3),
                (&arm.rotation, 3..6),
                (&arm.gripper, 6..7),
            ];
            for (slots, range) in groups {
                if slots.as_ref().is_some_and(Slots::from_consecutive_steps) {
                    out.extend(range.map(|s| i * 7 + s));
                }
            }
        }
        out
    }

    /// This manifest with OpenVLA's padding constants written as valid values (`valid`) or left
    /// masked.
    pub fn with_padding_valid(mut self, valid: bool) -> SourceManifest {
        self.padding_valid = valid;
        self
    }

    /// This manifest with every rotation derived from consecutive poses expressed as `how` says.
    pub fn with_rotation_difference(mut self, how: RotationDifference) -> SourceManifest {
        if how == RotationDifference::EulerDifference {
            for arm in self.arms.iter_mut().flatten() {
                arm.rotation = match arm.rotation.take() {
                    Some(Slots::RelativeRotationOf(k)) => Some(Slots::EulerDifferenceOf(k)),
                    Some(Slots::RelativeRotationOfQuaternion(k, w)) => {
                        Some(Slots::EulerDifferenceOfQuaternion(k, w))
                    }
                    other => other,
                };
            }
        }
        self
    }

    /// This manifest as it reads one dataset: each camera role's first name the dataset has,
    /// and each `KEY[name]` as the index `names` gives it (`names`: a feature's column names, as
    /// LeRobot's info.json declares them; none for RLDS and MCAP), then checked against the
    /// dataset's features ([`SourceManifest::check_against`]).
    pub fn fit(
        &self,
        leaves: &[Leaf],
        names: &BTreeMap<String, Vec<String>>,
    ) -> Result<SourceManifest, ManifestError> {
        let err = |line: usize, reason: String| ManifestError {
            path: self.path.clone(),
            line,
            reason,
        };
        let mut m = self.clone();
        for (role, others) in std::mem::take(&mut m.camera_alternatives) {
            let Some(slot) = m.cameras.iter_mut().find(|(r, _)| *r == role) else {
                continue;
            };
            let has = |k: &KeyRef| leaves.iter().any(|l| l.key == k.key);
            if has(&slot.1) {
                continue;
            }
            match others.iter().find(|k| has(k)) {
                Some(k) => slot.1 = k.clone(),
                None => {
                    let tried: Vec<&str> = std::iter::once(&slot.1)
                        .chain(&others)
                        .map(|k| k.key.as_str())
                        .collect();
                    return Err(err(
                        slot.1.line,
                        format!("camera '{role}': the dataset has none of {tried:?}"),
                    ));
                }
            }
        }
        let mut refs: Vec<&mut KeyRef> = m.state.iter_mut().collect();
        refs.extend(m.language_fallback.iter_mut());
        if let Some((k, _)) = m.language.as_mut() {
            refs.push(k);
        }
        for arm in m.arms.iter_mut().flatten() {
            for s in [&mut arm.translation, &mut arm.rotation, &mut arm.gripper]
                .into_iter()
                .flatten()
            {
                refs.push(s.key_mut());
            }
        }
        for k in refs {
            let Some(name) = k.name.clone() else { continue };
            let Some(cols) = names.get(&k.key) else {
                return Err(err(
                    k.line,
                    format!(
                        "'{}[{name}]' picks a value by name, but the dataset declares no names for '{}'",
                        k.key, k.key
                    ),
                ));
            };
            let Some(i) = cols.iter().position(|c| *c == name) else {
                return Err(err(
                    k.line,
                    format!(
                        "'{}' has no value named '{name}' (its names: {})",
                        k.key,
                        cols.join(", ")
                    ),
                ));
            };
            (k.start, k.end, k.name) = (i, Some(i + 1), None);
        }
        m.check_fitted(leaves)?;
        Ok(m)
    }

    /// Checks every key against a dataset's feature tree (as [`SourceManifest::fit`] does, with
    /// no column names known): it exists, is per step, has the width its use needs (3 for
    /// translation and rotation, 1 for a gripper), cameras are images, the state names match the
    /// state's width.
    pub fn check_against(&self, leaves: &[Leaf]) -> Result<(), ManifestError> {
        self.fit(leaves, &BTreeMap::new()).map(|_| ())
    }

    fn check_fitted(&self, leaves: &[Leaf]) -> Result<(), ManifestError> {
        let err = |line: usize, reason: String| ManifestError {
            path: self.path.clone(),
            line,
            reason,
        };
        let find = |k: &KeyRef| -> Result<&Leaf, ManifestError> {
            leaves.iter().find(|l| l.key == k.key).ok_or_else(|| {
                err(
                    k.line,
                    format!("key '{}' is not in the dataset's features.json", k.key),
                )
            })
        };
        let width_of = |k: &KeyRef, leaf: &Leaf| -> Result<usize, ManifestError> {
            let w: usize = leaf
                .shape()
                .iter()
                .map(|d| d.unwrap_or(0))
                .product::<usize>()
                .max(usize::from(leaf.shape().is_empty()));
            let end = k.end.unwrap_or(w);
            if k.start >= end || end > w {
                return Err(err(
                    k.line,
                    format!(
                        "'{}[{}:{}]' is outside its {} values",
                        k.key, k.start, end, w
                    ),
                ));
            }
            Ok(end - k.start)
        };
        for (role, k) in &self.cameras {
            let leaf = find(k)?;
            if !matches!(leaf.feature, TfdsFeature::Image { .. }) || !leaf.per_step {
                return Err(err(
                    k.line,
                    format!(
                        "camera '{role}': '{}' is not a per-step image ({})",
                        k.key,
                        leaf.describe()
                    ),
                ));
            }
        }
        if let Some((k, codepoints)) = &self.language {
            let leaf = find(k)?;
            let ok = if *codepoints {
                matches!(leaf.feature, TfdsFeature::Tensor { .. })
            } else {
                matches!(leaf.feature, TfdsFeature::Text)
            };
            if !ok {
                return Err(err(
                    k.line,
                    format!("language key '{}' is {}", k.key, leaf.describe()),
                ));
            }
        }
        for k in &self.language_fallback {
            let leaf = find(k)?;
            if !matches!(leaf.feature, TfdsFeature::Text) {
                return Err(err(
                    k.line,
                    format!("language fallback '{}' is {}", k.key, leaf.describe()),
                ));
            }
        }
        let mut state_width = 0;
        for k in &self.state {
            let leaf = find(k)?;
            if !leaf.per_step || !matches!(leaf.feature, TfdsFeature::Tensor { .. }) {
                return Err(err(
                    k.line,
                    format!("state key '{}' is not a per-step tensor", k.key),
                ));
            }
            state_width += width_of(k, leaf)?;
        }
        if let Some(names) = &self.state_names {
            if names.len() != state_width {
                return Err(err(
                    0,
                    format!(
                        "{} state names for a state of width {state_width}",
                        names.len()
                    ),
                ));
            }
        }
        if let Some(rule) = &self.success {
            let k = &rule.key;
            let leaf = find(k)?;
            let ok = match (&leaf.feature, &rule.contains) {
                (TfdsFeature::Text, Some(_)) => true,
                (TfdsFeature::Tensor { .. }, None) => width_of(k, leaf)? == 1,
                _ => false,
            };
            if !ok {
                return Err(err(
                    k.line,
                    format!(
                        "success key '{}' is {}: it takes one boolean or number per episode or \
                         step, or text with `contains`",
                        k.key,
                        leaf.describe()
                    ),
                ));
            }
        }
        for arm in self.arms.iter().flatten() {
            for (what, slots, need) in [
                ("translation", &arm.translation, 3),
                ("rotation", &arm.rotation, 3),
                ("gripper", &arm.gripper, 1),
            ] {
                let Some(s) = slots else { continue };
                let k = s.key();
                let leaf = find(k)?;
                if !leaf.per_step || !matches!(leaf.feature, TfdsFeature::Tensor { .. }) {
                    return Err(err(
                        k.line,
                        format!("{what}: '{}' is not a per-step tensor", k.key),
                    ));
                }
                let w = width_of(k, leaf)?;
                let need = if s.reads_quaternion() { 4 } else { need };
                // A planar translation (x, y; language_table) leaves z masked.
                let planar = what == "translation" && w == 2;
                if w != need && !planar {
                    return Err(err(
                        k.line,
                        format!("{what} takes {need} values, '{}' gives {w}", k.key),
                    ));
                }
            }
        }
        Ok(())
    }
}

fn parse_keyref(s: &str, line: usize) -> Result<KeyRef, String> {
    let Some(open) = s.find('[') else {
        return Ok(KeyRef {
            line,
            ..KeyRef::whole(s)
        });
    };
    let inner = s[open + 1..]
        .strip_suffix(']')
        .ok_or_else(|| format!("'{s}': a slice ends with ']'"))?;
    let key = s[..open].to_string();
    let num = |x: &str| {
        x.trim()
            .parse::<usize>()
            .map_err(|_| format!("'{s}': '{x}' is not an index"))
    };
    let named = |x: &str| {
        !x.is_empty()
            && !x.starts_with(|c: char| c.is_ascii_digit())
            && x.chars().all(|c| c.is_alphanumeric() || "_.-".contains(c))
    };
    let (start, end, name) = match inner.split_once(':') {
        Some((a, b)) => (num(a)?, Some(num(b)?), None),
        None if named(inner.trim()) => (0, Some(1), Some(inner.trim().to_string())),
        None => {
            let i = num(inner)?;
            let end = i
                .checked_add(1)
                .ok_or_else(|| format!("'{s}': index {i} is past any tensor"))?;
            (i, Some(end), None)
        }
    };
    Ok(KeyRef {
        key,
        start,
        end,
        line,
        name,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[dataset]
name = "x"
source = "rlds"
fps = 5
units = "physical"
reproduces = "test"

[cameras]
primary = "steps/observation/image"

[arm.right]
translation = "steps/action[0:3]"
gripper = "steps/action[6]"
gripper_ops = ["binarize"]
"#;

    #[test]
    fn key_references_parse_slices_and_indices() {
        assert_eq!(
            parse_keyref("steps/action[3:6]", 4).unwrap(),
            KeyRef {
                key: "steps/action".into(),
                start: 3,
                end: Some(6),
                line: 4,
                name: None,
            }
        );
        assert_eq!(parse_keyref("steps/action[6]", 1).unwrap().end, Some(7));
        // An index at the end of usize once overflowed (a debug-build panic).
        assert!(parse_keyref("steps/a[18446744073709551615]", 1)
            .unwrap_err()
            .contains("past any tensor"));
        assert_eq!(parse_keyref("steps/a", 1).unwrap().end, None);
        assert!(parse_keyref("steps/a[x:2]", 1)
            .unwrap_err()
            .contains("'x' is not an index"));
    }

    /// A camera named differently in two releases, and a gripper picked by its column name.
    #[test]
    fn fitting_picks_the_camera_name_a_dataset_has_and_indexes_columns_by_name() {
        use ingest::rlds::tfds::{TensorEncoding, TfDtype};
        let tensor = |key: &str, n: usize| Leaf {
            key: key.into(),
            per_step: true,
            feature: TfdsFeature::Tensor {
                shape: vec![Some(n)],
                dtype: TfDtype::Float32,
                encoding: TensorEncoding::None,
            },
        };
        let image = |key: &str| Leaf {
            key: key.into(),
            per_step: true,
            feature: TfdsFeature::Image {
                shape: vec![Some(8), Some(8), Some(3)],
                dtype: TfDtype::Uint8,
                format: None,
            },
        };
        let text = GOOD
            .replace(
                "primary = \"steps/observation/image\"",
                "primary = [\"head\", \"high\"]",
            )
            .replace("steps/action[6]", "steps/action[right_gripper]");
        let m = SourceManifest::parse(Path::new("m.toml"), &text).unwrap();
        let cols = |names: &[&str]| {
            BTreeMap::from([(
                "steps/action".to_string(),
                names.iter().map(|n| n.to_string()).collect::<Vec<_>>(),
            )])
        };
        let names = cols(&[
            "x",
            "y",
            "z",
            "a",
            "b",
            "c",
            "left_gripper",
            "right_gripper",
        ]);
        let fitted = m
            .fit(&[image("high"), tensor("steps/action", 8)], &names)
            .unwrap();
        assert_eq!(fitted.cameras[0].1.key, "high");
        assert!(fitted.camera_alternatives.is_empty());
        let g = fitted.arms[1]
            .as_ref()
            .unwrap()
            .gripper
            .as_ref()
            .unwrap()
            .key();
        assert_eq!((g.start, g.end, g.name.as_deref()), (7, Some(8), None));
        // The first name wins where both are there.
        let both = m
            .fit(
                &[image("high"), image("head"), tensor("steps/action", 8)],
                &names,
            )
            .unwrap();
        assert_eq!(both.cameras[0].1.key, "head");
        // Neither camera; a name the columns lack; no names at all (an RLDS dataset).
        let e = m.fit(&[tensor("steps/action", 8)], &names).unwrap_err();
        assert!(e.reason.contains("none of [\"head\", \"high\"]"), "{e}");
        let e = m
            .fit(&[image("head"), tensor("steps/action", 8)], &cols(&["x"]))
            .unwrap_err();
        assert!(e.reason.contains("no value named 'right_gripper'"), "{e}");
        let e = m
            .check_against(&[image("head"), tensor("steps/action", 8)])
            .unwrap_err();
        assert!(e.reason.contains("declares no names"), "{e}");
        assert!(SourceManifest::parse(
            Path::new("m.toml"),
            &GOOD.replace(
                "primary = \"steps/observation/image\"",
                "primary = [\"a[0:2]\"]"
            )
        )
        .is_err());
    }

    #[test]
    fn a_planar_translation_and_a_quaternion_rotation_fit_their_widths() {
        use ingest::rlds::tfds::{TensorEncoding, TfDtype};
        let tensor = |key: &str, n: usize| Leaf {
            key: key.into(),
            per_step: true,
            feature: TfdsFeature::Tensor {
                shape: vec![Some(n)],
                dtype: TfDtype::Float32,
                encoding: TensorEncoding::None,
            },
        };
        let image = Leaf {
            key: "steps/observation/image".into(),
            per_step: true,
            feature: TfdsFeature::Image {
                shape: vec![Some(8), Some(8), Some(3)],
                dtype: TfDtype::Uint8,
                format: None,
            },
        };
        let leaves = vec![image, tensor("steps/action", 8)];
        let text = GOOD
            .replace("steps/action[0:3]", "steps/action[0:2]")
            .replace(
                "gripper = ",
                "rotation = { rpy_of_quaternion = \"steps/action[2:6]\", quaternion_order = \"wxyz\" }\ngripper = ",
            );
        let m = SourceManifest::parse(Path::new("m.toml"), &text).unwrap();
        assert_eq!(
            m.arms[1].as_ref().unwrap().rotation,
            Some(Slots::RpyOfQuaternion(
                KeyRef {
                    key: "steps/action".into(),
                    start: 2,
                    end: Some(6),
                    line: 14,
                    name: None,
                },
                true
            ))
        );
        m.check_against(&leaves).unwrap();
        // One value is not a translation; three are not a quaternion.
        let one =
            SourceManifest::parse(Path::new("m.toml"), &text.replace("[0:2]", "[0:1]")).unwrap();
        assert!(one
            .check_against(&leaves)
            .unwrap_err()
            .reason
            .contains("translation takes 3"));
        let three =
            SourceManifest::parse(Path::new("m.toml"), &text.replace("[2:6]", "[2:5]")).unwrap();
        assert!(three
            .check_against(&leaves)
            .unwrap_err()
            .reason
            .contains("rotation takes 4"));
    }

    #[test]
    fn an_episode_clock_is_for_mcap_sources_only() {
        let with_clock = format!("{GOOD}\n[episode]\nclock = \"/robot_state\"\n");
        let e = SourceManifest::parse(Path::new("m.toml"), &with_clock).unwrap_err();
        assert!(
            e.to_string().starts_with("m.toml:18:") && e.reason.contains("MCAP"),
            "{e}"
        );
        let mcap = with_clock.replace("source = \"rlds\"", "source = \"mcap\"");
        let m = SourceManifest::parse(Path::new("m.toml"), &mcap).unwrap();
        assert_eq!(m.clock.as_deref(), Some("/robot_state"));
    }

    #[test]
    fn a_good_manifest_parses_and_bad_ones_name_their_line() {
        let m = SourceManifest::parse(Path::new("m.toml"), GOOD).unwrap();
        assert!(m.arms[0].is_none());
        assert_eq!(m.arms[1].as_ref().unwrap().gripper_ops, vec!["binarize"]);
        let bad_op = GOOD.replace("[\"binarize\"]", "[\"binarise\"]");
        let e = SourceManifest::parse(Path::new("m.toml"), &bad_op).unwrap_err();
        assert_eq!(e.line, 15);
        assert!(
            e.to_string()
                .starts_with("m.toml:15: unknown gripper op 'binarise'"),
            "{e}"
        );
        let bad_field = GOOD.replace("fps = 5", "fps = 5\nframerate = 5");
        let e = SourceManifest::parse(Path::new("m.toml"), &bad_field).unwrap_err();
        assert_eq!(e.line, 6, "{e}");
        let bad_role = GOOD.replace("primary =", "front =");
        let e = SourceManifest::parse(Path::new("m.toml"), &bad_role).unwrap_err();
        assert!(e.to_string().contains("unknown camera role 'front'"), "{e}");
    }

    #[test]
    fn frame_rates_may_be_decimals_but_must_be_rates() {
        assert_eq!(
            SourceManifest::parse(Path::new("m.toml"), GOOD)
                .unwrap()
                .fps,
            FrameRate::whole(5).unwrap()
        );
        let dobbe = GOOD.replace("fps = 5", "fps = 3.75");
        let m = SourceManifest::parse(Path::new("m.toml"), &dobbe).unwrap();
        assert_eq!(m.fps, FrameRate::new(15, 4).unwrap());
        for bad in ["fps = 0", "fps = -3", "fps = 3.14159265"] {
            let text = GOOD.replace("fps = 5", bad);
            let e = SourceManifest::parse(Path::new("m.toml"), &text).unwrap_err();
            assert!(
                e.to_string().starts_with("m.toml:5: fps ") && e.reason.contains("frame rate"),
                "{bad}: {e}"
            );
        }
    }
}
