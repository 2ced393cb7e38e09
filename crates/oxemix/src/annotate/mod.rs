//! Annotations of a built corpus: passes that add features beside what `build` wrote.
//!
//! - [`verbalize`]: the LAP-style action descriptions, as pure functions of an action chunk and
//!   the statistics (the natural-language and the integer form);
//! - [`verbalize_corpus`]: the pass that writes them into every dataset's data files
//!   (`oxemix verbalize`), swapping each dataset in whole;
//! - [`latents`]: the pass that writes V-JEPA 2 latents beside each dataset (`oxemix latents`).
//!
//! Reads and rewrites the datasets of a corpus the user named, under its lock
//! (`corpus::lock_corpus`); uses the corpus model (`crate::corpus`) and the LeRobot format, and
//! imports no other stage.

pub mod latents;
pub mod verbalize;
pub mod verbalize_corpus;
