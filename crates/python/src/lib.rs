//! `oxemix._native`: the corpus loader (`crates/loader`) for Python. The package's Python half
//! (`python/oxemix/`) re-exports `Corpus` and adds the PyTorch datasets.
//!
//! A sample is a dict keyed as LeRobot keys its items, with numpy arrays that own the loader's
//! buffers (no copy): each camera's frame (height, width, 3) uint8, `action` and `mask.action`
//! (16, 14) float32, `action_is_pad` (16,) bool, `latent` and `latent_future` (tokens, width)
//! float32 (zeros where the corpus has none, `latent_is_pad` / `latent_future_is_pad` set).
//! Work that waits (opening, decoding, the stream's next sample) runs without the GIL.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use corpus::norm::NormMode;
use corpus::space::{ACTION_DIM, CHUNK, INT_KEY, MASK_KEY, TEXT_KEY};
use loader::{ChunkTiming, Order, Plan};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyIndexError, PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

create_exception!(
    _native,
    CorpusError,
    PyException,
    "A corpus that cannot be read: the message names the file, the place and the reason."
);

fn corpus_err(e: String) -> PyErr {
    CorpusError::new_err(e)
}

/// A built corpus, read as samples.
#[pyclass(frozen, module = "oxemix")]
struct Corpus {
    inner: Arc<loader::Corpus>,
}

fn parse_norm(s: Option<&str>) -> PyResult<Option<NormMode>> {
    match s {
        None | Some("none") => Ok(None),
        Some(s) => NormMode::parse(s)
            .map(Some)
            .map_err(|e| PyValueError::new_err(format!("{e} (or none)"))),
    }
}

fn parse_timing(s: &str) -> PyResult<ChunkTiming> {
    match s {
        "stored" => Ok(ChunkTiming::Stored),
        "vlaflow" => Ok(ChunkTiming::Vlaflow),
        _ => Err(PyValueError::new_err(format!(
            "unknown chunk timing '{s}': use stored or vlaflow"
        ))),
    }
}

/// The video features every dataset of a corpus has, in sorted order.
fn common_cameras(path: &std::path::Path) -> Result<Vec<String>, String> {
    let (_, _, listed) = corpus::norm::datasets_with_episodes(path)?;
    let mut common: Option<std::collections::BTreeSet<String>> = None;
    for (_, root, _) in &listed {
        let info = lerobot_info(root)?;
        let here: std::collections::BTreeSet<String> = info.into_iter().collect();
        common = Some(match common {
            None => here,
            Some(c) => c.intersection(&here).cloned().collect(),
        });
    }
    Ok(common.unwrap_or_default().into_iter().collect())
}

/// A dataset's video features, from its `meta/info.json`.
fn lerobot_info(root: &std::path::Path) -> Result<Vec<String>, String> {
    let info = lerobot::read_info(root).map_err(|e| e.to_string())?;
    Ok(info
        .features
        .iter()
        .filter(|(_, f)| f.get("dtype").and_then(|d| d.as_str()) == Some("video"))
        .map(|(k, _)| k.clone())
        .collect())
}

fn array<'py, T: numpy::Element>(
    py: Python<'py>,
    values: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, values)
        .reshape(shape.to_vec())?
        .into_any())
}

fn sample_dict<'py>(
    py: Python<'py>,
    corpus: &loader::Corpus,
    s: loader::Sample,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("dataset", &corpus.datasets[s.dataset].name)?;
    d.set_item("dataset_index", s.dataset)?;
    d.set_item("episode_index", s.episode_index)?;
    d.set_item("frame_index", s.frame)?;
    d.set_item("index", s.index)?;
    d.set_item("timestamp", s.timestamp)?;
    d.set_item("task", s.task)?;
    for (camera, image) in corpus.options.cameras.iter().zip(s.images) {
        let (h, w) = (image.height as usize, image.width as usize);
        d.set_item(camera, array(py, image.rgb, &[h, w, 3])?)?;
    }
    d.set_item("action", array(py, s.actions, &[CHUNK, ACTION_DIM])?)?;
    d.set_item(MASK_KEY, array(py, s.mask, &[CHUNK, ACTION_DIM])?)?;
    d.set_item("action_is_pad", array(py, s.is_pad, &[CHUNK])?)?;
    d.set_item(TEXT_KEY, s.text)?;
    d.set_item(INT_KEY, s.int)?;
    if let Some((tokens, width)) = corpus.latent_shape {
        // A latent the corpus lacks (the future's past the episode's end) is zeros, its
        // `_is_pad` set, as LeRobot marks what it pads: every sample has the same keys and
        // shapes, so batches collate.
        for (key, z) in [("latent", s.latent), ("latent_future", s.latent_future)] {
            d.set_item(format!("{key}_is_pad"), z.is_none())?;
            let z = z.unwrap_or_else(|| vec![0.0; tokens * width]);
            d.set_item(key, array(py, z, &[tokens, width])?)?;
        }
    }
    Ok(d)
}

/// Samples stacked along a first axis of their own, as a DataLoader's default collate stacks
/// them (strings as lists): one copy into each stacked array, made here rather than in Python.
fn batch_dict<'py>(
    py: Python<'py>,
    corpus: &loader::Corpus,
    samples: Vec<loader::Sample>,
) -> PyResult<Bound<'py, PyDict>> {
    let b = samples.len();
    let d = PyDict::new(py);
    let names: Vec<&str> = samples
        .iter()
        .map(|s| corpus.datasets[s.dataset].name.as_str())
        .collect();
    d.set_item("dataset", names)?;
    let ints = |f: &dyn Fn(&loader::Sample) -> i64| samples.iter().map(f).collect::<Vec<i64>>();
    d.set_item(
        "dataset_index",
        array(py, ints(&|s| s.dataset as i64), &[b])?,
    )?;
    d.set_item(
        "episode_index",
        array(py, ints(&|s| s.episode_index as i64), &[b])?,
    )?;
    d.set_item("frame_index", array(py, ints(&|s| s.frame as i64), &[b])?)?;
    d.set_item("index", array(py, ints(&|s| s.index as i64), &[b])?)?;
    let times: Vec<f64> = samples.iter().map(|s| s.timestamp).collect();
    d.set_item("timestamp", array(py, times, &[b])?)?;
    let strings = |f: &dyn Fn(&loader::Sample) -> &str| -> Vec<String> {
        samples.iter().map(|s| f(s).to_string()).collect()
    };
    d.set_item("task", strings(&|s| &s.task))?;
    d.set_item(TEXT_KEY, strings(&|s| &s.text))?;
    d.set_item(INT_KEY, strings(&|s| &s.int))?;
    for (c, camera) in corpus.options.cameras.iter().enumerate() {
        let first = &samples[0].images[c];
        let (w, h) = (first.width, first.height);
        let mut pixels = Vec::with_capacity(b * first.rgb.len());
        for s in &samples {
            let image = &s.images[c];
            if (image.width, image.height) != (w, h) {
                return Err(PyValueError::new_err(format!(
                    "{camera}: frames of {w}x{h} and {}x{} in one batch (pass image_size to give them one size)",
                    image.width, image.height
                )));
            }
            pixels.extend_from_slice(&image.rgb);
        }
        d.set_item(camera, array(py, pixels, &[b, h as usize, w as usize, 3])?)?;
    }
    let stacked = |f: &dyn Fn(&loader::Sample) -> &[f32]| -> Vec<f32> {
        samples.iter().flat_map(|s| f(s).iter().copied()).collect()
    };
    d.set_item(
        "action",
        array(py, stacked(&|s| &s.actions), &[b, CHUNK, ACTION_DIM])?,
    )?;
    d.set_item(
        MASK_KEY,
        array(py, stacked(&|s| &s.mask), &[b, CHUNK, ACTION_DIM])?,
    )?;
    let pad: Vec<bool> = samples
        .iter()
        .flat_map(|s| s.is_pad.iter().copied())
        .collect();
    d.set_item("action_is_pad", array(py, pad, &[b, CHUNK])?)?;
    if let Some((tokens, width)) = corpus.latent_shape {
        let zeros = vec![0f32; tokens * width];
        for (key, pick) in [
            (
                "latent",
                (|s: &loader::Sample| s.latent.as_deref()) as fn(&loader::Sample) -> Option<&[f32]>,
            ),
            ("latent_future", |s: &loader::Sample| {
                s.latent_future.as_deref()
            }),
        ] {
            let missing: Vec<bool> = samples.iter().map(|s| pick(s).is_none()).collect();
            let values: Vec<f32> = samples
                .iter()
                .flat_map(|s| pick(s).unwrap_or(&zeros).iter().copied())
                .collect();
            d.set_item(format!("{key}_is_pad"), array(py, missing, &[b])?)?;
            d.set_item(key, array(py, values, &[b, tokens, width])?)?;
        }
    }
    Ok(d)
}

#[pymethods]
impl Corpus {
    /// Opens a corpus (a directory with `oxemix.json`). `cameras`: the video features samples
    /// carry (default: those every dataset has); `image_size`: (width, height) to scale frames
    /// to (default: each stream's own); `normalization`: `"dataset"`, `"embodiment"` or
    /// `"corpus"` to normalise actions as `oxemix train` does (default: as stored);
    /// `latents`: read the V-JEPA latents, `latent_pool` encoder tokens averaged into one;
    /// `chunk_timing`: `"stored"` or `"vlaflow"`.
    #[new]
    // Python's keyword arguments, one parameter each.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (path, *, cameras=None, image_size=None, normalization=None, latents=false, latent_pool=1, chunk_timing="stored"))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        cameras: Option<Vec<String>>,
        image_size: Option<(u32, u32)>,
        normalization: Option<&str>,
        latents: bool,
        latent_pool: usize,
        chunk_timing: &str,
    ) -> PyResult<Corpus> {
        let normalization = parse_norm(normalization)?;
        let chunk_timing = parse_timing(chunk_timing)?;
        if let Some((w, h)) = image_size {
            if w == 0 || h == 0 || w > 8192 || h > 8192 {
                return Err(PyValueError::new_err(format!(
                    "image_size ({w}, {h}): each side 1 to 8192"
                )));
            }
        }
        let inner = py
            .detach(move || {
                let cameras = match cameras {
                    Some(c) => c,
                    None => common_cameras(&path)?,
                };
                loader::Corpus::open(loader::Options {
                    corpus: path,
                    cameras,
                    image_size,
                    normalization,
                    chunk_timing,
                    latents,
                    latent_pool,
                })
            })
            .map_err(corpus_err)?;
        Ok(Corpus {
            inner: Arc::new(inner),
        })
    }

    /// The corpus's directory.
    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.options.corpus.clone()
    }

    /// The video features samples carry.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.inner.options.cameras.clone()
    }

    /// (tokens, width) of a latent as samples carry it; `None` for a corpus read without.
    #[getter]
    fn latent_shape(&self) -> Option<(usize, usize)> {
        self.inner.latent_shape
    }

    /// The corpus's `manifest_hash` (`oxemix.json`).
    #[getter]
    fn manifest_hash(&self) -> String {
        self.inner.manifest.manifest_hash.clone()
    }

    fn __len__(&self) -> usize {
        self.inner.len() as usize
    }

    fn __repr__(&self) -> String {
        format!(
            "oxemix.Corpus('{}': {} datasets, {} frames)",
            self.inner.options.corpus.display(),
            self.inner.datasets.len(),
            self.inner.len()
        )
    }

    /// Each dataset: name, group, embodiment, robot_type, probability, fps, episodes, frames,
    /// and where its frames start among the corpus's (`start`).
    #[getter]
    fn datasets<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for (i, d) in self.inner.datasets.iter().enumerate() {
            let entry = self
                .inner
                .manifest
                .datasets
                .iter()
                .find(|e| e.name == d.name);
            let x = PyDict::new(py);
            x.set_item("name", &d.name)?;
            x.set_item("group", entry.map(|e| e.group.clone()))?;
            x.set_item("embodiment", entry.and_then(|e| e.embodiment.clone()))?;
            x.set_item("robot_type", entry.and_then(|e| e.robot_type.clone()))?;
            x.set_item("probability", d.probability)?;
            x.set_item("fps", d.fps)?;
            x.set_item("episodes", d.episodes.len())?;
            x.set_item("frames", d.frames.len())?;
            x.set_item("start", self.inner.global_index(i, 0))?;
            list.append(x)?;
        }
        Ok(list)
    }

    /// The sampling probabilities of `oxemix.json`, by dataset.
    #[getter]
    fn probabilities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for x in &self.inner.datasets {
            d.set_item(&x.name, x.probability)?;
        }
        Ok(d)
    }

    /// The corpus-wide action statistics of `oxemix.json` (`stats.action`): names, count, min,
    /// max, mean, std, q01, q99 per slot (None for a slot without values), or None.
    #[getter]
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(a) = &self.inner.manifest.stats.action else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        let finite = |v: &[f64]| -> Vec<Option<f64>> {
            v.iter().map(|x| x.is_finite().then_some(*x)).collect()
        };
        d.set_item("names", a.names.clone())?;
        d.set_item("count", a.count.clone())?;
        d.set_item("min", finite(&a.min))?;
        d.set_item("max", finite(&a.max))?;
        d.set_item("mean", finite(&a.mean))?;
        d.set_item("std", finite(&a.std))?;
        d.set_item("q01", finite(&a.q01))?;
        d.set_item("q99", finite(&a.q99))?;
        Ok(Some(d))
    }

    /// The statistics actions are normalised with, by dataset (group, kind, low, high, clip), or
    /// None for a corpus read with actions as stored.
    #[getter]
    fn normalization<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(n) = &self.inner.normalization else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        for (name, s) in &n.datasets {
            let x = PyDict::new(py);
            let finite = |v: &[f64]| -> Vec<Option<f64>> {
                v.iter().map(|x| x.is_finite().then_some(*x)).collect()
            };
            x.set_item("group", &s.group)?;
            x.set_item("kind", &s.kind)?;
            x.set_item("low", finite(&s.low))?;
            x.set_item("high", finite(&s.high))?;
            x.set_item("clip", s.clip)?;
            d.set_item(name, x)?;
        }
        Ok(Some(d))
    }

    /// One dataset's episodes: episode_index, length, tasks, and where its frames start among
    /// the corpus's (`start`).
    fn episodes<'py>(&self, py: Python<'py>, dataset: &str) -> PyResult<Bound<'py, PyList>> {
        let di = self.dataset_position(dataset)?;
        let d = &self.inner.datasets[di];
        let list = PyList::empty(py);
        let mut at = 0usize;
        for e in &d.episodes {
            let x = PyDict::new(py);
            x.set_item("episode_index", e.index)?;
            x.set_item("length", e.length)?;
            let mut tasks: Vec<&str> = Vec::new();
            for f in 0..e.length {
                let t = e.task(f);
                if !tasks.contains(&t) {
                    tasks.push(t);
                }
            }
            x.set_item("tasks", tasks)?;
            x.set_item("start", self.inner.global_index(di, at))?;
            at += e.length;
            list.append(x)?;
        }
        Ok(list)
    }

    /// The sample of the corpus's frame `index` (negative counts from the end).
    fn __getitem__<'py>(&self, py: Python<'py>, index: i64) -> PyResult<Bound<'py, PyDict>> {
        let n = self.inner.len() as i64;
        let i = if index < 0 { index + n } else { index };
        let Some((d, f)) = (i >= 0).then(|| self.inner.global(i as u64)).flatten() else {
            return Err(PyIndexError::new_err(format!(
                "frame {index} of a corpus of {n} frames"
            )));
        };
        self.make(py, d, f)
    }

    /// The sample of frame `frame` of the episode with `episode_index` in `dataset`.
    fn sample<'py>(
        &self,
        py: Python<'py>,
        dataset: &str,
        episode_index: u64,
        frame: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let di = self.dataset_position(dataset)?;
        let d = &self.inner.datasets[di];
        let mut at = 0usize;
        for e in &d.episodes {
            if e.index == episode_index {
                if frame >= e.length {
                    return Err(PyIndexError::new_err(format!(
                        "{dataset} episode {episode_index} has {} frames: no frame {frame}",
                        e.length
                    )));
                }
                return self.make(py, di, at + frame);
            }
            at += e.length;
        }
        Err(PyKeyError::new_err(format!(
            "{dataset} has no episode {episode_index}"
        )))
    }

    /// The samples of an order from position `start` on, every `step`-th (`count` of them at
    /// most), made on `threads` threads at most `prefetch` ahead. `order`: `"sampled"` (a
    /// dataset drawn by the probabilities, then a frame uniformly, position p's draw keyed by
    /// `seed` and p alone, without end) or `"sequential"` (every frame in turn).
    #[pyo3(signature = (*, order="sampled", seed=0, start=0, step=1, count=None, threads=None, prefetch=64, batch_size=None))]
    // Python's keyword arguments, one parameter each.
    #[allow(clippy::too_many_arguments)]
    fn stream(
        &self,
        order: &str,
        seed: u64,
        start: u64,
        step: u64,
        count: Option<u64>,
        threads: Option<usize>,
        prefetch: usize,
        batch_size: Option<usize>,
    ) -> PyResult<Stream> {
        if batch_size == Some(0) {
            return Err(PyValueError::new_err("batch_size is at least 1"));
        }
        let order = match order {
            "sampled" => Order::Sampled { seed },
            "sequential" => Order::Sequential,
            _ => {
                return Err(PyValueError::new_err(format!(
                    "unknown order '{order}': use sampled or sequential"
                )))
            }
        };
        if step == 0 || prefetch == 0 || threads == Some(0) {
            return Err(PyValueError::new_err(
                "step, prefetch and threads are at least 1",
            ));
        }
        let mut plan = Plan {
            start,
            step,
            count,
            prefetch,
            ..Plan::default()
        };
        if let Some(t) = threads {
            plan.threads = t;
        }
        Ok(Stream {
            corpus: self.inner.clone(),
            inner: Mutex::new(loader::Stream::new(self.inner.clone(), order, plan)),
            batch: batch_size,
        })
    }
}

impl Corpus {
    fn dataset_position(&self, name: &str) -> PyResult<usize> {
        self.inner
            .datasets
            .iter()
            .position(|d| d.name == name)
            .ok_or_else(|| {
                let names: Vec<&str> = self
                    .inner
                    .datasets
                    .iter()
                    .map(|d| d.name.as_str())
                    .collect();
                PyKeyError::new_err(format!(
                    "no dataset '{name}' (the corpus has {})",
                    names.join(", ")
                ))
            })
    }

    fn make<'py>(&self, py: Python<'py>, d: usize, f: usize) -> PyResult<Bound<'py, PyDict>> {
        let inner = self.inner.clone();
        let s = py.detach(move || inner.sample(d, f)).map_err(corpus_err)?;
        sample_dict(py, &self.inner, s)
    }
}

/// Samples in order, made ahead on the loader's threads (see `Corpus.stream`), one at a time or
/// stacked into batches.
#[pyclass(module = "oxemix")]
struct Stream {
    corpus: Arc<loader::Corpus>,
    inner: Mutex<loader::Stream>,
    batch: Option<usize>,
}

#[pymethods]
impl Stream {
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(b) = self.batch else {
            let next = py.detach(|| self.inner.lock().unwrap_or_else(|p| p.into_inner()).next());
            return match next {
                None => Ok(None),
                Some(Err(e)) => Err(corpus_err(e)),
                Some(Ok(s)) => sample_dict(py, &self.corpus, s).map(Some),
            };
        };
        // The whole batch's positions are taken even where one fails, so the next batch starts
        // where this one ends.
        let made: Vec<Result<loader::Sample, String>> = py.detach(|| {
            let mut inner = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            inner.by_ref().take(b).collect()
        });
        let samples = made
            .into_iter()
            .collect::<Result<Vec<_>, _>>()
            .map_err(corpus_err)?;
        if samples.is_empty() {
            return Ok(None);
        }
        batch_dict(py, &self.corpus, samples).map(Some)
    }

    /// How many samples are left (None: without end).
    fn __length_hint__(&self, py: Python<'_>) -> usize {
        // Without the GIL: another thread may hold the stream, waiting for a sample.
        let left = py.detach(|| {
            self.inner
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .remaining()
        });
        left.map_or(0, |n| n as usize)
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Corpus>()?;
    m.add_class::<Stream>()?;
    m.add("CorpusError", m.py().get_type::<CorpusError>())?;
    m.add("ACTION_DIM", ACTION_DIM)?;
    m.add("CHUNK", CHUNK)?;
    Ok(())
}
