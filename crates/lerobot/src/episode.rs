//! The episode model: what a LeRobot dataset holds per episode, and what every reader of a
//! source format produces.
//!
//! An [`Episode`] is columnar: each numeric feature is one flat vector of `length * width`
//! values, each camera one flat buffer of `length * height * width * 3` RGB bytes. A [`Frame`] is
//! a borrowed view of one time step. Readers produce episodes, mappers transform them, the
//! LeRobot writer consumes them; nothing downstream needs to know which source they came from.

use std::collections::BTreeMap;

/// Element type of a numeric feature, named as LeRobot/numpy name it in `info.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dtype {
    Float32,
    Float64,
    Int64,
    Int32,
    Bool,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Float64 => "float64",
            Dtype::Int64 => "int64",
            Dtype::Int32 => "int32",
            Dtype::Bool => "bool",
        }
    }

    pub fn parse(name: &str) -> Option<Dtype> {
        Some(match name {
            "float32" => Dtype::Float32,
            "float64" => Dtype::Float64,
            "int64" => Dtype::Int64,
            "int32" => Dtype::Int32,
            "bool" => Dtype::Bool,
            _ => return None,
        })
    }
}

/// The values of one numeric feature over an episode, frame-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    I32(Vec<i32>),
    Bool(Vec<bool>),
}

impl Values {
    pub fn dtype(&self) -> Dtype {
        match self {
            Values::F32(_) => Dtype::Float32,
            Values::F64(_) => Dtype::Float64,
            Values::I64(_) => Dtype::Int64,
            Values::I32(_) => Dtype::Int32,
            Values::Bool(_) => Dtype::Bool,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Values::F32(v) => v.len(),
            Values::F64(v) => v.len(),
            Values::I64(v) => v.len(),
            Values::I32(v) => v.len(),
            Values::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Element `i` widened to f64 (bools as 0/1), the form statistics are computed in.
    pub fn get_f64(&self, i: usize) -> f64 {
        match self {
            Values::F32(v) => v[i] as f64,
            Values::F64(v) => v[i],
            Values::I64(v) => v[i] as f64,
            Values::I32(v) => v[i] as f64,
            Values::Bool(v) => v[i] as u8 as f64,
        }
    }

    /// Position of the first NaN or infinite element, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self {
            Values::F32(v) => v.iter().position(|x| !x.is_finite()),
            Values::F64(v) => v.iter().position(|x| !x.is_finite()),
            _ => None,
        }
    }
}

/// One numeric feature: a per-frame shape (`[]` for a scalar, `[n]` for a vector) and the values.
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    pub shape: Vec<usize>,
    pub values: Values,
}

impl Column {
    pub fn new(shape: Vec<usize>, values: Values) -> Column {
        Column { shape, values }
    }

    /// A vector feature of `width` float32 values per frame.
    pub fn f32(width: usize, values: Vec<f32>) -> Column {
        Column::new(vec![width], Values::F32(values))
    }

    /// Values per frame (1 for a scalar).
    pub fn width(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }

    /// Frames held (values / width).
    pub fn frames(&self) -> usize {
        self.values.len() / self.width()
    }
}

/// One camera's frames over an episode: RGB24, row-major, frames concatenated.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageStream {
    pub height: u32,
    pub width: u32,
    pub pixels: Vec<u8>,
}

impl ImageStream {
    pub fn new(height: u32, width: u32) -> ImageStream {
        ImageStream {
            height,
            width,
            pixels: Vec::new(),
        }
    }

    pub fn frame_bytes(&self) -> usize {
        self.height as usize * self.width as usize * 3
    }

    pub fn frames(&self) -> usize {
        self.pixels
            .len()
            .checked_div(self.frame_bytes())
            .unwrap_or(0)
    }

    pub fn frame(&self, i: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.pixels[i * n..(i + 1) * n]
    }

    pub fn push_frame(&mut self, rgb: &[u8]) {
        self.pixels.extend_from_slice(rgb);
    }
}

/// One trajectory, in the form every stage shares.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// Where it came from (file and episode), for error messages and provenance.
    pub origin: String,
    /// Number of frames.
    pub length: usize,
    /// The distinct task strings of this episode, in first-use order.
    pub tasks: Vec<String>,
    /// For each frame, an index into `tasks`.
    pub frame_tasks: Vec<u32>,
    /// Numeric features by LeRobot key (`action`, `observation.state`, ...).
    pub numeric: BTreeMap<String, Column>,
    /// String features by key, one string per frame.
    pub strings: BTreeMap<String, Vec<String>>,
    /// Cameras by key (`observation.images.primary`, ...).
    pub images: BTreeMap<String, ImageStream>,
}

/// Why an episode is not internally consistent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{origin}: {reason}")]
pub struct EpisodeError {
    pub origin: String,
    pub reason: String,
}

impl Episode {
    /// An empty episode of `length` frames whose frames all carry `task`.
    pub fn new(origin: impl Into<String>, length: usize, task: impl Into<String>) -> Episode {
        Episode {
            origin: origin.into(),
            length,
            tasks: vec![task.into()],
            frame_tasks: vec![0; length],
            ..Episode::default()
        }
    }

    /// The task string of frame `i`.
    pub fn task(&self, i: usize) -> &str {
        &self.tasks[self.frame_tasks[i] as usize]
    }

    /// A view of frame `i`.
    pub fn frame(&self, i: usize) -> Frame<'_> {
        assert!(
            i < self.length,
            "frame {i} of an episode of {}",
            self.length
        );
        Frame {
            episode: self,
            index: i,
        }
    }

    pub fn frames(&self) -> impl Iterator<Item = Frame<'_>> {
        (0..self.length).map(|i| Frame {
            episode: self,
            index: i,
        })
    }

    /// Checks that every feature holds exactly `length` frames, task indices are in range and no
    /// float is NaN or infinite; the error names the feature and the first bad frame.
    pub fn check(&self) -> Result<(), EpisodeError> {
        let fail = |reason: String| EpisodeError {
            origin: self.origin.clone(),
            reason,
        };
        if self.frame_tasks.len() != self.length {
            return Err(fail(format!(
                "{} task indices for {} frames",
                self.frame_tasks.len(),
                self.length
            )));
        }
        if let Some(i) = self
            .frame_tasks
            .iter()
            .position(|&t| t as usize >= self.tasks.len())
        {
            return Err(fail(format!(
                "frame {i} names task {} of {}",
                self.frame_tasks[i],
                self.tasks.len()
            )));
        }
        for (key, col) in &self.numeric {
            if col.values.len() != col.width() * self.length {
                return Err(fail(format!(
                    "feature '{key}' has {} values, expected {} frames x {}",
                    col.values.len(),
                    self.length,
                    col.width()
                )));
            }
            if let Some(pos) = col.values.first_non_finite() {
                return Err(fail(format!(
                    "feature '{key}' frame {} dim {} is {}",
                    pos / col.width(),
                    pos % col.width(),
                    col.values.get_f64(pos)
                )));
            }
        }
        for (key, s) in &self.strings {
            if s.len() != self.length {
                return Err(fail(format!(
                    "feature '{key}' has {} strings for {} frames",
                    s.len(),
                    self.length
                )));
            }
        }
        for (key, cam) in &self.images {
            if cam.pixels.len() != cam.frame_bytes() * self.length {
                return Err(fail(format!(
                    "camera '{key}' holds {} bytes, expected {} frames of {}x{}x3",
                    cam.pixels.len(),
                    self.length,
                    cam.height,
                    cam.width
                )));
            }
        }
        Ok(())
    }
}

/// A borrowed view of one time step of an episode.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub episode: &'a Episode,
    pub index: usize,
}

impl<'a> Frame<'a> {
    pub fn task(&self) -> &'a str {
        self.episode.task(self.index)
    }

    /// The float32 vector of feature `key` at this frame, if it is a float32 feature.
    pub fn f32s(&self, key: &str) -> Option<&'a [f32]> {
        let col = self.episode.numeric.get(key)?;
        let w = col.width();
        match &col.values {
            Values::F32(v) => Some(&v[self.index * w..(self.index + 1) * w]),
            _ => None,
        }
    }

    /// Element `d` of feature `key` at this frame, widened to f64.
    pub fn value(&self, key: &str, d: usize) -> Option<f64> {
        let col = self.episode.numeric.get(key)?;
        (d < col.width()).then(|| col.values.get_f64(self.index * col.width() + d))
    }

    /// The RGB pixels of camera `key` at this frame.
    pub fn image(&self, key: &str) -> Option<&'a [u8]> {
        self.episode.images.get(key).map(|c| c.frame(self.index))
    }

    pub fn string(&self, key: &str) -> Option<&'a str> {
        self.episode
            .strings
            .get(key)
            .map(|s| s[self.index].as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Episode {
        let mut ep = Episode::new("test ep 0", 3, "pick the cube");
        ep.numeric.insert(
            "action".into(),
            Column::f32(2, vec![0.5, -1.0, 1.5, -2.0, 2.5, -3.0]),
        );
        let mut cam = ImageStream::new(1, 2);
        for t in 0..3u8 {
            cam.push_frame(&[t, 1, 2, 3, 4, 5 + t]);
        }
        ep.images.insert("observation.images.primary".into(), cam);
        ep
    }

    #[test]
    fn frame_views_index_the_right_slices() {
        let ep = sample();
        ep.check().unwrap();
        let f = ep.frame(1);
        assert_eq!(f.f32s("action"), Some(&[1.5f32, -2.0][..]));
        assert_eq!(f.value("action", 1), Some(-2.0));
        assert_eq!(
            f.image("observation.images.primary"),
            Some(&[1u8, 1, 2, 3, 4, 6][..])
        );
        assert_eq!(f.task(), "pick the cube");
        assert_eq!(ep.frames().count(), 3);
    }

    #[test]
    fn check_names_the_feature_and_frame_of_a_nan() {
        let mut ep = sample();
        ep.numeric.insert(
            "action".into(),
            Column::f32(2, vec![0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0]),
        );
        let err = ep.check().unwrap_err().to_string();
        assert_eq!(err, "test ep 0: feature 'action' frame 1 dim 1 is NaN");
    }

    #[test]
    fn check_rejects_a_short_camera() {
        let mut ep = sample();
        ep.images
            .get_mut("observation.images.primary")
            .unwrap()
            .pixels
            .pop();
        let err = ep.check().unwrap_err().to_string();
        assert!(
            err.contains("camera 'observation.images.primary' holds 17 bytes"),
            "{err}"
        );
    }
}
