//! The report's pictures, drawn with plotters, each as SVG and PNG:
//!
//! - `composition`: hours and trajectories per dataset and per group, as VLAFlow's OXEMix figure
//!   shows its corpus (one bar per dataset and one per group in each of the two measures);
//! - `episode_lengths`: one histogram of episode lengths per dataset;
//! - `actions`: one histogram per dataset and action slot of the valid values after the trainer's
//!   normalisation, so a dataset whose mapping or statistics are off stands out (a slot that
//!   should move sitting at -1, a pile at the clip edges, a gripper with one state).
//!
//! Text is laid out, and the PNGs' set, with the DejaVu Sans the binary carries (`assets/`), so
//! no system font is needed; the SVGs name `sans-serif` and show in the viewer's.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use corpus::norm::{NormMode, Normalization};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{hours, Report};
use crate::corpus::{io_err, listed_datasets, BuildError};
use crate::manifest::mapping::ACTION_NAMES;

const FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";
/// Group colours, in order of a group's first appearance in the corpus manifest.
pub(super) const PALETTE: [RGBColor; 6] = [
    RGBColor(0x4e, 0x79, 0xa7),
    RGBColor(0xf2, 0x8e, 0x2b),
    RGBColor(0x59, 0xa1, 0x4f),
    RGBColor(0xe1, 0x57, 0x59),
    RGBColor(0x76, 0xb7, 0xb2),
    RGBColor(0xb0, 0x7a, 0xa1),
];
const GREY: RGBColor = RGBColor(0x88, 0x88, 0x88);
/// At most this many episodes of a dataset, evenly spread, give its action histograms.
pub const ACTION_EPISODES: usize = 64;
/// Bins of an action histogram, over [-1, 1] (values beyond it, which only unclipped min/max
/// statistics give, fall into the edge bins).
pub const ACTION_BINS: usize = 20;
/// Bins of an episode-length histogram, over the dataset's shortest to longest episode.
pub const LENGTH_BINS: usize = 20;

/// The pictures `oxemix report` draws: (file stem below the output directory, title).
pub const PICTURES: [(&str, &str); 3] = [
    ("report.composition", "Composition: hours and trajectories"),
    ("report.episode_lengths", "Episode lengths"),
    ("report.actions", "Actions after normalisation"),
];

/// The most datasets the pictures draw (a row each); `oxemix report` writes the tables alone for
/// a corpus of more.
pub const MAX_DRAWN_DATASETS: usize = 256;

/// The fill colour a group's bars get, as the SVG writes it (`#RRGGBB`).
pub fn colour_hex(report: &Report, group: &str) -> String {
    let RGBColor(r, g, b) = colour(report, group);
    format!("#{r:02X}{g:02X}{b:02X}")
}

fn colour(report: &Report, group: &str) -> RGBColor {
    let i = report.groups.iter().position(|x| x.0 == group).unwrap_or(0);
    PALETTE[i % PALETTE.len()]
}

/// What the pictures show of one dataset, read from its files.
#[derive(Debug, Clone)]
pub struct DatasetSample {
    pub name: String,
    pub group: String,
    pub fps: f64,
    /// Every episode's length in frames (from the episodes metadata).
    pub lengths: Vec<u64>,
    /// How many episodes (evenly spread) the action values were read from.
    pub sampled: usize,
    /// Per slot, the histogram ([`ACTION_BINS`] bins over [-1, 1]) of the sampled episodes'
    /// normalised valid values; all zero where none is valid.
    pub actions: Vec<Vec<u64>>,
}

/// Reads what the pictures need of every dataset with episodes: the episode lengths from the
/// metadata, and the valid actions of up to [`ACTION_EPISODES`] episodes normalised as a training
/// run with `--normalization mode` would normalise them.
pub fn read_samples(corpus: &Path, mode: NormMode) -> Result<Vec<DatasetSample>, BuildError> {
    let manifest = crate::corpus::CorpusManifest::read(corpus)?;
    let listed = listed_datasets(corpus, &manifest)?;
    // A corpus whose every dataset came out empty has nothing to draw but its tables.
    if listed.iter().all(|l| l.root.is_none()) {
        return Ok(Vec::new());
    }
    let norm = Normalization::open(corpus, mode).map_err(|e| io_err(corpus, e))?;
    let mut out = Vec::new();
    for listed in listed {
        let Some(root) = listed.root else { continue };
        let ds = lerobot::LeRobotDataset::open(&root)?;
        let stats = norm.get(&listed.name).ok_or_else(|| {
            io_err(
                &root,
                format!("no action statistics for dataset '{}'", listed.name),
            )
        })?;
        let n = ds.num_episodes();
        let sampled = n.min(ACTION_EPISODES);
        let mut actions = vec![vec![0u64; ACTION_BINS]; ACTION_NAMES.len()];
        for k in 0..sampled {
            // Evenly spread: the k-th of `sampled` equal parts of the episodes, its first.
            let e = k * n / sampled;
            let ep = ds.read_episode_data(e)?;
            corpus::norm::each_valid_action(&ep, stats, |i, a| {
                actions[i % ACTION_NAMES.len()][bin(a, -1.0, 1.0, ACTION_BINS)] += 1;
            })
            .map_err(|e| io_err(&root, e))?;
        }
        out.push(DatasetSample {
            name: listed.name.clone(),
            group: super::group_of(&listed.entry),
            fps: ds.fps().as_f64(),
            lengths: ds.episodes.iter().map(|r| r.length).collect(),
            sampled,
            actions,
        });
    }
    Ok(out)
}

/// The bin of `v` among `bins` equal bins over `[lo, hi]`, values beyond the ends (and NaN) in
/// the edge bins.
fn bin(v: f64, lo: f64, hi: f64, bins: usize) -> usize {
    let width = (hi - lo) / bins as f64;
    if width > 0.0 && v.is_finite() {
        ((v - lo) / width).floor().clamp(0.0, (bins - 1) as f64) as usize
    } else {
        0
    }
}

/// Counts of `values` in `bins` equal bins over `[lo, hi]`, values beyond the ends (and NaN)
/// in the edge bins.
pub fn histogram(values: impl Iterator<Item = f64>, lo: f64, hi: f64, bins: usize) -> Vec<u64> {
    let mut counts = vec![0u64; bins.max(1)];
    for v in values {
        counts[bin(v, lo, hi, bins.max(1))] += 1;
    }
    counts
}

/// The range and number of bins of an episode-length histogram: one bin per length when the
/// lengths take fewer than [`LENGTH_BINS`] values (padded to at least five, so the axis reads),
/// else [`LENGTH_BINS`] equal bins from the shortest to the longest.
pub fn length_bins(lengths: &[u64]) -> (f64, f64, usize) {
    let lo = lengths.iter().copied().min().unwrap_or(0);
    let hi = lengths.iter().copied().max().unwrap_or(0);
    let values = hi.saturating_sub(lo).saturating_add(1);
    if values < LENGTH_BINS as u64 {
        let values = values as usize;
        let pad = 5usize.saturating_sub(values).div_ceil(2);
        let (lo, hi) = (lo as f64 - 0.5 - pad as f64, hi as f64 + 0.5 + pad as f64);
        (lo, hi, values + 2 * pad)
    } else {
        (lo as f64, hi as f64, LENGTH_BINS)
    }
}

/// One picture: its size in pixels and how to draw it on any plotters backend.
trait Picture {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> String {
    format!("drawing failed: {e}")
}

/// Registers the bundled font under the family every picture names (once per process).
pub(super) fn font() -> Result<(), String> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok()
            && plotters::style::register_font(FAMILY, FontStyle::Bold, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the bundled DejaVu Sans is not a readable font".to_string())
    }
}

/// Writes `picture` as `DIR/STEM.svg` and `DIR/STEM.png`; returns both paths.
fn write(picture: &impl Picture, dir: &Path, stem: &str) -> Result<[PathBuf; 2], BuildError> {
    font().map_err(|e| io_err(dir, e))?;
    let (w, h) = picture.size();
    let svg_path = dir.join(format!("{stem}.svg"));
    let mut svg = String::new();
    {
        let area = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        picture.draw(&area).map_err(|e| io_err(&svg_path, e))?;
        area.present().map_err(|e| io_err(&svg_path, drawing(e)))?;
    }
    lerobot::writer::write_atomic(&svg_path, svg.as_bytes()).map_err(|e| io_err(&svg_path, e))?;

    let png_path = dir.join(format!("{stem}.png"));
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let area = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        picture.draw(&area).map_err(|e| io_err(&png_path, e))?;
        area.present().map_err(|e| io_err(&png_path, drawing(e)))?;
    }
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &rgb,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| io_err(&png_path, e))?;
    lerobot::writer::write_atomic(&png_path, &png).map_err(|e| io_err(&png_path, e))?;
    Ok([svg_path, png_path])
}

/// Draws the pictures of [`PICTURES`] into `dir` (without `samples`, the composition only);
/// returns the files written.
pub fn write_all(
    report: &Report,
    samples: Option<&[DatasetSample]>,
    mode: NormMode,
    dir: &Path,
) -> Result<Vec<PathBuf>, BuildError> {
    let mut files = Vec::new();
    files.extend(write(&Composition { report }, dir, PICTURES[0].0)?);
    let Some(samples) = samples else {
        return Ok(files);
    };
    files.extend(write(&Lengths { report, samples }, dir, PICTURES[1].0)?);
    files.extend(write(
        &Actions {
            report,
            samples,
            mode,
        },
        dir,
        PICTURES[2].0,
    )?);
    Ok(files)
}

pub(super) fn text_style(size: u32) -> TextStyle<'static> {
    // plotters' ab_glyph rasteriser places each glyph at `size / 2 + top` truncated toward zero:
    // at an odd size that lifts a glyph above the baseline (a decimal point) one pixel against a
    // glyph reaching above it (a digit), and "1.6" reads "1·6". At an even size every glyph
    // keeps the baseline.
    TextStyle::from((FAMILY, size + size % 2).into_font())
}

/// One bar of a bar chart: label, value, colour, the text beside the bar.
struct Bar {
    label: String,
    value: f64,
    colour: RGBColor,
    note: String,
}

/// Horizontal bars, the first at the top, each labelled on the left and annotated on its right.
fn bars<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    bars: &[Bar],
    label_width: u32,
    counts: bool,
) -> Result<(), String> {
    let n = bars.len();
    let max = bars
        .iter()
        .map(|b| b.value)
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    // Room on the right for the longest note.
    let max = if max > 0.0 && (max * 1.45).is_finite() {
        max * 1.45
    } else {
        1.0
    };
    // Ticks with the digits their spacing needs; counts only at whole numbers.
    let digits = if counts || max >= 10.0 {
        0
    } else {
        (-(max / 5.0).log10().floor()).clamp(0.0, 6.0) as usize
    };
    let tick = |v: &f64| {
        if counts && v.fract() != 0.0 {
            String::new()
        } else {
            format!("{v:.digits$}")
        }
    };
    // Row i (from the top) spans [n - 1 - i, n - i] of the y axis, which counts from the bottom.
    let rows = n.max(1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(caption, text_style(15))
        .margin(8)
        .x_label_area_size(24)
        .y_label_area_size(label_width)
        .build_cartesian_2d(0f64..max, 0f64..rows)
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(0)
        .x_label_formatter(&tick)
        .x_labels(5)
        .label_style(text_style(12))
        .draw()
        .map_err(drawing)?;
    let top = |i: usize| rows - i as f64;
    chart
        .draw_series(bars.iter().enumerate().map(|(i, b)| {
            let mut r = Rectangle::new([(0.0, top(i) - 1.0), (b.value, top(i))], b.colour.filled());
            r.set_margin(3, 3, 0, 0);
            r
        }))
        .map_err(drawing)?;
    chart
        .draw_series(bars.iter().enumerate().map(|(i, b)| {
            Text::new(
                format!(" {}", b.note),
                (b.value, top(i) - 0.5),
                text_style(12).pos(Pos::new(HPos::Left, VPos::Center)),
            )
        }))
        .map_err(drawing)?;
    // Each row's label left of the axis, at its bar's height.
    let (bx, by) = area.get_base_pixel();
    for (i, b) in bars.iter().enumerate() {
        let (x, y) = chart.backend_coord(&(0.0, top(i) - 0.5));
        area.draw_text(
            &b.label,
            &text_style(12).pos(Pos::new(HPos::Right, VPos::Center)),
            (x - bx - 6, y - by),
        )
        .map_err(drawing)?;
    }
    Ok(())
}

/// Hours and trajectories per dataset (top) and per group (bottom).
struct Composition<'a> {
    report: &'a Report,
}

const ROW: u32 = 24;
const TITLE: u32 = 40;

impl Composition<'_> {
    fn label_width(&self) -> u32 {
        let longest = self
            .report
            .datasets
            .iter()
            .map(|d| d.name.chars().count())
            .chain(self.report.groups.iter().map(|g| g.0.chars().count()))
            .max()
            .unwrap_or(0);
        (longest as u32 * 8 + 16).clamp(90, 320)
    }

    /// The height of a bar panel of `n` rows.
    fn panel(n: usize) -> u32 {
        n as u32 * ROW + 70
    }
}

impl Picture for Composition<'_> {
    fn size(&self) -> (u32, u32) {
        let h =
            TITLE + Self::panel(self.report.datasets.len()) + Self::panel(self.report.groups.len());
        (2 * (self.label_width() + 330), h)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let r = self.report;
        area.fill(&WHITE).map_err(drawing)?;
        let total_h: f64 = r.datasets.iter().map(|d| d.hours).sum();
        let total_e: u64 = r.datasets.iter().map(|d| d.episodes).sum();
        let body = area
            .titled(
                &format!(
                    "{}: {} h, {total_e} trajectories",
                    r.mixture,
                    hours(total_h)
                ),
                text_style(18),
            )
            .map_err(drawing)?;
        let (top, bottom) = body.split_vertically(Self::panel(r.datasets.len()));
        let (w, _) = body.dim_in_pixel();
        let label_width = self.label_width();
        let datasets_hours: Vec<Bar> = r
            .datasets
            .iter()
            .map(|d| Bar {
                label: d.name.clone(),
                value: d.hours,
                colour: colour(r, &d.group),
                note: format!("{} h", hours(d.hours)),
            })
            .collect();
        let datasets_traj: Vec<Bar> = r
            .datasets
            .iter()
            .map(|d| Bar {
                label: d.name.clone(),
                value: d.episodes as f64,
                colour: colour(r, &d.group),
                note: d.episodes.to_string(),
            })
            .collect();
        let groups_hours: Vec<Bar> = r
            .groups
            .iter()
            .map(|(g, _, h)| Bar {
                label: g.clone(),
                value: *h,
                colour: colour(r, g),
                note: format!("{} h ({:.1}%)", hours(*h), super::pct(*h, total_h)),
            })
            .collect();
        let groups_traj: Vec<Bar> = r
            .groups
            .iter()
            .map(|(g, e, _)| Bar {
                label: g.clone(),
                value: *e as f64,
                colour: colour(r, g),
                note: e.to_string(),
            })
            .collect();
        let (tl, tr) = top.split_horizontally(w / 2);
        bars(
            &tl,
            "hours per dataset",
            &datasets_hours,
            label_width,
            false,
        )?;
        bars(
            &tr,
            "trajectories per dataset",
            &datasets_traj,
            label_width,
            true,
        )?;
        let (bl, br) = bottom.split_horizontally(w / 2);
        bars(&bl, "hours per group", &groups_hours, label_width, false)?;
        bars(
            &br,
            "trajectories per group",
            &groups_traj,
            label_width,
            true,
        )?;
        Ok(())
    }
}

/// One histogram of episode lengths per dataset, in a grid.
struct Lengths<'a> {
    report: &'a Report,
    samples: &'a [DatasetSample],
}

const LENGTH_COLUMNS: usize = 3;
const LENGTH_PANEL: (u32, u32) = (400, 240);

impl Picture for Lengths<'_> {
    fn size(&self) -> (u32, u32) {
        let n = self.samples.len().max(1);
        let cols = n.min(LENGTH_COLUMNS);
        let rows = n.div_ceil(cols);
        (
            cols as u32 * LENGTH_PANEL.0,
            TITLE + rows as u32 * LENGTH_PANEL.1,
        )
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(drawing)?;
        let body = area
            .titled("Episode lengths (frames) per dataset", text_style(18))
            .map_err(drawing)?;
        let n = self.samples.len().max(1);
        let cols = n.min(LENGTH_COLUMNS);
        let panels = body.split_evenly((n.div_ceil(cols), cols));
        for (s, panel) in self.samples.iter().zip(&panels) {
            let (lo, hi, bins) = length_bins(&s.lengths);
            let counts = histogram(s.lengths.iter().map(|&l| l as f64), lo, hi, bins);
            let top = counts.iter().copied().max().unwrap_or(0).max(1);
            let top = top + top / 10 + 1;
            let mut sorted = s.lengths.clone();
            sorted.sort_unstable();
            let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0);
            let caption = format!(
                "{}: {} episodes, median {median} ({:.1} s)",
                s.name,
                s.lengths.len(),
                median as f64 / s.fps.max(1e-9)
            );
            let mut chart = ChartBuilder::on(panel)
                .caption(caption, text_style(13))
                .margin(8)
                .x_label_area_size(22)
                .y_label_area_size(36)
                .build_cartesian_2d(lo..hi, 0u64..top)
                .map_err(drawing)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(5)
                .y_labels(top.min(5) as usize)
                .x_label_formatter(&|v| format!("{v:.0}"))
                .label_style(text_style(11))
                .draw()
                .map_err(drawing)?;
            let width = (hi - lo) / bins as f64;
            let fill = colour(self.report, &s.group).filled();
            chart
                .draw_series(
                    counts
                        .iter()
                        .enumerate()
                        .filter(|(_, &c)| c > 0)
                        .map(|(i, &c)| {
                            let x = lo + i as f64 * width;
                            let mut r = Rectangle::new([(x, 0), (x + width, c)], fill);
                            r.set_margin(0, 0, 1, 1);
                            r
                        }),
                )
                .map_err(drawing)?;
        }
        Ok(())
    }
}

/// A grid of histograms: a row per dataset, a column per action slot.
struct Actions<'a> {
    report: &'a Report,
    samples: &'a [DatasetSample],
    mode: NormMode,
}

const ACTION_PANEL: (u32, u32) = (100, 74);
const ACTION_LABELS: u32 = 170;

impl Picture for Actions<'_> {
    fn size(&self) -> (u32, u32) {
        (
            ACTION_LABELS + ACTION_NAMES.len() as u32 * ACTION_PANEL.0,
            TITLE + 16 + self.samples.len().max(1) as u32 * ACTION_PANEL.1,
        )
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(drawing)?;
        let mode = match self.mode {
            NormMode::Dataset => "each dataset's q01/q99, clipped",
            NormMode::Embodiment => "per embodiment tag, as VLAFlow",
            NormMode::Corpus => "the corpus-wide q01/q99, clipped",
        };
        let body = area
            .titled(
                &format!(
                    "Valid actions after the trainer's normalisation ({mode}), over [-1, 1], \
                     each histogram scaled to its tallest bin; up to {ACTION_EPISODES} episodes \
                     per dataset"
                ),
                text_style(15),
            )
            .map_err(drawing)?;
        let body = body.margin(16, 0, 0, 0);
        let (labels, grid) = body.split_horizontally(ACTION_LABELS);
        let n = self.samples.len().max(1);
        let label_cells = labels.split_evenly((n, 1));
        let cells = grid.split_evenly((n, ACTION_NAMES.len()));
        for (d, s) in self.samples.iter().enumerate() {
            let cell = &label_cells[d];
            let (_, h) = cell.dim_in_pixel();
            cell.draw_text(&s.name, &text_style(13), (8, h as i32 / 2 - 14))
                .map_err(drawing)?;
            cell.draw_text(
                &format!("{}, {} of {} ep.", s.group, s.sampled, s.lengths.len()),
                &text_style(11).color(&GREY),
                (8, h as i32 / 2 + 4),
            )
            .map_err(drawing)?;
            let fill = colour(self.report, &s.group).filled();
            for (slot, counts) in s.actions.iter().enumerate() {
                let panel = &cells[d * ACTION_NAMES.len() + slot];
                let mut chart = ChartBuilder::on(panel)
                    .caption(ACTION_NAMES[slot], text_style(10))
                    .margin(3)
                    .x_label_area_size(14)
                    .build_cartesian_2d(-1f64..1f64, 0f64..1f64)
                    .map_err(drawing)?;
                chart
                    .configure_mesh()
                    .disable_mesh()
                    .x_labels(3)
                    .x_label_formatter(&|v| format!("{v:.0}"))
                    .label_style(text_style(10))
                    .draw()
                    .map_err(drawing)?;
                if counts.iter().all(|&c| c == 0) {
                    chart
                        .draw_series(std::iter::once(Text::new(
                            "no values",
                            (0.0, 0.5),
                            text_style(10)
                                .color(&GREY)
                                .pos(Pos::new(HPos::Center, VPos::Center)),
                        )))
                        .map_err(drawing)?;
                    continue;
                }
                let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
                let width = 2.0 / ACTION_BINS as f64;
                chart
                    .draw_series(counts.iter().enumerate().filter(|(_, &c)| c > 0).map(
                        |(i, &c)| {
                            let x = -1.0 + i as f64 * width;
                            // Each panel scaled to its tallest bin.
                            Rectangle::new([(x, 0.0), (x + width, c as f64 / top)], fill)
                        },
                    ))
                    .map_err(drawing)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bottom row of each glyph of `text` drawn at `size` (columns of dark pixels between
    /// blank ones).
    fn glyph_bottoms(text: &str, size: u32) -> Vec<u32> {
        let (w, h) = (120u32, 40u32);
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        {
            let area = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
            area.draw_text(text, &text_style(size), (4, 4))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        let dark = |x: u32, y: u32| rgb[((y * w + x) * 3) as usize] < 128;
        let mut bottoms = Vec::new();
        let mut current: Option<u32> = None;
        for x in 0..w {
            match (0..h).rev().find(|&y| dark(x, y)) {
                Some(y) => current = Some(current.map_or(y, |c| c.max(y))),
                None => bottoms.extend(current.take()),
            }
        }
        bottoms
    }

    #[test]
    fn a_decimal_point_sits_on_the_baseline_at_every_size_the_pictures_use() {
        font().unwrap_or_else(|e| panic!("{e}"));
        for size in [12, 13, 15] {
            let b = glyph_bottoms("1.1", size);
            assert_eq!(b.len(), 3, "{size}: {b:?}");
            assert_eq!(b[1], b[0], "{size}: the point is off the baseline: {b:?}");
        }
    }
}
