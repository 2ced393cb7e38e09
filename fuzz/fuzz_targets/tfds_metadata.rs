//! TFDS metadata: features.json and dataset_info.json as JSON, and the printed feature
//! structure (the recorded schemas' format).
#![no_main]

use ingest::rlds::tfds::{parse_feature_repr, DatasetInfo, TfdsFeature};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(v) = serde_json::from_slice::<serde_json::Value>(data) {
        let _ = TfdsFeature::parse(&v, "");
        if let Ok(info) = DatasetInfo::parse(&v) {
            // Shard lengths sum without overflow, and shard paths are checked, never trusted.
            for split in &info.splits {
                let _ = split.episodes();
                for name in info.shard_files(split).iter().take(64) {
                    let _ = ingest::rlds::tfds::stays_inside(name);
                }
            }
        }
    }
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = parse_feature_repr(text);
    }
});
