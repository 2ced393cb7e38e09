//! What each of a dataset's 14 action slots holds, from its source manifest: the quantity, its
//! unit, whether a frame's value is a step or a target, the frame a step is in, how a rotation is
//! written and the gripper's convention. Recorded in the dataset's `meta/oxemix.json`
//! (`action.slots`) and the corpus's `oxemix.json` (`datasets[].action`); docs/FORMAT.md, "What
//! each action slot holds".

use serde::{Deserialize, Serialize};

/// What one action slot of a dataset holds, as its source manifest says: the quantity, its
/// unit, whether a frame's value is a step or a target, the frame a step is expressed in, how a
/// rotation is written and the gripper's convention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlotSemantics {
    /// The slot's name (`corpus::space::ACTION_NAMES`).
    pub name: String,
    pub quantity: Quantity,
    /// Absent for a slot the dataset does not fill.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<Unit>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<StepKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<Frame>,
    /// Rotations: `relative_rotation` (R_t^T R_{t+1} as roll, pitch, yaw), `euler_difference`
    /// (the wrapped per-angle difference of consecutive roll, pitch, yaw), `rpy` (an
    /// orientation as roll, pitch, yaw) or `as_stored`; grippers: `binary` or `continuous`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub representation: Option<String>,
    /// Grippers: what the values mean (`1 = open, 0 = closed`, the corpus's convention).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub convention: Option<String>,
    /// The constant an unfilled slot holds, with mask 1, under `--openvla-padding`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub padded: Option<f64>,
}

/// What fills a slot: `none` for one the dataset does not record (0 with mask 0, or
/// [`SlotSemantics::padded`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    Translation,
    Rotation,
    Gripper,
    None,
}

/// A slot's unit: metres, radians, or none known (a controller's command units, a gripper's
/// opening).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Unit {
    #[serde(rename = "m")]
    Metre,
    #[serde(rename = "rad")]
    Radian,
    #[serde(rename = "unitless")]
    Unitless,
}

/// Whether a frame's value is a step (`delta`: the motion to the next frame), a rate taken as
/// one (`velocity`), a target (`absolute`), or undocumented (`unknown`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepKind {
    Delta,
    Velocity,
    Absolute,
    Unknown,
}

/// The frame a step is expressed in: the robot's base, the end effector's own (a relative
/// rotation R_t^T R_{t+1} always is), or undocumented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    Base,
    EndEffector,
    Unknown,
}

impl SlotSemantics {
    /// Slot `name` of a dataset that does not fill it (no padding constant).
    pub fn unfilled(name: &str) -> SlotSemantics {
        SlotSemantics {
            name: name.to_string(),
            quantity: Quantity::None,
            unit: None,
            kind: None,
            frame: None,
            representation: None,
            convention: None,
            padded: None,
        }
    }

    /// Whether the dataset records this slot (its mask can be 1 without padding).
    pub fn filled(&self) -> bool {
        self.quantity != Quantity::None
    }

    /// Whether a frame's value is a target rather than a step: GR00T's `absolute`, which its
    /// loaders read as "repeat the last value past an episode's end" (a step is padded with 0).
    /// A slot of undocumented kind is taken as absolute, GR00T's default.
    pub fn absolute(&self) -> bool {
        !matches!(self.kind, Some(StepKind::Delta) | Some(StepKind::Velocity))
    }
}
