//! What a user opens: `oxemix report`'s pictures and page, read back element by element (one bar
//! per dataset and group, one histogram per dataset and per dataset and action slot, the PNGs
//! the SVGs' size, the page referencing them), and `oxemix view`'s MP4 decoded frame by frame.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use common::{ok, run_oxemix as oxemix};
use lerobot::LeRobotDataset;
use oxemix::corpus::report::charts;
use oxemix::manifest::mapping::ACTION_NAMES;

/// The rectangles and texts of an SVG, in drawing order.
#[derive(Debug, Clone, PartialEq)]
enum El {
    Rect(Rect),
    Text(String),
}

#[derive(Debug, Clone, PartialEq)]
struct Rect {
    fill: String,
    x: f64,
    y: f64,
    width: f64,
    height: f64,
}

fn attr<'a>(tag: &'a str, name: &str) -> &'a str {
    let key = format!(" {name}=\"");
    let at = tag
        .find(&key)
        .unwrap_or_else(|| panic!("no {name} in <{tag}>"))
        + key.len();
    &tag[at..at + tag[at..].find('"').unwrap()]
}

fn elements(svg: &str) -> Vec<El> {
    let mut out = Vec::new();
    let mut rest = svg;
    while let Some(i) = rest.find('<') {
        rest = &rest[i + 1..];
        let end = rest.find('>').unwrap();
        let tag = &rest[..end];
        if tag.starts_with("rect ") {
            let num = |name: &str| attr(tag, name).parse::<f64>().unwrap();
            out.push(El::Rect(Rect {
                fill: attr(tag, "fill").to_string(),
                x: num("x"),
                y: num("y"),
                width: num("width"),
                height: num("height"),
            }));
        } else if tag.starts_with("text ") {
            let close = rest.find("</text>").unwrap();
            let text = rest[end + 1..close].trim();
            out.push(El::Text(
                text.replace("&lt;", "<")
                    .replace("&gt;", ">")
                    .replace("&amp;", "&"),
            ));
        }
    }
    out
}

/// The SVG's declared size.
fn svg_size(svg: &str) -> (u32, u32) {
    let tag = &svg[..svg.find('>').unwrap()];
    (
        attr(tag, "width").parse().unwrap(),
        attr(tag, "height").parse().unwrap(),
    )
}

/// The bars of a picture: every filled rectangle but the white background.
fn bars(els: &[El]) -> Vec<Rect> {
    els.iter()
        .filter_map(|e| match e {
            El::Rect(r) if r.fill != "#FFFFFF" => Some(r.clone()),
            _ => None,
        })
        .collect()
}

/// Asserts `sizes` are proportional to `values` (the largest to the largest), to a pixel or two.
fn assert_proportional(what: &str, sizes: &[f64], values: &[f64]) {
    assert_eq!(sizes.len(), values.len(), "{what}");
    let smax = sizes.iter().copied().fold(0.0, f64::max);
    let vmax = values.iter().copied().fold(0.0, f64::max);
    for (s, v) in sizes.iter().zip(values) {
        assert!(
            (s - smax * v / vmax).abs() <= 2.0,
            "{what}: {s} px for {v} (the largest {smax} px for {vmax}); all {sizes:?} for {values:?}"
        );
    }
}

fn position(els: &[El], from: usize, pred: impl Fn(&str) -> bool) -> Option<usize> {
    els.iter()
        .enumerate()
        .skip(from)
        .find(|(_, e)| matches!(e, El::Text(t) if pred(t)))
        .map(|(i, _)| i)
}

#[test]
fn the_report_draws_every_dataset_and_slot_and_its_page_shows_them() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    let out = dir.path().join("pictures");
    let printed = ok(oxemix(&[
        "report",
        corpus.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let report = oxemix::corpus::report::report(&corpus).unwrap();
    assert_eq!(report.datasets.len(), 5, "{printed}");
    let colour = |g: &str| charts::colour_hex(&report, g);

    // Composition: per dataset an hours bar and a trajectories bar, then per group the same,
    // each in its group's colour and as long as its value.
    let svg = std::fs::read_to_string(out.join("report.composition.svg")).unwrap();
    let got = bars(&elements(&svg));
    let (n, g) = (report.datasets.len(), report.groups.len());
    assert_eq!(got.len(), 2 * n + 2 * g, "{got:?}");
    let mut want: Vec<String> = Vec::new();
    for _ in 0..2 {
        want.extend(report.datasets.iter().map(|d| colour(&d.group)));
    }
    for _ in 0..2 {
        want.extend(report.groups.iter().map(|(g, _, _)| colour(g)));
    }
    assert_eq!(
        got.iter().map(|b| b.fill.clone()).collect::<Vec<_>>(),
        want,
        "bar colours"
    );
    let widths = |r: std::ops::Range<usize>| got[r].iter().map(|b| b.width).collect::<Vec<_>>();
    let hours: Vec<f64> = report.datasets.iter().map(|d| d.hours).collect();
    let traj: Vec<f64> = report.datasets.iter().map(|d| d.episodes as f64).collect();
    assert_proportional("hours per dataset", &widths(0..n), &hours);
    assert_proportional("trajectories per dataset", &widths(n..2 * n), &traj);
    let group_hours: Vec<f64> = report.groups.iter().map(|x| x.2).collect();
    let group_traj: Vec<f64> = report.groups.iter().map(|x| x.1 as f64).collect();
    assert_proportional("hours per group", &widths(2 * n..2 * n + g), &group_hours);
    assert_proportional(
        "trajectories per group",
        &widths(2 * n + g..2 * n + 2 * g),
        &group_traj,
    );
    // Each panel lists its rows from the top in the manifest's order, each labelled.
    for panel in [0..n, n..2 * n, 2 * n..2 * n + g, 2 * n + g..2 * n + 2 * g] {
        let ys: Vec<f64> = got[panel].iter().map(|b| b.y).collect();
        assert!(
            ys.windows(2).all(|w| w[0] < w[1]),
            "bars not top to bottom: {ys:?}"
        );
    }
    // The row labels, read left panel first and top to bottom, name the datasets in order.
    let names: Vec<&str> = report.datasets.iter().map(|d| d.name.as_str()).collect();
    let mut placed: Vec<(f64, f64, String)> = Vec::new();
    let mut rest = svg.as_str();
    while let Some(i) = rest.find("<text ") {
        rest = &rest[i + 1..];
        let tag = &rest[..rest.find('>').unwrap()];
        let text = rest[rest.find('>').unwrap() + 1..rest.find("</text>").unwrap()].trim();
        if names.contains(&text) {
            let num = |n: &str| attr(tag, n).parse::<f64>().unwrap();
            placed.push((num("x"), num("y"), text.to_string()));
        }
    }
    placed.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let labels: Vec<&str> = placed.iter().map(|p| p.2.as_str()).collect();
    assert_eq!(
        labels,
        [names.clone(), names.clone()].concat(),
        "row labels"
    );

    // Episode lengths: a histogram per dataset under its caption, one bar per distinct length
    // (the sample's episodes take fewer lengths than the histogram has bins).
    let svg = std::fs::read_to_string(out.join("report.episode_lengths.svg")).unwrap();
    let els = elements(&svg);
    let mut from = 0;
    for d in &report.datasets {
        let ds = LeRobotDataset::open(&corpus.join(&d.name)).unwrap();
        let lengths: BTreeSet<u64> = ds.episodes.iter().map(|e| e.length).collect();
        let caption = format!("{}: {} episodes", d.name, ds.episodes.len());
        let at = position(&els, from, |t| t.starts_with(&caption))
            .unwrap_or_else(|| panic!("no histogram captioned '{caption}'"));
        let next =
            position(&els, at + 1, |t| t.contains(" episodes, median ")).unwrap_or(els.len());
        let drawn = bars(&els[at..next]);
        assert_eq!(drawn.len(), lengths.len(), "{}: {drawn:?}", d.name);
        assert!(drawn.iter().all(|b| b.fill == colour(&d.group)));
        // One bar per length, in order of length, as tall as its count.
        assert!(drawn.windows(2).all(|w| w[0].x < w[1].x), "{}", d.name);
        let counts: Vec<f64> = lengths
            .iter()
            .map(|l| ds.episodes.iter().filter(|e| e.length == *l).count() as f64)
            .collect();
        let heights: Vec<f64> = drawn.iter().map(|b| b.height).collect();
        assert_proportional(&d.name, &heights, &counts);
        from = next;
    }

    check_actions(&out, &corpus, &report, train::data::NormMode::Dataset);
    let corpus_wide = dir.path().join("corpus-wide");
    ok(oxemix(&[
        "report",
        corpus.to_str().unwrap(),
        "--out",
        corpus_wide.to_str().unwrap(),
        "--normalization",
        "corpus",
    ]));
    check_actions(
        &corpus_wide,
        &corpus,
        &report,
        train::data::NormMode::Corpus,
    );

    // Each picture also as a PNG of the SVG's size, its bars in the groups' colours.
    for (stem, _) in charts::PICTURES {
        let svg = std::fs::read_to_string(out.join(format!("{stem}.svg"))).unwrap();
        let png = image::open(out.join(format!("{stem}.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(png.dimensions(), svg_size(&svg), "{stem}");
        for (group, _, _) in &report.groups {
            let hex = colour(group);
            let rgb: Vec<u8> = (0..3)
                .map(|i| u8::from_str_radix(&hex[1 + 2 * i..3 + 2 * i], 16).unwrap())
                .collect();
            assert!(
                png.pixels().any(|p| p.0[..] == rgb[..]),
                "{stem}.png has no pixel of {group}'s {hex}"
            );
        }
    }

    // The page: the tables and every picture, as SVG linking to its PNG.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(printed.contains(&out.join("report.html").display().to_string()));
    for (stem, _) in charts::PICTURES {
        assert!(html.contains(&format!("<img src=\"{stem}.svg\"")), "{stem}");
        assert!(html.contains(&format!("href=\"{stem}.png\"")), "{stem}");
    }
    for d in &report.datasets {
        assert!(
            html.contains(&format!("<tr><td>{}</td>", d.name)),
            "{}",
            d.name
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("![Episode lengths](report.episode_lengths.svg)"),
        "{md}"
    );
}

/// Actions: per dataset its row label, then a histogram per slot under the slot's name: where the
/// dataset has valid values of the slot, one bar per non-empty bin of its normalised values
/// (worked out here from every episode), as tall as the bin's count; "no values" otherwise.
fn check_actions(
    out: &Path,
    corpus: &Path,
    report: &oxemix::corpus::report::Report,
    mode: train::data::NormMode,
) {
    let svg = std::fs::read_to_string(out.join("report.actions.svg")).unwrap();
    let els = elements(&svg);
    let norm = train::data::Normalization::open(corpus, mode).unwrap();
    let mut from = 0;
    for d in &report.datasets {
        let stats = norm.get(&d.name).unwrap();
        let ds = LeRobotDataset::open(&corpus.join(&d.name)).unwrap();
        assert!(
            ds.num_episodes() <= charts::ACTION_EPISODES,
            "the sample is read whole"
        );
        let mut want = vec![vec![0u64; charts::ACTION_BINS]; ACTION_NAMES.len()];
        for e in 0..ds.num_episodes() {
            let ep = ds.read_episode_data(e).unwrap();
            let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
            for i in 0..ep.length * ACTION_NAMES.len() {
                let slot = i % ACTION_NAMES.len();
                if m.values.get_f64(i) != 0.0 && stats.has(slot) {
                    let v = stats.normalize(slot, a.values.get_f64(i));
                    let b = (((v + 1.0) / 2.0 * charts::ACTION_BINS as f64).floor() as i64)
                        .clamp(0, charts::ACTION_BINS as i64 - 1);
                    want[slot][b as usize] += 1;
                }
            }
        }
        from = position(&els, from, |t| t == d.name).unwrap_or_else(|| panic!("no row {}", d.name));
        for (slot, name) in ACTION_NAMES.iter().enumerate() {
            let at = position(&els, from, |t| t == *name)
                .unwrap_or_else(|| panic!("{}: no histogram of {name}", d.name));
            let next = position(&els, at + 1, |t| {
                ACTION_NAMES.contains(&t) || report.datasets.iter().any(|x| x.name == t)
            })
            .unwrap_or(els.len());
            let panel = &els[at..next];
            let drawn = bars(panel);
            let counts: Vec<f64> = want[slot]
                .iter()
                .filter(|&&c| c > 0)
                .map(|&c| c as f64)
                .collect();
            let what = format!("{mode:?} {} {name}", d.name);
            if counts.is_empty() {
                assert!(drawn.is_empty(), "{what}: bars of no values");
                assert!(panel.contains(&El::Text("no values".into())), "{what}");
            } else {
                assert!(drawn
                    .iter()
                    .all(|b| b.fill == charts::colour_hex(report, &d.group)));
                assert!(drawn.windows(2).all(|w| w[0].x < w[1].x), "{what}");
                let heights: Vec<f64> = drawn.iter().map(|b| b.height).collect();
                assert_proportional(&what, &heights, &counts);
                // The sample's MCAP recordings move: normalised with their own statistics,
                // each of their slots but the gripper spreads over more than one bar (one
                // spike is what a bad mapping looks like).
                let own = mode == train::data::NormMode::Dataset;
                assert!(
                    !own || d.name != "mcap_example" || slot == 13 || counts.len() > 1,
                    "{what}: one spike, {counts:?}"
                );
            }
            from = at + 1;
        }
    }
}

/// Mean absolute difference of two RGB images of the same size.
fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn view_writes_each_frame_of_the_episode_with_its_camera_and_actions() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    let dataset = corpus.join("bridge_orig");
    let ds = LeRobotDataset::open(&dataset).unwrap();
    let pos = ds
        .episodes
        .iter()
        .position(|e| e.episode_index == 1)
        .unwrap();
    let camera = ds.read_camera(pos, "observation.images.primary").unwrap();
    let mp4 = dir.path().join("views/bridge_1.mp4");
    let printed = ok(oxemix(&[
        "view",
        dataset.to_str().unwrap(),
        "--episode",
        "1",
        "--out",
        mp4.to_str().unwrap(),
        "--json",
    ]));
    let summary: serde_json::Value = serde_json::from_str(&printed).unwrap();
    let n = ds.episodes[pos].length as usize;
    assert_eq!(summary["frames"], n);

    let mut reader = video::Mp4Reader::open(&mp4).unwrap();
    let info = reader.info().clone();
    assert_eq!(info.codec, "h264");
    assert_eq!(
        (info.width, info.height),
        (
            summary["width"].as_u64().unwrap() as u32,
            summary["height"].as_u64().unwrap() as u32
        )
    );
    let frames = reader.decode_range(0.0, 1e9).unwrap();
    assert_eq!(frames.len(), n, "one MP4 frame per episode frame");

    // The camera sits at the top, scaled by a whole factor: shrunk back, each frame is the
    // episode's frame (up to the codec's loss) and matches no other frame as well.
    let (cw, ch) = (camera.width as usize, camera.height as usize);
    let w = info.width as usize;
    let scale = (w / cw).min(360 / ch);
    let x0 = (w - cw * scale) / 2;
    let shrunk = |rgb: &[u8]| -> Vec<u8> {
        let mut out = Vec::with_capacity(cw * ch * 3);
        for y in 0..ch {
            for x in 0..cw {
                let at = ((y * scale + scale / 2) * w + x0 + x * scale + scale / 2) * 3;
                out.extend_from_slice(&rgb[at..at + 3]);
            }
        }
        out
    };
    for (i, f) in frames.iter().enumerate() {
        let shown = shrunk(&f.rgb);
        let own = mean_diff(&shown, camera.frame(i));
        assert!(
            own < 12.0,
            "frame {i}: differs from its camera frame by {own}"
        );
        for j in (0..n).filter(|&j| j != i) {
            let other = mean_diff(&shown, camera.frame(j));
            assert!(own <= other, "frame {i} looks more like frame {j}");
        }
    }
    // Below the camera the charts move with the frame (the cursor and the values).
    let below = (ch * scale + 70) * w * 3;
    assert!(mean_diff(&frames[0].rgb[below..], &frames[n - 1].rgb[below..]) > 0.1);

    // Asked for what is not there, it says what is.
    let bad = oxemix(&[
        "view",
        dataset.to_str().unwrap(),
        "--episode",
        "99",
        "--out",
        dir.path().join("x.mp4").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("no episode 99"),
        "{err}"
    );
    assert!(err.contains("episodes 0 to"), "{err}");
    let bad = oxemix(&[
        "view",
        dataset.to_str().unwrap(),
        "--camera",
        "observation.images.nope",
        "--out",
        dir.path().join("x.mp4").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("observation.images.nope"),
        "{err}"
    );
    assert!(
        !dir.path().join("x.mp4").exists()
            && !Path::new(&format!("{}.partial", dir.path().join("x.mp4").display())).exists()
    );
}

/// A corpus the pictures cannot read (a dataset's statistics gone) still gets its tables and
/// composition, with a warning naming what is missing, and a page that shows only what was drawn;
/// a quarantine line's text reaches the page escaped.
#[test]
fn a_corpus_without_what_the_pictures_read_still_gets_its_tables() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    std::fs::remove_file(corpus.join("droid/meta/oxemix_stats.json")).unwrap();
    std::fs::write(
        corpus.join("droid/meta/oxemix_quarantine.jsonl"),
        "{\"episode\": \"<script>\", \"origin\": \"<b>x</b>\", \"reason\": \"a & b\"}\n",
    )
    .unwrap();
    let manifest = corpus.join("oxemix.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    for d in m["datasets"].as_array_mut().unwrap() {
        if d["name"] == "droid" {
            d["quarantined"] = 1.into();
        }
    }
    std::fs::write(&manifest, m.to_string()).unwrap();
    let out = oxemix(&["report", corpus.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("drawing the composition only") && err.contains("oxemix_stats.json"),
        "{err}"
    );
    assert!(corpus.join("report.composition.png").is_file());
    assert!(!corpus.join("report.actions.svg").exists());
    let html = std::fs::read_to_string(corpus.join("report.html")).unwrap();
    assert!(html.contains("report.composition.svg") && !html.contains("report.actions.svg"));
    assert!(
        !html.contains("<script>") && !html.contains("<b>"),
        "{html}"
    );
    assert!(
        html.contains("&lt;b&gt;x&lt;/b&gt;") && html.contains("a &amp; b"),
        "{html}"
    );
}
