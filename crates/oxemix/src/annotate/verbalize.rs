//! LAP-style action descriptions (SPEC section 6): for each frame, the 16-step action chunk that
//! starts there, as 1000-bin integers of the normalised action and as words in centimetres and
//! degrees, plus the parsers that turn either form back into numbers.
//!
//! This module is the pure part; [`crate::annotate::verbalize_corpus`] adds the descriptions to a corpus.

use serde::{Deserialize, Serialize};

use crate::corpus::GRIPPER_SLOTS;

/// Steps per chunk, and the string features holding the natural-language and integer forms.
pub use corpus::space::{CHUNK, INT_KEY, TEXT_KEY};
/// The normalisation epsilon of SPEC section 7.
pub const NORM_EPS: f64 = 1e-6;

/// Which statistics normalise the actions of the integer form: the trainer's choices
/// ([`corpus::norm::NormMode`]), so `lpi`/`lwpi` learn integers that describe the actions they are
/// trained on. The text form is always clipped with the corpus-wide q01/q99 (the paper's
/// appendix B).
pub use corpus::norm::NormMode as StatsSource;

/// How descriptions are made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Options {
    /// 1000 (uniform bins, `floor`, the default) or 1001 (LAP's and VLAFlow's `round` levels).
    pub int_levels: u32,
    /// Rotations are rounded to a multiple of this many degrees (the paper: 5; LAP: 10).
    pub rot_step: f64,
    /// Describe both arms (`Left arm: ... Right arm: ...`) where the left arm has data.
    pub bimanual: bool,
    pub stats: StatsSource,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            int_levels: 1000,
            rot_step: 5.0,
            bimanual: false,
            stats: StatsSource::Dataset,
        }
    }
}

/// Per-slot q01/q99 (NaN where a slot has no statistics).
#[derive(Debug, Clone, PartialEq)]
pub struct Norm {
    pub q01: [f64; 14],
    pub q99: [f64; 14],
}

impl Norm {
    /// `a_n = 2 (a - q01) / (q99 - q01 + 1e-6) - 1`; gripper slots thresholded at 0.5 to 0 or
    /// 1, as the trainer does (a continuous opening is described as the binary target the
    /// trainer learns).
    pub fn normalize(&self, slot: usize, a: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return if a >= 0.5 { 1.0 } else { 0.0 };
        }
        2.0 * (a - self.q01[slot]) / (self.q99[slot] - self.q01[slot] + NORM_EPS) - 1.0
    }

    /// The inverse of [`Norm::normalize`].
    pub fn denormalize(&self, slot: usize, a_n: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return a_n;
        }
        0.5 * (a_n + 1.0) * (self.q99[slot] - self.q01[slot] + NORM_EPS) + self.q01[slot]
    }

    /// Whether `slot` can be normalised: a gripper slot (thresholded), or finite statistics
    /// with q01 <= q99.
    pub fn covers(&self, slot: usize) -> bool {
        let (lo, hi) = (self.q01[slot], self.q99[slot]);
        GRIPPER_SLOTS.contains(&slot) || (lo.is_finite() && hi.is_finite() && lo <= hi)
    }

    /// `denormalize(clip(normalize(a), -1, 1))`, computed as a clamp to the interval that the
    /// normalised range [-1, 1] maps back to, so values inside it come through bit for bit.
    /// Meant for slots the statistics [cover](Norm::covers); on others it returns `a` unclipped
    /// rather than panic.
    pub fn clip_physical(&self, slot: usize, a: f64) -> f64 {
        if !self.covers(slot) || GRIPPER_SLOTS.contains(&slot) {
            return a;
        }
        a.clamp(self.q01[slot], self.denormalize(slot, 1.0))
    }
}

/// One chunk: `steps` rows of the 14-D action and its mask.
pub struct Chunk<'a> {
    pub action: &'a [f32],
    pub mask: &'a [f32],
}

impl Chunk<'_> {
    pub fn steps(&self) -> usize {
        self.action.len() / 14
    }
    fn valid(&self, t: usize, slot: usize) -> bool {
        self.mask[t * 14 + slot] != 0.0
    }
    fn value(&self, t: usize, slot: usize) -> f64 {
        self.action[t * 14 + slot] as f64
    }
}

/// The integer of one normalised value.
pub fn to_int(a_n: f64, levels: u32) -> u32 {
    let a = a_n.clamp(-1.0, 1.0);
    if levels == 1001 {
        ((a + 1.0) / 2.0 * 1000.0).round_ties_even() as u32
    } else {
        let n = levels as f64;
        (((a + 1.0) / 2.0 * n).floor() as u32).min(levels - 1)
    }
}

/// The normalised value an integer stands for: the bin centre (1000 levels) or the level.
pub fn from_int(k: u32, levels: u32) -> f64 {
    if levels == 1001 {
        k as f64 / 1000.0 * 2.0 - 1.0
    } else {
        (k as f64 + 0.5) / levels as f64 * 2.0 - 1.0
    }
}

/// The integer form: every valid slot of every step, time-major, space-separated.
pub fn int_form(chunk: &Chunk, norm: &Norm, levels: u32) -> String {
    let mut out = String::new();
    for t in 0..chunk.steps() {
        for slot in 0..14 {
            if chunk.valid(t, slot) {
                if !out.is_empty() {
                    out.push(' ');
                }
                let k = to_int(norm.normalize(slot, chunk.value(t, slot)), levels);
                out.push_str(&k.to_string());
            }
        }
    }
    out
}

/// One arm's movement over a chunk, in physical units.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ArmMotion {
    /// x (forward), y (left), z (up), metres.
    pub translation_m: [f64; 3],
    /// roll, pitch, yaw, radians.
    pub rotation_rad: [f64; 3],
    /// 1 = open, 0 = closed; `None` when not described.
    pub gripper: Option<f64>,
}

/// Sums one arm (`base` = 0 for the left, 7 for the right) over the chunk: valid steps only,
/// each value clipped to what the normalisation can represent; the gripper of the last step.
pub fn arm_motion(chunk: &Chunk, norm: &Norm, base: usize) -> ArmMotion {
    let mut m = ArmMotion::default();
    for t in 0..chunk.steps() {
        for i in 0..3 {
            if chunk.valid(t, base + i) {
                m.translation_m[i] += norm.clip_physical(base + i, chunk.value(t, base + i));
            }
            if chunk.valid(t, base + 3 + i) {
                m.rotation_rad[i] += norm.clip_physical(base + 3 + i, chunk.value(t, base + 3 + i));
            }
        }
    }
    let last = chunk.steps().saturating_sub(1);
    if chunk.steps() > 0 && chunk.valid(last, base + 6) {
        m.gripper = Some(chunk.value(last, base + 6));
    }
    m
}

/// LAP's clauses for one arm, in LAP's order: x, z, y, roll, pitch, yaw, gripper. A clause whose
/// rounded magnitude is 0 is left out; rounding is half-to-even (Python's `round`).
pub fn clauses(m: &ArmMotion, rot_step: f64) -> Vec<String> {
    let mut out = Vec::new();
    let [x, y, z] = m.translation_m;
    for (v, pos, neg) in [
        (x, "move forward", "move back"),
        (z, "move up", "move down"),
        (y, "move left", "move right"),
    ] {
        let cm = (v * 100.0).abs().round_ties_even();
        if cm > 0.0 {
            out.push(format!("{} {cm} cm", if v > 0.0 { pos } else { neg }));
        }
    }
    let [roll, pitch, yaw] = m.rotation_rad;
    for (v, pos, neg) in [
        (roll, "tilt left", "tilt right"),
        (pitch, "tilt back", "tilt forward"),
        (yaw, "rotate counterclockwise", "rotate clockwise"),
    ] {
        let deg = (v.to_degrees().abs() / rot_step).round_ties_even() * rot_step;
        if deg > 0.0 {
            out.push(format!("{} {deg} degrees", if v > 0.0 { pos } else { neg }));
        }
    }
    if let Some(g) = m.gripper {
        out.push(
            if g >= 0.5 {
                "open gripper"
            } else {
                "close gripper"
            }
            .to_string(),
        );
    }
    out
}

fn sentence(c: &[String]) -> String {
    if c.is_empty() {
        "stay still".to_string()
    } else {
        c.join(", ")
    }
}

/// The natural-language form: the right arm's clauses joined by ", " with a final "."
/// ("stay still." when nothing is left); with `bimanual` and a left arm with data,
/// `Left arm: ... Right arm: ...`.
pub fn text_form(chunk: &Chunk, norm: &Norm, opts: &Options) -> String {
    let right = clauses(&arm_motion(chunk, norm, 7), opts.rot_step);
    let left_has_data = (0..chunk.steps()).any(|t| (0..7).any(|s| chunk.valid(t, s)));
    if opts.bimanual && left_has_data {
        let left = clauses(&arm_motion(chunk, norm, 0), opts.rot_step);
        format!(
            "Left arm: {}. Right arm: {}.",
            sentence(&left),
            sentence(&right)
        )
    } else {
        format!("{}.", sentence(&right))
    }
}

/// A description that does not parse, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cannot parse {what:?}: {reason}")]
pub struct ParseError {
    pub what: String,
    pub reason: String,
}

/// Parses the natural-language form back into (left, right) arm motions; the left is `None`
/// unless the text has a `Left arm:` part. Values come back at the text's resolution (whole
/// centimetres, multiples of the rotation step).
pub fn parse_text(s: &str) -> Result<(Option<ArmMotion>, ArmMotion), ParseError> {
    let s = s.trim();
    if let Some(rest) = s.strip_prefix("Left arm:") {
        let (left, right) = rest.split_once("Right arm:").ok_or_else(|| ParseError {
            what: s.to_string(),
            reason: "a 'Left arm:' part without a 'Right arm:' part".into(),
        })?;
        return Ok((Some(parse_arm(left)?), parse_arm(right)?));
    }
    Ok((None, parse_arm(s)?))
}

fn parse_arm(s: &str) -> Result<ArmMotion, ParseError> {
    let body = s.trim().trim_end_matches('.').trim();
    let mut m = ArmMotion::default();
    if body == "stay still" || body.is_empty() {
        return Ok(m);
    }
    for clause in body.split(", ") {
        let fail = |reason: &str| ParseError {
            what: clause.to_string(),
            reason: reason.to_string(),
        };
        let clause = clause.trim();
        match clause {
            "open gripper" => {
                m.gripper = Some(1.0);
                continue;
            }
            "close gripper" => {
                m.gripper = Some(0.0);
                continue;
            }
            _ => {}
        }
        let words: Vec<&str> = clause.split_whitespace().collect();
        let (verb, value, unit) = match words.as_slice() {
            [a, b, v, u] => (format!("{a} {b}"), *v, *u),
            _ => return Err(fail("expected '<verb> <direction> <number> <unit>'")),
        };
        let v: f64 = value
            .parse()
            .map_err(|_| fail("the number does not parse"))?;
        let (slot, sign, rotation) = match verb.as_str() {
            "move forward" => (0, 1.0, false),
            "move back" | "move backward" => (0, -1.0, false),
            "move left" => (1, 1.0, false),
            "move right" => (1, -1.0, false),
            "move up" => (2, 1.0, false),
            "move down" => (2, -1.0, false),
            "tilt left" => (0, 1.0, true),
            "tilt right" => (0, -1.0, true),
            "tilt back" => (1, 1.0, true),
            "tilt forward" => (1, -1.0, true),
            "rotate counterclockwise" => (2, 1.0, true),
            "rotate clockwise" => (2, -1.0, true),
            _ => return Err(fail("unknown movement")),
        };
        match (rotation, unit) {
            (false, "cm") => m.translation_m[slot] += sign * v / 100.0,
            (true, "degrees") => m.rotation_rad[slot] += sign * v.to_radians(),
            _ => {
                return Err(fail(
                    "wrong unit (translations are in cm, rotations in degrees)",
                ))
            }
        }
    }
    Ok(m)
}

/// Parses the integer form back into normalised values (valid slots, time-major).
pub fn parse_int(s: &str, levels: u32) -> Result<Vec<f64>, ParseError> {
    s.split_whitespace()
        .map(|w| {
            let k: u32 = w.parse().map_err(|_| ParseError {
                what: w.to_string(),
                reason: "not a non-negative integer".into(),
            })?;
            if k >= levels {
                return Err(ParseError {
                    what: w.to_string(),
                    reason: format!("above the largest level {}", levels - 1),
                });
            }
            Ok(from_int(k, levels))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Wide statistics: nothing in the tests is clipped; q01 = -1, q99 = 1 on every slot.
    fn unit_norm() -> Norm {
        Norm {
            q01: [-1.0; 14],
            q99: [1.0; 14],
        }
    }

    /// A chunk of `steps` single-arm (right) steps, every right slot valid, from a closure.
    fn chunk(steps: usize, f: impl Fn(usize) -> [f32; 7]) -> (Vec<f32>, Vec<f32>) {
        let mut a = vec![0f32; steps * 14];
        let mut m = vec![0f32; steps * 14];
        for t in 0..steps {
            let v = f(t);
            for i in 0..7 {
                a[t * 14 + 7 + i] = v[i];
                m[t * 14 + 7 + i] = 1.0;
            }
        }
        (a, m)
    }

    fn text(a: &[f32], m: &[f32]) -> String {
        text_form(
            &Chunk { action: a, mask: m },
            &unit_norm(),
            &Options::default(),
        )
    }

    #[test]
    fn the_papers_example() {
        // 16 steps of 0.0075 m forward and 0.005 m up: 12 cm and 8 cm; gripper closed.
        let (a, m) = chunk(16, |_| [0.0075, 0.0, 0.005, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            text(&a, &m),
            "move forward 12 cm, move up 8 cm, close gripper."
        );
    }

    #[test]
    fn every_clause_and_sign_in_laps_order() {
        let d = 10f32.to_radians();
        let (a, m) = chunk(1, |_| [0.03, 0.02, 0.01, d, d, d, 1.0]);
        assert_eq!(
            text(&a, &m),
            "move forward 3 cm, move up 1 cm, move left 2 cm, tilt left 10 degrees, \
             tilt back 10 degrees, rotate counterclockwise 10 degrees, open gripper."
        );
        let (a, m) = chunk(1, |_| [-0.03, -0.02, -0.01, -d, -d, -d, 0.0]);
        assert_eq!(
            text(&a, &m),
            "move back 3 cm, move down 1 cm, move right 2 cm, tilt right 10 degrees, \
             tilt forward 10 degrees, rotate clockwise 10 degrees, close gripper."
        );
    }

    #[test]
    fn rounding_is_half_to_even_at_the_boundaries() {
        // 0.125 m and 0.375 m are exact in binary: 12.5 cm -> 12, 37.5 cm -> 38.
        let (a, m) = chunk(1, |_| [0.125, 0.375, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(
            text(&a, &m),
            "move forward 12 cm, move left 38 cm, open gripper."
        );
        // 62.5 cm -> 62, 87.5 cm -> 88; under half a centimetre the clause goes.
        let (a, m) = chunk(1, |_| [0.625, 0.875, 0.004, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(
            text(&a, &m),
            "move forward 62 cm, move left 88 cm, open gripper."
        );
        // Rotations to multiples of 5 degrees (radians cannot hold exact ties, so just either
        // side of them): 2.4 -> 0 (left out), 7.6 -> 10, 12.4 -> 10, -12.6 -> 15 clockwise.
        let r = |deg: f64| deg.to_radians() as f32;
        let (a, m) = chunk(1, |_| [0.0, 0.0, 0.0, r(2.4), r(7.6), r(12.4), 1.0]);
        assert_eq!(
            text(&a, &m),
            "tilt back 10 degrees, rotate counterclockwise 10 degrees, open gripper."
        );
        let (a, m) = chunk(1, |_| [0.0, 0.0, 0.0, 0.0, 0.0, r(-12.6), 1.0]);
        assert_eq!(text(&a, &m), "rotate clockwise 15 degrees, open gripper.");
        // LAP's 10-degree step: 14.9 -> 10, 15.1 -> 20.
        let (a, m) = chunk(1, |_| [0.0, 0.0, 0.0, r(14.9), r(15.1), 0.0, 1.0]);
        let opts = Options {
            rot_step: 10.0,
            ..Options::default()
        };
        let s = text_form(
            &Chunk {
                action: &a,
                mask: &m,
            },
            &unit_norm(),
            &opts,
        );
        assert_eq!(
            s,
            "tilt left 10 degrees, tilt back 20 degrees, open gripper."
        );
    }

    #[test]
    fn a_masked_gripper_is_left_out_and_a_static_chunk_keeps_only_the_gripper() {
        let (a, mut m) = chunk(4, |_| [0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        m[3 * 14 + 13] = 0.0; // the last step's gripper is masked
        assert_eq!(text(&a, &m), "move forward 4 cm.");
        let (a, m) = chunk(16, |_| [0.0001, 0.0, -0.0001, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(text(&a, &m), "close gripper.");
        let (a, mut m) = chunk(2, |_| [0.0; 7]);
        m.iter_mut().for_each(|v| *v = 0.0);
        assert_eq!(text(&a, &m), "stay still.");
    }

    #[test]
    fn masked_steps_do_not_count_and_the_gripper_is_the_last_steps() {
        // Bridge-like: the last step's translation is masked (no next state).
        let (a, mut m) = chunk(3, |t| [0.02, 0.0, 0.0, 0.0, 0.0, 0.0, [1.0, 1.0, 0.0][t]]);
        for s in 7..13 {
            m[2 * 14 + s] = 0.0;
        }
        assert_eq!(text(&a, &m), "move forward 4 cm, close gripper.");
    }

    #[test]
    fn values_beyond_the_statistics_are_clipped_as_normalisation_clips_them() {
        let norm = Norm {
            q01: [-0.01; 14],
            q99: [0.01; 14],
        };
        let (a, m) = chunk(2, |_| [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let s = text_form(
            &Chunk {
                action: &a,
                mask: &m,
            },
            &norm,
            &Options::default(),
        );
        assert_eq!(s, "move forward 2 cm, open gripper.");
    }

    #[test]
    fn bimanual_describes_both_arms() {
        let (mut a, mut m) = chunk(1, |_| [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        a[2] = 0.03; // left z
        m[..7].iter_mut().for_each(|v| *v = 1.0);
        let opts = Options {
            bimanual: true,
            ..Options::default()
        };
        let s = text_form(
            &Chunk {
                action: &a,
                mask: &m,
            },
            &unit_norm(),
            &opts,
        );
        assert_eq!(
            s,
            "Left arm: move up 3 cm, close gripper. Right arm: move forward 5 cm, open gripper."
        );
        let (l, r) = parse_text(&s).unwrap();
        assert_eq!(l.unwrap().translation_m, [0.0, 0.0, 0.03]);
        assert_eq!(r.translation_m, [0.05, 0.0, 0.0]);
        assert_eq!(r.gripper, Some(1.0));
    }

    #[test]
    fn integers_are_valid_slots_time_major_and_decode_within_1e3() {
        // Values at bin centres, so the 1e-6 of the normalisation cannot move them across an edge.
        let (a, mut m) = chunk(2, |t| {
            [
                0.501,
                -0.499,
                0.001,
                1.0,
                -1.0,
                0.001 + 0.25 * t as f32,
                1.0,
            ]
        });
        m[14 + 13] = 0.0;
        let norm = unit_norm();
        let s = int_form(
            &Chunk {
                action: &a,
                mask: &m,
            },
            &norm,
            1000,
        );
        // a_n ~ a for these stats; k = floor((a + 1) / 2 * 1000), 999 at most; gripper 1 -> 999.
        assert_eq!(s, "750 250 500 999 0 500 999 750 250 500 999 0 625");
        let back = parse_int(&s, 1000).unwrap();
        let want = [
            0.501, -0.499, 0.001, 1.0, -1.0, 0.001, 1.0, 0.501, -0.499, 0.001, 1.0, -1.0, 0.251,
        ];
        for (b, w) in back.iter().zip(want) {
            assert!((b - w).abs() <= 1e-3 + 1e-9, "{b} vs {w}");
        }
        // LAP's 1001 levels: round((a + 1) / 2 * 1000), 0..1000, decoded exactly at the level.
        let s = int_form(
            &Chunk {
                action: &a,
                mask: &m,
            },
            &norm,
            1001,
        );
        assert!(s.starts_with("750 250 500 1000 0 500 1000"), "{s}");
        assert_eq!(parse_int("1000", 1001).unwrap(), vec![1.0]);
        assert!(parse_int("1000", 1000).is_err());
        assert!(parse_int("12 x", 1000).is_err());
    }

    #[test]
    fn integer_round_trips_stay_within_1e3_everywhere() {
        for i in 0..=20_000 {
            let a = -1.0 + i as f64 / 10_000.0;
            for levels in [1000, 1001] {
                let back = from_int(to_int(a, levels), levels);
                assert!((back - a).abs() <= 1e-3 + 1e-12, "{a} at {levels}: {back}");
            }
        }
    }

    #[test]
    fn parse_of_verbalize_agrees_with_the_summed_chunk_to_the_rounding() {
        let mut s = 0x2545F4914F6CDD1Du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for case in 0..2000 {
            let steps = 1 + case % CHUNK;
            let values: Vec<[f32; 7]> = (0..steps)
                .map(|_| {
                    let mut v = [0f32; 7];
                    for (i, x) in v.iter_mut().enumerate().take(6) {
                        *x = (next() * if i < 3 { 0.04 } else { 0.2 }) as f32;
                    }
                    v[6] = (next() + 0.5) as f32;
                    v
                })
                .collect();
            let (a, m) = chunk(steps, |t| values[t]);
            let c = Chunk {
                action: &a,
                mask: &m,
            };
            for step in [5.0, 10.0] {
                let opts = Options {
                    rot_step: step,
                    ..Options::default()
                };
                let text = text_form(&c, &unit_norm(), &opts);
                let (_, got) = parse_text(&text).unwrap_or_else(|e| panic!("{text}: {e}"));
                let want = arm_motion(&c, &unit_norm(), 7);
                for i in 0..3 {
                    let (g, w) = (got.translation_m[i] * 100.0, want.translation_m[i] * 100.0);
                    assert!((g - w).abs() <= 0.5 + 1e-9, "{text}: cm {g} vs {w}");
                    let (g, w) = (
                        got.rotation_rad[i].to_degrees(),
                        want.rotation_rad[i].to_degrees(),
                    );
                    assert!((g - w).abs() <= step / 2.0 + 1e-9, "{text}: deg {g} vs {w}");
                }
                let g = want.gripper.unwrap();
                assert_eq!(
                    got.gripper,
                    Some(if g >= 0.5 { 1.0 } else { 0.0 }),
                    "{text}"
                );
            }
        }
    }

    #[test]
    fn bad_text_is_an_error_naming_the_clause() {
        let e = parse_text("move forward 3 cm, jump 2 cm.").unwrap_err();
        assert_eq!(e.what, "jump 2 cm");
        let e = parse_text("tilt left 3 cm.").unwrap_err();
        assert!(e.reason.contains("unit"), "{e}");
        let e = parse_text("move up x cm.").unwrap_err();
        assert!(e.reason.contains("number"), "{e}");
    }
}
