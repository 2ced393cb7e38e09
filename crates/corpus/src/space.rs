//! The 14-D action space every dataset of a corpus is mapped into (docs/FORMAT.md): two arms of
//! x, y, z, roll, pitch, yaw and gripper, left first, with a validity mask per slot; and the
//! names of what the pipeline adds to each dataset.

/// Action slots per frame.
pub const ACTION_DIM: usize = 14;

/// Steps per action chunk (the trainer's horizon and the descriptions' window).
pub const CHUNK: usize = 16;

/// The names of the 14 action slots, as written into `info.json` and `oxemix.json`.
pub const ACTION_NAMES: [&str; ACTION_DIM] = [
    "left_x",
    "left_y",
    "left_z",
    "left_roll",
    "left_pitch",
    "left_yaw",
    "left_gripper",
    "right_x",
    "right_y",
    "right_z",
    "right_roll",
    "right_pitch",
    "right_yaw",
    "right_gripper",
];

/// Gripper slots (left, right): binary, left out of normalisation.
pub const GRIPPER_SLOTS: [usize; 2] = [6, 13];

/// The name of a dataset's accumulator of valid (mask 1) action values, per slot, in its
/// `meta/oxemix_stats.json`.
pub const VALID_ACTION: &str = "action@valid";

/// The feature that says which of a frame's 14 action slots hold data (1) and which are
/// padding (0).
pub const MASK_KEY: &str = "mask.action";

/// The string feature `oxemix verbalize` adds: the natural-language description of the chunk.
pub const TEXT_KEY: &str = "annotation.action_text";

/// The string feature `oxemix verbalize` adds: the integer form.
pub const INT_KEY: &str = "annotation.action_int";

/// The camera the trainer shows the model and `oxemix latents` encodes by default.
pub const PRIMARY_CAMERA: &str = "observation.images.primary";

/// A dataset's quarantine list: one JSON object per skipped episode.
pub const QUARANTINE_PATH: &str = "meta/oxemix_quarantine.jsonl";

/// The episodes a mixture's filters left out, one JSON line each (episode, origin, reason).
pub const FILTERED_PATH: &str = "meta/oxemix_filtered.jsonl";
