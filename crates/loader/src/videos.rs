//! The open video decoders. Each thread that makes a sample takes one [`Videos`] from the pool
//! for the sample's time and puts it back after, so decoders are never shared between threads
//! and a thread that reads on in the same file finds its decoder where it left it. Each decoder
//! runs on its caller's thread alone (the loader's threads are the parallelism) and decodes from
//! the keyframe before a frame up to that frame, no further.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// A thread's open files, the most recently used last.
#[derive(Default)]
pub(crate) struct Videos {
    open: Vec<(PathBuf, video::Mp4Reader)>,
}

/// Files one [`Videos`] keeps open (two cameras of eight episodes' files, or more of one).
const OPEN_VIDEOS: usize = 16;

impl Videos {
    /// The frame at `t` seconds of `path`, decoded at `size` (the stream's own without).
    pub(crate) fn frame(
        &mut self,
        path: &Path,
        t: f64,
        fps: f64,
        size: Option<(u32, u32)>,
    ) -> Result<crate::Image, String> {
        let at = match self.open.iter().position(|(p, _)| p == path) {
            Some(i) => i,
            None => {
                let mut reader =
                    video::Mp4Reader::open_threads(path, 1).map_err(|e| e.to_string())?;
                if let Some((w, h)) = size {
                    reader.set_output_size(w, h);
                }
                if self.open.len() >= OPEN_VIDEOS {
                    self.open.remove(0);
                }
                self.open.push((path.to_path_buf(), reader));
                self.open.len() - 1
            }
        };
        let entry = self.open.remove(at);
        self.open.push(entry);
        let reader = &mut self.open.last_mut().expect("pushed above").1;
        let (width, height) = size.unwrap_or((reader.info().width, reader.info().height));
        let frame = reader
            .frame_at(t, fps)
            .map_err(|e| e.to_string())?
            .ok_or_else(|| format!("{}: no frame at {t:.4} s", path.display()))?;
        if frame.rgb.len() != width as usize * height as usize * 3 {
            return Err(format!(
                "{}: a frame of {} bytes at {t:.4} s is not {width}x{height} RGB",
                path.display(),
                frame.rgb.len()
            ));
        }
        Ok(crate::Image {
            width,
            height,
            rgb: frame.rgb,
        })
    }
}

/// The [`Videos`] not in use.
#[derive(Default)]
pub(crate) struct Pool(Mutex<Vec<Videos>>);

impl Pool {
    pub(crate) fn take(&self) -> Videos {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop()
            .unwrap_or_default()
    }

    pub(crate) fn put(&self, v: Videos) {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).push(v);
    }
}
