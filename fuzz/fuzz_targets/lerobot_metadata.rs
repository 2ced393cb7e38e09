//! LeRobot v2.1 metadata: `meta/info.json`, `meta/episodes.jsonl` and `meta/tasks.jsonl`, given
//! as one input split at the first two `\0\0` separators, opened as a dataset (its features,
//! frame rate, path templates, episode records and video spans). Opening must return a dataset
//! or an error, never panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use lerobot::LeRobotDataset;
use libfuzzer_sys::fuzz_target;

fn root() -> &'static PathBuf {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("oxemix-fuzz-lerobot-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("meta")).unwrap();
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let mut parts: Vec<&[u8]> = Vec::new();
    let mut rest = data;
    for _ in 0..2 {
        match rest.windows(2).position(|w| w == b"\0\0") {
            Some(i) => {
                parts.push(&rest[..i]);
                rest = &rest[i + 2..];
            }
            None => break,
        }
    }
    parts.push(rest);
    let meta = root().join("meta");
    for (name, body) in ["info.json", "episodes.jsonl", "tasks.jsonl"]
        .iter()
        .zip(parts.iter().copied().chain(std::iter::repeat(&b""[..])))
    {
        std::fs::write(meta.join(name), body).unwrap();
    }
    if let Ok(ds) = LeRobotDataset::open(root()) {
        let _ = (ds.num_episodes(), ds.fps(), ds.features.len());
        let _ = ds.read_episode(0);
    }
});
