//! JSON-encoded channels: DROID's own MCAP layout (droid-dataset/droid `docs/mcap_format.md`:
//! `jsonschema` schemas, `json` messages, images as base64 JPEG in `foxglove.CompressedImage`).

use std::collections::BTreeMap;

use serde_json::Value;

use super::{Decoded, Stamped};

/// The JSON schemas oxemix decodes.
pub const SUPPORTED_JSON: [&str; 4] = [
    "droid.RobotState",
    "droid.Action",
    "foxglove.CompressedImage",
    "foxglove.PoseInFrame",
];

/// `{"sec", "nsec"}` as nanoseconds.
fn stamp(v: &Value) -> Result<Option<u64>, String> {
    let Some(ts) = v.get("timestamp") else {
        return Ok(None);
    };
    let (Some(sec), Some(nsec)) = (ts["sec"].as_u64(), ts["nsec"].as_u64()) else {
        return Err(format!(
            "timestamp {ts} is not {{\"sec\": n, \"nsec\": n}} with non-negative integers"
        ));
    };
    sec.checked_mul(1_000_000_000)
        .and_then(|ns| ns.checked_add(nsec))
        .map(Some)
        .ok_or_else(|| format!("timestamp {ts} is past what u64 nanoseconds hold"))
}

/// Every numeric field of an object by its path (`a/b` for nested objects): a number is one
/// value, an array of numbers its values; strings, booleans and nulls are left out.
fn numeric_fields(
    prefix: &str,
    v: &Value,
    out: &mut BTreeMap<String, Vec<f64>>,
) -> Result<(), String> {
    let Some(obj) = v.as_object() else {
        return Ok(());
    };
    for (k, x) in obj {
        if prefix.is_empty() && k == "timestamp" {
            continue;
        }
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}/{k}")
        };
        match x {
            Value::Number(n) => {
                out.insert(key, vec![n.as_f64().unwrap_or(f64::NAN)]);
            }
            Value::Array(items) => {
                let vals = items
                    .iter()
                    .map(|i| i.as_f64())
                    .collect::<Option<Vec<f64>>>()
                    .ok_or_else(|| format!("field '{key}' is an array but not of numbers"))?;
                out.insert(key, vals);
            }
            Value::Object(_) => numeric_fields(&key, x, out)?,
            _ => {}
        }
    }
    Ok(())
}

fn number(v: &Value, path: &str) -> Result<f64, String> {
    v.pointer(path)
        .and_then(Value::as_f64)
        .ok_or_else(|| format!("no number at {path}"))
}

/// Decodes one JSON message of a supported schema; `None` for other schemas.
pub fn decode_json(schema: &str, data: &[u8]) -> Option<Result<Stamped, String>> {
    if !SUPPORTED_JSON.contains(&schema) {
        return None;
    }
    let run = || -> Result<Stamped, String> {
        let v: Value = serde_json::from_slice(data).map_err(|e| format!("not JSON: {e}"))?;
        if !v.is_object() {
            return Err("not a JSON object".into());
        }
        let t = stamp(&v)?;
        let decoded = match schema {
            "foxglove.CompressedImage" => {
                let b64 = v["data"].as_str().ok_or("no base64 string 'data'")?;
                Decoded::Image {
                    format: v["format"].as_str().unwrap_or_default().to_string(),
                    data: base64_decode(b64).map_err(|e| format!("'data': {e}"))?,
                }
            }
            "foxglove.PoseInFrame" => Decoded::Pose {
                position: [
                    number(&v, "/pose/position/x")?,
                    number(&v, "/pose/position/y")?,
                    number(&v, "/pose/position/z")?,
                ],
                orientation: [
                    number(&v, "/pose/orientation/x")?,
                    number(&v, "/pose/orientation/y")?,
                    number(&v, "/pose/orientation/z")?,
                    number(&v, "/pose/orientation/w")?,
                ],
            },
            _ => {
                let mut fields = BTreeMap::new();
                numeric_fields("", &v, &mut fields)?;
                Decoded::Fields(fields)
            }
        };
        Ok((t, decoded))
    };
    Some(run())
}

/// Standard base64 (RFC 4648, `+/`, `=` padding optional; whitespace is an error).
pub fn base64_decode(s: &str) -> Result<Vec<u8>, String> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let bytes = s.trim_end_matches('=').as_bytes();
    if bytes.len() % 4 == 1 {
        return Err(format!(
            "not base64: {} characters cannot be whole bytes",
            bytes.len()
        ));
    }
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for (ci, chunk) in bytes.chunks(4).enumerate() {
        let mut acc = 0u32;
        for (j, &c) in chunk.iter().enumerate() {
            let v = val(c)
                .ok_or_else(|| format!("not base64: byte {:?} at {}", c as char, ci * 4 + j))?;
            acc |= v << (18 - 6 * j);
        }
        let n = chunk.len() * 6 / 8;
        out.extend_from_slice(&acc.to_be_bytes()[1..1 + n]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn base64_round_trips() {
        assert_eq!(base64_decode("aGVsbG8=").unwrap(), b"hello");
        assert_eq!(base64_decode("aGVsbG8h").unwrap(), b"hello!");
        assert_eq!(base64_decode("aA==").unwrap(), b"h");
        assert_eq!(base64_decode("").unwrap(), b"");
        assert!(base64_decode("aGV sbG8=").unwrap_err().contains("byte ' '"));
        assert!(base64_decode("a").is_err());
    }

    #[test]
    fn robot_state_fields_and_stamp() {
        let msg = br#"{"timestamp": {"sec": 2, "nsec": 5}, "joint_positions": [1, 2.5],
                       "gripper_position": 0.25, "note": "x", "nested": {"a": [3]}}"#;
        let (t, d) = decode_json("droid.RobotState", msg).unwrap().unwrap();
        assert_eq!(t, Some(2_000_000_005));
        let Decoded::Fields(f) = d else {
            panic!("{d:?}")
        };
        assert_eq!(f["joint_positions"], vec![1.0, 2.5]);
        assert_eq!(f["gripper_position"], vec![0.25]);
        assert_eq!(f["nested/a"], vec![3.0]);
        assert!(!f.contains_key("note") && !f.contains_key("timestamp"));
        assert!(decode_json("droid.Action", b"[1]")
            .unwrap()
            .unwrap_err()
            .contains("object"));
        assert!(decode_json("droid.Action", br#"{"data": [1, "x"]}"#)
            .unwrap()
            .unwrap_err()
            .contains("'data'"));
        assert!(decode_json("droid.Action", b"{")
            .unwrap()
            .unwrap_err()
            .contains("not JSON"));
        assert!(decode_json("other.Type", b"{}").is_none());
    }
}
