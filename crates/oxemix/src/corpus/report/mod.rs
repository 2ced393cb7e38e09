//! `oxemix report`: what a corpus is made of, as the paper shows it: hours and trajectories per
//! source dataset and per group (DROID, OXE, OXE-AugE, RoboCOIN) as markdown and HTML tables,
//! what was filtered and quarantined, and the pictures of [`charts`] (the composition, episode
//! lengths, normalised actions).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use corpus::lists::Shown;

use crate::corpus::{io_err, BuildError, CorpusManifest, CORPUS_MANIFEST};
use corpus::DatasetEntry;

pub mod charts;
pub mod view;

#[derive(Debug, Clone, Serialize)]
pub struct ReportRow {
    pub name: String,
    pub group: String,
    pub episodes: u64,
    pub frames: u64,
    pub hours: f64,
    pub probability: f64,
    pub quarantined: u64,
    /// Episodes the mixture's filters left out, per reason.
    pub filtered: BTreeMap<String, u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub mixture: String,
    pub datasets: Vec<ReportRow>,
    /// Per group: (episodes, hours), in order of first appearance.
    pub groups: Vec<(String, u64, f64)>,
    /// Per dataset with quarantined episodes: up to five (episode, origin, reason) examples.
    pub quarantine: BTreeMap<String, Vec<Shown>>,
}

/// The largest count (episodes, frames, quarantined) and the most hours a dataset of
/// `oxemix.json` may claim: far above any real dataset (OXE has about 10^8 frames), and low
/// enough that the totals of a million datasets fit.
pub const MAX_COUNT: u64 = 1 << 40;
pub const MAX_HOURS: f64 = 1e9;

/// Reads a corpus's `oxemix.json` and quarantine lists.
pub fn report(corpus: &Path) -> Result<Report, BuildError> {
    let path = corpus.join(CORPUS_MANIFEST);
    let v = CorpusManifest::read(corpus)?;
    let bad = |what: &str| io_err(&path, format!("'{what}' is missing or malformed"));
    // Counts and hours are claims of the file: bounded, so the totals cannot overflow (and
    // plotters is never handed an infinite axis).
    let count = |n: u64, what: &str| {
        if n <= MAX_COUNT {
            Ok(n)
        } else {
            Err(io_err(
                &path,
                format!("'{what}' is missing, malformed or above {MAX_COUNT}"),
            ))
        }
    };
    let real = |h: f64, what: &str, max: f64| {
        if h.is_finite() && (0.0..=max).contains(&h) {
            Ok(h)
        } else {
            Err(io_err(
                &path,
                format!("'{what}' is missing, malformed or not a number from 0 to {max}"),
            ))
        }
    };
    let mut datasets = Vec::new();
    let mut groups: Vec<(String, u64, f64)> = Vec::new();
    let mut quarantine = BTreeMap::new();
    for listed in crate::corpus::listed_datasets(corpus, &v)? {
        let d = &listed.entry;
        let name = listed.name.clone();
        let group = group_of(d);
        let row = ReportRow {
            episodes: count(d.episodes, "episodes")?,
            frames: count(d.frames, "frames")?,
            hours: real(d.hours, "hours", MAX_HOURS)?,
            probability: real(d.probability, "probability", 1.0)?,
            quarantined: count(d.quarantined, "quarantined")?,
            filtered: {
                if d.filtered.values().any(|&n| n > MAX_COUNT) {
                    return Err(bad("filtered"));
                }
                d.filtered.clone()
            },
            name: name.clone(),
            group: group.clone(),
        };
        match groups.iter_mut().find(|g| g.0 == group) {
            Some(g) => {
                g.1 += row.episodes;
                g.2 += row.hours;
            }
            None => groups.push((group, row.episodes, row.hours)),
        }
        if let Some(dir) = &listed.root {
            let examples = corpus::lists::show_quarantine(dir, 5)?;
            if !examples.is_empty() {
                quarantine.insert(name, examples);
            }
        }
        datasets.push(row);
    }
    Ok(Report {
        mixture: v.mixture.clone(),
        datasets,
        groups,
        quarantine,
    })
}

impl Report {
    /// The quarantine's examples, one line each: `DATASET episode N: ORIGIN: REASON` (or
    /// `episodes A to B` for a range).
    fn quarantine_lines(&self) -> Vec<String> {
        let mut lines = Vec::new();
        for (name, examples) in &self.quarantine {
            for e in examples {
                let e = match e {
                    Shown::Listed(e) => e,
                    Shown::AsWritten(text) => {
                        lines.push(format!("{name}: {text}"));
                        continue;
                    }
                };
                let which = match e.through {
                    Some(b) if b > e.episode.saturating_add(1) => {
                        format!("episodes {} to {}", e.episode, b - 1)
                    }
                    _ => format!("episode {}", e.episode),
                };
                lines.push(format!("{name} {which}: {}: {}", e.origin, e.reason));
            }
        }
        lines
    }

    /// The composition as markdown tables, linking the pictures `pictures` (stem, caption; of
    /// [`charts::PICTURES`]).
    pub fn markdown(&self, pictures: &[(&str, &str)]) -> String {
        let mut s = String::new();
        let total_h: f64 = self.datasets.iter().map(|d| d.hours).sum();
        let total_e: u64 = self.datasets.iter().map(|d| d.episodes).sum();
        let _ = writeln!(s, "# Corpus {}\n", md(&self.mixture));
        let _ = writeln!(s, "| group | trajectories | hours | share of hours |");
        let _ = writeln!(s, "|---|---:|---:|---:|");
        for (g, e, h) in &self.groups {
            let _ = writeln!(
                s,
                "| {} | {e} | {} | {:.1}% |",
                md(g),
                hours(*h),
                pct(*h, total_h)
            );
        }
        let _ = writeln!(
            s,
            "| **total** | **{total_e}** | **{total_h:.2}** | 100% |\n"
        );
        let _ = writeln!(
            s,
            "| dataset | group | trajectories | frames | hours | sampling p | quarantined | filtered |"
        );
        let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|");
        for d in &self.datasets {
            let filtered: Vec<String> = d
                .filtered
                .iter()
                .map(|(r, n)| format!("{n} {}", md(r)))
                .collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.4} | {} | {} |",
                md(&d.name),
                md(&d.group),
                d.episodes,
                d.frames,
                hours(d.hours),
                d.probability,
                d.quarantined,
                if filtered.is_empty() {
                    "0".to_string()
                } else {
                    filtered.join(", ")
                }
            );
        }
        let mut filtered: BTreeMap<&str, u64> = BTreeMap::new();
        for d in &self.datasets {
            for (r, n) in &d.filtered {
                *filtered.entry(r.as_str()).or_default() += n;
            }
        }
        if !filtered.is_empty() {
            let _ = writeln!(s, "\n## Filtered\n");
            let _ = writeln!(
                s,
                "The mixture's filters left out (each episode with its reason in the dataset's \
                 `{}`):\n",
                crate::corpus::FILTERED_PATH
            );
            for (r, n) in &filtered {
                let _ = writeln!(s, "- {}: {n} episode(s)", md(r));
            }
        }
        let _ = writeln!(s, "\n## Pictures\n");
        for (stem, caption) in pictures {
            let _ = writeln!(s, "![{caption}]({stem}.svg)");
        }
        let q: u64 = self.datasets.iter().map(|d| d.quarantined).sum();
        let _ = writeln!(s, "\n## Quarantine\n");
        if q == 0 {
            let _ = writeln!(s, "No episode was left out.");
        } else {
            let _ = writeln!(s, "{q} episode(s) left out.\n");
            for line in self.quarantine_lines() {
                let _ = writeln!(s, "- {}", md(&line));
            }
        }
        s
    }

    /// The report as one HTML page: the tables of [`Report::markdown`] and the pictures
    /// `pictures` (stem, caption; of [`charts::PICTURES`]) as SVG, each linking to its PNG, which
    /// sit beside it.
    pub fn html(&self, pictures: &[(&str, &str)]) -> String {
        let mut s = String::new();
        let total_h: f64 = self.datasets.iter().map(|d| d.hours).sum();
        let total_e: u64 = self.datasets.iter().map(|d| d.episodes).sum();
        let title = format!("Corpus {}", escape(&self.mixture));
        let _ = writeln!(
            s,
            "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{title}</title>\n\
             <style>body{{font-family:sans-serif;margin:2em;max-width:110em}}\
             table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:.25em .6em}}\
             td.n{{text-align:right}}img{{max-width:100%;border:1px solid #eee}}</style>\n</head>\n<body>\n<h1>{title}</h1>"
        );
        let _ = writeln!(
            s,
            "<table>\n<tr><th>group</th><th>trajectories</th><th>hours</th><th>share of hours</th></tr>"
        );
        for (g, e, h) in &self.groups {
            let _ = writeln!(
                s,
                "<tr><td>{}</td><td class=\"n\">{e}</td><td class=\"n\">{}</td><td class=\"n\">{:.1}%</td></tr>",
                escape(g),
                hours(*h),
                pct(*h, total_h)
            );
        }
        let _ = writeln!(
            s,
            "<tr><th>total</th><th class=\"n\">{total_e}</th><th class=\"n\">{total_h:.2}</th><th class=\"n\">100%</th></tr>\n</table>"
        );
        let _ = writeln!(
            s,
            "<table>\n<tr><th>dataset</th><th>group</th><th>trajectories</th><th>frames</th><th>hours</th>\
             <th>sampling p</th><th>quarantined</th><th>filtered</th></tr>"
        );
        for d in &self.datasets {
            let filtered: u64 = d.filtered.values().sum();
            let _ = writeln!(
                s,
                "<tr><td>{}</td><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td>\
                 <td class=\"n\">{:.4}</td><td class=\"n\">{}</td><td class=\"n\">{filtered}</td></tr>",
                escape(&d.name),
                escape(&d.group),
                d.episodes,
                d.frames,
                hours(d.hours),
                d.probability,
                d.quarantined
            );
        }
        s.push_str("</table>\n");
        for (stem, caption) in pictures {
            let _ = writeln!(
                s,
                "<figure>\n<a href=\"{stem}.png\"><img src=\"{stem}.svg\" alt=\"{caption}\"></a>\n\
                 <figcaption>{caption} (<a href=\"{stem}.png\">PNG</a>)</figcaption>\n</figure>"
            );
        }
        let q: u64 = self.datasets.iter().map(|d| d.quarantined).sum();
        let _ = writeln!(s, "<h2>Quarantine</h2>");
        if q == 0 {
            let _ = writeln!(s, "<p>No episode was left out.</p>");
        } else {
            let _ = writeln!(s, "<p>{q} episode(s) left out.</p>\n<ul>");
            for line in self.quarantine_lines() {
                let _ = writeln!(s, "<li>{}</li>", escape(&line));
            }
            s.push_str("</ul>\n");
        }
        s.push_str("</body>\n</html>\n");
        s
    }
}

/// A corpus manifest entry's group, `other` where it names none.
fn group_of(entry: &DatasetEntry) -> String {
    match entry.group.as_str() {
        "" => "other".to_string(),
        g => g.to_string(),
    }
}

/// Hours with enough digits to be worth reading at any scale.
fn hours(h: f64) -> String {
    if h >= 10.0 {
        format!("{h:.1}")
    } else if h >= 0.1 {
        format!("{h:.2}")
    } else {
        format!("{h:.4}")
    }
}

fn pct(x: f64, total: f64) -> f64 {
    if total > 0.0 {
        100.0 * x / total
    } else {
        0.0
    }
}

/// Text from the corpus (names, groups, origins, quarantine reasons) as literal markdown: on
/// one line, with the punctuation that makes code, emphasis, links and table cells
/// backslash-escaped and HTML's `&`, `<`, `>` as entities, so a name cannot break a table,
/// start a link or inject markup. An underscore inside a word (`bridge_orig`) starts no
/// emphasis and is left as it is.
fn md(s: &str) -> String {
    let chars: Vec<char> = s.chars().collect();
    let word = |i: Option<usize>| {
        i.and_then(|i| chars.get(i))
            .is_some_and(|c| c.is_alphanumeric())
    };
    let mut out = String::with_capacity(s.len());
    for (i, &c) in chars.iter().enumerate() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '_' if word(i.checked_sub(1)) && word(Some(i + 1)) => out.push(c),
            '\\' | '`' | '*' | '_' | '[' | ']' | '|' | '~' => {
                out.push('\\');
                out.push(c);
            }
            c if c.is_control() => out.push(' '),
            c => out.push(c),
        }
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::md;

    /// Names that would break a table row, open a link or inject HTML come through literal;
    /// ordinary dataset names are left as they are.
    #[test]
    fn corpus_text_is_literal_markdown() {
        assert_eq!(md("bridge_orig"), "bridge_orig");
        assert_eq!(md("a | b"), "a \\| b");
        assert_eq!(md("<img src=x>"), "&lt;img src=x&gt;");
        assert_eq!(md("[x](http://e)"), "\\[x\\](http://e)");
        assert_eq!(md("_em_ *b* `c`"), "\\_em\\_ \\*b\\* \\`c\\`");
        assert_eq!(md("two\nlines"), "two lines");
        assert_eq!(md("a\\|"), "a\\\\\\|");
    }
}
