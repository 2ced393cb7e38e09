//! `oxemix view`: one episode of a dataset as an MP4 to watch. Each frame shows the camera, a
//! line naming the episode, the frame and its time, the task and the frame's action description,
//! and below them one small chart per action slot: the slot's whole trajectory over the episode,
//! the current frame marked, its value in the title ("masked" where the mask says the slot is not
//! valid; gaps in the line there; grey throughout for a slot never valid). H.264, so any player
//! opens it.

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use corpus::space::{PRIMARY_CAMERA, TEXT_KEY};

use super::charts::{font, text_style, PALETTE};
use crate::corpus::{io_err, BuildError};

/// Slot charts per row, and one chart's size.
const COLUMNS: usize = 7;
const PANEL: (u32, u32) = (112, 96);
/// The camera is scaled (by a whole factor up, or down to fit) into this box.
const CAMERA_BOX: (u32, u32) = (COLUMNS as u32 * PANEL.0, 360);
/// The height of one header line, and the space below the header.
const LINE_HEIGHT: u32 = 20;
const TEXT_MARGIN: u32 = 6;
/// Camera frames decoded at a time.
const DECODE_AT_ONCE: usize = 64;
const GREY: RGBColor = RGBColor(0xaa, 0xaa, 0xaa);

#[derive(Debug, Clone)]
pub struct ViewOptions {
    /// A LeRobot dataset directory.
    pub dataset: PathBuf,
    /// The episode's `episode_index`.
    pub episode: u64,
    /// The video feature to show; the primary camera, or the first, by default.
    pub camera: Option<String>,
    /// The MP4 to write.
    pub out: PathBuf,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ViewSummary {
    pub out: PathBuf,
    pub camera: String,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// The action's values drawn, of how many it has (at most [`MAX_DRAWN_SLOTS`] are).
    pub slots_drawn: usize,
    pub slots: usize,
}

/// The most action values a view draws (ten rows of panels): a wider action (a hand's joints, a
/// whole-body robot's) is drawn in its first values, and the summary says how many there are;
/// drawing every one made a frame taller than the encoder takes.
pub const MAX_DRAWN_SLOTS: usize = 10 * COLUMNS;

/// One action slot over the episode.
struct Slot {
    name: String,
    values: Vec<f64>,
    valid: Vec<bool>,
    /// The y range of its chart (its valid values', padded).
    range: (f64, f64),
    /// The trajectory to draw: runs of valid frames, each at most [`LINE_POINTS`] points.
    runs: Vec<Vec<(f64, f64)>>,
}

/// A chart is about 100 pixels wide: a run of more frames is drawn as each bucket's first,
/// lowest and highest value, so every frame costs the same whatever the episode's length and
/// spikes still show.
const LINE_POINTS: usize = 3 * PANEL.0 as usize;

/// The runs of valid frames of `values`, each thinned to at most [`LINE_POINTS`] points.
fn runs(values: &[f64], valid: &[bool]) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut run = Vec::new();
    for (i, (&v, &ok)) in values.iter().zip(valid).enumerate() {
        if ok {
            run.push((i as f64, v));
        } else if !run.is_empty() {
            runs.push(std::mem::take(&mut run));
        }
    }
    if !run.is_empty() {
        runs.push(run);
    }
    runs.into_iter()
        .map(|run| {
            if run.len() <= LINE_POINTS {
                return run;
            }
            let per = run.len().div_ceil(LINE_POINTS / 3);
            run.chunks(per)
                .flat_map(|c| {
                    let lo = c
                        .iter()
                        .copied()
                        .fold(c[0], |a, p| if p.1 < a.1 { p } else { a });
                    let hi = c
                        .iter()
                        .copied()
                        .fold(c[0], |a, p| if p.1 > a.1 { p } else { a });
                    let (a, b) = if lo.0 <= hi.0 { (lo, hi) } else { (hi, lo) };
                    [c[0], a, b]
                })
                .collect()
        })
        .collect()
}

/// Writes episode `episode_index` of a dataset as an MP4 (see the module docs).
pub fn view(o: &ViewOptions) -> Result<ViewSummary, BuildError> {
    font().map_err(|e| io_err(&o.dataset, e))?;
    let ds = lerobot::LeRobotDataset::open(&o.dataset)?;
    let pos = ds
        .episodes
        .iter()
        .position(|r| r.episode_index == o.episode)
        .ok_or_else(|| {
            let range = match (ds.episodes.first(), ds.episodes.last()) {
                (Some(a), Some(b)) => {
                    format!("episodes {} to {}", a.episode_index, b.episode_index)
                }
                _ => "no episodes".to_string(),
            };
            io_err(
                &o.dataset.join("meta/episodes"),
                format!("no episode {} (the dataset has {range})", o.episode),
            )
        })?;
    let rec = &ds.episodes[pos];
    let camera = match &o.camera {
        Some(c) => c.clone(),
        None if rec.videos.contains_key(PRIMARY_CAMERA) => PRIMARY_CAMERA.to_string(),
        None => rec.videos.keys().next().cloned().ok_or_else(|| {
            io_err(
                &o.dataset.join("meta/info.json"),
                "no video feature to show (oxemix view shows a video camera)",
            )
        })?,
    };
    let ep = ds.read_episode_data(pos)?;
    let span = rec.videos.get(&camera).ok_or_else(|| {
        io_err(
            &o.dataset.join("meta/info.json"),
            format!(
                "no video feature '{camera}' (the episode has {})",
                rec.videos.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        )
    })?;
    store::ensure(&span.path).map_err(|e| io_err(&span.path, e))?;
    let mut reader = video::Mp4Reader::open(&span.path)?;
    let (cw, ch) = (reader.info().width, reader.info().height);
    // The stream must be the size info.json declares before a frame is decoded.
    let declared = ds
        .features
        .iter()
        .find(|f| f.key == camera)
        .and_then(|f| f.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)));
    if declared != Some(ch as usize * cw as usize * 3) {
        return Err(io_err(
            &span.path,
            format!(
                "the video is {cw}x{ch}, which is not the shape info.json declares for '{camera}'"
            ),
        ));
    }
    let n = ep.length;
    if n == 0 {
        return Err(io_err(
            &rec.data_path,
            format!("episode {} has no frames", o.episode),
        ));
    }
    let slots = slots(&ds, &ep);
    let all_slots = ep.numeric.get("action").map_or(0, |a| a.width());
    let descriptions = ep.strings.get(TEXT_KEY);

    // The camera scaled into its box: up by a whole factor, or down to fit.
    let (cw, ch) = (cw.max(1), ch.max(1));
    let scale = (CAMERA_BOX.0 as f64 / cw as f64).min(CAMERA_BOX.1 as f64 / ch as f64);
    let scale = if scale >= 1.0 { scale.floor() } else { scale };
    let (iw, ih) = (
        ((cw as f64 * scale) as u32).max(1),
        ((ch as f64 * scale) as u32).max(1),
    );
    let rows = slots.len().div_ceil(COLUMNS).max(1) as u32;
    let width = CAMERA_BOX.0;
    // Each frame's header: the episode line, then its task and its description wrapped to the
    // frame's width, none of it cut; the video is as tall as the longest header needs.
    let per_line = chars_per_line(width);
    let header = |f: usize| -> Vec<String> {
        let mut lines = vec![format!(
            "episode {} · frame {} of {n} · {:.2} s · {camera}",
            o.episode,
            f + 1,
            ds.fps().time_of(f as u64)
        )];
        lines.extend(wrap(&format!("task: {}", ep.task(f)), per_line));
        let described = match descriptions.and_then(|d| d.get(f)).map(String::as_str) {
            Some(d) if !d.is_empty() => format!("described: {d}"),
            _ => "described: (no action description; run oxemix verbalize)".to_string(),
        };
        lines.extend(wrap(&described, per_line));
        lines
    };
    let text_lines = (0..n).map(|f| header(f).len()).max().unwrap_or(3) as u32;
    let text_height = LINE_HEIGHT * text_lines + TEXT_MARGIN;
    let height = ih + text_height + rows * PANEL.1;
    let height = height + height % 2;
    let fps = ds.fps();

    if let Some(dir) = o.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    }
    // Partial files of earlier views of this --out whose process is gone (killed) go first.
    if let (Some(dir), Some(name)) = (
        o.out.parent().map(|d| {
            if d.as_os_str().is_empty() {
                Path::new(".")
            } else {
                d
            }
        }),
        o.out.file_name().and_then(|n| n.to_str()),
    ) {
        store::cache::clear_stale_files(
            dir,
            |file| {
                file.strip_prefix(name)?
                    .strip_prefix('.')?
                    .strip_suffix(".partial")?
                    .parse()
                    .ok()
            },
            std::time::Duration::ZERO,
        );
    }
    // Named for this process: two views of one --out at once never write one file.
    let partial = {
        let mut s = o.out.as_os_str().to_owned();
        s.push(format!(".{}.partial", std::process::id()));
        std::path::PathBuf::from(s)
    };
    let mut encode = || -> Result<(), BuildError> {
        let mut writer =
            video::Mp4Writer::create(&partial, width, height, fps, &video::EncoderConfig::h264())?;
        let mut rgb = vec![0u8; width as usize * height as usize * 3];
        // The camera decoded a chunk at a time: an episode's frames need not fit in memory.
        let mut chunk: Vec<video::DecodedFrame> = Vec::new();
        for f in 0..n {
            if f % DECODE_AT_ONCE == 0 {
                let end = (f + DECODE_AT_ONCE).min(n);
                let t0 = span.from_timestamp;
                chunk = reader.decode_range_at_most(
                    t0 + fps.time_of(f as u64),
                    t0 + fps.time_of(end as u64),
                    end - f,
                )?;
                if chunk.len() != end - f {
                    return Err(io_err(
                        &span.path,
                        format!(
                            "episode {}: frames {f} to {} of {camera} are {} frames in the video",
                            o.episode,
                            end - 1,
                            chunk.len()
                        ),
                    ));
                }
            }
            let header = header(f);
            draw_frame(
                &mut rgb,
                (width, height),
                (ih, text_height),
                &header,
                &slots,
                f,
            )
            .map_err(|e| io_err(&o.out, e))?;
            blit(
                &mut rgb,
                width,
                &chunk[f % DECODE_AT_ONCE].rgb,
                (cw, ch),
                ((width - iw) / 2, (iw, ih)),
            );
            writer.push_rgb(&rgb)?;
        }
        writer.finish()?;
        lerobot::files::commit(&partial, &o.out).map_err(|e| io_err(&o.out, e))
    };
    if let Err(e) = encode() {
        // A failed view leaves nothing behind.
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    Ok(ViewSummary {
        out: o.out.clone(),
        camera,
        frames: n,
        width,
        height,
        fps: fps.as_f64(),
        slots_drawn: slots.len(),
        slots: all_slots,
    })
}

/// The action slots of an episode: `action`'s columns, named by `info.json` where it names
/// them, valid where `mask.action` (when the dataset has one of the same width) is 1.
fn slots(ds: &lerobot::LeRobotDataset, ep: &lerobot::Episode) -> Vec<Slot> {
    let Some(action) = ep.numeric.get("action") else {
        return Vec::new();
    };
    let w = action.width();
    let mask = ep.numeric.get("mask.action").filter(|m| m.width() == w);
    let names: Vec<String> = ds
        .features
        .iter()
        .find(|f| f.key == "action")
        .and_then(|f| f.value_names())
        .filter(|n| n.len() == w)
        .unwrap_or_else(|| (0..w).map(|i| format!("action[{i}]")).collect());
    (0..w.min(MAX_DRAWN_SLOTS))
        .map(|s| {
            let values: Vec<f64> = (0..ep.length)
                .map(|f| action.values.get_f64(f * w + s))
                .collect();
            let valid: Vec<bool> = (0..ep.length)
                .map(|f| {
                    mask.is_none_or(|m| m.values.get_f64(f * w + s) != 0.0) && values[f].is_finite()
                })
                .collect();
            let (lo, hi) = values
                .iter()
                .zip(&valid)
                .filter(|(_, &ok)| ok)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (&v, _)| {
                    (lo.min(v), hi.max(v))
                });
            let range = if lo > hi {
                (-1.0, 1.0)
            } else {
                let pad = ((hi - lo) * 0.08).max(1e-6);
                (lo - pad, hi + pad)
            };
            Slot {
                name: names[s].clone(),
                runs: runs(&values, &valid),
                values,
                valid,
                range,
            }
        })
        .collect()
}

/// How many characters of the header's 13 px text fit a frame `width` pixels wide (DejaVu Sans
/// averages under 7 px a character at that size; 8 px margins).
fn chars_per_line(width: u32) -> usize {
    (width.saturating_sub(16) / 7).max(20) as usize
}

/// `text` in lines of at most `per_line` characters, broken between words (a word longer than
/// a line is broken inside it); the lines after the first are indented.
fn wrap(text: &str, per_line: usize) -> Vec<String> {
    const INDENT: &str = "  ";
    let per_line = per_line.max(INDENT.len() + 1);
    let mut lines: Vec<String> = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        let mut rest: Vec<char> = word.chars().collect();
        while !rest.is_empty() {
            let fresh = line.trim().is_empty();
            let used = line.chars().count();
            let sep = usize::from(!fresh);
            let room = per_line.saturating_sub(used + sep);
            if rest.len() <= room {
                if !fresh {
                    line.push(' ');
                }
                line.extend(rest.drain(..));
            } else if !fresh && (rest.len() <= per_line - INDENT.len() || room == 0) {
                // The word fits a line of its own: it starts the next.
                lines.push(std::mem::replace(&mut line, INDENT.into()));
            } else {
                // Longer than a line: as much as fits here, the rest on the next.
                if !fresh {
                    line.push(' ');
                }
                line.extend(rest.drain(..room.min(rest.len())));
                lines.push(std::mem::replace(&mut line, INDENT.into()));
            }
        }
    }
    if !line.trim().is_empty() || lines.is_empty() {
        lines.push(line);
    }
    lines
}

/// Draws everything but the camera into `rgb`: the header lines and the slot charts.
fn draw_frame(
    rgb: &mut [u8],
    size: (u32, u32),
    (camera_height, text_height): (u32, u32),
    header: &[String],
    slots: &[Slot],
    f: usize,
) -> Result<(), String> {
    let area = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    let failed = |e: DrawingAreaErrorKind<_>| format!("drawing failed: {e}");
    area.fill(&WHITE).map_err(failed)?;
    let (_, rest) = area.split_vertically(camera_height);
    let (text, charts) = rest.split_vertically(text_height);
    for (i, line) in header.iter().enumerate() {
        text.draw_text(
            line,
            &text_style(13),
            (8, 4 + (LINE_HEIGHT as i32) * i as i32),
        )
        .map_err(failed)?;
    }
    let rows = slots.len().div_ceil(COLUMNS).max(1);
    let n = slots.first().map_or(1, |s| s.values.len()).max(2);
    for (s, panel) in slots
        .iter()
        .zip(charts.split_evenly((rows, COLUMNS)).iter())
    {
        let valid = s.valid[f];
        let value = if valid {
            format!("{:.3}", s.values[f])
        } else {
            "masked".to_string()
        };
        let style = text_style(11);
        let title = fit(panel, &s.name, &value, &style, PANEL.0.saturating_sub(6))?;
        let colour = if !s.valid.iter().any(|&v| v) {
            GREY
        } else if s.name.starts_with("right") {
            PALETTE[1]
        } else {
            PALETTE[0]
        };
        let mut chart = ChartBuilder::on(panel)
            .caption(title, style.color(if valid { &BLACK } else { &GREY }))
            .margin(4)
            .build_cartesian_2d(0f64..(n - 1) as f64, s.range.0..s.range.1)
            .map_err(failed)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(0)
            .y_labels(0)
            .draw()
            .map_err(failed)?;
        for run in &s.runs {
            chart
                .draw_series(LineSeries::new(run.iter().copied(), colour))
                .map_err(failed)?;
        }
        if !s.valid.iter().any(|&v| v) {
            chart
                .draw_series(std::iter::once(Text::new(
                    "not valid",
                    ((n - 1) as f64 / 2.0, (s.range.0 + s.range.1) / 2.0),
                    text_style(10)
                        .color(&GREY)
                        .pos(Pos::new(HPos::Center, VPos::Center)),
                )))
                .map_err(failed)?;
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(f as f64, s.range.0), (f as f64, s.range.1)],
                RED.stroke_width(1),
            )))
            .map_err(failed)?;
    }
    area.present().map_err(failed)?;
    Ok(())
}

/// `NAME VALUE` as wide as `width` pixels at most: a long name (a source's own action names, say
/// `left_eef_rot_euler_x_rad`) loses characters from its middle, marked by an ellipsis.
fn fit<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    name: &str,
    value: &str,
    style: &TextStyle,
    width: u32,
) -> Result<String, String> {
    let chars: Vec<char> = name.chars().collect();
    let mut keep = chars.len();
    loop {
        let shown: String = if keep == chars.len() {
            name.to_string()
        } else {
            let head = keep.div_ceil(2);
            let tail = keep - head;
            chars[..head]
                .iter()
                .chain(std::iter::once(&'…'))
                .chain(&chars[chars.len() - tail..])
                .collect()
        };
        let title = format!("{shown} {value}");
        let (w, _) = area
            .estimate_text_size(&title, style)
            .map_err(|e| format!("drawing failed: {e}"))?;
        if w <= width || keep == 0 {
            return Ok(title);
        }
        keep -= 1;
    }
}

/// Copies the `(cw, ch)` camera frame into `rgb` (a `width`-wide frame) at `(x, 0)`, resized to
/// `(iw, ih)` by nearest neighbour (whole-factor scaling up keeps pixels sharp).
fn blit(
    rgb: &mut [u8],
    width: u32,
    frame: &[u8],
    (cw, ch): (u32, u32),
    (x, (iw, ih)): (u32, (u32, u32)),
) {
    for y in 0..ih {
        let sy = (y as u64 * ch as u64 / ih as u64) as usize;
        for xi in 0..iw {
            let sx = (xi as u64 * cw as u64 / iw as u64) as usize;
            let src = (sy * cw as usize + sx) * 3;
            let dst = ((y * width + x + xi) as usize) * 3;
            rgb[dst..dst + 3].copy_from_slice(&frame[src..src + 3]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs split at masked frames; a long run is thinned to at most LINE_POINTS points, in
    /// frame order, keeping its first frame and a one-frame spike.
    #[test]
    fn runs_split_at_masked_frames_and_long_runs_keep_their_spikes() {
        let n = 5000;
        let mut values: Vec<f64> = (0..n).map(|i| (i as f64 / 300.0).sin()).collect();
        values[3217] = 40.0;
        let mut valid = vec![true; n];
        valid[10] = false;
        let r = runs(&values, &valid);
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].len(), 10, "a short run is kept whole");
        assert!(r[1].len() <= LINE_POINTS, "{}", r[1].len());
        assert_eq!(r[1][0], (11.0, values[11]));
        assert!(r[1].windows(2).all(|w| w[0].0 <= w[1].0), "frame order");
        assert!(r[1].contains(&(3217.0, 40.0)), "the spike survives");
        assert!(runs(&values, &vec![false; n]).is_empty());
    }

    /// A header line longer than the frame is wrapped between words, every character kept and
    /// no line wider than the frame; a word longer than a line is broken inside it.
    #[test]
    fn a_long_description_wraps_to_the_frames_width_and_loses_nothing() {
        let text = "described: move forward 12 cm, left 3 cm and down 20 cm, tilt down 15 degrees, open the gripper, then a_word_far_longer_than_any_line_could_hold_at_all";
        for per_line in [20, 37, 60, 500] {
            let lines = wrap(text, per_line);
            assert!(
                lines.iter().all(|l| l.chars().count() <= per_line),
                "{per_line}: {lines:?}"
            );
            let joined: String = lines.iter().map(|l| l.trim()).collect::<Vec<_>>().join(" ");
            let squeeze = |s: &str| s.chars().filter(|c| !c.is_whitespace()).collect::<String>();
            assert_eq!(squeeze(&joined), squeeze(text), "{per_line}: {lines:?}");
            assert_eq!(
                lines.len() == 1,
                per_line >= text.len(),
                "{per_line}: {lines:?}"
            );
        }
        assert_eq!(wrap("task: pick", 40), ["task: pick"]);
        assert!(chars_per_line(CAMERA_BOX.0) >= 100);
    }

    /// A title wider than its chart loses characters from the middle of the name until it fits;
    /// one that fits is left whole.
    #[test]
    fn a_long_slot_name_is_shortened_in_the_middle_to_fit_its_chart() {
        font().unwrap();
        let mut rgb = vec![0u8; 300 * 40 * 3];
        let area = BitMapBackend::with_buffer(&mut rgb, (300, 40)).into_drawing_area();
        let style = text_style(11);
        let width = PANEL.0 - 6;
        assert_eq!(
            fit(&area, "right_gripper", "1.000", &style, width).unwrap(),
            "right_gripper 1.000"
        );
        let t = fit(&area, "left_eef_rot_euler_x_rad", "-0.093", &style, width).unwrap();
        assert!(
            t.starts_with("left_") && t.ends_with("_rad -0.093") && t.contains('…'),
            "{t}"
        );
        assert!(
            area.estimate_text_size(&t, &style).unwrap().0 <= width,
            "{t}"
        );
    }
}
