//! LeRobot datasets (v2.1 and v3.0) as a source: metadata, parquet frames and MP4 cameras,
//! read episode by episode into [`Episode`]s.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int64Type};
use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::statistics::Statistics;

use crate::episode::{Column, Dtype, Episode, ImageStream, Values};
use crate::format::{fill_episode_template, fill_template, Feature, Info, TemplateValue};

/// A read failure, naming the file and what was wrong.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", .path.display())]
pub struct ReadError {
    pub path: PathBuf,
    pub reason: String,
    /// The OS error behind it, when the OS failed the read (not the file's contents).
    pub errno: Option<i32>,
}

impl ReadError {
    /// Whether the machine failed (a full disk, no memory, a failing device, too many open
    /// files: [`crate::files::is_resource_errno`]) rather than the dataset.
    pub fn is_resource(&self) -> bool {
        self.errno.is_some_and(crate::files::is_resource_errno)
    }
}

fn err(path: &Path, reason: impl Into<String>) -> ReadError {
    ReadError {
        path: path.to_path_buf(),
        reason: reason.into(),
        errno: None,
    }
}

/// A read the OS failed, keeping why.
fn io_read_err(path: &Path, e: std::io::Error) -> ReadError {
    let errno = e
        .raw_os_error()
        .or((e.kind() == std::io::ErrorKind::OutOfMemory).then_some(12));
    ReadError {
        path: path.to_path_buf(),
        reason: e.to_string(),
        errno,
    }
}

/// A parquet file that could not be read: the file's fault, unless an OS error of the machine's
/// (too many open files, a failing device) is behind it, which is kept.
fn parquet_read_err(path: &Path, what: &str, e: impl std::error::Error + 'static) -> ReadError {
    ReadError {
        path: path.to_path_buf(),
        reason: format!("{what}: {e}"),
        errno: crate::files::os_errno(&e),
    }
}

/// A video the codec could not open or decode, keeping the OS error behind it, if any.
fn video_read_err(path: &Path, e: video::VideoError, context: &str) -> ReadError {
    ReadError {
        path: path.to_path_buf(),
        reason: format!("{e}{context}"),
        errno: e.errno(),
    }
}

/// The dataset layouts this reader understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    V21,
    V30,
}

/// Where one camera's frames of one episode live.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    pub path: PathBuf,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// One row of the episodes metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    pub episode_index: u64,
    pub length: u64,
    pub tasks: Vec<String>,
    pub data_path: PathBuf,
    pub videos: BTreeMap<String, VideoSpan>,
}

/// An open LeRobot dataset.
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: Info,
    pub version: Version,
    pub features: Vec<Feature>,
    /// Task strings by task index.
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeRecord>,
    /// Where `info.json` disagrees with the data and the data was believed (a declared vector
    /// width that the stored fixed-size lists do not have), one sentence each.
    pub shape_notes: Vec<String>,
    fps: video::FrameRate,
    video_cache: std::cell::RefCell<BTreeMap<String, (PathBuf, video::Mp4Reader)>>,
}

/// Reads `meta/info.json` of a dataset.
pub fn read_info(root: &Path) -> Result<Info, ReadError> {
    let path = root.join("meta/info.json");
    let text = std::fs::read_to_string(&path).map_err(|e| io_read_err(&path, e))?;
    serde_json::from_str(&text).map_err(|e| err(&path, format!("not a LeRobot info.json: {e}")))
}

/// All parquet files under `dir/*/`, sorted, as LeRobot's `load_nested_dataset` finds them.
pub fn nested_parquet_files(dir: &Path) -> Result<Vec<PathBuf>, ReadError> {
    let mut files = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| io_read_err(dir, e))?;
    for chunk in entries {
        let chunk = chunk.map_err(|e| io_read_err(dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| io_read_err(&chunk, e))? {
            let f = f.map_err(|e| io_read_err(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                files.push(f);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Reads every record batch of a parquet file.
pub fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, ReadError> {
    store::ensure(path).map_err(|e| io_read_err(path, e))?;
    let file = File::open(path).map_err(|e| io_read_err(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.with_batch_size(64 * 1024).build())
        .map_err(|e| parquet_read_err(path, "not a readable parquet file", e))?;
    reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| parquet_read_err(path, "corrupt parquet data", e))
}

impl LeRobotDataset {
    /// Opens a v2.1 or v3.0 dataset and reads its metadata (not its frames).
    pub fn open(root: &Path) -> Result<LeRobotDataset, ReadError> {
        let info = read_info(root)?;
        let info_path = root.join("meta/info.json");
        let version = match info.codebase_version.as_str() {
            v if v.starts_with("v3.") => Version::V30,
            "v2.1" | "v2.0" => Version::V21,
            v => {
                return Err(err(
                    &info_path,
                    format!("unsupported codebase_version '{v}'"),
                ))
            }
        };
        let Some(fps) = info.frame_rate() else {
            return Err(err(
                &info_path,
                format!("fps {} is not {}", info.fps, video::NOT_A_RATE),
            ));
        };
        let features = info.feature_list().map_err(|e| err(&info_path, e))?;
        let mut ds = LeRobotDataset {
            root: root.to_path_buf(),
            info,
            version,
            features,
            tasks: Vec::new(),
            episodes: Vec::new(),
            shape_notes: Vec::new(),
            fps,
            video_cache: Default::default(),
        };
        match version {
            Version::V30 => {
                ds.tasks = ds.read_tasks_v30()?;
                ds.episodes = ds.read_episodes_v30()?;
            }
            Version::V21 => {
                ds.tasks = ds.read_tasks_v21()?;
                ds.episodes = ds.read_episodes_v21()?;
            }
        }
        ds.believe_the_data()?;
        Ok(ds)
    }

    /// Some published cards declare a vector feature wider or narrower than what their parquet
    /// files hold (RoboCOIN's R1_Lite declares an 18-wide action and names 16). The stored
    /// fixed-size list width is the truth: the feature's shape becomes it, and a note says so.
    fn believe_the_data(&mut self) -> Result<(), ReadError> {
        let Some(first) = self.episodes.first() else {
            return Ok(());
        };
        let path = first.data_path.clone();
        store::ensure(&path).map_err(|e| io_read_err(&path, e))?;
        let file = File::open(&path).map_err(|e| io_read_err(&path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| parquet_read_err(&path, "not a readable parquet file", e))?;
        let schema = builder.schema().clone();
        for f in self.features.iter_mut() {
            if f.is_visual() || f.is_string() {
                continue;
            }
            let Some(field) = schema.fields().iter().find(|x| x.name() == &f.key) else {
                continue;
            };
            if let arrow_schema::DataType::FixedSizeList(_, n) = field.data_type() {
                let declared: usize = f.shape.iter().product::<usize>().max(1);
                if *n as usize != declared {
                    self.shape_notes.push(format!(
                        "feature '{}': info.json declares shape {:?}, {} holds {n} values per frame; using {n}",
                        f.key,
                        f.shape,
                        path.display()
                    ));
                    f.shape = vec![*n as usize];
                    f.names = serde_json::Value::Null;
                }
            }
        }
        Ok(())
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// The dataset's frame rate.
    pub fn fps(&self) -> video::FrameRate {
        self.fps
    }

    fn read_tasks_v30(&self) -> Result<Vec<String>, ReadError> {
        let path = self.root.join("meta/tasks.parquet");
        let mut by_index: BTreeMap<i64, String> = BTreeMap::new();
        let index = pandas_index_columns(&path);
        for batch in read_parquet(&path)? {
            let idx = column(&batch, "task_index", &path)?;
            // A `task` column, or the task strings as the pandas index under whatever name
            // pandas gave it (lerobot's `load_tasks` reads them back through pandas either way).
            let task = batch
                .column_by_name("task")
                .or_else(|| index.iter().find_map(|name| batch.column_by_name(name)))
                .or_else(|| batch.column_by_name("__index_level_0__"))
                .ok_or_else(|| {
                    err(
                        &path,
                        "no 'task' column and no pandas index holding the tasks",
                    )
                })?;
            let idx = idx
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(|| err(&path, "task_index is not int64"))?;
            let task = crate::arrow_values::strings(task.as_ref())
                .map_err(|e| err(&path, format!("task: {e}")))?;
            for (i, t) in idx.values().iter().zip(task) {
                by_index.insert(*i, t);
            }
        }
        dense_tasks(by_index, &path)
    }

    /// How this dataset stores its tasks, in words (for `oxemix inspect`).
    pub fn tasks_storage(&self) -> String {
        if self.version != Version::V30 {
            return "meta/tasks.jsonl".into();
        }
        let path = self.root.join("meta/tasks.parquet");
        let index = pandas_index_columns(&path);
        match read_parquet(&path).ok().and_then(|b| b.into_iter().next()) {
            Some(b) if b.column_by_name("task").is_some() => {
                if index.iter().any(|c| c == "task") {
                    "tasks.parquet, the pandas index 'task' (lerobot's writer)".into()
                } else {
                    "tasks.parquet, a 'task' column".into()
                }
            }
            Some(_) => match index.first() {
                Some(name) => format!("tasks.parquet, an unnamed pandas index ('{name}')"),
                None => "tasks.parquet, '__index_level_0__'".into(),
            },
            None => "tasks.parquet (unreadable)".into(),
        }
    }

    fn read_tasks_v21(&self) -> Result<Vec<String>, ReadError> {
        let path = self.root.join("meta/tasks.jsonl");
        let mut by_index = BTreeMap::new();
        for (n, v) in read_jsonl(&path)?.into_iter().enumerate() {
            let i = v.get("task_index").and_then(|v| v.as_i64());
            let t = v.get("task").and_then(|v| v.as_str());
            match (i, t) {
                (Some(i), Some(t)) => {
                    by_index.insert(i, t.to_string());
                }
                _ => {
                    return Err(err(
                        &path,
                        format!("line {}: needs task_index and task", n + 1),
                    ))
                }
            }
        }
        dense_tasks(by_index, &path)
    }

    fn video_keys(&self) -> Vec<&str> {
        self.features
            .iter()
            .filter(|f| f.is_video())
            .map(|f| f.key.as_str())
            .collect()
    }

    fn read_episodes_v30(&self) -> Result<Vec<EpisodeRecord>, ReadError> {
        let dir = self.root.join("meta/episodes");
        let mut records = Vec::new();
        let video_path = self.info.video_path.clone().unwrap_or_default();
        let mut next_from = 0i64;
        for path in nested_parquet_files(&dir)? {
            for batch in read_parquet(&path)? {
                let int = |name: &str| -> Result<Vec<i64>, ReadError> {
                    Ok(column(&batch, name, &path)?
                        .as_primitive_opt::<Int64Type>()
                        .ok_or_else(|| err(&path, format!("'{name}' is not int64")))?
                        .values()
                        .to_vec())
                };
                let float = |name: &str| -> Result<Vec<f64>, ReadError> {
                    Ok(column(&batch, name, &path)?
                        .as_primitive_opt::<Float64Type>()
                        .ok_or_else(|| err(&path, format!("'{name}' is not float64")))?
                        .values()
                        .to_vec())
                };
                let ep = int("episode_index")?;
                let len = int("length")?;
                // lerobot takes an episode's frames from these, not from `length`.
                let bounds =
                    int("dataset_from_index").and_then(|f| Ok((f, int("dataset_to_index")?)));
                let chunk = int("data/chunk_index")?;
                let file = int("data/file_index")?;
                // Not read by lerobot's loader either (a frame's task comes from its
                // task_index): an episode without the column lists no tasks of its own.
                let tasks_col = batch.column_by_name("tasks").cloned();
                let mut videos = Vec::new();
                for key in self.video_keys() {
                    videos.push((
                        key,
                        int(&format!("videos/{key}/chunk_index"))?,
                        int(&format!("videos/{key}/file_index"))?,
                        float(&format!("videos/{key}/from_timestamp"))?,
                        float(&format!("videos/{key}/to_timestamp"))?,
                    ));
                }
                for r in 0..batch.num_rows() {
                    let tasks = match &tasks_col {
                        Some(col) => crate::arrow_values::string_list(col.as_ref(), r)
                            .map_err(|e| err(&path, format!("tasks of row {r}: {e}")))?,
                        None => Vec::new(),
                    };
                    let at = [
                        ("chunk_index", TemplateValue::Int(chunk[r] as u64)),
                        ("file_index", TemplateValue::Int(file[r] as u64)),
                    ];
                    // lerobot's loader reads every data/*/*.parquet whatever `data_path` says
                    // (only its writer fills the template): one with a field no writer fills
                    // is read at the layout lerobot writes. One that leaves the dataset is
                    // refused all the same.
                    let template = match crate::format::unknown_template_field(
                        &self.info.data_path,
                        &["chunk_index", "file_index"],
                    ) {
                        Some(_) => crate::format::DATA_PATH_V30,
                        None => self.info.data_path.as_str(),
                    };
                    let data_path = fill_template(template, &at)
                        .map_err(|e| err(&self.root.join("meta/info.json"), e))?;
                    let mut spans = BTreeMap::new();
                    for (key, vc, vf, from, to) in &videos {
                        let p = fill_template(
                            &video_path,
                            &[
                                ("video_key", TemplateValue::Str(key)),
                                ("chunk_index", TemplateValue::Int(vc[r] as u64)),
                                ("file_index", TemplateValue::Int(vf[r] as u64)),
                            ],
                        )
                        .map_err(|e| err(&self.root.join("meta/info.json"), e))?;
                        spans.insert(
                            key.to_string(),
                            VideoSpan {
                                path: self.root.join(p),
                                from_timestamp: from[r],
                                to_timestamp: to[r],
                            },
                        );
                    }
                    // As lerobot's loader reads them: the episode is its row's position, its
                    // frames the span of data rows its indices give, each episode's following
                    // on from the one before (validate says where the label or `length`
                    // disagree).
                    let length = match &bounds {
                        Ok((from, to)) => {
                            if from[r] != next_from {
                                return Err(err(
                                    &path,
                                    format!(
                                        "row {r}: dataset_from_index {} does not follow on from the previous episode's dataset_to_index {next_from}",
                                        from[r]
                                    ),
                                ));
                            }
                            next_from = to[r];
                            to[r].checked_sub(from[r])
                        }
                        Err(_) => Some(len[r]),
                    };
                    let (Ok(episode_index), Some(Ok(length))) =
                        (u64::try_from(records.len()), length.map(u64::try_from))
                    else {
                        return Err(err(
                            &path,
                            format!(
                                "row {r} (episode {}): its length must not be negative",
                                ep[r]
                            ),
                        ));
                    };
                    records.push(EpisodeRecord {
                        episode_index,
                        length,
                        tasks,
                        data_path: self.root.join(data_path),
                        videos: spans,
                    });
                }
            }
        }
        records.sort_by_key(|r| r.episode_index);
        Ok(records)
    }

    fn read_episodes_v21(&self) -> Result<Vec<EpisodeRecord>, ReadError> {
        let path = self.root.join("meta/episodes.jsonl");
        let fps = self.fps();
        let chunks = self.info.chunks_size.max(1);
        let video_path = self.info.video_path.clone().unwrap_or_default();
        let mut records = Vec::new();
        for (n, v) in read_jsonl(&path)?.into_iter().enumerate() {
            let (Some(ep), Some(len)) = (
                v.get("episode_index").and_then(|v| v.as_u64()),
                v.get("length").and_then(|v| v.as_u64()),
            ) else {
                return Err(err(
                    &path,
                    format!("line {}: needs episode_index and length", n + 1),
                ));
            };
            let tasks = v
                .get("tasks")
                .and_then(|t| t.as_array())
                .map(|t| {
                    t.iter()
                        .filter_map(|s| s.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default();
            let info_path = self.root.join("meta/info.json");
            let data_path = fill_episode_template(&self.info.data_path, ep, chunks, "")
                .map_err(|e| err(&info_path, e))?;
            let mut videos = BTreeMap::new();
            for key in self.video_keys() {
                let p = fill_episode_template(&video_path, ep, chunks, key)
                    .map_err(|e| err(&info_path, e))?;
                videos.insert(
                    key.to_string(),
                    VideoSpan {
                        path: self.root.join(p),
                        from_timestamp: 0.0,
                        to_timestamp: fps.time_of(len),
                    },
                );
            }
            records.push(EpisodeRecord {
                episode_index: ep,
                length: len,
                tasks,
                data_path: self.root.join(data_path),
                videos,
            });
        }
        records.sort_by_key(|r| r.episode_index);
        Ok(records)
    }

    /// Reads episode `i` (by position in the episodes metadata): its numeric, string and image
    /// features from parquet and its cameras decoded from MP4.
    pub fn read_episode(&self, i: usize) -> Result<Episode, ReadError> {
        self.read_episode_with(i, |_| true)
    }

    /// [`LeRobotDataset::read_episode`] decoding only the video cameras `keep` says: a source's
    /// other cameras cost nothing (an OXE-AugE dataset has one per robot rendering, and a build
    /// maps one of them).
    pub fn read_episode_with(
        &self,
        i: usize,
        keep: impl Fn(&str) -> bool,
    ) -> Result<Episode, ReadError> {
        let mut ep = self.read_episode_data(i)?;
        let rec = &self.episodes[i];
        for (key, span) in rec.videos.iter().filter(|(k, _)| keep(k)) {
            let frames = self.decode_span(key, span, ep.length)?;
            ep.images.insert(key.clone(), frames);
        }
        ep.check().map_err(|e| err(&rec.data_path, e.reason))?;
        Ok(ep)
    }

    /// One video camera of episode `i`, decoded.
    pub fn read_camera(&self, i: usize, key: &str) -> Result<ImageStream, ReadError> {
        let rec = self.episodes.get(i).ok_or_else(|| {
            err(
                &self.root,
                format!("no episode {i} (the dataset has {})", self.episodes.len()),
            )
        })?;
        let span = rec.videos.get(key).ok_or_else(|| {
            err(
                &self.root.join("meta/info.json"),
                format!("no video feature '{key}'"),
            )
        })?;
        self.decode_span(key, span, rec.length as usize)
    }

    /// Episode `i` without its video cameras (which stay in their MP4 files; `episodes[i].videos`
    /// says where): everything the parquet data holds.
    pub fn read_episode_data(&self, i: usize) -> Result<Episode, ReadError> {
        let rec = self.episodes.get(i).ok_or_else(|| {
            err(
                &self.root,
                format!("no episode {i} (the dataset has {})", self.episodes.len()),
            )
        })?;
        let path = &rec.data_path;
        let want = rec.episode_index as i64;
        store::ensure(path).map_err(|e| io_read_err(path, e))?;
        let file = File::open(path).map_err(|e| io_read_err(path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| parquet_read_err(path, "not a readable parquet file", e))?;
        // Read only the row groups whose episode_index range contains this episode.
        let meta = builder.metadata().clone();
        let ep_col = meta
            .file_metadata()
            .schema_descr()
            .columns()
            .iter()
            .position(|c| c.name() == "episode_index")
            .ok_or_else(|| err(path, "no episode_index column"))?;
        let groups: Vec<usize> = (0..meta.num_row_groups())
            .filter(|&g| match meta.row_group(g).column(ep_col).statistics() {
                Some(Statistics::Int64(s)) => match (s.min_opt(), s.max_opt()) {
                    (Some(lo), Some(hi)) => *lo <= want && want <= *hi,
                    _ => true,
                },
                _ => true,
            })
            .collect();
        let reader = builder
            .with_row_groups(groups)
            .with_batch_size(64 * 1024)
            .build()
            .map_err(|e| parquet_read_err(path, "not a readable parquet file", e))?;
        let origin = format!("{} episode {}", self.root.display(), rec.episode_index);
        let mut ep = Episode {
            origin: origin.clone(),
            ..Episode::default()
        };
        let mut task_map: BTreeMap<i64, u32> = BTreeMap::new();
        for batch in reader {
            let batch = batch.map_err(|e| parquet_read_err(path, "corrupt parquet data", e))?;
            let eps = column(&batch, "episode_index", path)?
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(|| err(path, "episode_index is not int64"))?;
            let rows: Vec<usize> = (0..batch.num_rows())
                .filter(|&r| eps.value(r) == want)
                .collect();
            if rows.is_empty() {
                continue;
            }
            ep.length += rows.len();
            let task_idx = column(&batch, "task_index", path)?
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(|| err(path, "task_index is not int64"))?;
            for &r in &rows {
                let t = task_idx.value(r);
                let local = match task_map.get(&t) {
                    Some(&l) => l,
                    None => {
                        let text = usize::try_from(t).ok().and_then(|i| self.tasks.get(i)).ok_or_else(|| {
                            err(path, format!("row {r}: task_index {t} is not in the tasks table ({} tasks)", self.tasks.len()))
                        })?;
                        ep.tasks.push(text.clone());
                        let l = task_map.len() as u32;
                        task_map.insert(t, l);
                        l
                    }
                };
                ep.frame_tasks.push(local);
            }
            for f in &self.features {
                if f.is_video() || crate::format::is_default_feature(&f.key) {
                    continue;
                }
                let arr = column(&batch, &f.key, path)?;
                let ctx = |e: String| err(path, format!("feature '{}': {e}", f.key));
                if f.is_image() {
                    let cam = crate::arrow_values::images(arr.as_ref(), &rows, Some(&self.root))
                        .map_err(ctx)?;
                    merge_images(&mut ep, &f.key, cam).map_err(ctx)?;
                } else if f.is_string() {
                    let s = crate::arrow_values::strings(arr.as_ref()).map_err(ctx)?;
                    ep.strings
                        .entry(f.key.clone())
                        .or_default()
                        .extend(rows.iter().map(|&r| s[r].clone()));
                } else {
                    let dtype = Dtype::parse(&f.dtype)
                        .ok_or_else(|| ctx(format!("unsupported dtype '{}'", f.dtype)))?;
                    let width = f.shape.iter().product::<usize>().max(1);
                    let col = ep
                        .numeric
                        .entry(f.key.clone())
                        .or_insert_with(|| Column::new(f.shape.clone(), empty_values(dtype)));
                    crate::arrow_values::extend_numeric(
                        arr.as_ref(),
                        &rows,
                        width,
                        &mut col.values,
                    )
                    .map_err(ctx)?;
                }
            }
        }
        if ep.length as u64 != rec.length {
            return Err(err(
                path,
                format!(
                    "episode {} has {} rows, the episodes metadata says {}",
                    rec.episode_index, ep.length, rec.length
                ),
            ));
        }
        Ok(ep)
    }

    fn decode_span(
        &self,
        key: &str,
        span: &VideoSpan,
        length: usize,
    ) -> Result<ImageStream, ReadError> {
        let mut cache = self.video_cache.borrow_mut();
        let reopen = cache.get(key).is_none_or(|(p, _)| *p != span.path);
        if reopen {
            store::ensure(&span.path).map_err(|e| io_read_err(&span.path, e))?;
            let reader = video::Mp4Reader::open(&span.path)
                .map_err(|e| video_read_err(&span.path, e, ""))?;
            cache.insert(key.to_string(), (span.path.clone(), reader));
        }
        let (_, reader) = cache.get_mut(key).expect("inserted above");
        // The stream must be the size info.json declares, before a frame is decoded (a header
        // claiming 16384 x 16384 would otherwise allocate gigabytes for a few frames).
        let info = reader.info();
        if let Some(f) = self.features.iter().find(|f| f.key == key) {
            let declared: Option<usize> = f.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
            let actual = (info.height as usize)
                .checked_mul(info.width as usize)
                .and_then(|p| p.checked_mul(3));
            // A camera declared without a height and width (`shape: []`, which lerobot loads)
            // is held to the largest side oxemix decodes instead.
            let undeclared = f.shape.len() < 2;
            let max = video::MAX_FRAME_SIDE;
            if undeclared && (info.width > max || info.height > max) {
                return Err(err(
                    &span.path,
                    format!(
                        "the video is {}x{}, more than the {max} a side oxemix decodes ('{key}' declares no shape)",
                        info.width, info.height
                    ),
                ));
            }
            if !undeclared && declared != actual {
                return Err(err(
                    &span.path,
                    format!(
                        "the video is {}x{}, but info.json declares '{key}' with shape {:?}",
                        info.width, info.height, f.shape
                    ),
                ));
            }
        }
        // The episode's frames are at from_timestamp + i / fps, as lerobot looks them up (each
        // within its tolerance): the span ends after the last of them, whether `to_timestamp`
        // says n / fps (lerobot's writer) or (n - 1) / fps (some converters' last frame time).
        let end = span.from_timestamp + self.fps.time_of(length as u64);
        // A span that ends before its own last frame does not hold the episode: in a video
        // file shared by episodes, decoding on would take the next episode's first frames.
        let last = span.from_timestamp + self.fps.time_of((length as u64).saturating_sub(1));
        if span.to_timestamp.is_finite() && span.to_timestamp < last - 1e-4 {
            return Err(err(
                &span.path,
                format!(
                    "the episode's span ends at {:.4} s, before its last frame ({} frames from {:.4} s at {} fps end at {last:.4} s)",
                    span.to_timestamp,
                    length,
                    span.from_timestamp,
                    self.fps.as_f64()
                ),
            ));
        }
        let frames = reader
            .decode_range_at_most(span.from_timestamp, end, length)
            .map_err(|e| {
                video_read_err(
                    &span.path,
                    e,
                    &format!(" (the episode has {length} frames)"),
                )
            })?;
        if frames.len() != length {
            return Err(err(
                &span.path,
                format!(
                    "{} frames between {:.4} s and {:.4} s (from_timestamp + {length} frames at {} fps), the episode has {length}",
                    frames.len(),
                    span.from_timestamp,
                    end,
                    self.fps.as_f64()
                ),
            ));
        }
        let info = reader.info();
        let mut cam = ImageStream::new(info.height, info.width);
        cam.pixels.reserve(cam.frame_bytes() * length);
        for f in frames {
            cam.push_frame(&f.rgb);
        }
        Ok(cam)
    }
}

/// The `pandas` key-value metadata of a parquet file (as pyarrow writes it), parsed; `None`
/// where there is none or it is not JSON.
pub fn pandas_metadata(
    meta: &parquet::file::metadata::ParquetMetaData,
) -> Option<serde_json::Value> {
    meta.file_metadata()
        .key_value_metadata()?
        .iter()
        .find(|e| e.key == "pandas")?
        .value
        .as_deref()
        .and_then(|m| serde_json::from_str(m).ok())
}

/// The columns a parquet file written by pandas names as its index (the string entries of its
/// [`pandas_metadata`]'s `index_columns`); empty where there is none or the file cannot be read.
pub fn pandas_index_columns(path: &Path) -> Vec<String> {
    let Ok(file) = File::open(path) else {
        return Vec::new();
    };
    let Ok(builder) = ParquetRecordBatchReaderBuilder::try_new(file) else {
        return Vec::new();
    };
    pandas_metadata(builder.metadata())
        .and_then(|v| {
            v["index_columns"].as_array().map(|a| {
                a.iter()
                    .filter_map(|c| c.as_str().map(str::to_string))
                    .collect()
            })
        })
        .unwrap_or_default()
}

fn merge_images(ep: &mut Episode, key: &str, cam: ImageStream) -> Result<(), String> {
    match ep.images.get_mut(key) {
        None => {
            ep.images.insert(key.to_string(), cam);
        }
        Some(existing) => {
            if (existing.height, existing.width) != (cam.height, cam.width) {
                return Err(format!(
                    "frames change size from {}x{} to {}x{}",
                    existing.height, existing.width, cam.height, cam.width
                ));
            }
            existing.pixels.extend_from_slice(&cam.pixels);
        }
    }
    Ok(())
}

fn empty_values(dtype: Dtype) -> Values {
    match dtype {
        Dtype::Float32 => Values::F32(Vec::new()),
        Dtype::Float64 => Values::F64(Vec::new()),
        Dtype::Int64 => Values::I64(Vec::new()),
        Dtype::Int32 => Values::I32(Vec::new()),
        Dtype::Bool => Values::Bool(Vec::new()),
    }
}

fn column<'a>(
    batch: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'a arrow_array::ArrayRef, ReadError> {
    batch
        .column_by_name(name)
        .ok_or_else(|| err(path, format!("missing column '{name}'")))
}

fn dense_tasks(by_index: BTreeMap<i64, String>, path: &Path) -> Result<Vec<String>, ReadError> {
    let mut tasks = Vec::with_capacity(by_index.len());
    for (n, (i, t)) in by_index.into_iter().enumerate() {
        if i != n as i64 {
            return Err(err(
                path,
                format!("task indices are not 0..n: index {i} at position {n}"),
            ));
        }
        tasks.push(t);
    }
    Ok(tasks)
}

fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_read_err(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| err(path, format!("line {}: {e}", n + 1)))
        })
        .collect()
}
