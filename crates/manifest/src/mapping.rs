//! The one generic mapper: a [`SourceManifest`] applied to an RLDS episode gives an [`Episode`]
//! with `action` `float32[14]` and `mask.action` `float32[14]` in the unified space (SPEC section 4),
//! `observation.state`, and `observation.images.<role>` cameras.
//!
//! Per arm 7 slots: translation delta xyz, rotation delta roll/pitch/yaw, gripper (1 = open);
//! left arm 0..7, right arm 7..14; single-arm data use the right arm. Slots the manifest gives no
//! source for are 0 with mask 0, and so is the last step of a delta computed from consecutive
//! poses (there is no next pose).

use std::collections::BTreeMap;

use ingest::rlds::{decode_image, RldsEpisode, TfData};
use lerobot::{Column, Episode, ImageStream, Values};

use crate::{Arm, KeyRef, Slots, SourceManifest};

/// The names of the 14 action slots, as written into `info.json`.
pub use corpus::space::ACTION_NAMES;

/// A mapping failure, naming the episode (shard, byte offset, index) and the reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{origin}: {reason}")]
pub struct MapError {
    pub origin: String,
    pub reason: String,
}

/// Per-step rows of `width` values of a key, sliced as the reference says.
fn rows(ep: &RldsEpisode, k: &KeyRef) -> Result<Vec<Vec<f64>>, String> {
    let t = ep
        .values
        .get(&k.key)
        .ok_or_else(|| format!("no feature '{}'", k.key))?;
    let steps = t.shape.first().copied().unwrap_or(0);
    if steps != ep.steps {
        return Err(format!("'{}' is not a per-step feature", k.key));
    }
    let per: usize = t.shape[1..].iter().product::<usize>().max(1);
    let get = |i: usize| -> f64 {
        match &t.data {
            TfData::F32(v) => v[i] as f64,
            TfData::F64(v) => v[i],
            TfData::I64(v) => v[i] as f64,
            TfData::U8(v) => f64::from(v[i]),
            TfData::Bytes(_) => f64::NAN,
        }
    };
    if matches!(t.data, TfData::Bytes(_)) {
        return Err(format!("'{}' holds bytes, not numbers", k.key));
    }
    let end = k.end.unwrap_or(per);
    if end > per || k.start >= end {
        return Err(format!(
            "'{}[{}:{end}]' is outside its {per} values",
            k.key, k.start
        ));
    }
    Ok((0..steps)
        .map(|s| (k.start..end).map(|j| get(s * per + j)).collect())
        .collect())
}

/// Rotation matrix of extrinsic x-y-z Euler angles (roll about x, then pitch about y, then yaw
/// about z, fixed axes): R = Rz(yaw) Ry(pitch) Rx(roll).
pub fn rpy_to_matrix(r: f64, p: f64, y: f64) -> [[f64; 3]; 3] {
    let (sr, cr) = r.sin_cos();
    let (sp, cp) = p.sin_cos();
    let (sy, cy) = y.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// Roll, pitch, yaw of a rotation matrix (the inverse of [`rpy_to_matrix`]), each in (-pi, pi].
pub fn matrix_to_rpy(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let pitch = (-m[2][0]).clamp(-1.0, 1.0).asin();
    let roll = m[2][1].atan2(m[2][2]);
    let yaw = m[1][0].atan2(m[0][0]);
    [wrap(roll), wrap(pitch), wrap(yaw)]
}

/// Wraps an angle into (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let mut w = (a + pi).rem_euclid(2.0 * pi) - pi;
    if w <= -pi {
        w += 2.0 * pi;
    }
    w
}

/// The relative rotation R_t^T R_{t+1} of two roll/pitch/yaw triples, as roll/pitch/yaw.
pub fn relative_rpy(a: &[f64], b: &[f64]) -> [f64; 3] {
    let ra = rpy_to_matrix(a[0], a[1], a[2]);
    let rb = rpy_to_matrix(b[0], b[1], b[2]);
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| ra[k][i] * rb[k][j]).sum();
        }
    }
    matrix_to_rpy(&m)
}

/// The rotation matrix of a quaternion (normalised first), given as x, y, z, w.
pub fn quaternion_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [x, y, z, w] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The rotation from quaternion `a` to quaternion `b` in `a`'s frame, `R_a^T R_b`, as roll,
/// pitch, yaw; `w_first` when stored w, x, y, z.
pub fn relative_rpy_of_quaternions(a: &[f64], b: &[f64], w_first: bool) -> [f64; 3] {
    let (ra, rb) = (
        quaternion_to_matrix(xyzw(a, w_first)),
        quaternion_to_matrix(xyzw(b, w_first)),
    );
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| ra[k][i] * rb[k][j]).sum();
        }
    }
    matrix_to_rpy(&m)
}

/// Extrinsic x-y-z Euler angles (roll, pitch, yaw; scipy's `as_euler("xyz")`) of a quaternion;
/// `w_first` when stored w, x, y, z.
pub fn euler_of_quaternion(q: &[f64], w_first: bool) -> [f64; 3] {
    matrix_to_rpy(&quaternion_to_matrix(xyzw(q, w_first)))
}

/// A stored quaternion in x, y, z, w order; `w_first` when stored w, x, y, z.
fn xyzw(q: &[f64], w_first: bool) -> [f64; 4] {
    if w_first {
        [q[1], q[2], q[3], q[0]]
    } else {
        [q[0], q[1], q[2], q[3]]
    }
}

/// The per-angle difference `b - a` of two Euler triples, each wrapped into (-pi, pi]: the
/// angle-wise step VLAFlow, OpenVLA's Bridge relabelling and GR00T's delta mode take, without
/// the 2 pi jumps of a plain subtraction. It is not a rotation (see [`relative_rpy`]).
pub fn euler_difference(a: &[f64], b: &[f64]) -> [f64; 3] {
    [wrap(b[0] - a[0]), wrap(b[1] - a[1]), wrap(b[2] - a[2])]
}

/// DROID's `RobotIKSolver.cartesian_velocity_to_delta` for one 3-vector: a normalised velocity
/// command longer than 1 is scaled down to norm 1, then multiplied by the step a unit command
/// takes (`max_lin_delta` 0.075 m, `max_rot_delta` 0.15 rad per 15 Hz step).
pub fn unit_velocity_step(v: &[f64], max_step: f64) -> Vec<f64> {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let scale = if norm > 1.0 { 1.0 / norm } else { 1.0 };
    v.iter().map(|x| x * scale * max_step).collect()
}

/// OpenVLA's `binarize_gripper_actions`: > 0.95 open (1), < 0.05 closed (0); values in between
/// take the next definite state, and a trailing run of them the episode's last value as it is
/// (OpenVLA's reverse `tf.scan` starts from the raw `actions[-1]`).
pub fn binarize(g: &mut [f64]) {
    let mut next: Option<f64> = g.last().copied();
    for v in g.iter_mut().rev() {
        if *v > 0.95 {
            *v = 1.0;
            next = Some(1.0);
        } else if *v < 0.05 {
            *v = 0.0;
            next = Some(0.0);
        } else if let Some(n) = next {
            *v = n;
        }
    }
}

/// OpenVLA's `rel2abs_gripper_actions`: relative commands (+1 close, -1 open, |x| <= 0.1 no
/// change) to absolute (1 open, 0 closed); the state before the first command is its opposite.
pub fn rel2abs(g: &mut [f64]) {
    let cmd: Vec<f64> = g
        .iter()
        .map(|&a| {
            if a < -0.1 {
                1.0
            } else if a > 0.1 {
                -1.0
            } else {
                0.0
            }
        })
        .collect();
    let first = cmd.iter().copied().find(|&c| c != 0.0).unwrap_or(-1.0);
    let mut carry = -first;
    for (v, c) in g.iter_mut().zip(cmd) {
        if c != 0.0 {
            carry = c;
        }
        *v = carry / 2.0 + 0.5;
    }
}

fn apply_gripper_ops(g: &mut [f64], ops: &[String]) {
    for op in ops {
        match op.as_str() {
            "invert" => g.iter_mut().for_each(|v| *v = 1.0 - *v),
            "clip01" => g.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0)),
            "binarize" => binarize(g),
            "rel2abs" => rel2abs(g),
            _ => unreachable!("ops are checked when the manifest loads"),
        }
    }
}

/// Values and per-step validity of one slot group.
fn slot_values(ep: &RldsEpisode, s: &Slots) -> Result<(Vec<Vec<f64>>, Vec<bool>), String> {
    let n = ep.steps;
    match s {
        Slots::Direct(k) => Ok((rows(ep, k)?, vec![true; n])),
        Slots::DeltaOf(k) => {
            let r = rows(ep, k)?;
            let mut out = vec![vec![0.0; r.first().map_or(0, Vec::len)]; n];
            let mut valid = vec![false; n];
            for t in 0..n.saturating_sub(1) {
                out[t] = r[t + 1].iter().zip(&r[t]).map(|(b, a)| b - a).collect();
                valid[t] = true;
            }
            Ok((out, valid))
        }
        Slots::RpyOfQuaternion(k, w_first) => {
            let r = rows(ep, k)?;
            let out = r
                .iter()
                .map(|q| euler_of_quaternion(q, *w_first).to_vec())
                .collect();
            Ok((out, vec![true; n]))
        }
        Slots::ScaledOf(k, scale) => {
            let out = rows(ep, k)?
                .into_iter()
                .map(|v| v.into_iter().map(|x| x * scale).collect())
                .collect();
            Ok((out, vec![true; n]))
        }
        Slots::UnitVelocityOf(k, max_step) => {
            let out = rows(ep, k)?
                .into_iter()
                .map(|v| unit_velocity_step(&v, *max_step))
                .collect();
            Ok((out, vec![true; n]))
        }
        Slots::EulerDifferenceOf(k) | Slots::EulerDifferenceOfQuaternion(k, _) => {
            let r = rows(ep, k)?;
            let euler: Vec<[f64; 3]> = r
                .iter()
                .map(|v| match s {
                    Slots::EulerDifferenceOfQuaternion(_, w_first) => {
                        euler_of_quaternion(v, *w_first)
                    }
                    _ => [v[0], v[1], v[2]],
                })
                .collect();
            let mut out = vec![vec![0.0; 3]; n];
            let mut valid = vec![false; n];
            for t in 0..n.saturating_sub(1) {
                out[t] = euler_difference(&euler[t], &euler[t + 1]).to_vec();
                valid[t] = true;
            }
            Ok((out, valid))
        }
        Slots::RelativeRotationOf(k) | Slots::RelativeRotationOfQuaternion(k, _) => {
            let r = rows(ep, k)?;
            let mut out = vec![vec![0.0; 3]; n];
            let mut valid = vec![false; n];
            for t in 0..n.saturating_sub(1) {
                out[t] = match s {
                    Slots::RelativeRotationOfQuaternion(_, w_first) => {
                        relative_rpy_of_quaternions(&r[t], &r[t + 1], *w_first).to_vec()
                    }
                    _ => relative_rpy(&r[t], &r[t + 1]).to_vec(),
                };
                valid[t] = true;
            }
            Ok((out, valid))
        }
    }
}

/// The instruction at every step from key `k` (one stored for the episode is repeated).
fn instructions(
    ep: &RldsEpisode,
    k: &KeyRef,
    codepoints: bool,
    n: usize,
) -> Result<Vec<String>, String> {
    let t = ep
        .values
        .get(&k.key)
        .ok_or_else(|| format!("no feature '{}'", k.key))?;
    let strings: Vec<String> = match (&t.data, codepoints) {
        // Parquet strings are UTF-8: an instruction that is not is refused, never mended.
        (TfData::Bytes(b), false) => b
            .iter()
            .enumerate()
            .map(|(i, s)| {
                String::from_utf8(s.clone()).map_err(|e| {
                    let at = e.utf8_error().valid_up_to();
                    let bad = &s[at..s.len().min(at + 4)];
                    format!(
                        "'{}' step {i}: the instruction is not UTF-8 (bytes {bad:02x?} at byte {at})",
                        k.key
                    )
                })
            })
            .collect::<Result<_, _>>()?,
        (TfData::I64(_) | TfData::U8(_), true) => {
            let cp: Vec<i64> = match &t.data {
                TfData::U8(b) => b.iter().map(|&x| i64::from(x)).collect(),
                TfData::I64(v) => v.clone(),
                _ => Vec::new(),
            };
            let per: usize = t
                .shape
                .iter()
                .skip(usize::from(t.shape.first() == Some(&n)))
                .product::<usize>()
                .max(1);
            cp.chunks(per)
                .map(|c| {
                    c.iter()
                        .take_while(|&&x| x != 0)
                        .filter_map(|&x| char::from_u32(x as u32))
                        .collect()
                })
                .collect()
        }
        _ => return Err(format!("language key '{}' has the wrong type", k.key)),
    };
    match strings.len() {
        1 => Ok(vec![strings[0].clone(); n]),
        l if l == n => Ok(strings),
        l => Err(format!("{l} instructions for {n} steps in '{}'", k.key)),
    }
}

fn map_arm(
    ep: &RldsEpisode,
    arm: &Arm,
    offset: usize,
    padding_valid: bool,
    action: &mut [f32],
    mask: &mut [f32],
) -> Result<(), String> {
    let p = arm.padded;
    let groups: [(&Option<Slots>, usize, usize, Option<f64>); 3] = [
        (&arm.translation, 0, 3, p.translation),
        (&arm.rotation, 3, 3, p.rotation),
        (&arm.gripper, 6, 1, p.gripper),
    ];
    for (slots, at, size, pad) in groups {
        // OpenVLA's constant in the slots the group does not map, as a valid value.
        let pad_from = |from: usize, action: &mut [f32], mask: &mut [f32]| {
            if let (true, Some(v)) = (padding_valid, pad) {
                for t in 0..ep.steps {
                    for j in from..size {
                        action[t * 14 + offset + at + j] = v as f32;
                        mask[t * 14 + offset + at + j] = 1.0;
                    }
                }
            }
        };
        let Some(s) = slots else {
            pad_from(0, action, mask);
            continue;
        };
        let (mut values, valid) = slot_values(ep, s)?;
        pad_from(values.first().map_or(size, Vec::len), action, mask);
        if at == 6 {
            let mut g: Vec<f64> = values.iter().map(|r| r[0]).collect();
            apply_gripper_ops(&mut g, &arm.gripper_ops);
            values = g.into_iter().map(|v| vec![v]).collect();
        }
        for (t, (row, ok)) in values.iter().zip(&valid).enumerate() {
            if !ok {
                continue;
            }
            for (j, v) in row.iter().enumerate() {
                action[t * 14 + offset + at + j] = *v as f32;
                mask[t * 14 + offset + at + j] = 1.0;
            }
        }
    }
    Ok(())
}

/// Applies a manifest to one RLDS episode.
pub fn map_rlds_episode(m: &SourceManifest, ep: &RldsEpisode) -> Result<Episode, MapError> {
    map_episode(m, ep, &BTreeMap::new())
}

/// Applies a manifest to one episode in the mapper's form; cameras whose key is in `decoded`
/// come already decoded (LeRobot sources), the others are decoded from their image bytes.
pub fn map_episode(
    m: &SourceManifest,
    ep: &RldsEpisode,
    decoded: &BTreeMap<String, ImageStream>,
) -> Result<Episode, MapError> {
    let origin = format!(
        "{}: byte {} (episode {} of the shard)",
        ep.shard.display(),
        ep.offset,
        ep.index_in_shard
    );
    let fail = |reason: String| MapError {
        origin: origin.clone(),
        reason,
    };
    let n = ep.steps;
    if n <= m.drop_first {
        return Err(fail(format!(
            "{n} steps, nothing left after dropping the first {}",
            m.drop_first
        )));
    }
    let keep = m.drop_first..n;
    let len = keep.len();

    let mut action = vec![0f32; n * 14];
    let mut mask = vec![0f32; n * 14];
    for (i, arm) in m.arms.iter().enumerate() {
        if let Some(arm) = arm {
            map_arm(ep, arm, i * 7, m.padding_valid, &mut action, &mut mask).map_err(fail)?;
        }
    }
    let tasks_per_step: Vec<String> = match &m.language {
        None => vec![String::new(); n],
        Some((k, codepoints)) => {
            let mut tasks = instructions(ep, k, *codepoints, n).map_err(&fail)?;
            for fb in &m.language_fallback {
                if tasks.iter().all(|t| !t.is_empty()) {
                    break;
                }
                let more = instructions(ep, fb, false, n).map_err(&fail)?;
                for (t, alt) in tasks.iter_mut().zip(more) {
                    if t.is_empty() {
                        *t = alt;
                    }
                }
            }
            tasks
        }
    };
    let mut out = Episode {
        origin: origin.clone(),
        length: len,
        ..Episode::default()
    };
    for s in &tasks_per_step[keep.clone()] {
        let idx = match out.tasks.iter().position(|t| t == s) {
            Some(i) => i,
            None => {
                out.tasks.push(s.clone());
                out.tasks.len() - 1
            }
        };
        out.frame_tasks.push(idx as u32);
    }
    let slice14 = |v: &[f32]| v[keep.start * 14..keep.end * 14].to_vec();
    out.numeric
        .insert("action".into(), Column::f32(14, slice14(&action)));
    out.numeric.insert(
        "mask.action".into(),
        Column::new(vec![14], Values::F32(slice14(&mask))),
    );
    if !m.state.is_empty() {
        let parts: Vec<Vec<Vec<f64>>> = m
            .state
            .iter()
            .map(|k| rows(ep, k))
            .collect::<Result<_, _>>()
            .map_err(fail)?;
        let width: usize = parts.iter().map(|p| p.first().map_or(0, Vec::len)).sum();
        let mut state = Vec::with_capacity(len * width);
        for t in keep.clone() {
            for p in &parts {
                state.extend(p[t].iter().map(|&v| v as f32));
            }
        }
        out.numeric
            .insert("observation.state".into(), Column::f32(width, state));
    }
    for (role, k) in &m.cameras {
        if let Some(cam) = decoded.get(&k.key) {
            if cam.frames() != n {
                return Err(fail(format!(
                    "camera '{}' has {} frames for {n} steps",
                    k.key,
                    cam.frames()
                )));
            }
            let mut c = ImageStream::new(cam.height, cam.width);
            c.pixels = cam.pixels[keep.start * cam.frame_bytes()..].to_vec();
            out.images.insert(format!("observation.images.{role}"), c);
            continue;
        }
        let t = ep
            .values
            .get(&k.key)
            .ok_or_else(|| fail(format!("no feature '{}'", k.key)))?;
        let TfData::Bytes(images) = &t.data else {
            return Err(fail(format!("camera '{}' holds no images", k.key)));
        };
        let mut cam: Option<ImageStream> = None;
        for (s, bytes) in images.iter().enumerate().skip(keep.start) {
            let (h, w, px) = decode_image(bytes)
                .map_err(|e| fail(format!("camera '{}' step {s}: {e}", k.key)))?;
            let c = cam.get_or_insert_with(|| ImageStream::new(h, w));
            if (c.height, c.width) != (h, w) {
                return Err(fail(format!(
                    "camera '{}' step {s} is {h}x{w}, earlier steps {}x{}",
                    k.key, c.height, c.width
                )));
            }
            c.push_frame(&px);
        }
        out.images.insert(
            format!("observation.images.{role}"),
            cam.unwrap_or_else(|| ImageStream::new(0, 0)),
        );
    }
    out.check().map_err(|e| fail(e.reason))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binarize_relabels_intermediates_with_the_next_definite_state() {
        let mut g = vec![1.0, 0.5, 0.3, 0.0, 0.02, 0.6, 0.97, 0.5];
        binarize(&mut g);
        assert_eq!(g, vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.5]);
        // A trailing run in between takes the last raw value, as OpenVLA's scan does.
        let mut g = vec![0.0, 0.6, 0.3];
        binarize(&mut g);
        assert_eq!(g, vec![0.0, 0.3, 0.3]);
    }

    #[test]
    fn rel2abs_carries_commands_and_starts_opposite_the_first() {
        // RT-1: +1 closes, -1 opens. First command is close, so it starts open.
        let mut g = vec![0.0, 0.0, 1.0, 0.0, -1.0, 0.05, 1.0];
        rel2abs(&mut g);
        assert_eq!(g, vec![1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0]);
        let mut none = vec![0.0, 0.0];
        rel2abs(&mut none);
        assert_eq!(none, vec![1.0, 1.0], "no command: open");
    }

    /// Quaternions of the same rotations give the same relative rotation as the Euler path, in
    /// either storage order; a quaternion and its negation are the same rotation.
    #[test]
    fn relative_rotation_of_quaternions_matches_the_euler_form() {
        // q = qz(yaw) qy(pitch) qx(roll), x y z w.
        let quat = |r: f64, p: f64, y: f64| {
            let (cr, sr) = ((r / 2.0).cos(), (r / 2.0).sin());
            let (cp, sp) = ((p / 2.0).cos(), (p / 2.0).sin());
            let (cy, sy) = ((y / 2.0).cos(), (y / 2.0).sin());
            [
                cy * cp * sr - sy * sp * cr,
                cy * sp * cr + sy * cp * sr,
                sy * cp * cr - cy * sp * sr,
                cy * cp * cr + sy * sp * sr,
            ]
        };
        let (a, b) = ([3.1, -0.2, 0.4], [-3.05, -0.15, 0.5]);
        let want = relative_rpy(&a, &b);
        let (qa, qb) = (quat(a[0], a[1], a[2]), quat(b[0], b[1], b[2]));
        let got = relative_rpy_of_quaternions(&qa, &qb, false);
        let neg: Vec<f64> = qb.iter().map(|v| -v).collect();
        let got_neg = relative_rpy_of_quaternions(&qa, &neg, false);
        let wf = |q: [f64; 4]| [q[3], q[0], q[1], q[2]];
        let got_w = relative_rpy_of_quaternions(&wf(qa), &wf(qb), true);
        for i in 0..3 {
            assert!((got[i] - want[i]).abs() < 1e-12, "{got:?} {want:?}");
            assert!((got_neg[i] - want[i]).abs() < 1e-12);
            assert!((got_w[i] - want[i]).abs() < 1e-12);
        }
        assert!(
            want[0].abs() < 0.2,
            "a small roll step across +-pi: {want:?}"
        );
    }

    #[test]
    fn a_unit_velocity_longer_than_one_is_scaled_to_norm_one_first() {
        // |(3, 4, 0)| = 5: (0.6, 0.8, 0) times 0.075 m; a shorter command is only scaled.
        let v = unit_velocity_step(&[3.0, 4.0, 0.0], 0.075);
        assert!(
            (v[0] - 0.045).abs() < 1e-12 && (v[1] - 0.06).abs() < 1e-12 && v[2] == 0.0,
            "{v:?}"
        );
        assert_eq!(
            unit_velocity_step(&[0.5, 0.0, -0.5], 0.15),
            vec![0.075, 0.0, -0.075]
        );
    }

    #[test]
    fn euler_difference_wraps_each_angle() {
        let pi = std::f64::consts::PI;
        // +3.1 to -3.1 rad is a step of 2 pi - 6.2 rad forward, not -6.2.
        let d = euler_difference(&[3.1, 0.5, -1.0], &[-3.1, 0.25, -1.5]);
        assert!((d[0] - (2.0 * pi - 6.2)).abs() < 1e-12, "{d:?}");
        assert!(
            (d[1] + 0.25).abs() < 1e-12 && (d[2] + 0.5).abs() < 1e-12,
            "{d:?}"
        );
        // A quarter turn about z, stored x, y, z, w and w, x, y, z.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        for (q, w_first) in [([0.0, 0.0, s, s], false), ([s, 0.0, 0.0, s], true)] {
            let e = euler_of_quaternion(&q, w_first);
            assert!(
                e[0].abs() < 1e-12 && e[1].abs() < 1e-12 && (e[2] - pi / 2.0).abs() < 1e-12,
                "{e:?}"
            );
        }
    }

    #[test]
    fn relative_rotation_is_not_euler_subtraction() {
        // Yaw from 179 to -179 degrees is a +2 degree turn, not -358.
        let d = std::f64::consts::PI / 180.0;
        let r = relative_rpy(&[0.0, 0.0, 179.0 * d], &[0.0, 0.0, -179.0 * d]);
        assert!(
            (r[2] - 2.0 * d).abs() < 1e-12 && r[0].abs() < 1e-12 && r[1].abs() < 1e-12,
            "{r:?}"
        );
        // With roll, a pure pitch change of the world frame is not a pure pitch delta.
        let a = [90.0 * d, 0.0, 0.0];
        let b = [90.0 * d, 10.0 * d, 0.0];
        let r = relative_rpy(&a, &b);
        let back = rpy_to_matrix(b[0], b[1], b[2]);
        let ra = rpy_to_matrix(a[0], a[1], a[2]);
        let rr = rpy_to_matrix(r[0], r[1], r[2]);
        for i in 0..3 {
            for j in 0..3 {
                let composed: f64 = (0..3).map(|k| ra[i][k] * rr[k][j]).sum();
                assert!(
                    (composed - back[i][j]).abs() < 1e-12,
                    "R_a * R_rel must equal R_b"
                );
            }
        }
    }

    #[test]
    fn wrap_keeps_angles_in_minus_pi_exclusive_to_pi_inclusive() {
        let pi = std::f64::consts::PI;
        assert_eq!(wrap(pi), pi);
        assert!((wrap(-pi) - pi).abs() < 1e-15);
        assert!((wrap(3.0 * pi / 2.0) + pi / 2.0).abs() < 1e-12);
    }
}
