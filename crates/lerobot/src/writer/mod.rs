//! A LeRobot v3.0 dataset writer that takes episodes one at a time.
//!
//! Layout and schema follow LeRobot 0.6's own writer: `data/chunk-XXX/file-YYY.parquet` with one
//! row group per episode and `fixed_size_list<float32>[D]` vectors, one MP4 per camera and file
//! holding many episodes back to back (frame `i` of a file at `i / fps`, so `from_timestamp` is
//! exact), `meta/episodes/...parquet` with per-episode `stats/*` columns, `meta/tasks.parquet`
//! with pandas index metadata, `meta/stats.json` and `meta/info.json`.
//!
//! Every file is written under a `.partial` name and renamed when complete; `meta/info.json` is
//! renamed last, so a directory without it is an unfinished dataset and nothing in it that looks
//! complete is wrong.
//!
//! Here: [`LeRobotWriter`], an episode's rows and its cameras' packets appended to the open
//! files; `spec`: what a dataset will hold ([`DatasetSpec`], [`WriterOptions`]); `cameras`: an
//! episode's cameras encoded, or their source packets copied; `meta`: the metadata written as
//! episodes come and when the dataset is finished (`meta/episodes`, tasks, stats, info).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::episode::{Dtype, Episode, ImageStream, Values};
use crate::format::{
    fill_template, is_default_feature, Feature, Info, TemplateValue, CODEBASE_VERSION,
    DATA_PATH_V30, DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_FEATURES,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB, EPISODES_PATH_V30, VIDEO_PATH_V30,
};
use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, Int64Array,
    RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Map, Value};
use video::{Codec, EncoderConfig, FrameRate, Mp4Concat, Mp4Reader, Mp4Writer, Piece};

use crate::stats::{self, ChannelCounts, FeatureStats, NumericAccumulator};

mod cameras;
mod meta;
mod spec;

pub use cameras::{
    copy_or_encode_cameras, encode_cameras, CameraStats, EncodedCamera, PreparedCamera, SourceVideo,
};
pub use meta::huggingface_features;
pub use spec::{video_feature, DatasetSpec, EpisodeWritten, WriterOptions};

/// A write failure, naming the file or episode and what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("{}: {reason}", .path.display())]
    File { path: PathBuf, reason: String },
    #[error("{origin}: {reason}")]
    Episode { origin: String, reason: String },
    #[error(transparent)]
    Video(#[from] video::VideoError),
    #[error(transparent)]
    Files(#[from] crate::files::FilesError),
    /// A dataset read to write another (an export) could not be.
    #[error(transparent)]
    Read(#[from] crate::ReadError),
}

impl WriteError {
    /// Whether the machine, not the data, failed: a full disk, no memory, a failing device (see
    /// [`crate::files::is_resource_errno`]). Such an error stops a build; it never quarantines.
    pub fn is_resource(&self) -> bool {
        match self {
            WriteError::Files(crate::files::FilesError::Io { source, .. }) => {
                crate::files::is_resource_error(source)
            }
            WriteError::Video(v) => v.errno().is_some_and(crate::files::is_resource_errno),
            WriteError::Read(r) => r.is_resource(),
            _ => false,
        }
    }
}

/// A failed write of `path`: an error whose cause is an I/O error of the machine's (a full disk,
/// no memory) keeps it, so [`WriteError::is_resource`] can tell; any other says its reason.
fn write_err(path: &Path, e: impl std::error::Error + 'static) -> WriteError {
    match crate::files::os_errno(&e).filter(|&n| crate::files::is_resource_errno(n)) {
        Some(errno) => WriteError::Files(crate::files::FilesError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::from_raw_os_error(errno),
        }),
        None => file_err(path, e),
    }
}

fn file_err(path: &Path, reason: impl ToString) -> WriteError {
    WriteError::File {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

struct OpenParquet {
    chunk: u64,
    file: u64,
    partial: PathBuf,
    target: PathBuf,
    writer: ArrowWriter<File>,
}

impl OpenParquet {
    /// Writes `batch` as one row group of its own.
    fn write_row_group(&mut self, batch: &RecordBatch) -> Result<(), WriteError> {
        self.writer
            .write(batch)
            .map_err(|e| write_err(&self.partial, e))?;
        self.writer.flush().map_err(|e| write_err(&self.partial, e))
    }
}

struct OpenVideo {
    chunk: u64,
    file: u64,
    partial: PathBuf,
    target: PathBuf,
    mp4: Mp4Concat,
}

/// One row of `meta/episodes`.
struct EpisodeRow {
    episode_index: u64,
    tasks: Vec<String>,
    length: u64,
    data_chunk: u64,
    data_file: u64,
    from_index: u64,
    to_index: u64,
    /// Per video key: chunk, file, from and to timestamp.
    videos: Vec<(u64, u64, f64, f64)>,
    stats: Vec<FeatureStats>,
}

enum Accumulator {
    Numeric(NumericAccumulator),
    Camera(Box<ChannelCounts>),
}

/// Files a writer derives from a finished dataset's `info.json`, `stats.json` and provenance
/// ([`LeRobotWriter::set_derived_meta`]): each one's path inside the dataset and its JSON.
pub type DerivedMeta = fn(&Info, &Map<String, Value>, Option<&Value>) -> Vec<(&'static str, Value)>;

/// Writes one LeRobot v3.0 dataset.
pub struct LeRobotWriter {
    root: PathBuf,
    spec: DatasetSpec,
    options: WriterOptions,
    schema: SchemaRef,
    /// Keys of the stats-bearing features in stats order: user features, then the defaults.
    stats_keys: Vec<String>,
    accumulators: Vec<Accumulator>,
    video_keys: Vec<String>,
    /// Codec actually used per camera (small frames fall back to H.264).
    video_codecs: Vec<Option<video::Codec>>,
    /// Per camera, the encoder settings of copied frames ([`LeRobotWriter::set_video_encoding`]).
    video_encoding: HashMap<String, Map<String, Value>>,
    tasks: Vec<String>,
    task_index: HashMap<String, u64>,
    data: Option<OpenParquet>,
    next_data: (u64, u64),
    videos: Vec<Option<OpenVideo>>,
    next_video: Vec<(u64, u64)>,
    pending_rows: Vec<EpisodeRow>,
    episodes_file: Option<OpenParquet>,
    next_episodes: (u64, u64),
    total_episodes: u64,
    total_frames: u64,
    provenance: Option<Value>,
    derived_meta: Option<DerivedMeta>,
    /// Whether some episode brought its camera statistics ready-made (their dataset totals must
    /// then be added with `add_camera_totals`), and which totals were added.
    given_camera_stats: bool,
    camera_totals_added: Vec<bool>,
    extra_accumulators: std::collections::BTreeMap<String, NumericAccumulator>,
}

const EPISODE_ROWS_PER_GROUP: usize = 1000;

fn mb(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

/// LeRobot's `update_chunk_file_indices`: files count up to `chunks_size - 1`, then a new chunk.
fn next_file(chunk: u64, file: u64, chunks_size: u64) -> (u64, u64) {
    if file + 1 >= chunks_size {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

use crate::files::partial_of;

/// Fsyncs `partial`, renames it to `target` and fsyncs the directory.
fn commit(partial: &Path, target: &Path) -> Result<(), WriteError> {
    Ok(crate::files::commit(partial, target)?)
}

/// Writes `bytes` to `target` atomically and durably (temporary file, fsync, rename, fsync of the
/// directory).
pub fn write_atomic(target: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    Ok(crate::files::write_atomic(target, bytes)?)
}

fn arrow_type(dtype: Dtype) -> DataType {
    match dtype {
        Dtype::Float32 => DataType::Float32,
        Dtype::Float64 => DataType::Float64,
        Dtype::Int64 => DataType::Int64,
        Dtype::Int32 => DataType::Int32,
        Dtype::Bool => DataType::Boolean,
    }
}

/// The element field of LeRobot's list columns (pyarrow names it `element`).
fn element(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("element", dt, true))
}

fn feature_width(f: &Feature) -> usize {
    f.shape.iter().product::<usize>().max(1)
}

/// Whether a feature is stored as a scalar column (LeRobot: shape `(1,)` is a plain value).
fn is_scalar(f: &Feature) -> bool {
    f.shape == [1] || f.shape.is_empty()
}

impl LeRobotWriter {
    /// Starts a dataset in `root`, which must not exist or be empty.
    pub fn create(
        root: &Path,
        spec: DatasetSpec,
        options: WriterOptions,
    ) -> Result<LeRobotWriter, WriteError> {
        if root.exists()
            && std::fs::read_dir(root)
                .map_err(|e| file_err(root, e))?
                .next()
                .is_some()
        {
            return Err(file_err(root, "output directory is not empty"));
        }
        let mut fields = Vec::new();
        let mut stats_keys = Vec::new();
        let mut accumulators = Vec::new();
        let mut video_keys = Vec::new();
        for f in &spec.features {
            if f.key.contains('/') {
                return Err(file_err(
                    root,
                    format!("feature '{}': LeRobot forbids '/' in names", f.key),
                ));
            }
            if crate::format::is_default_feature(&f.key) {
                return Err(file_err(
                    root,
                    format!("feature '{}' is one of LeRobot's defaults", f.key),
                ));
            }
            match f.dtype.as_str() {
                "video" => {
                    if f.shape.len() != 3 || f.shape[2] != 3 {
                        return Err(file_err(
                            root,
                            format!("camera '{}' must have shape (H, W, 3)", f.key),
                        ));
                    }
                    video_keys.push(f.key.clone());
                    stats_keys.push(f.key.clone());
                    accumulators.push(Accumulator::Camera(Box::default()));
                }
                "string" => fields.push(Field::new(&f.key, DataType::Utf8, true)),
                other => {
                    let dtype = Dtype::parse(other).ok_or_else(|| {
                        file_err(
                            root,
                            format!("feature '{}': unsupported dtype '{other}'", f.key),
                        )
                    })?;
                    if f.shape.len() > 1 {
                        return Err(file_err(
                            root,
                            format!(
                                "feature '{}': only scalars and vectors are supported",
                                f.key
                            ),
                        ));
                    }
                    let dt = if is_scalar(f) {
                        arrow_type(dtype)
                    } else {
                        DataType::FixedSizeList(element(arrow_type(dtype)), feature_width(f) as i32)
                    };
                    fields.push(Field::new(&f.key, dt, true));
                    stats_keys.push(f.key.clone());
                    accumulators.push(Accumulator::Numeric(NumericAccumulator::default()));
                }
            }
        }
        for (key, dtype) in DEFAULT_FEATURES {
            let dt = if dtype == "float32" {
                DataType::Float32
            } else {
                DataType::Int64
            };
            fields.push(Field::new(key, dt, true));
            stats_keys.push(key.to_string());
            accumulators.push(Accumulator::Numeric(NumericAccumulator::default()));
        }
        crate::files::create_dir_durably(&root.join("meta"))?;
        let n_video = video_keys.len();
        Ok(LeRobotWriter {
            root: root.to_path_buf(),
            spec,
            options,
            schema: Arc::new(Schema::new(fields.clone()).with_metadata(HashMap::from([(
                "huggingface".to_string(),
                huggingface_features(&fields).to_string(),
            )]))),
            stats_keys,
            accumulators,
            video_codecs: vec![None; n_video],
            video_encoding: HashMap::new(),
            video_keys,
            tasks: Vec::new(),
            task_index: HashMap::new(),
            data: None,
            next_data: (0, 0),
            videos: (0..n_video).map(|_| None).collect(),
            next_video: vec![(0, 0); n_video],
            pending_rows: Vec::new(),
            episodes_file: None,
            next_episodes: (0, 0),
            total_episodes: 0,
            total_frames: 0,
            provenance: None,
            derived_meta: None,
            given_camera_stats: false,
            camera_totals_added: vec![false; n_video],
            extra_accumulators: Default::default(),
        })
    }

    /// Where the data came from and how it was mapped, written as `meta/oxemix.json` (before
    /// `meta/info.json`, so a complete dataset always has it).
    pub fn set_provenance(&mut self, provenance: Value) {
        self.provenance = Some(provenance);
    }

    /// Files derived from the finished dataset's metadata, written with it (before
    /// `meta/info.json`, so a complete dataset always has them): `derive` is given the
    /// `info.json` to be written, `meta/stats.json` and the provenance, and returns each file's
    /// path inside the dataset and its JSON (another trainer's view of the same dataset).
    pub fn set_derived_meta(&mut self, derive: DerivedMeta) {
        self.derived_meta = Some(derive);
    }

    /// Declares how camera `key`'s frames were encoded where this writer's encoder did not
    /// encode them (packets copied from a source dataset, whose `info.json` entry `info` is):
    /// its encoder settings (`video.g`, `video.crf`, ...) replace this writer's in `info.json`;
    /// the codec, size, pixel format and rate are always the stream's.
    pub fn set_video_encoding(&mut self, key: &str, info: &Value) {
        const STREAM: [&str; 7] = [
            "video.height",
            "video.width",
            "video.codec",
            "video.pix_fmt",
            "video.fps",
            "video.channels",
            "has_audio",
        ];
        if let Some(map) = info.as_object() {
            let kept: Map<String, Value> = map
                .iter()
                .filter(|(k, _)| !STREAM.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            self.video_encoding.insert(key.to_string(), kept);
        }
    }

    /// Keeps another accumulator (a statistic the caller gathers itself, like the action values
    /// whose mask is 1) in `meta/oxemix_stats.json` beside the features'.
    pub fn set_extra_accumulator(&mut self, name: &str, acc: NumericAccumulator) {
        self.extra_accumulators.insert(name.to_string(), acc);
    }

    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    pub fn parquet_props() -> WriterProperties {
        WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_max_row_group_row_count(None)
            .set_max_row_group_bytes(None)
            .build()
    }

    /// The final path of a file from a LeRobot path template, with its directory created, and
    /// the `.partial` path it is written under until complete.
    fn staged_path(
        &self,
        template: &str,
        video_key: &str,
        chunk: u64,
        file: u64,
    ) -> Result<(PathBuf, PathBuf), WriteError> {
        let rel = fill_template(
            template,
            &[
                ("video_key", TemplateValue::Str(video_key)),
                ("chunk_index", TemplateValue::Int(chunk)),
                ("file_index", TemplateValue::Int(file)),
            ],
        )
        .map_err(|e| file_err(&self.root, e))?;
        let target = self.root.join(rel);
        let dir = target.parent().expect("templates have directories");
        crate::files::create_dir_durably(dir)?;
        let partial = partial_of(&target);
        Ok((target, partial))
    }

    fn open_parquet(
        &self,
        template: &str,
        chunk: u64,
        file: u64,
        schema: SchemaRef,
    ) -> Result<OpenParquet, WriteError> {
        let (target, partial) = self.staged_path(template, "", chunk, file)?;
        let f = crate::files::create_partial(&partial)?;
        let writer = ArrowWriter::try_new(f, schema, Some(Self::parquet_props()))
            .map_err(|e| write_err(&partial, e))?;
        Ok(OpenParquet {
            chunk,
            file,
            partial,
            target,
            writer,
        })
    }

    fn close_parquet(open: OpenParquet) -> Result<(), WriteError> {
        let file = open
            .writer
            .into_inner()
            .map_err(|e| write_err(&open.partial, e))?;
        file.sync_all().map_err(|e| write_err(&open.partial, e))?;
        commit(&open.partial, &open.target)
    }

    /// Checks an episode against the spec: every declared feature present with its shape, nothing
    /// undeclared (LeRobot refuses undeclared columns). [`LeRobotWriter::append_episode`] checks
    /// it too; a caller that would rather skip an episode than stop asks first.
    pub fn conform(&self, ep: &Episode, cameras: &[EncodedCamera]) -> Result<(), WriteError> {
        let fail = |reason: String| WriteError::Episode {
            origin: ep.origin.clone(),
            reason,
        };
        ep.check().map_err(|e| fail(e.reason))?;
        if ep.length == 0 {
            return Err(fail("episode has no frames".into()));
        }
        for f in &self.spec.features {
            match f.dtype.as_str() {
                "video" => {
                    let cam = cameras
                        .iter()
                        .find(|c| c.key == f.key)
                        .ok_or_else(|| fail(format!("camera '{}' is missing", f.key)))?;
                    if cam.piece.frames != ep.length as u64 {
                        return Err(fail(format!(
                            "camera '{}' has {} frames, the episode {}",
                            f.key, cam.piece.frames, ep.length
                        )));
                    }
                    if [cam.height as usize, cam.width as usize, 3] != f.shape[..] {
                        return Err(fail(format!(
                            "camera '{}' is {}x{}, the dataset declares {:?}",
                            f.key, cam.height, cam.width, f.shape
                        )));
                    }
                    let v = self.video_keys.iter().position(|k| *k == f.key);
                    if let Some(c) = v.and_then(|v| self.video_codecs[v]) {
                        if c != cam.codec {
                            return Err(fail(format!(
                                "camera '{}' is {}, the dataset's earlier episodes {}",
                                f.key,
                                cam.codec.stream_name(),
                                c.stream_name()
                            )));
                        }
                    }
                }
                "string" => {
                    ep.strings
                        .get(&f.key)
                        .ok_or_else(|| fail(format!("feature '{}' is missing", f.key)))?;
                }
                dtype => {
                    let col = ep
                        .numeric
                        .get(&f.key)
                        .ok_or_else(|| fail(format!("feature '{}' is missing", f.key)))?;
                    if col.values.dtype().name() != dtype || col.width() != feature_width(f) {
                        return Err(fail(format!(
                            "feature '{}' is {}[{}], the dataset declares {dtype}{:?}",
                            f.key,
                            col.values.dtype().name(),
                            col.width(),
                            f.shape
                        )));
                    }
                }
            }
        }
        let declared = |k: &String| self.spec.features.iter().any(|f| &f.key == k);
        let extra = ep
            .numeric
            .keys()
            .chain(ep.strings.keys())
            .chain(cameras.iter().map(|c| &c.key))
            .find(|k| !declared(k));
        if let Some(k) = extra {
            return Err(fail(format!(
                "feature '{k}' is not declared in the dataset"
            )));
        }
        Ok(())
    }

    fn record_batch(
        &self,
        ep: &Episode,
        episode_index: u64,
        task_of_frame: &[u64],
    ) -> Result<RecordBatch, WriteError> {
        let n = ep.length;
        let mut columns: Vec<ArrayRef> = Vec::new();
        for f in &self.spec.features {
            match f.dtype.as_str() {
                "video" => {}
                "string" => {
                    columns.push(Arc::new(StringArray::from_iter_values(&ep.strings[&f.key])))
                }
                _ => {
                    let col = &ep.numeric[&f.key];
                    let values: ArrayRef = match &col.values {
                        Values::F32(v) => Arc::new(Float32Array::from(v.clone())),
                        Values::F64(v) => Arc::new(Float64Array::from(v.clone())),
                        Values::I64(v) => Arc::new(Int64Array::from(v.clone())),
                        Values::I32(v) => Arc::new(Int32Array::from(v.clone())),
                        Values::Bool(v) => Arc::new(BooleanArray::from(v.clone())),
                    };
                    if is_scalar(f) {
                        columns.push(values);
                    } else {
                        let dt = values.data_type().clone();
                        let list = FixedSizeListArray::try_new(
                            element(dt),
                            feature_width(f) as i32,
                            values,
                            None,
                        )
                        .map_err(|e| file_err(&self.root, format!("feature '{}': {e}", f.key)))?;
                        columns.push(Arc::new(list));
                    }
                }
            }
        }
        let fps = self.spec.fps;
        columns.push(Arc::new(Float32Array::from_iter_values(
            (0..n).map(|i| fps.time_of(i as u64) as f32),
        )));
        columns.push(Arc::new(Int64Array::from_iter_values(0..n as i64)));
        columns.push(Arc::new(Int64Array::from(vec![episode_index as i64; n])));
        let start = self.total_frames as i64;
        columns.push(Arc::new(Int64Array::from_iter_values(
            start..start + n as i64,
        )));
        columns.push(Arc::new(Int64Array::from_iter_values(
            task_of_frame.iter().map(|&t| t as i64),
        )));
        RecordBatch::try_new(self.schema.clone(), columns).map_err(|e| file_err(&self.root, e))
    }

    /// Appends one episode; returns its index in the dataset. Its cameras are encoded into a
    /// scratch directory inside the dataset, copied in and removed.
    pub fn write_episode(&mut self, ep: &Episode) -> Result<EpisodeWritten, WriteError> {
        let scratch = self.root.join(".oxemix-scratch");
        let cameras = encode_cameras(ep, &scratch, self.spec.fps, &self.options.encoder)?;
        let written = self.append_episode(ep, &cameras);
        let _ = crate::files::remove_dir_within(&self.root, &scratch);
        written
    }

    /// [`LeRobotWriter::write_episode`] for an episode whose cameras are already encoded in
    /// `sources` (by camera key): each is copied where it can be ([`copy_or_encode_cameras`]),
    /// else encoded. Returns also whether every camera was copied.
    pub fn write_episode_from(
        &mut self,
        ep: &Episode,
        sources: &BTreeMap<String, SourceVideo>,
    ) -> Result<(EpisodeWritten, bool), WriteError> {
        let scratch = self.root.join(".oxemix-scratch");
        let written =
            copy_or_encode_cameras(ep, &scratch, self.spec.fps, &self.options.encoder, sources)
                .and_then(|prepared| {
                    let copied =
                        !prepared.is_empty() && prepared.iter().all(|p| p.reencoded.is_none());
                    let cameras: Vec<EncodedCamera> =
                        prepared.into_iter().map(|p| p.camera).collect();
                    self.append_episode(ep, &cameras).map(|w| (w, copied))
                });
        let _ = crate::files::remove_dir_within(&self.root, &scratch);
        written
    }

    /// Appends one episode whose cameras are already encoded (see [`encode_cameras`]); its
    /// `images`, if any, are ignored. Returns its index in the dataset.
    pub fn append_episode(
        &mut self,
        ep: &Episode,
        cameras: &[EncodedCamera],
    ) -> Result<EpisodeWritten, WriteError> {
        self.conform(ep, cameras)?;
        let episode_index = self.total_episodes;
        let n = ep.length as u64;
        let local_to_global: Vec<u64> = ep
            .tasks
            .iter()
            .map(|t| {
                let next = self.tasks.len() as u64;
                *self.task_index.entry(t.clone()).or_insert_with(|| {
                    self.tasks.push(t.clone());
                    next
                })
            })
            .collect();
        let task_of_frame: Vec<u64> = ep
            .frame_tasks
            .iter()
            .map(|&t| local_to_global[t as usize])
            .collect();
        let batch = self.record_batch(ep, episode_index, &task_of_frame)?;

        // Data parquet, rolling over like LeRobot: a new file when this episode would reach the limit.
        let estimate = batch.get_array_memory_size() as u64;
        if self.options.aligned_files {
            self.roll_aligned(estimate, cameras)?;
        }
        if let Some(open) = &self.data {
            if !self.options.aligned_files
                && mb(open.writer.bytes_written() as u64 + estimate)
                    >= self.options.data_files_size_in_mb
            {
                let open = self.data.take().expect("checked");
                self.next_data = next_file(open.chunk, open.file, self.options.chunks_size);
                Self::close_parquet(open)?;
            }
        }
        if self.data.is_none() {
            let (c, f) = self.next_data;
            self.data = Some(self.open_parquet(DATA_PATH_V30, c, f, self.schema.clone())?);
        }
        let open = self.data.as_mut().expect("opened above");
        open.write_row_group(&batch)?;
        let (data_chunk, data_file) = (open.chunk, open.file);

        let mut video_rows = Vec::new();
        for v in 0..self.video_keys.len() {
            let key = &self.video_keys[v];
            let cam = cameras.iter().find(|c| &c.key == key).expect("conformed");
            video_rows.push(self.write_video(v, cam)?);
        }

        let stats = self.episode_stats(ep, cameras, &batch);
        self.pending_rows.push(EpisodeRow {
            episode_index,
            tasks: ep.tasks.clone(),
            length: n,
            data_chunk,
            data_file,
            from_index: self.total_frames,
            to_index: self.total_frames + n,
            videos: video_rows,
            stats,
        });
        self.total_episodes += 1;
        self.total_frames += n;
        if self.pending_rows.len() >= EPISODE_ROWS_PER_GROUP {
            self.flush_episode_rows()?;
        }
        Ok(EpisodeWritten {
            episode_index,
            frames: n,
        })
    }

    /// [`WriterOptions::aligned_files`]: before an episode, closes the data file and every
    /// camera's video file, and starts the next index for all of them, if any one is due to
    /// roll over: the data file would reach its limit with this episode (`estimate` bytes), a
    /// video file has reached its limit, or a camera's stream changes (another encoder's
    /// parameters). They start together at (0, 0) and only ever roll together, so an
    /// episode's data and videos always share their chunk and file index.
    fn roll_aligned(&mut self, estimate: u64, cameras: &[EncodedCamera]) -> Result<(), WriteError> {
        let Some(open) = &self.data else {
            return Ok(());
        };
        let mut due =
            mb(open.writer.bytes_written() as u64 + estimate) >= self.options.data_files_size_in_mb;
        let next = next_file(open.chunk, open.file, self.options.chunks_size);
        for v in 0..self.videos.len() {
            if due {
                break;
            }
            if let Some(video) = &self.videos[v] {
                let key = &self.video_keys[v];
                let cam = cameras.iter().find(|c| &c.key == key).expect("conformed");
                due = mb(video.mp4.bytes()) >= self.options.video_files_size_in_mb
                    || (video.mp4.frames() > 0 && !video.mp4.accepts(&cam.piece)?);
            }
        }
        if !due {
            return Ok(());
        }
        Self::close_parquet(self.data.take().expect("checked"))?;
        self.next_data = next;
        for v in 0..self.videos.len() {
            if let Some(video) = self.videos[v].take() {
                video.mp4.finish()?;
                commit(&video.partial, &video.target)?;
            }
            self.next_video[v] = next;
        }
        Ok(())
    }

    /// Copies one camera's frames into the camera's current video file. A file is closed once
    /// it reaches the size limit, so it holds at most the limit plus one episode; the decision
    /// uses the bytes of the packets copied, which are the same whichever machine encoded them.
    fn write_video(
        &mut self,
        v: usize,
        cam: &EncodedCamera,
    ) -> Result<(u64, u64, f64, f64), WriteError> {
        // A piece whose stream differs from the open file's (another encoder's parameters:
        // episodes copied from a source beside re-encoded ones) starts the camera's next file.
        if let Some(open) = &self.videos[v] {
            if !self.options.aligned_files
                && open.mp4.frames() > 0
                && !open.mp4.accepts(&cam.piece)?
            {
                let open = self.videos[v].take().expect("checked");
                self.next_video[v] = next_file(open.chunk, open.file, self.options.chunks_size);
                open.mp4.finish()?;
                commit(&open.partial, &open.target)?;
            }
        }
        if self.videos[v].is_none() {
            let (chunk, file) = self.next_video[v];
            let key = self.video_keys[v].clone();
            let (target, partial) = self.staged_path(VIDEO_PATH_V30, &key, chunk, file)?;
            drop(crate::files::create_partial(&partial)?);
            let mp4 = Mp4Concat::create(&partial, self.spec.fps)?;
            self.videos[v] = Some(OpenVideo {
                chunk,
                file,
                partial,
                target,
                mp4,
            });
        }
        match self.video_codecs[v] {
            None => self.video_codecs[v] = Some(cam.codec),
            Some(c) if c != cam.codec => {
                return Err(file_err(
                    &cam.piece.path,
                    format!(
                        "camera '{}' is {}, earlier episodes are {}",
                        cam.key,
                        cam.codec.stream_name(),
                        c.stream_name()
                    ),
                ))
            }
            Some(_) => {}
        }
        let open = self.videos[v].as_mut().expect("opened above");
        let first = open.mp4.frames();
        open.mp4.append(&cam.piece)?;
        let fps = self.spec.fps;
        let row = (
            open.chunk,
            open.file,
            fps.time_of(first),
            fps.time_of(first + cam.piece.frames),
        );
        if !self.options.aligned_files
            && mb(open.mp4.bytes()) >= self.options.video_files_size_in_mb
        {
            let open = self.videos[v].take().expect("checked");
            self.next_video[v] = next_file(open.chunk, open.file, self.options.chunks_size);
            open.mp4.finish()?;
            commit(&open.partial, &open.target)?;
        }
        Ok(row)
    }

    /// Adds a camera's dataset-wide pixel counts, for episodes appended with
    /// [`CameraStats::Episode`] (whose counts the writer never saw).
    pub fn add_camera_totals(
        &mut self,
        key: &str,
        counts: &ChannelCounts,
    ) -> Result<(), WriteError> {
        let v = self
            .video_keys
            .iter()
            .position(|k| k == key)
            .ok_or_else(|| file_err(&self.root, format!("no camera '{key}' in the dataset")))?;
        let s = self
            .stats_keys
            .iter()
            .position(|k| k == key)
            .expect("cameras have stats");
        if let Accumulator::Camera(total) = &mut self.accumulators[s] {
            total.merge(counts);
        }
        self.camera_totals_added[v] = true;
        Ok(())
    }
}

/// Writes `episodes` as one dataset (a convenience over [`LeRobotWriter`]).
pub fn write_dataset<'a>(
    root: &Path,
    spec: DatasetSpec,
    options: WriterOptions,
    episodes: impl IntoIterator<Item = &'a Episode>,
) -> Result<Info, WriteError> {
    let mut w = LeRobotWriter::create(root, spec, options)?;
    for ep in episodes {
        w.write_episode(ep)?;
    }
    w.finish()
}
