//! `oxemix inspect`: what a source holds, without converting it. A TFDS/RLDS directory shows
//! its feature tree (keys, dtypes, shapes, encodings), splits and shards and a summary of the
//! first episode; a LeRobot directory shows the same from `meta/info.json`; an MCAP file shows
//! its topics, schemas, message counts and rates.

use std::path::Path;

use ingest::rlds::{decode_image, RldsDataset, TfData};
use lerobot::LeRobotDataset;
use serde_json::{json, Value};

/// Inspects `path` and returns the report as JSON (see [`render`] for text).
pub fn inspect(path: &Path) -> anyhow::Result<Value> {
    let rosbag2 = ingest::mcap::rosbag2::is_rosbag2(path);
    if rosbag2 || (path.is_file() && path.extension().is_some_and(|e| e == "mcap")) {
        inspect_recording(path)
    } else if path.join("features.json").is_file() {
        inspect_tfds(path)
    } else if path.join("meta/info.json").is_file() {
        inspect_lerobot(path)
    } else if let Ok(recordings) = crate::mcap_source::episode_files(path) {
        // A directory of recordings (an MCAP source): each listed like a file.
        let mut listed = Vec::new();
        for r in &recordings {
            listed.push(inspect_recording(r)?);
        }
        let recordings = listed;
        Ok(
            json!({"format": "mcap-directory", "path": path.display().to_string(),
            "recordings": recordings}),
        )
    } else {
        anyhow::bail!(
            "{}: neither a TFDS dataset directory (features.json), a LeRobot dataset (meta/info.json), an .mcap file, a rosbag2 directory (metadata.yaml) nor a directory of recordings",
            path.display()
        )
    }
}

/// One recording: an `.mcap` file, or a rosbag2 directory with the files it is split into.
fn inspect_recording(path: &Path) -> anyhow::Result<Value> {
    let topics = ingest::mcap::summarize(path)?;
    let mut v = json!({"format": "mcap", "path": path.display().to_string(), "topics": topics});
    if ingest::mcap::rosbag2::is_rosbag2(path) {
        let files: Vec<String> = ingest::mcap::rosbag2::files(path)?
            .iter()
            .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        v["rosbag2_files"] = json!(files);
    }
    Ok(v)
}

fn preview(data: &TfData) -> Value {
    match data {
        TfData::F32(v) => json!(v.iter().take(4).collect::<Vec<_>>()),
        TfData::F64(v) => json!(v.iter().take(4).collect::<Vec<_>>()),
        TfData::I64(v) => json!(v.iter().take(4).collect::<Vec<_>>()),
        TfData::U8(v) => json!(v.iter().take(4).collect::<Vec<_>>()),
        TfData::Bytes(v) => match v.first() {
            Some(b) if b.starts_with(&[0xff, 0xd8, 0xff]) || b.starts_with(b"\x89PNG") => {
                match decode_image(b) {
                    Ok((h, w, _)) => json!(format!(
                        "{} {h}x{w}, {} bytes",
                        if b[0] == 0xff { "jpeg" } else { "png" },
                        b.len()
                    )),
                    Err(e) => json!(e),
                }
            }
            Some(b) => json!(String::from_utf8_lossy(&b[..b.len().min(80)])),
            None => Value::Null,
        },
    }
}

fn inspect_tfds(dir: &Path) -> anyhow::Result<Value> {
    let ds = RldsDataset::open(dir)?;
    let features: Vec<Value> = ds
        .leaves
        .iter()
        .map(|l| json!({"key": l.key, "per_step": l.per_step, "type": l.describe()}))
        .collect();
    let splits: Vec<Value> = ds
        .info
        .splits
        .iter()
        .map(|s| {
            json!({"name": s.name, "episodes": s.shard_lengths.iter().sum::<u64>(),
                   "shards": s.shard_lengths.len(), "bytes": s.num_bytes})
        })
        .collect();
    let mut first = Value::Null;
    if let Some(split) = ds.info.splits.first() {
        if let Some(shard) = ds.shards(&split.name)?.first() {
            if let Some(ep) = ds.read_shard(shard)?.next() {
                let ep = ep?;
                let values: serde_json::Map<String, Value> = ep
                    .values
                    .iter()
                    .map(|(k, t)| {
                        (
                            k.clone(),
                            json!({"shape": t.shape, "first": preview(&t.data)}),
                        )
                    })
                    .collect();
                first = json!({"shard": shard.file_name().map(|f| f.to_string_lossy().to_string()),
                               "steps": ep.steps, "values": values});
            }
        }
    }
    Ok(
        json!({"format": "tfds", "path": dir.display().to_string(), "name": ds.info.name,
              "version": ds.info.version, "splits": splits, "features": features, "first_episode": first}),
    )
}

fn inspect_lerobot(root: &Path) -> anyhow::Result<Value> {
    let ds = LeRobotDataset::open(root)?;
    let features: Vec<Value> = ds
        .features
        .iter()
        .map(|f| json!({"key": f.key, "dtype": f.dtype, "shape": f.shape, "names": f.names}))
        .collect();
    let first = ds
        .episodes
        .first()
        .map(|e| json!({"episode_index": e.episode_index, "length": e.length, "tasks": e.tasks}));
    Ok(
        json!({"format": "lerobot", "path": root.display().to_string(),
              "codebase_version": ds.info.codebase_version, "fps": ds.fps(), "robot_type": ds.info.robot_type,
              "episodes": ds.info.total_episodes, "frames": ds.info.total_frames, "tasks": ds.tasks.len(),
              "features": features, "first_episode": first, "conventions": conventions(&ds)}),
    )
}

/// Which of the conventions lerobot's loaders accept this dataset uses (docs/FORMAT.md, "What
/// the LeRobot reader accepts"), so a user knows before converting: how its tasks are stored,
/// where its video spans end, its codecs, and the optional files it lacks.
fn conventions(ds: &LeRobotDataset) -> Value {
    let fps = ds.fps().as_f64();
    // The first episode's spans: (to - from) against its n frames.
    let span_end = ds.episodes.first().and_then(|e| {
        e.videos.values().next().map(|v| {
            let n = e.length as f64;
            let d = v.to_timestamp - v.from_timestamp;
            if (d - n / fps).abs() <= 1e-4 {
                "to_timestamp = from + n / fps (lerobot's writer)".to_string()
            } else if (d - (n - 1.0) / fps).abs() <= 1e-4 {
                "to_timestamp = from + (n - 1) / fps (the last frame's time)".to_string()
            } else {
                format!("to_timestamp - from_timestamp = {d:.4} s for {n} frames at {fps} fps (not read: frames are taken at from + i / fps)")
            }
        })
    });
    let codecs: serde_json::Map<String, Value> = ds
        .features
        .iter()
        .filter(|f| f.is_video())
        .map(|f| {
            let codec = f
                .info
                .as_ref()
                .and_then(|i| i.get("video.codec"))
                .cloned()
                .unwrap_or(Value::Null);
            (f.key.clone(), codec)
        })
        .collect();
    let optional: &[&str] = match ds.version {
        lerobot::Version::V30 => &["meta/stats.json"],
        lerobot::Version::V21 => &["meta/episodes_stats.jsonl"],
    };
    let missing: Vec<&str> = optional
        .iter()
        .copied()
        .filter(|f| !ds.root.join(f).is_file())
        .collect();
    json!({"tasks": ds.tasks_storage(), "video_span_end": span_end, "codecs": codecs,
           "missing_optional_files": missing})
}

/// The report as text, one fact per line.
pub fn render(r: &Value) -> String {
    let mut out = String::new();
    let s = |v: &Value| {
        v.as_str()
            .map(String::from)
            .unwrap_or_else(|| v.to_string())
    };
    match r["format"].as_str() {
        Some("mcap-directory") => {
            let recordings = r["recordings"].as_array().cloned().unwrap_or_default();
            out += &format!("{} ({} recordings)\n", s(&r["path"]), recordings.len());
            for rec in &recordings {
                out += &render(rec);
            }
        }
        Some("mcap") => {
            match r["rosbag2_files"].as_array() {
                Some(files) => {
                    let names: Vec<String> = files.iter().map(s).collect();
                    out += &format!("{} (rosbag2, MCAP: {})\n", s(&r["path"]), names.join(", "))
                }
                None => out += &format!("{} (MCAP)\n", s(&r["path"])),
            }
            for t in r["topics"].as_array().into_iter().flatten() {
                out += &format!(
                    "  {:<32} {:<34} {:>6} messages {:>8.2} Hz  {}{}\n",
                    s(&t["topic"]),
                    s(&t["schema"]),
                    t["messages"],
                    t["rate_hz"].as_f64().unwrap_or(0.0),
                    s(&t["message_encoding"]),
                    if t["supported"] == true {
                        ""
                    } else {
                        "  (not decoded by oxemix)"
                    }
                );
            }
        }
        Some("tfds") => {
            out += &format!(
                "{} (TFDS {} {})\n",
                s(&r["path"]),
                s(&r["name"]),
                s(&r["version"])
            );
            for sp in r["splits"].as_array().into_iter().flatten() {
                out += &format!(
                    "  split {}: {} episodes in {} shards, {} bytes\n",
                    s(&sp["name"]),
                    sp["episodes"],
                    sp["shards"],
                    sp["bytes"]
                );
            }
            out += "  features:\n";
            for f in r["features"].as_array().into_iter().flatten() {
                let scope = if f["per_step"] == json!(true) {
                    "per step"
                } else {
                    "per episode"
                };
                out += &format!("    {:<48} {:<34} {scope}\n", s(&f["key"]), s(&f["type"]));
            }
            if let Some(ep) = r["first_episode"].as_object() {
                out += &format!(
                    "  first episode ({}): {} steps\n",
                    s(&ep["shard"]),
                    ep["steps"]
                );
                for (k, v) in ep["values"].as_object().into_iter().flatten() {
                    out += &format!(
                        "    {k:<48} {:<16} {}\n",
                        v["shape"].to_string(),
                        v["first"]
                    );
                }
            }
        }
        _ => {
            out += &format!(
                "{} (LeRobot {}, {} fps, robot {})\n  {} episodes, {} frames, {} tasks\n  features:\n",
                s(&r["path"]), s(&r["codebase_version"]), r["fps"], s(&r["robot_type"]), r["episodes"], r["frames"], r["tasks"]
            );
            for f in r["features"].as_array().into_iter().flatten() {
                out += &format!(
                    "    {:<40} {:<8} {:<16} {}\n",
                    s(&f["key"]),
                    s(&f["dtype"]),
                    f["shape"].to_string(),
                    f["names"]
                );
            }
            if let Some(ep) = r["first_episode"].as_object() {
                out += &format!(
                    "  first episode: {} frames, tasks {}\n",
                    ep["length"], ep["tasks"]
                );
            }
            let c = &r["conventions"];
            if c.is_object() {
                out += &format!("  tasks stored as: {}\n", s(&c["tasks"]));
                if !c["video_span_end"].is_null() {
                    out += &format!("  video spans: {}\n", s(&c["video_span_end"]));
                }
                for (k, codec) in c["codecs"].as_object().into_iter().flatten() {
                    out += &format!("  video {k}: {}\n", s(codec));
                }
                let missing: Vec<String> = c["missing_optional_files"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(s)
                    .collect();
                if !missing.is_empty() {
                    out += &format!(
                        "  missing (recomputed where needed): {}\n",
                        missing.join(", ")
                    );
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixtures() -> std::path::PathBuf {
        Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../tests/fixtures")
    }

    #[test]
    fn inspect_shows_the_rlds_feature_tree_splits_and_first_episode() {
        let r = inspect(&fixtures().join("rlds/fractal_like")).unwrap();
        assert_eq!(
            r["splits"][0],
            json!({"name": "train", "episodes": 4, "shards": 2, "bytes": r["splits"][0]["bytes"]})
        );
        let keys: Vec<&str> = r["features"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["key"].as_str().unwrap())
            .collect();
        assert!(keys.contains(&"steps/action/world_vector"));
        let wv = r["features"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["key"] == "steps/action/terminate_episode")
            .unwrap();
        assert_eq!(wv["type"], "int32[3]");
        let steps = r["first_episode"]["steps"].as_u64().unwrap() as usize;
        assert_eq!(
            r["first_episode"]["values"]["steps/action/world_vector"]["shape"],
            json!([steps, 3])
        );
        let text = render(&r);
        assert!(
            text.contains("split train: 4 episodes in 2 shards"),
            "{text}"
        );
        assert!(text.contains("image uint8[64,80,3] jpeg"), "{text}");
    }

    #[test]
    fn inspect_shows_a_lerobot_dataset_from_info_json() {
        let r = inspect(&fixtures().join("lerobot_v21")).unwrap();
        assert_eq!(r["codebase_version"], "v2.1");
        assert_eq!(r["episodes"], 3);
        let text = render(&r);
        assert!(text.contains("observation.images.front"), "{text}");
        assert!(inspect(&fixtures())
            .unwrap_err()
            .to_string()
            .contains("neither a TFDS dataset directory"));
    }
}
