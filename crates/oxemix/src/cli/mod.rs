//! One file per subcommand: each turns its arguments into one library call and prints what it
//! made. What they share (the writer's encoding flags, the thread pool, a dataset table) is here.

pub(crate) mod bench;
pub(crate) mod build;
pub(crate) mod convert;
pub(crate) mod export;
pub(crate) mod fetch;
pub(crate) mod init;
pub(crate) mod inspect;
pub(crate) mod latents;
pub(crate) mod merge;
pub(crate) mod progress;
pub(crate) mod push;
pub(crate) mod report;
pub(crate) mod train;
pub(crate) mod validate;
pub(crate) mod verbalize;
pub(crate) mod view;

use clap::Args;
use lerobot::writer::WriterOptions;
use video::{Codec, EncoderConfig};

/// Video and file settings of the LeRobot writer (defaults: lerobot's).
#[derive(Args, Clone)]
pub(crate) struct Encoding {
    /// Camera codec: av1 (libsvtav1) or h264 (libx264).
    #[arg(long, default_value = "av1")]
    codec: Codec,
    /// Constant rate factor (lower: better quality, larger files).
    #[arg(long, default_value_t = 30)]
    crf: u32,
    /// SVT-AV1 preset.
    #[arg(long, default_value_t = 12)]
    preset: u32,
    /// Keyframe interval in frames (lerobot: 2).
    #[arg(long, default_value_t = 2)]
    gop: u32,
    /// Roll data parquet files over at this size.
    #[arg(long, default_value_t = 100.0)]
    data_file_size_mb: f64,
    /// Roll video files over at this size.
    #[arg(long, default_value_t = 200.0)]
    video_file_size_mb: f64,
}

impl Encoding {
    pub(crate) fn options(&self) -> WriterOptions {
        WriterOptions {
            encoder: EncoderConfig {
                codec: self.codec,
                crf: self.crf,
                preset: self.preset,
                gop: self.gop,
                x264_preset: None,
            },
            data_files_size_in_mb: self.data_file_size_mb,
            video_files_size_in_mb: self.video_file_size_mb,
            ..WriterOptions::default()
        }
    }
}

/// A size in bytes: `1048576`, `512M`, `200G`, `1.5T` (powers of 1024).
pub(crate) fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let m: u64 = match c.to_ascii_uppercase() {
                'K' => 1 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                'B' => 1,
                _ => return Err(format!("'{s}': the unit is K, M, G or T")),
            };
            (&t[..i], m)
        }
        _ => (t, 1),
    };
    let n: f64 = num
        .parse()
        .map_err(|_| format!("'{s}' is not a size (bytes, or a number with K, M, G or T)"))?;
    if !(n.is_finite() && n >= 0.0) {
        return Err(format!("'{s}' is not a size"));
    }
    Ok((n * mult as f64) as u64)
}

/// A source given as a local path or a remote URL: the local path, or the local directory (or
/// file) that stands for the URL, its metadata fetched; with `whole`, every file fetched.
pub(crate) fn local_source(
    path: &std::path::Path,
    whole: bool,
) -> anyhow::Result<std::path::PathBuf> {
    let s = path.to_string_lossy();
    if !store::is_remote(&s) {
        return Ok(path.to_path_buf());
    }
    Ok(if s.ends_with(".mcap") {
        store::open_file(&s)?
    } else if whole {
        store::open_dir_whole(&s)?
    } else {
        store::open_dir(&s)?
    })
}

/// A value parser for one of `names`, turned into its value by `parse`: clap lists the names in
/// `--help` and the shell completions complete them.
pub(crate) fn choice<T: Clone + Send + Sync + 'static>(
    names: &'static [&'static str],
    parse: fn(&str) -> Result<T, String>,
) -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(names).try_map(move |s: String| parse(&s))
}

pub(crate) const GLOBAL_QUANTILES: &[&str] = &["merged", "min-max-of-datasets"];

pub(crate) fn parse_global_quantiles(s: &str) -> Result<oxemix::corpus::GlobalQuantiles, String> {
    match s {
        "merged" => Ok(oxemix::corpus::GlobalQuantiles::Merged),
        "min-max-of-datasets" => Ok(oxemix::corpus::GlobalQuantiles::MinMaxOfDatasets),
        _ => Err(format!("'{s}': use merged or min-max-of-datasets")),
    }
}

pub(crate) fn pool(jobs: Option<usize>) -> anyhow::Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(j) = jobs {
        b = b.num_threads(j.max(1));
    }
    Ok(b.build()?)
}

/// `noun` for a count of `n`: "episode" for one, "episodes" otherwise (an `s` plural).
pub(crate) fn plural(n: u64, noun: &str) -> String {
    if n == 1 {
        noun.to_string()
    } else {
        format!("{noun}s")
    }
}

/// `n noun`, with the noun's plural where `n` is not one: "1 episode", "6 episodes".
pub(crate) fn count(n: u64, noun: &str) -> String {
    format!("{n} {}", plural(n, noun))
}

/// ", shard I/N" for a shard of a build in several; nothing for an unsharded one.
pub(crate) fn shard_text(shard: oxemix::corpus::Shard) -> String {
    if shard.count > 1 {
        format!(", shard {}/{}", shard.index, shard.count)
    } else {
        String::new()
    }
}

pub(crate) fn print_datasets(datasets: &[oxemix::corpus::DatasetSummary]) {
    for d in datasets {
        println!(
            "  {:<28} {:>7} {:<8} {:>9} {:<6} {:>8.2} h at {} fps, {} quarantined{}{}",
            d.name,
            d.episodes,
            plural(d.episodes, "episode"),
            d.frames,
            plural(d.frames, "frame"),
            d.hours,
            d.fps,
            d.quarantined,
            filtered_text(&d.filtered),
            if d.video.copied > 0 {
                format!(
                    "; video copied for {}, encoded for {}",
                    count(d.video.copied, "episode"),
                    d.video.encoded
                )
            } else {
                String::new()
            }
        );
    }
}

static QUIET: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// `-q`: no progress unless a command's `--progress` asks for it.
pub(crate) fn set_quiet(quiet: bool) {
    QUIET.store(quiet, std::sync::atomic::Ordering::Relaxed);
}

/// What `--progress auto` means: bars on a terminal, lines when stderr is not one, nothing with
/// `--json` (whose stdout is the summary) or `-q`.
pub(crate) fn progress_mode(arg: &str, json: bool) -> &str {
    use std::io::IsTerminal;
    match arg {
        "auto" if json || QUIET.load(std::sync::atomic::Ordering::Relaxed) => "off",
        "auto" if std::io::stderr().is_terminal() => "bar",
        "auto" => "plain",
        other => other,
    }
}

/// `--progress` and `--progress-interval` of the commands that run long.
#[derive(Args, Clone)]
pub(crate) struct ProgressArgs {
    /// Progress on stderr: bar, plain (a line every --progress-interval seconds, for logs),
    /// json (the same as JSON lines), off, or auto (a bar on a terminal, else plain; off with
    /// --json).
    #[arg(long, default_value = "auto", value_parser = ["auto", "bar", "plain", "json", "off"])]
    progress: String,
    /// Seconds between progress lines (--progress plain or json).
    #[arg(long, default_value_t = 30.0)]
    progress_interval: f64,
}

impl ProgressArgs {
    /// What the flags ask for, `json` being whether stdout carries a JSON summary.
    pub(crate) fn mode(&self, json: bool) -> anyhow::Result<progress::Mode> {
        use progress::Mode;
        if !(self.progress_interval.is_finite() && self.progress_interval > 0.0) {
            anyhow::bail!("--progress-interval is a number of seconds > 0");
        }
        let lines = |json| Mode::Lines {
            every: std::time::Duration::from_secs_f64(self.progress_interval),
            json,
        };
        Ok(match progress_mode(&self.progress, json) {
            "bar" => Mode::Bar,
            "plain" => lines(false),
            "json" => lines(true),
            _ => Mode::Off,
        })
    }

    /// The report the command's library call makes: to the observer the flags ask for.
    pub(crate) fn report(&self, json: bool) -> anyhow::Result<oxemix::corpus::progress::Report> {
        Ok(progress::report(self.mode(json)?))
    }
}

/// `, N filtered (reason n, ...)`, or nothing when no episode was filtered.
pub(crate) fn filtered_text(filtered: &std::collections::BTreeMap<String, u64>) -> String {
    let n: u64 = filtered.values().sum();
    if n == 0 {
        return String::new();
    }
    let parts: Vec<String> = filtered.iter().map(|(r, c)| format!("{r} {c}")).collect();
    format!(", {n} filtered ({})", parts.join(", "))
}
