//! The validator (`oxemix validate`): checks a LeRobot v3.0 dataset against every rule lerobot 0.6's loader
//! relies on, including the ones it never checks and breaks on silently (see
//! `docs/FORMAT.md`): a tasks.parquet without pandas index metadata, timestamps off
//! `frame_index / fps`, video frames off their expected times by more than 1e-4 s, columns and
//! features that disagree, non-contiguous episodes, `index` off the row position, missing stats.
//!
//! Each problem is a [`Problem`] naming the file. Every group of rules (info, tasks, episodes,
//! data, stats, videos) runs whatever the others found; within the data rows the first bad row
//! is reported and the row checks stop there, since everything after it would repeat it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::format::{fill_template, Feature, Info, TemplateValue, DEFAULT_FEATURES};
use crate::{nested_parquet_files, read_info};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Serialize;
use serde_json::Value;

use crate::stats::FeatureStats;

/// LeRobot's default `tolerance_s` for video frame times.
pub const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// One failed rule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// The file, relative to the dataset root.
    pub file: String,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.file, self.message)
    }
}

/// Everything found wrong with a dataset: `problems`, where lerobot fails or silently returns
/// wrong data (errors: `validate` exits 1), and `notes`, where the dataset differs from what
/// lerobot's writer produces but lerobot loads it (shown, never a failure).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    pub root: String,
    pub episodes: u64,
    pub frames: u64,
    pub problems: Vec<Problem>,
    pub notes: Vec<Problem>,
}

impl Report {
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

struct Checker<'a> {
    root: &'a Path,
    problems: Vec<Problem>,
    notes: Vec<Problem>,
}

impl Checker<'_> {
    fn rel(&self, p: &Path) -> String {
        p.strip_prefix(self.root).unwrap_or(p).display().to_string()
    }
    fn fail(&mut self, file: impl AsRef<Path>, message: impl Into<String>) {
        let file = self.rel(file.as_ref());
        self.problems.push(Problem {
            file,
            message: message.into(),
        });
    }
    /// A difference from lerobot's writer that lerobot loads.
    fn note(&mut self, file: impl AsRef<Path>, message: impl Into<String>) {
        let file = self.rel(file.as_ref());
        self.notes.push(Problem {
            file,
            message: message.into(),
        });
    }
}

/// Episode metadata as the validator needs it.
struct EpisodeMeta {
    index: i64,
    length: i64,
    from_index: i64,
    to_index: i64,
    data: (i64, i64),
    videos: BTreeMap<String, (i64, i64, f64, f64)>,
}

/// Checks the dataset at `root`.
pub fn validate(root: &Path) -> Report {
    let mut c = Checker {
        root,
        problems: Vec::new(),
        notes: Vec::new(),
    };
    let mut report = Report {
        root: root.display().to_string(),
        ..Report::default()
    };
    let info_path = root.join("meta/info.json");
    let info = match read_info(root) {
        Ok(i) => i,
        Err(e) => {
            c.fail(&info_path, e.reason);
            report.problems = c.problems;
            return report;
        }
    };
    report.episodes = info.total_episodes;
    report.frames = info.total_frames;
    // A v2.x dataset is a dataset of the previous layout, not a broken v3.0 one: one problem
    // that says so, not one per file the v3.0 rules look for.
    if info.codebase_version.starts_with("v2.") {
        c.fail(
            &info_path,
            format!(
                "codebase_version is '{}': this is a LeRobot v2 dataset, which lerobot 0.6 does not load; convert it to v3.0 with `oxemix convert {} --out OUT`",
                info.codebase_version,
                root.display()
            ),
        );
        report.problems = c.problems;
        return report;
    }
    let features = check_info(&mut c, &info, &info_path);
    check_tasks(&mut c, &info);
    let episodes = check_episodes(&mut c, &info, &features);
    check_data(&mut c, &info, &features, &episodes);
    check_stats(&mut c, &features);
    check_videos(&mut c, &info, &features, &episodes);
    check_modality(&mut c, &features, &episodes);
    report.problems = c.problems;
    report.notes = c.notes;
    report
}

fn check_info(c: &mut Checker, info: &Info, path: &Path) -> Vec<Feature> {
    if !info.codebase_version.starts_with("v3.") {
        c.fail(
            path,
            format!(
                "codebase_version is '{}'; lerobot 0.6 loads only v3.x",
                info.codebase_version
            ),
        );
    }
    if info.frame_rate().is_none() {
        c.fail(
            path,
            format!("fps {} is not {}", info.fps, video::NOT_A_RATE),
        );
    }
    if info.chunks_size == 0 {
        c.fail(path, "chunks_size must be positive");
    }
    for (name, v) in [
        ("data_files_size_in_mb", info.data_files_size_in_mb),
        ("video_files_size_in_mb", info.video_files_size_in_mb),
    ] {
        if v.is_some_and(|v| v <= 0.0) {
            c.fail(path, format!("{name} must be positive"));
        }
    }
    let features = match info.feature_list() {
        Ok(f) => f,
        Err(e) => {
            c.fail(path, e);
            return Vec::new();
        }
    };
    for (key, dtype) in DEFAULT_FEATURES {
        match features.iter().find(|f| f.key == key) {
            None => c.fail(path, format!("default feature '{key}' is not declared")),
            Some(f) if f.dtype != dtype => c.fail(
                path,
                format!("feature '{key}' is {}, lerobot uses {dtype}", f.dtype),
            ),
            _ => {}
        }
    }
    let has_video = features.iter().any(Feature::is_video);
    if has_video && info.video_path.is_none() {
        c.fail(path, "video features are declared but video_path is null");
    }
    for f in &features {
        if f.key.contains('/') {
            c.fail(
                path,
                format!(
                    "feature '{}': '/' is lerobot's flatten separator and may not appear in a name (lerobot reads its statistics back nested under the part before the '/')",
                    f.key
                ),
            );
        }
        let numeric = !(f.is_visual() || f.is_string());
        if numeric
            && crate::Dtype::parse(&f.dtype).is_none()
            && !matches!(
                f.dtype.as_str(),
                "uint8" | "int16" | "float16" | "uint16" | "int8"
            )
        {
            c.fail(
                path,
                format!(
                    "feature '{}': dtype '{}' is not one lerobot accepts",
                    f.key, f.dtype
                ),
            );
        }
        if f.is_visual() {
            let names_ok = f.names.as_array().is_some_and(|n| {
                n.len() == 3 && matches!(n[2].as_str(), Some("channel") | Some("channels"))
            });
            if !names_ok {
                c.fail(
                    path,
                    format!(
                        "camera '{}': names must be [\"height\", \"width\", \"channels\"] (lerobot reads names[2] to find the channel axis), found {}",
                        f.key, f.names
                    ),
                );
            }
            if f.shape.len() != 3 || f.shape[2] != 3 {
                c.fail(
                    path,
                    format!("camera '{}': shape {:?} is not (H, W, 3)", f.key, f.shape),
                );
            }
        } else if f.key.contains("image") && numeric {
            c.fail(
                path,
                format!("feature '{}': lerobot requires (3,1,1) stats for any key containing \"image\"; rename it", f.key),
            );
        }
        if f.key.starts_with("action") && (f.key.contains("mask") || f.key.contains("valid")) {
            c.fail(
                path,
                format!("feature '{}': keys starting with 'action' are policy outputs in lerobot; name the mask 'mask.action'", f.key),
            );
        }
    }
    features
}

fn check_tasks(c: &mut Checker, info: &Info) {
    let path = c.root.join("meta/tasks.parquet");
    if info.total_tasks == 0 && !path.exists() {
        return;
    }
    let file = match std::fs::File::open(&path) {
        Ok(f) => f,
        Err(e) => return c.fail(&path, format!("cannot open: {e}")),
    };
    let builder = match ParquetRecordBatchReaderBuilder::try_new(file) {
        Ok(b) => b,
        Err(e) => return c.fail(&path, format!("not a readable parquet file: {e}")),
    };
    // lerobot's load_tasks reads the file with pandas and names whatever index it restores
    // `task`: the text comes back wherever pandas restores a column as the index, named `task`
    // (lerobot's writer) or unnamed (`__index_level_0__`, a DataFrame written with its index
    // unnamed). Without such an index pandas gives a RangeIndex and lerobot returns row numbers.
    let index_column = crate::reader::pandas_metadata(builder.metadata())
        .and_then(|p| match p["index_columns"].as_array().map(Vec::as_slice) {
            Some([Value::String(name)]) => Some(name.clone()),
            _ => None,
        })
        .filter(|name| builder.schema().column_with_name(name).is_some());
    let task_column = index_column.unwrap_or_else(|| {
        c.fail(
            &path,
            "no pandas metadata naming a column of the file as its index (index_columns): lerobot would return the task's row number instead of its text",
        );
        "task".to_string()
    });
    let batches: Vec<RecordBatch> = match builder
        .build()
        .and_then(|r| r.collect::<Result<Vec<_>, _>>().map_err(Into::into))
    {
        Ok(b) => b,
        Err(e) => return c.fail(&path, format!("corrupt parquet data: {e}")),
    };
    let mut indices = Vec::new();
    for b in &batches {
        if b.column_by_name(&task_column).is_none() {
            c.fail(&path, format!("no '{task_column}' column"));
            return;
        }
        match b
            .column_by_name("task_index")
            .and_then(|a| a.as_primitive_opt::<Int64Type>().cloned())
        {
            Some(a) => indices.extend(a.values().iter().copied()),
            None => return c.fail(&path, "no int64 'task_index' column"),
        }
    }
    if indices.len() as u64 != info.total_tasks {
        c.fail(
            &path,
            format!(
                "{} tasks, info.json says total_tasks = {}",
                indices.len(),
                info.total_tasks
            ),
        );
    }
    if indices.iter().enumerate().any(|(i, &t)| t != i as i64) {
        c.fail(
            &path,
            "task_index is not 0, 1, 2, ... in row order (lerobot looks tasks up by position)",
        );
    }
}

fn int_col(b: &RecordBatch, name: &str) -> Option<Vec<i64>> {
    Some(
        b.column_by_name(name)?
            .as_primitive_opt::<Int64Type>()?
            .values()
            .to_vec(),
    )
}

fn float_col(b: &RecordBatch, name: &str) -> Option<Vec<f64>> {
    Some(
        b.column_by_name(name)?
            .as_primitive_opt::<Float64Type>()?
            .values()
            .to_vec(),
    )
}

fn read_all(c: &mut Checker, path: &Path) -> Option<(Vec<RecordBatch>, usize)> {
    let file = std::fs::File::open(path)
        .map_err(|e| c.fail(path, format!("cannot open: {e}")))
        .ok()?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| c.fail(path, format!("not a readable parquet file: {e}")))
        .ok()?;
    let groups = builder.metadata().num_row_groups();
    let batches = builder
        .build()
        .map_err(|e| e.to_string())
        .and_then(|r| r.collect::<Result<Vec<_>, _>>().map_err(|e| e.to_string()))
        .map_err(|e| c.fail(path, format!("corrupt parquet data: {e}")))
        .ok()?;
    Some((batches, groups))
}

fn check_episodes(c: &mut Checker, info: &Info, features: &[Feature]) -> Vec<EpisodeMeta> {
    let dir = c.root.join("meta/episodes");
    let files = match nested_parquet_files(&dir) {
        Ok(f) if !f.is_empty() => f,
        Ok(_) => {
            c.fail(&dir, "no episodes parquet files");
            return Vec::new();
        }
        Err(e) => {
            c.fail(&dir, e.reason);
            return Vec::new();
        }
    };
    let videos: Vec<&Feature> = features.iter().filter(|f| f.is_video()).collect();
    let stat_features: Vec<&Feature> = features.iter().filter(|f| !f.is_string()).collect();
    let mut out = Vec::new();
    for path in files {
        let Some((batches, _)) = read_all(c, &path) else {
            continue;
        };
        let mut missing_reported = false;
        for b in &batches {
            let mut required = vec![
                "episode_index".to_string(),
                "tasks".into(),
                "length".into(),
                "data/chunk_index".into(),
                "data/file_index".into(),
                "dataset_from_index".into(),
                "dataset_to_index".into(),
                "meta/episodes/chunk_index".into(),
                "meta/episodes/file_index".into(),
            ];
            for v in &videos {
                for s in [
                    "chunk_index",
                    "file_index",
                    "from_timestamp",
                    "to_timestamp",
                ] {
                    required.push(format!("videos/{}/{s}", v.key));
                }
            }
            let missing: Vec<&String> = required
                .iter()
                .filter(|n| b.column_by_name(n).is_none())
                .collect();
            if !missing.is_empty() {
                if !missing_reported {
                    c.fail(&path, format!("missing columns {missing:?}"));
                    missing_reported = true;
                }
                continue;
            }
            let mut missing_stats = Vec::new();
            for f in &stat_features {
                for s in FeatureStats::names() {
                    let name = format!("stats/{}/{s}", f.key);
                    if b.column_by_name(&name).is_none() {
                        missing_stats.push(name);
                    }
                }
            }
            if !missing_stats.is_empty() && !missing_reported {
                c.note(
                    &path,
                    format!("missing per-episode statistics {missing_stats:?}: lerobot's loader does not read them (meta/stats.json holds the dataset's), its dataset tools (lerobot-edit-dataset, aggregate) do"),
                );
                missing_reported = true;
            }
            let get = |n: &str| int_col(b, n);
            let (Some(ep), Some(len), Some(from), Some(to), Some(dc), Some(df)) = (
                get("episode_index"),
                get("length"),
                get("dataset_from_index"),
                get("dataset_to_index"),
                get("data/chunk_index"),
                get("data/file_index"),
            ) else {
                c.fail(
                    &path,
                    "episode_index, length, dataset_*_index and data/* must be int64",
                );
                continue;
            };
            let mut vids = Vec::new();
            for v in &videos {
                let k = &v.key;
                match (
                    get(&format!("videos/{k}/chunk_index")),
                    get(&format!("videos/{k}/file_index")),
                    float_col(b, &format!("videos/{k}/from_timestamp")),
                    float_col(b, &format!("videos/{k}/to_timestamp")),
                ) {
                    (Some(a), Some(b2), Some(f), Some(t)) => vids.push((k.clone(), a, b2, f, t)),
                    _ => c.fail(&path, format!("videos/{k}/* columns have the wrong types (int64, int64, float64, float64)")),
                }
            }
            for r in 0..b.num_rows() {
                for (k, _, _, f, t) in &vids {
                    if !f[r].is_finite() {
                        c.fail(
                            &path,
                            format!(
                                "episode {}: videos/{k}/from_timestamp {} must be finite (lerobot looks the frames up at from_timestamp + their timestamps, and finds none at a NaN time)",
                                ep[r], f[r]
                            ),
                        );
                    } else if !t[r].is_finite() {
                        c.note(
                            &path,
                            format!(
                                "episode {}: videos/{k}/to_timestamp is {} (lerobot does not read it)",
                                ep[r], t[r]
                            ),
                        );
                    }
                }
                out.push(EpisodeMeta {
                    index: ep[r],
                    length: len[r],
                    from_index: from[r],
                    to_index: to[r],
                    data: (dc[r], df[r]),
                    videos: vids
                        .iter()
                        .map(|(k, a, b2, f, t)| (k.clone(), (a[r], b2[r], f[r], t[r])))
                        .collect(),
                });
            }
        }
    }
    let path = dir;
    // lerobot's loader takes episode k's metadata from row k (and its frames from the data rows
    // whose episode_index is k), but its episode filters select by the row's label: a label off
    // its position makes the two disagree.
    if let Some((i, e)) = out.iter().enumerate().find(|(i, e)| e.index != *i as i64) {
        c.fail(
            &path,
            format!("row {i} is labelled episode {}: lerobot's loader takes episode {i} from row {i}, its episode filters (LeRobotDataset(episode_filter=...)) select by the label", e.index),
        );
    }
    for (i, e) in out.iter_mut().enumerate() {
        e.index = i as i64;
    }
    if out.len() as u64 != info.total_episodes {
        c.fail(
            &path,
            format!(
                "{} episodes, info.json says total_episodes = {}",
                out.len(),
                info.total_episodes
            ),
        );
    }
    let mut expected_from = 0;
    let mut noted_length = false;
    for e in &mut out {
        // Indices are claims of the file: compared without arithmetic that could overflow.
        let span = e.to_index.checked_sub(e.from_index).filter(|n| *n >= 0);
        let Some(span) = span.filter(|_| e.from_index == expected_from) else {
            c.fail(
                &path,
                format!(
                    "episode {}: dataset_from_index {} / dataset_to_index {} do not follow on from the previous episode (expected {} to {})",
                    e.index,
                    e.from_index,
                    e.to_index,
                    expected_from,
                    expected_from.saturating_add(e.length)
                ),
            );
            break;
        };
        // lerobot's loader bounds an episode by its indices, but its episode filters read
        // `length` (lerobot's own example filters on it).
        if span != e.length && !noted_length {
            c.fail(
                &path,
                format!(
                    "episode {}: length {}, dataset_to_index - dataset_from_index = {span}: lerobot's loader reads the indices, its episode filters the length",
                    e.index, e.length
                ),
            );
            noted_length = true;
        }
        e.length = span;
        expected_from = e.to_index;
    }
    let frames: i64 = out.iter().map(|e| e.length).fold(0, i64::saturating_add);
    if frames as u64 != info.total_frames && !out.is_empty() {
        c.fail(
            &path,
            format!(
                "episode lengths sum to {frames}, info.json says total_frames = {}",
                info.total_frames
            ),
        );
    }
    out
}

fn expected_type(f: &Feature) -> Option<DataType> {
    let elem = match f.dtype.as_str() {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "int32" => DataType::Int32,
        "bool" => DataType::Boolean,
        "string" => return Some(DataType::Utf8),
        _ => return None,
    };
    Some(elem)
}

fn check_data(c: &mut Checker, info: &Info, features: &[Feature], episodes: &[EpisodeMeta]) {
    let dir = c.root.join("data");
    let files = match nested_parquet_files(&dir) {
        Ok(f) => f,
        Err(e) => return c.fail(&dir, e.reason),
    };
    let fps = info.fps;
    let columns: Vec<&Feature> = features.iter().filter(|f| !f.is_video()).collect();
    let mut row: i64 = 0;
    let mut by_episode: BTreeMap<i64, (i64, String, i64)> = BTreeMap::new(); // first row, file, count
    for path in &files {
        let Some((batches, groups)) = read_all(c, path) else {
            continue;
        };
        let Some(first) = batches.first() else {
            continue;
        };
        let schema = first.schema();
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        for n in &names {
            if !columns.iter().any(|f| f.key == *n) {
                c.fail(path, format!("column '{n}' is not declared in info.json (lerobot refuses to load undeclared columns)"));
            }
        }
        for f in &columns {
            let Some(field) = schema.field_with_name(&f.key).ok() else {
                c.fail(
                    path,
                    format!(
                        "declared feature '{}' has no column (lerobot would return None for it)",
                        f.key
                    ),
                );
                continue;
            };
            let width = f.shape.iter().product::<usize>().max(1);
            let scalar = f.shape == [1];
            let ok = match (field.data_type(), expected_type(f)) {
                (_, None) => true,
                (DataType::LargeUtf8 | DataType::Utf8View, Some(DataType::Utf8)) => scalar,
                (DataType::FixedSizeList(e, n), Some(t)) => {
                    !scalar && *e.data_type() == t && *n as usize == width
                }
                (DataType::List(e) | DataType::LargeList(e), Some(t)) => {
                    !scalar && *e.data_type() == t
                }
                (dt, Some(t)) => scalar && *dt == t,
            };
            if !ok {
                c.fail(
                    path,
                    format!(
                        "column '{}' is {}, info.json declares {}{:?}",
                        f.key,
                        field.data_type(),
                        f.dtype,
                        f.shape
                    ),
                );
            }
        }
        let rel = c.rel(path);
        let mut episodes_in_file = 0usize;
        let mut last_ep = None;
        for b in &batches {
            let (Some(index), Some(ep), Some(fi), Some(ti)) = (
                int_col(b, "index"),
                int_col(b, "episode_index"),
                int_col(b, "frame_index"),
                int_col(b, "task_index"),
            ) else {
                c.fail(
                    path,
                    "index, episode_index, frame_index and task_index must be int64 columns",
                );
                break;
            };
            let ts: Option<Vec<f64>> =
                b.column_by_name("timestamp")
                    .and_then(|a| match a.data_type() {
                        DataType::Float32 => Some(
                            a.as_primitive::<Float32Type>()
                                .values()
                                .iter()
                                .map(|&v| v as f64)
                                .collect(),
                        ),
                        DataType::Float64 => {
                            Some(a.as_primitive::<Float64Type>().values().to_vec())
                        }
                        _ => None,
                    });
            let Some(ts) = ts else {
                c.fail(path, "timestamp must be a float32 column");
                break;
            };
            for r in 0..b.num_rows() {
                if index[r] != row {
                    c.fail(path, format!("row {row}: index is {}, must equal the row position (lerobot indexes by it)", index[r]));
                    return;
                }
                let expected = (fi[r] as f64 / fps) as f32 as f64;
                // A NaN timestamp fails too (it compares false with any tolerance).
                if ts[r].is_nan() || (ts[r] - expected).abs() > 1e-6 {
                    c.fail(
                        path,
                        format!(
                            "row {row} (episode {} frame {}): timestamp {} is not frame_index / fps = {expected}",
                            ep[r], fi[r], ts[r]
                        ),
                    );
                    return;
                }
                if ti[r] < 0 || ti[r] as u64 >= info.total_tasks {
                    c.fail(
                        path,
                        format!(
                            "row {row}: task_index {} is out of range (total_tasks = {})",
                            ti[r], info.total_tasks
                        ),
                    );
                    return;
                }
                if last_ep != Some(ep[r]) {
                    episodes_in_file += 1;
                    last_ep = Some(ep[r]);
                    if by_episode.contains_key(&ep[r]) {
                        c.fail(
                            path,
                            format!(
                                "row {row}: episode {} appears twice, its rows are not contiguous",
                                ep[r]
                            ),
                        );
                        return;
                    }
                    by_episode.insert(ep[r], (row, rel.clone(), 0));
                    if fi[r] != 0 {
                        c.fail(
                            path,
                            format!(
                                "row {row}: episode {} starts at frame_index {}",
                                ep[r], fi[r]
                            ),
                        );
                        return;
                    }
                }
                let entry = by_episode.get_mut(&ep[r]).expect("inserted");
                if fi[r] != entry.2 {
                    c.fail(
                        path,
                        format!(
                            "row {row}: episode {} frame_index {} follows {}",
                            ep[r],
                            fi[r],
                            entry.2 - 1
                        ),
                    );
                    return;
                }
                entry.2 += 1;
                row += 1;
            }
            // Null cells in declared columns come back as None in lerobot.
            for f in &columns {
                if let Some(a) = b.column_by_name(&f.key) {
                    if a.null_count() > 0 {
                        c.fail(
                            path,
                            format!("column '{}' holds {} null values", f.key, a.null_count()),
                        );
                    }
                }
            }
        }
        if groups != episodes_in_file {
            // lerobot reads data files whole (after `lerobot-edit-dataset ... delete_episodes`
            // rewrites one with a single row group, it still loads).
            c.note(path, format!("{groups} row groups for {episodes_in_file} episodes; lerobot's writer makes one row group per episode, and lerobot loads either"));
        }
    }
    if row as u64 != info.total_frames {
        c.fail(
            &dir,
            format!(
                "{row} rows, info.json says total_frames = {}",
                info.total_frames
            ),
        );
    }
    // Said once, with its cause. lerobot's loader reads every data/*/*.parquet, but a download
    // of some episodes from the Hub and its writer fill the template: one with a field no writer
    // fills is an error, and the files are still checked where lerobot writes them.
    let mut template = info.data_path.as_str();
    if let Some(field) =
        crate::format::unknown_template_field(template, &["chunk_index", "file_index"])
    {
        c.fail(
            c.root.join("meta/info.json"),
            format!("data_path '{template}' uses unknown field '{field}': lerobot's loader reads every data/*/*.parquet, but its download of some episodes from the Hub and its writer fill the template"),
        );
        template = crate::format::DATA_PATH_V30;
    }
    for e in episodes {
        let at = [
            ("chunk_index", TemplateValue::Int(e.data.0 as u64)),
            ("file_index", TemplateValue::Int(e.data.1 as u64)),
        ];
        let expected_file = match fill_template(template, &at) {
            Ok(f) => f,
            Err(reason) => {
                c.fail(
                    c.root.join("meta/info.json"),
                    format!("data_path '{template}': {reason}"),
                );
                break;
            }
        };
        match by_episode.get(&e.index) {
            None => c.fail(&dir, format!("episode {} has no rows", e.index)),
            Some((first, file, count)) => {
                if *file != expected_file || *first != e.from_index || *count != e.length {
                    c.fail(
                        file,
                        format!(
                            "episode {}: rows {first}..{} in {file}, the episodes metadata says {}..{} in {expected_file}",
                            e.index,
                            first + count,
                            e.from_index,
                            e.to_index
                        ),
                    );
                }
            }
        }
    }
}

fn check_stats(c: &mut Checker, features: &[Feature]) {
    let path = c.root.join("meta/stats.json");
    let stats: Value = match std::fs::read_to_string(&path)
        .map_err(|e| e.to_string())
        .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
    {
        Ok(v) => v,
        Err(e) => {
            return c.fail(
                &path,
                format!("unreadable ({e}); lerobot's training setup needs it"),
            )
        }
    };
    for f in features.iter().filter(|f| !f.is_string()) {
        let Some(s) = stats.get(&f.key) else {
            c.fail(&path, format!("no statistics for '{}'", f.key));
            continue;
        };
        let width = if f.is_visual() {
            3
        } else {
            f.shape.iter().product::<usize>().max(1)
        };
        for name in FeatureStats::names() {
            let Some(v) = s.get(name).and_then(Value::as_array) else {
                c.fail(&path, format!("'{}' has no '{name}'", f.key));
                continue;
            };
            let expected_len = if name == "count" { 1 } else { width };
            let shaped = v.len() == expected_len
                && (name == "count"
                    || !f.is_visual()
                    || v.iter().all(|x| {
                        x.as_array().is_some_and(|y| {
                            y.len() == 1 && y[0].as_array().is_some_and(|z| z.len() == 1)
                        })
                    }));
            if !shaped {
                c.fail(
                    &path,
                    format!(
                        "'{}' {name} has the wrong shape (expected {})",
                        f.key,
                        if f.is_visual() && name != "count" {
                            "(3, 1, 1)".to_string()
                        } else {
                            format!("({expected_len},)")
                        }
                    ),
                );
            }
        }
    }
}

fn check_videos(c: &mut Checker, info: &Info, features: &[Feature], episodes: &[EpisodeMeta]) {
    let Some(template) = &info.video_path else {
        return;
    };
    let fps = info.fps;
    for f in features.iter().filter(|f| f.is_video()) {
        let mut files: BTreeMap<(i64, i64), Vec<&EpisodeMeta>> = BTreeMap::new();
        for e in episodes {
            if let Some(v) = e.videos.get(&f.key) {
                files.entry((v.0, v.1)).or_default().push(e);
            }
        }
        for ((chunk, file), eps) in files {
            let rel = match fill_template(
                template,
                &[
                    ("video_key", TemplateValue::Str(&f.key)),
                    ("chunk_index", TemplateValue::Int(chunk as u64)),
                    ("file_index", TemplateValue::Int(file as u64)),
                ],
            ) {
                Ok(rel) => rel,
                Err(reason) => {
                    c.fail(
                        c.root.join("meta/info.json"),
                        format!("video_path '{template}': {reason}"),
                    );
                    break;
                }
            };
            let path: PathBuf = c.root.join(&rel);
            let mut reader = match video::Mp4Reader::open(&path) {
                Ok(r) => r,
                Err(e) => {
                    c.fail(&path, format!("camera '{}': {e}", f.key));
                    continue;
                }
            };
            let si = reader.info().clone();
            if f.shape.len() == 3
                && (si.height as usize, si.width as usize) != (f.shape[0], f.shape[1])
            {
                c.fail(
                    &path,
                    format!(
                        "frames are {}x{}, info.json declares {:?}",
                        si.height, si.width, f.shape
                    ),
                );
            }
            let times = match reader.frame_times() {
                Ok(t) => t,
                Err(e) => {
                    c.fail(&path, e.to_string());
                    continue;
                }
            };
            for e in eps {
                let (_, _, from, to) = e.videos[&f.key];
                // lerobot takes the frames at from_timestamp + i / fps and never reads
                // to_timestamp: a span that is not n / fps long (converters write (n - 1) / fps)
                // loads, so it is a note; the frames themselves are checked below.
                if ((to - from) - e.length as f64 / fps).abs() > VIDEO_TOLERANCE_S {
                    c.note(
                        &path,
                        format!("episode {}: to_timestamp - from_timestamp = {:.6} s, its {} frames last {:.6} s (lerobot's writer writes that; lerobot does not read it)", e.index, to - from, e.length, e.length as f64 / fps),
                    );
                }
                for j in 0..e.length {
                    let t = from + j as f64 / fps;
                    let k = times.partition_point(|&x| x < t - VIDEO_TOLERANCE_S);
                    if k >= times.len() || (times[k] - t).abs() > VIDEO_TOLERANCE_S {
                        let nearest = times
                            .get(k)
                            .or(times.last())
                            .map(|x| format!("{x:.6} s"))
                            .unwrap_or_else(|| "none".into());
                        c.fail(
                            &path,
                            format!(
                                "episode {} frame {j}: no video frame within {VIDEO_TOLERANCE_S} s of {t:.6} s (nearest {nearest}); lerobot raises FrameTimestampError",
                                e.index
                            ),
                        );
                        break;
                    }
                }
            }
        }
    }
}

/// `meta/modality.json`, where a dataset has one (GR00T-style loaders read it: VLAFlow's
/// `LeRobotSingleDataset`, Isaac-GR00T's): every state and action entry a slice `start < end`
/// within its `original_key` column, every video entry a camera, every annotation a column; and,
/// since those loaders open an episode's video by its data file's chunk and file index, every
/// episode's videos in the files its data indices name.
fn check_modality(c: &mut Checker, features: &[Feature], episodes: &[EpisodeMeta]) {
    let path = c.root.join("meta/modality.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return;
    };
    let m: Value = match serde_json::from_str(&text) {
        Ok(v) => v,
        Err(e) => return c.fail(&path, format!("not JSON: {e}")),
    };
    let feature = |k: &str| features.iter().find(|f| f.key == k);
    for section in ["state", "action", "video"] {
        if !m[section].is_object() {
            c.fail(
                &path,
                format!("'{section}' is missing or not an object (GR00T's schema requires it)"),
            );
        }
    }
    for section in ["state", "action"] {
        let default_key = if section == "state" {
            "observation.state"
        } else {
            "action"
        };
        for (subkey, e) in m[section].as_object().into_iter().flatten() {
            let key = e["original_key"].as_str().unwrap_or(default_key);
            let (start, end) = (e["start"].as_u64(), e["end"].as_u64());
            let width = feature(key)
                .filter(|f| !f.is_video() && !f.is_image() && f.dtype != "string")
                .map(|f| f.shape.iter().product::<usize>() as u64);
            match (start, end, width) {
                (Some(a), Some(b), Some(w)) if a < b && b <= w => {}
                (Some(a), Some(b), Some(w)) => c.fail(
                    &path,
                    format!("{section}.{subkey}: [{a}:{b}] is not a slice of '{key}' ({w} values)"),
                ),
                (_, _, None) => c.fail(
                    &path,
                    format!("{section}.{subkey}: original_key '{key}' is not a numeric feature of info.json"),
                ),
                _ => c.fail(&path, format!("{section}.{subkey}: start and end must be whole numbers")),
            }
        }
    }
    for (subkey, e) in m["video"].as_object().into_iter().flatten() {
        let key = e["original_key"].as_str().unwrap_or(subkey);
        if !feature(key).is_some_and(|f| f.is_video() || f.is_image()) {
            c.fail(
                &path,
                format!("video.{subkey}: original_key '{key}' is not a camera of info.json"),
            );
        }
    }
    for (subkey, e) in m["annotation"].as_object().into_iter().flatten() {
        let fallback = format!("annotation.{subkey}");
        let key = e["original_key"].as_str().unwrap_or(&fallback);
        if feature(key).is_none() && !crate::format::is_default_feature(key) {
            c.fail(
                &path,
                format!("annotation.{subkey}: original_key '{key}' is not a column"),
            );
        }
    }
    if let Some(ep) = episodes.iter().find(|ep| {
        ep.videos
            .values()
            .any(|&(chunk, file, _, _)| (chunk, file) != ep.data)
    }) {
        c.fail(
            &path,
            format!(
                "episode {}: its videos are not in the files its data indices (chunk {}, file {}) name, and GR00T-style loaders open them by those; write the dataset with the data and video files rolling over together (oxemix build does)",
                ep.index, ep.data.0, ep.data.1
            ),
        );
    }
}
