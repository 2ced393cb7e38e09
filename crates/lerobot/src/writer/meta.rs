//! A dataset's metadata: each episode's row of `meta/episodes` and its exact statistics as
//! episodes come, and, when the dataset is finished, the tasks, `meta/stats.json` and
//! `meta/info.json` (renamed last).

use super::*;

impl LeRobotWriter {
    /// Exact per-episode statistics of every feature, also merged into the dataset's.
    pub(super) fn episode_stats(
        &mut self,
        ep: &Episode,
        cameras: &[EncodedCamera],
        batch: &RecordBatch,
    ) -> Vec<FeatureStats> {
        let mut out = Vec::with_capacity(self.stats_keys.len());
        for (key, acc) in self.stats_keys.iter().zip(self.accumulators.iter_mut()) {
            match acc {
                Accumulator::Camera(total) => {
                    let cam = cameras.iter().find(|c| &c.key == key).expect("conformed");
                    match &cam.stats {
                        CameraStats::Counts(counts) => {
                            out.push(counts.stats());
                            total.merge(counts);
                        }
                        CameraStats::Episode(s) => {
                            out.push(s.clone());
                            self.given_camera_stats = true;
                        }
                    }
                }
                Accumulator::Numeric(total) => {
                    let (values, width) = match ep.numeric.get(key) {
                        Some(col) => (
                            (0..col.values.len())
                                .map(|i| col.values.get_f64(i))
                                .collect::<Vec<_>>(),
                            col.width(),
                        ),
                        None => (default_column_f64(batch, key), 1),
                    };
                    let (s, moments, columns) = stats::numeric_episode_stats(&values, width);
                    total.add_episode(&moments, &columns);
                    out.push(s);
                }
            }
        }
        out
    }

    pub(super) fn episodes_schema(&self) -> SchemaRef {
        let i64f = |n: &str| Field::new(n, DataType::Int64, true);
        let f64f = |n: &str| Field::new(n, DataType::Float64, true);
        let list = |dt: DataType| DataType::List(element(dt));
        let mut fields = vec![
            i64f("episode_index"),
            Field::new("tasks", list(DataType::Utf8), true),
            i64f("length"),
            i64f("data/chunk_index"),
            i64f("data/file_index"),
            i64f("dataset_from_index"),
            i64f("dataset_to_index"),
        ];
        for key in &self.video_keys {
            fields.push(i64f(&format!("videos/{key}/chunk_index")));
            fields.push(i64f(&format!("videos/{key}/file_index")));
            fields.push(f64f(&format!("videos/{key}/from_timestamp")));
            fields.push(f64f(&format!("videos/{key}/to_timestamp")));
        }
        for (key, acc) in self.stats_keys.iter().zip(&self.accumulators) {
            let camera = matches!(acc, Accumulator::Camera(_));
            for stat in FeatureStats::names() {
                let dt = if stat == "count" {
                    list(DataType::Int64)
                } else if camera {
                    list(list(list(DataType::Float64)))
                } else {
                    list(DataType::Float64)
                };
                fields.push(Field::new(format!("stats/{key}/{stat}"), dt, true));
            }
        }
        fields.push(i64f("meta/episodes/chunk_index"));
        fields.push(i64f("meta/episodes/file_index"));
        Arc::new(Schema::new(fields))
    }

    pub(super) fn flush_episode_rows(&mut self) -> Result<(), WriteError> {
        if self.pending_rows.is_empty() {
            return Ok(());
        }
        let schema = self.episodes_schema();
        if let Some(open) = &self.episodes_file {
            if mb(open.writer.bytes_written() as u64) >= self.options.data_files_size_in_mb {
                let open = self.episodes_file.take().expect("checked");
                self.next_episodes = next_file(open.chunk, open.file, self.options.chunks_size);
                Self::close_parquet(open)?;
            }
        }
        if self.episodes_file.is_none() {
            let (c, f) = self.next_episodes;
            self.episodes_file =
                Some(self.open_parquet(EPISODES_PATH_V30, c, f, schema.clone())?);
        }
        let (meta_chunk, meta_file) = {
            let o = self.episodes_file.as_ref().expect("opened above");
            (o.chunk, o.file)
        };
        let rows = std::mem::take(&mut self.pending_rows);
        let ints = |f: &dyn Fn(&EpisodeRow) -> u64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| f(r) as i64),
            ))
        };
        let mut columns: Vec<ArrayRef> = vec![ints(&|r| r.episode_index)];
        let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(element(DataType::Utf8));
        for r in &rows {
            for t in &r.tasks {
                tasks.values().append_value(t);
            }
            tasks.append(true);
        }
        columns.push(Arc::new(tasks.finish()));
        columns.push(ints(&|r| r.length));
        columns.push(ints(&|r| r.data_chunk));
        columns.push(ints(&|r| r.data_file));
        columns.push(ints(&|r| r.from_index));
        columns.push(ints(&|r| r.to_index));
        for v in 0..self.video_keys.len() {
            columns.push(ints(&|r| r.videos[v].0));
            columns.push(ints(&|r| r.videos[v].1));
            columns.push(Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| r.videos[v].2),
            )));
            columns.push(Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| r.videos[v].3),
            )));
        }
        for (s, acc) in self.accumulators.iter().enumerate() {
            let camera = matches!(acc, Accumulator::Camera(_));
            for stat in FeatureStats::names() {
                if stat == "count" {
                    let mut b =
                        ListBuilder::new(Int64Builder::new()).with_field(element(DataType::Int64));
                    for r in &rows {
                        b.values().append_value(r.stats[s].count as i64);
                        b.append(true);
                    }
                    columns.push(Arc::new(b.finish()));
                } else if camera {
                    let inner = ListBuilder::new(Float64Builder::new())
                        .with_field(element(DataType::Float64));
                    let mid = ListBuilder::new(inner)
                        .with_field(element(DataType::List(element(DataType::Float64))));
                    let mut b = ListBuilder::new(mid).with_field(element(DataType::List(element(
                        DataType::List(element(DataType::Float64)),
                    ))));
                    for r in &rows {
                        for v in r.stats[s].get(stat).unwrap_or_default() {
                            b.values().values().values().append_value(v);
                            b.values().values().append(true);
                            b.values().append(true);
                        }
                        b.append(true);
                    }
                    columns.push(Arc::new(b.finish()));
                } else {
                    let mut b = ListBuilder::new(Float64Builder::new())
                        .with_field(element(DataType::Float64));
                    for r in &rows {
                        b.values()
                            .append_slice(&r.stats[s].get(stat).unwrap_or_default());
                        b.append(true);
                    }
                    columns.push(Arc::new(b.finish()));
                }
            }
        }
        columns.push(Arc::new(Int64Array::from(vec![
            meta_chunk as i64;
            rows.len()
        ])));
        columns.push(Arc::new(Int64Array::from(vec![
            meta_file as i64;
            rows.len()
        ])));
        let batch = RecordBatch::try_new(schema, columns).map_err(|e| file_err(&self.root, e))?;
        let open = self.episodes_file.as_mut().expect("opened above");
        open.write_row_group(&batch)?;
        Ok(())
    }

    /// Closes every file and writes the metadata; `meta/info.json` last.
    pub fn finish(mut self) -> Result<Info, WriteError> {
        if self.total_episodes == 0 {
            return Err(file_err(&self.root, "no episodes were written"));
        }
        if self.given_camera_stats {
            if let Some(v) = self.camera_totals_added.iter().position(|&a| !a) {
                return Err(file_err(
                    &self.root,
                    format!(
                        "camera '{}': episodes came with their statistics but the dataset's pixel \
                         counts were never added",
                        self.video_keys[v]
                    ),
                ));
            }
        }
        if let Some(open) = self.data.take() {
            Self::close_parquet(open)?;
        }
        for v in 0..self.videos.len() {
            if let Some(open) = self.videos[v].take() {
                open.mp4.finish()?;
                commit(&open.partial, &open.target)?;
            }
        }
        self.flush_episode_rows()?;
        if let Some(open) = self.episodes_file.take() {
            Self::close_parquet(open)?;
        }
        self.write_tasks()?;
        let mut stats = Map::new();
        for (key, acc) in self.stats_keys.iter().zip(&self.accumulators) {
            let s = match acc {
                Accumulator::Camera(c) => c.stats(),
                Accumulator::Numeric(n) => n.stats(self.total_frames),
            };
            stats.insert(key.clone(), s.to_json());
        }
        let stats_text =
            serde_json::to_string_pretty(&stats).map_err(|e| file_err(&self.root, e))?;
        write_atomic(&self.root.join("meta/stats.json"), stats_text.as_bytes())?;
        let sidecar = self.accumulator_state().to_json();
        write_atomic(
            &self.root.join(stats::ACCUMULATORS_PATH),
            sidecar.to_string().as_bytes(),
        )?;
        if let Some(p) = &self.provenance {
            let text = serde_json::to_string_pretty(p).map_err(|e| file_err(&self.root, e))?;
            write_atomic(&self.root.join("meta/oxemix.json"), text.as_bytes())?;
        }
        let info = self.info();
        if let Some(derive) = self.derived_meta {
            for (path, value) in derive(&info, &stats, self.provenance.as_ref()) {
                let text =
                    serde_json::to_string_pretty(&value).map_err(|e| file_err(&self.root, e))?;
                write_atomic(&self.root.join(path), text.as_bytes())?;
            }
        }
        let text = serde_json::to_string_pretty(&info).map_err(|e| file_err(&self.root, e))?;
        write_atomic(&self.root.join("meta/info.json"), text.as_bytes())?;
        Ok(info)
    }

    /// The mergeable state behind `meta/stats.json`: per-dimension histograms of every numeric
    /// feature and the pixel counts of every camera.
    pub fn accumulator_state(&self) -> stats::DatasetAccumulators {
        let mut state = stats::DatasetAccumulators::default();
        for (key, acc) in self.stats_keys.iter().zip(&self.accumulators) {
            match acc {
                Accumulator::Camera(c) => {
                    state.cameras.insert(key.clone(), (**c).clone());
                }
                Accumulator::Numeric(n) if !is_default_feature(key) => {
                    state.numeric.insert(key.clone(), n.clone());
                }
                Accumulator::Numeric(_) => {}
            }
        }
        for (k, a) in &self.extra_accumulators {
            state.numeric.insert(k.clone(), a.clone());
        }
        state
    }

    pub(super) fn write_tasks(&self) -> Result<(), WriteError> {
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null}
            ],
            "attributes": {},
            "creator": {"library": "oxemix", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.3.3"
        });
        let schema = Arc::new(
            Schema::new(vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ])
            .with_metadata(std::collections::HashMap::from([(
                "pandas".to_string(),
                pandas.to_string(),
            )])),
        );
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
                Arc::new(StringArray::from_iter_values(&self.tasks)),
            ],
        )
        .map_err(|e| file_err(&self.root, e))?;
        let target = self.root.join("meta/tasks.parquet");
        let partial = partial_of(&target);
        let f = crate::files::create_partial(&partial)?;
        // pyarrow keeps the pandas metadata both inside ARROW:schema and as its own key; so do we,
        // for readers that look at only one of them.
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
                "pandas".to_string(),
                pandas.to_string(),
            )]))
            .build();
        let mut w = ArrowWriter::try_new(BufWriter::new(f), schema, Some(props))
            .map_err(|e| write_err(&partial, e))?;
        w.write(&batch).map_err(|e| write_err(&partial, e))?;
        w.close().map_err(|e| write_err(&partial, e))?;
        commit(&partial, &target)
    }

    pub(super) fn info(&self) -> Info {
        let mut features = Map::new();
        let mut video_index = 0;
        for f in &self.spec.features {
            let mut f = f.clone();
            if f.is_video() {
                let codec = self.video_codecs[video_index].unwrap_or(self.options.encoder.codec);
                video_index += 1;
                let enc = &self.options.encoder;
                let mut info = json!({
                    "video.height": f.shape[0], "video.width": f.shape[1],
                    "video.codec": codec.stream_name(), "video.pix_fmt": "yuv420p",
                    "video.fps": self.spec.fps, "video.channels": 3, "has_audio": false,
                });
                match self.video_encoding.get(&f.key) {
                    Some(given) => {
                        for (k, v) in given {
                            info[k.as_str()] = v.clone();
                        }
                    }
                    None => {
                        info["video.g"] = json!(enc.gop);
                        info["video.crf"] = json!(enc.crf);
                        if codec == video::Codec::Av1 {
                            info["video.preset"] = json!(enc.preset);
                            info["video.fast_decode"] = json!(0);
                        }
                        info["video.video_backend"] = json!("pyav");
                        info["video.extra_options"] = json!({});
                        info["is_depth_map"] = json!(false);
                    }
                }
                f.info = Some(info);
            }
            features.insert(f.key.clone(), f.to_json());
        }
        for (key, dtype) in DEFAULT_FEATURES {
            features.insert(
                key.into(),
                json!({"dtype": dtype, "shape": [1], "names": null}),
            );
        }
        let mut splits = Map::new();
        splits.insert("train".into(), json!(format!("0:{}", self.total_episodes)));
        Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: self.spec.robot_type.clone(),
            total_episodes: self.total_episodes,
            total_frames: self.total_frames,
            total_tasks: self.tasks.len() as u64,
            chunks_size: self.options.chunks_size,
            data_files_size_in_mb: Some(self.options.data_files_size_in_mb),
            video_files_size_in_mb: Some(self.options.video_files_size_in_mb),
            fps: self.spec.fps.as_f64(),
            splits,
            data_path: DATA_PATH_V30.into(),
            video_path: (!self.video_keys.is_empty()).then(|| VIDEO_PATH_V30.to_string()),
            features,
            extra: Map::new(),
        }
    }
}

/// The `huggingface` schema metadata lerobot's writer leaves in data parquet files (the
/// `datasets` 4.x feature description of each column).
pub fn huggingface_features(fields: &[Field]) -> Value {
    let value = |dt: &DataType| {
        let name = match dt {
            DataType::Float32 => "float32",
            DataType::Float64 => "float64",
            DataType::Int64 => "int64",
            DataType::Int32 => "int32",
            DataType::Boolean => "bool",
            _ => "string",
        };
        json!({"dtype": name, "_type": "Value"})
    };
    let mut features = Map::new();
    for f in fields {
        let v = match f.data_type() {
            DataType::FixedSizeList(e, n) => {
                json!({"feature": value(e.data_type()), "length": n, "_type": "List"})
            }
            dt => value(dt),
        };
        features.insert(f.name().clone(), v);
    }
    json!({"info": {"features": features}})
}

/// A default column (timestamp, frame_index, ...) of a batch, widened to f64.
fn default_column_f64(batch: &RecordBatch, key: &str) -> Vec<f64> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Int64Type};
    let col = batch
        .column_by_name(key)
        .expect("default columns are in every batch");
    match col.data_type() {
        DataType::Float32 => col
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        _ => col
            .as_primitive::<Int64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
    }
}
