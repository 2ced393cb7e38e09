//! Hostile and broken inputs through the real binary: names and paths read back from a corpus or a
//! source's metadata never reach outside the directories the user named, a full disk stops a build
//! instead of quarantining good episodes, and a second writer is refused. Every command runs with
//! a time limit and an address-space limit (the safety net), and its peak resident memory, read by
//! `wait4`, must stay under a stated bound.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// What any one hostile case may take.
const CASE_SECONDS: u64 = 120;
/// What all the hostile cases of this file may take together.
const SUITE_SECONDS: u64 = 900;
/// The address-space limit each command runs under (a safety net: an unbounded allocation fails
/// there instead of taking the machine).
const ADDRESS_SPACE: &str = "6000000000";
/// The peak resident memory a command may reach on these small inputs.
const PEAK_RSS_MB: i64 = 1500;

struct Run {
    code: i32,
    stderr: String,
    peak_rss_mb: i64,
}

/// Runs the binary under `prlimit --as`, with a time limit, and reads its peak resident memory.
// The child is reaped by wait4 below, which is how its rusage is read.
#[allow(clippy::zombie_processes)]
fn oxemix(args: &[&str]) -> Run {
    static SUITE: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    let suite = *SUITE.get_or_init(Instant::now);
    assert!(
        suite.elapsed() < Duration::from_secs(SUITE_SECONDS),
        "the hostile-input suite ran past {SUITE_SECONDS} s"
    );
    let mut child = Command::new("prlimit")
        .arg(format!("--as={ADDRESS_SPACE}"))
        .arg(env!("CARGO_BIN_EXE_oxemix"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("prlimit (util-linux) runs the binary");
    let pid = child.id() as libc::pid_t;
    let stderr = child.stderr.take().expect("piped");
    let reader = std::thread::spawn(move || std::io::read_to_string(stderr).unwrap_or_default());
    let start = Instant::now();
    let (status, rusage) = loop {
        let mut status = 0;
        // SAFETY: a zeroed rusage is a valid out-parameter; `pid` is our own child.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break (status, usage);
        }
        assert!(r == 0, "wait4 failed");
        if start.elapsed() > Duration::from_secs(CASE_SECONDS) {
            let _ = child.kill();
            panic!("oxemix {args:?} ran past {CASE_SECONDS} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = reader.join().unwrap();
    assert!(
        libc::WIFEXITED(status),
        "oxemix {args:?} died of signal {} (a panic or an abort): {stderr}",
        libc::WTERMSIG(status)
    );
    let code = libc::WEXITSTATUS(status);
    assert!(
        [0, 1, 2].contains(&code),
        "oxemix {args:?} exited {code}: {stderr}"
    );
    let run = Run {
        code,
        stderr,
        peak_rss_mb: rusage.ru_maxrss / 1024,
    };
    assert!(
        run.peak_rss_mb < PEAK_RSS_MB,
        "oxemix {args:?} reached {} MB resident",
        run.peak_rss_mb
    );
    run
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A tree of files outside everything a command was given, to check nothing in it changes.
fn sentinel(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::create_dir_all(dir.join("deeper")).unwrap();
    std::fs::write(dir.join("keep.txt"), b"not yours").unwrap();
    std::fs::write(dir.join("deeper/metrics.jsonl"), b"{\"mine\": 1}\n").unwrap();
    common::tree(dir)
}

/// The bundled sample's Bridge and RT-1 datasets, built once per test binary.
fn small_corpus() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let dir = tempfile::tempdir().unwrap().keep();
            let out = dir.join("corpus");
            common::build(
                &common::repo().join("manifests/sample.toml"),
                Some("bridge_rt_1"),
                &out,
                true,
            );
            out
        })
        .clone()
}

fn edit_manifest(corpus: &Path, edit: impl FnOnce(&mut Value)) {
    let path = corpus.join("oxemix.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn a_corpus_naming_datasets_outside_itself_changes_nothing_outside_it() {
    let t = tempfile::tempdir().unwrap();
    let victim = t.path().join("victim");
    let before = sentinel(&victim);
    let hostile = [
        "../victim".to_string(),
        victim.display().to_string(),
        "../../victim".to_string(),
        ".oxemix".to_string(),
        "oxemix.json".to_string(),
        "meta".to_string(),
    ];
    for (i, name) in hostile.iter().enumerate() {
        let corpus = t.path().join(format!("corpus{i}"));
        common::copy_dir(&small_corpus(), &corpus);
        let untouched = common::tree(&corpus);
        edit_manifest(&corpus, |v| {
            v["datasets"][0]["name"] = Value::String(name.clone());
            v["datasets"][0]["path"] = Value::String(name.clone());
        });
        let merged = t.path().join(format!("merged{i}"));
        let run_dir = t.path().join(format!("run{i}"));
        for args in [
            vec!["verbalize", "--corpus", s(&corpus)],
            vec!["report", s(&corpus)],
            vec!["merge", s(&corpus), "--out", s(&merged)],
            vec![
                "latents",
                "--corpus",
                s(&corpus),
                "--weights",
                &format!(
                    "{}/tests/fixtures/latents/two_tubelets/model.safetensors",
                    common::repo().display()
                ),
                "--dtype",
                "f32",
            ],
            vec![
                "train",
                "--corpus",
                s(&corpus),
                "--out",
                s(&run_dir),
                "--steps",
                "1",
                "--paradigm",
                "wpi",
            ],
        ] {
            let r = oxemix(&args);
            assert_eq!(
                r.code, 2,
                "{args:?} with dataset name {name:?}: {}",
                r.stderr
            );
            assert!(
                r.stderr.contains("datasets[0]"),
                "{args:?}: the error names the entry: {}",
                r.stderr
            );
            assert_eq!(common::tree(&victim), before, "{args:?} changed {name:?}");
        }
        // The corpus itself is as it was, but for the edited manifest.
        let mut now = common::tree(&corpus);
        let mut was = untouched.clone();
        now.remove("oxemix.json");
        was.remove("oxemix.json");
        assert_eq!(now, was, "a refused command changed the corpus ({name:?})");
        assert!(!t.path().join("created").exists());
    }
}

/// A dataset listed twice in `oxemix.json` (by name, or under another name with the same
/// directory) is refused by every command that reads the list, and the corpus stays byte for
/// byte as it was: `verbalize` once emptied such a dataset's files (its hard-link fallback copied
/// each file onto a link of itself).
#[test]
fn a_dataset_listed_twice_is_refused_and_loses_nothing() {
    let t = tempfile::tempdir().unwrap();
    for (i, rename) in [None, Some("bridge_again")].into_iter().enumerate() {
        let corpus = t.path().join(format!("corpus{i}"));
        common::copy_dir(&small_corpus(), &corpus);
        edit_manifest(&corpus, |v| {
            let mut twin = v["datasets"][0].clone();
            if let Some(name) = rename {
                twin["name"] = Value::String(name.into());
            }
            v["datasets"].as_array_mut().unwrap().push(twin);
        });
        let untouched = common::tree(&corpus);
        let merged = t.path().join(format!("merged{i}"));
        let run_dir = t.path().join(format!("run{i}"));
        for args in [
            vec!["verbalize", "--corpus", s(&corpus)],
            vec!["report", s(&corpus)],
            vec!["merge", s(&corpus), "--out", s(&merged)],
            vec![
                "train",
                "--corpus",
                s(&corpus),
                "--out",
                s(&run_dir),
                "--steps",
                "1",
                "--paradigm",
                "pi",
            ],
        ] {
            let r = oxemix(&args);
            assert_eq!(r.code, 2, "{args:?} ({rename:?}): {}", r.stderr);
            assert!(
                r.stderr.contains("datasets[2]") && r.stderr.contains("listed once"),
                "{args:?}: the error names the entry: {}",
                r.stderr
            );
            assert_eq!(
                common::tree(&corpus),
                untouched,
                "{args:?} changed the corpus ({rename:?})"
            );
        }
    }
}

/// Corpus statistics that are null for a slot with valid values (a hand-edited or truncated
/// `oxemix.json`): `verbalize` once panicked clamping to NaN bounds; it now refuses, naming the
/// data file, the row and the slot, and the datasets are as they were.
#[test]
fn verbalize_refuses_statistics_missing_for_a_slot_with_data() {
    let t = tempfile::tempdir().unwrap();
    for (i, edit) in [
        |v: &mut Value| v["stats"]["action"]["q01"][7] = Value::Null,
        |v: &mut Value| {
            v["stats"]["action"]["q99"]
                .as_array_mut()
                .unwrap()
                .truncate(2);
        },
    ]
    .into_iter()
    .enumerate()
    {
        let corpus = t.path().join(format!("corpus{i}"));
        common::copy_dir(&small_corpus(), &corpus);
        edit_manifest(&corpus, edit);
        let datasets = |c: &Path| {
            common::tree(c)
                .into_iter()
                .filter(|(k, _)| !k.starts_with(".") && k.contains('/'))
                .collect::<BTreeMap<_, _>>()
        };
        let untouched = datasets(&corpus);
        let r = oxemix(&["verbalize", "--corpus", s(&corpus)]);
        assert_ne!(r.code, 0, "{}", r.stderr);
        assert!(
            r.stderr.contains("action slot") && r.stderr.contains("no finite q01"),
            "{}",
            r.stderr
        );
        assert!(
            r.stderr.contains(".parquet"),
            "names the file: {}",
            r.stderr
        );
        assert_eq!(datasets(&corpus), untouched);
    }
}

/// A group name in `oxemix.json` carrying a table separator, a link and HTML: report.md shows it
/// literally (the HTML page and the SVGs escape it already), so the table keeps its columns.
#[test]
fn report_md_shows_names_from_the_corpus_literally() {
    let t = tempfile::tempdir().unwrap();
    let corpus = t.path().join("corpus");
    common::copy_dir(&small_corpus(), &corpus);
    let hostile = "OXE | <script>x</script> [a](http://e)";
    edit_manifest(&corpus, |v| {
        v["datasets"][0]["group"] = Value::String(hostile.into());
    });
    let out = t.path().join("report");
    let r = oxemix(&["report", s(&corpus), "--out", s(&out)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(!md.contains("<script>") && !md.contains("[a]("), "{md}");
    let row = md
        .lines()
        .find(|l| l.contains("&lt;script&gt;") && !l.contains("sampling"))
        .unwrap_or_else(|| panic!("{md}"));
    let cells = row.replace("\\|", "").matches('|').count();
    assert!(cells == 5 || cells == 9, "{row}");
}

/// A rosbag2 `metadata.yaml` naming one `.mcap` 20,000 times (once 4 GB and an abort: each
/// entry was read again and every message kept), and one naming a FIFO (once a hang: it was
/// read without a check that it is a file). Both are refused naming metadata.yaml.
#[test]
fn rosbag2_metadata_naming_a_file_again_or_a_fifo_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let bag = t.path().join("bag");
    common::copy_dir(&common::repo().join("tests/fixtures/rosbag2/whole"), &bag);
    let meta = bag.join("metadata.yaml");
    let text = std::fs::read_to_string(&meta).unwrap();
    let many = "- whole.mcap\n".repeat(20_000);
    let line = text.lines().find(|l| l.contains("- whole.mcap")).unwrap();
    let pad = &line[..line.len() - line.trim_start().len()];
    let many: String = many.lines().map(|l| format!("{pad}{l}\n")).collect();
    std::fs::write(&meta, text.replace(&format!("{line}\n"), &many)).unwrap();
    let r = oxemix(&["inspect", s(&bag)]);
    assert_ne!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("metadata.yaml") && r.stderr.contains("listed twice"),
        "{}",
        r.stderr
    );
    std::fs::write(&meta, &text).unwrap();
    std::fs::remove_file(bag.join("whole.mcap")).unwrap();
    let fifo = std::ffi::CString::new(s(&bag.join("whole.mcap"))).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o644) }, 0);
    let r = oxemix(&["inspect", s(&bag)]);
    assert_ne!(r.code, 0, "{}", r.stderr);
    assert!(r.stderr.contains("not a regular file"), "{}", r.stderr);
}

/// `report` on an `oxemix.json` of 20,000 datasets (once 3.1 GB and a 868x960228 picture):
/// the tables, no pictures, in bounded memory. And counts or hours no dataset has (u64::MAX
/// episodes, 1e308 hours, which overflowed the totals and gave plotters an infinite axis)
/// are refused naming the field.
#[test]
fn report_bounds_what_oxemix_json_claims() {
    let t = tempfile::tempdir().unwrap();
    let corpus = t.path().join("corpus");
    common::copy_dir(&small_corpus(), &corpus);
    let path = corpus.join("oxemix.json");
    let original: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut many = original.clone();
    let template = many["datasets"][0].clone();
    let list = many["datasets"].as_array_mut().unwrap();
    for i in 0..20_000 {
        let mut d = template.clone();
        d["name"] = Value::String(format!("ghost_{i}"));
        d["path"] = Value::Null;
        list.push(d);
    }
    std::fs::write(&path, many.to_string()).unwrap();
    let out = t.path().join("many");
    let r = oxemix(&["report", s(&corpus), "--out", s(&out)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(r.stderr.contains("tables only"), "{}", r.stderr);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| ghost_19999 |"));
    assert!(!out.join("report.composition.png").exists());
    for (field, value, says) in [
        ("episodes", serde_json::json!(u64::MAX), "'episodes'"),
        ("hours", serde_json::json!(1e308), "'hours'"),
        ("hours", serde_json::json!(-1.0), "'hours'"),
        ("probability", serde_json::json!(7.0), "'probability'"),
    ] {
        let mut v = original.clone();
        v["datasets"][0][field] = value;
        std::fs::write(&path, v.to_string()).unwrap();
        let r = oxemix(&["report", s(&corpus), "--out", s(&t.path().join(field))]);
        assert_eq!(r.code, 2, "{field}: {}", r.stderr);
        assert!(
            r.stderr.contains(says) && r.stderr.contains("oxemix.json"),
            "{}",
            r.stderr
        );
    }
}

/// A dataset whose action has 300 values (a hand's joints, a whole-body robot): `view` once
/// made a frame taller than the encoder takes and failed with the encoder's opaque error; it
/// now draws the first values and says how many there are.
#[test]
fn view_draws_a_very_wide_action_in_its_first_values() {
    use oxemix::bench::synthetic::{self, SyntheticSpec};
    let t = tempfile::tempdir().unwrap();
    let spec = SyntheticSpec {
        frames: 12,
        cameras: vec!["observation.images.primary".into()],
        height: 48,
        width: 64,
        state_dim: 4,
    };
    let mut ep = synthetic::episode(&spec, 0);
    let wide: Vec<f32> = (0..12 * 300).map(|i| (i % 97) as f32 / 97.0).collect();
    ep.numeric
        .insert("action".into(), lerobot::Column::f32(300, wide));
    ep.numeric.remove("mask.action");
    let root = t.path().join("wide");
    let ds_spec =
        lerobot::writer::DatasetSpec::from_episode(&ep, video::FrameRate::whole(10).unwrap(), None);
    lerobot::writer::write_dataset(&root, ds_spec, Default::default(), &[ep]).unwrap();
    let out = t.path().join("wide.mp4");
    let r = oxemix(&[
        "view",
        s(&root),
        "--episode",
        "0",
        "--out",
        s(&out),
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr
            .contains("the action has 300 values; the first 70 are drawn"),
        "{}",
        r.stderr
    );
    assert!(video::Mp4Reader::open(&out).is_ok());
}

/// Two `view`s of one episode into one --out at once: each writes its own partial file (they
/// once shared `OUT.partial`, so one wrote into the other's), both finish, and the video is
/// whole.
#[test]
fn two_views_into_one_out_at_once_both_finish() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("v.mp4");
    let dataset = small_corpus().join("bridge_orig");
    let spawn = || {
        Command::new(env!("CARGO_BIN_EXE_oxemix"))
            .args(["view", s(&dataset), "--episode", "0", "--out", s(&out)])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(), spawn());
    for child in [a, b] {
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let mut reader = video::Mp4Reader::open(&out).unwrap();
    assert!(!reader.decode_range(0.0, 1e9).unwrap().is_empty());
    let left: Vec<_> = std::fs::read_dir(t.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(
        left,
        vec![std::ffi::OsString::from("v.mp4")],
        "no partial left"
    );
}

/// Shards whose `oxemix.json` claims u64::MAX quarantined, filtered and copied-video counts:
/// `merge` sums them without overflowing (a debug build once panicked) and finishes.
#[test]
fn merge_sums_counts_a_shard_claims_without_overflow() {
    let t = tempfile::tempdir().unwrap();
    let mixture = common::repo().join("manifests/sample.toml");
    let shards: Vec<PathBuf> = (0..2).map(|i| t.path().join(format!("shard{i}"))).collect();
    for (i, shard) in shards.iter().enumerate() {
        let r = oxemix(&[
            "build",
            "--manifest",
            s(&mixture),
            "--mixture",
            "bridge_rt_1",
            "--out",
            s(shard),
            "--shard",
            &format!("{i}/2"),
        ]);
        assert_eq!(r.code, 0, "{}", r.stderr);
    }
    for shard in &shards {
        edit_manifest(shard, |v| {
            for d in v["datasets"].as_array_mut().unwrap() {
                d["quarantined"] = u64::MAX.into();
                d["filtered"] = serde_json::json!({"unsuccessful": u64::MAX});
                d["video"] = serde_json::json!({"copied": u64::MAX, "encoded": u64::MAX});
            }
        });
    }
    let merged = t.path().join("merged");
    let r = oxemix(&["merge", s(&shards[0]), s(&shards[1]), "--out", s(&merged)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("oxemix.json")).unwrap())
            .unwrap();
    for d in m["datasets"].as_array().unwrap() {
        assert_eq!(d["quarantined"], u64::MAX, "saturated, not wrapped: {d}");
        assert_eq!(d["filtered"]["unsuccessful"], u64::MAX, "{d}");
    }
}

#[test]
fn a_new_training_run_never_replaces_a_file_it_did_not_write() {
    let t = tempfile::tempdir().unwrap();
    let corpus = t.path().join("corpus");
    common::copy_dir(&small_corpus(), &corpus);
    common::small_latents(&corpus);
    let run = t.path().join("someone-elses-dir");
    let before = sentinel(&run);
    let args = |out: &Path| {
        let mut a: Vec<String> = [
            "train",
            "--corpus",
            s(&corpus),
            "--out",
            s(out),
            "--steps",
            "1",
            "--paradigm",
            "wpi",
            "--dim",
            "32",
            "--heads",
            "2",
            "--depth",
            "1",
            "--context-depth",
            "1",
            "--batch",
            "2",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        a.push("--json".into());
        a
    };
    let r = oxemix(&args(&run).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("is not empty"), "{}", r.stderr);
    assert_eq!(common::tree(&run), before);
    // The same command in a new directory trains, and leaves no lock behind.
    let fresh = t.path().join("fresh");
    let r = oxemix(&args(&fresh).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(!fresh.join(lerobot::files::LOCK_FILE).exists());
    crafted_run_configs_are_refused_before_a_model_is_built(t.path(), &fresh);
    corpus_and_run_files_under_mutation(t.path(), &fresh);
}

/// A small deterministic generator for the mutations below (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation of a file's bytes: bit flips, a truncation, a zeroed run, or (for JSON) one
/// number, string or list somewhere in it replaced by a value no writer produces.
fn mutate(rng: &mut Rng, data: &[u8]) -> Vec<u8> {
    let mut d = data.to_vec();
    match rng.below(4) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(d.len());
                d[i] ^= 1 << rng.below(8);
            }
        }
        1 => d.truncate(rng.below(d.len() + 1)),
        2 => {
            let i = rng.below(d.len());
            let end = (i + 1 + rng.below(64)).min(d.len());
            d[i..end].fill(b'0');
        }
        _ => {
            let Ok(mut v) = serde_json::from_slice::<Value>(data) else {
                return d;
            };
            let extremes = [
                serde_json::json!(u64::MAX),
                serde_json::json!(i64::MIN),
                serde_json::json!(1e308),
                serde_json::json!(-1),
                serde_json::json!(0),
                Value::Null,
                serde_json::json!("\u{0}../../x"),
                serde_json::json!([]),
                serde_json::json!([1e308, -1e308]),
                serde_json::json!({}),
            ];
            let pick = extremes[rng.below(extremes.len())].clone();
            // A random walk down from the root, as a JSON pointer; that node is replaced.
            let mut pointer = String::new();
            let mut node = &v;
            for _ in 0..1 + rng.below(6) {
                let (step, next) = match node {
                    Value::Object(m) if !m.is_empty() => {
                        let (k, x) = m.iter().nth(rng.below(m.len())).unwrap();
                        (k.replace('~', "~0").replace('/', "~1"), x)
                    }
                    Value::Array(a) if !a.is_empty() => {
                        let i = rng.below(a.len());
                        (i.to_string(), &a[i])
                    }
                    _ => break,
                };
                pointer.push('/');
                pointer.push_str(&step);
                node = next;
            }
            *v.pointer_mut(&pointer).unwrap() = pick;
            d = serde_json::to_vec(&v).unwrap();
        }
    }
    d
}

/// Runs `read` on `runs` mutations of the file at `path` (restored after), in this process:
/// each must return, never panic (debug builds check every overflow).
fn mutations_never_panic(path: &Path, runs: usize, seed: u64, read: impl Fn()) {
    let original = std::fs::read(path).unwrap();
    let mut rng = Rng(seed);
    for run in 0..runs {
        let bad = mutate(&mut rng, &original);
        std::fs::write(path, &bad).unwrap();
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(&read)).is_err() {
            let keep = path.with_extension(format!("panicked.{run}"));
            std::fs::write(&keep, &bad).unwrap();
            panic!(
                "{}: mutation {run} (seed {seed}) panicked: kept as {}",
                path.display(),
                keep.display()
            );
        }
    }
    std::fs::write(path, original).unwrap();
}

/// The corpus's own files and the run and weight configs, mutated: `oxemix.json` through the
/// report and the trainer's normalisation, a dataset's `oxemix_stats.json`, a rosbag2
/// `metadata.yaml`, a run's `config.json` (with its checkpoint) and a V-JEPA 2 `config.json`.
fn corpus_and_run_files_under_mutation(dir: &Path, run: &Path) {
    let corpus = dir.join("mutated-corpus");
    common::copy_dir(&small_corpus(), &corpus);
    let readers = || {
        let _ = oxemix::corpus::report::report(&corpus);
        let _ = train::data::Normalization::open(&corpus, train::data::NormMode::Dataset);
        let _ = train::data::Normalization::open(&corpus, train::data::NormMode::Corpus);
    };
    mutations_never_panic(&corpus.join("oxemix.json"), 400, 1, readers);
    let stats = std::fs::read_dir(&corpus)
        .unwrap()
        .flatten()
        .map(|e| e.path().join("meta/oxemix_stats.json"))
        .find(|p| p.is_file())
        .unwrap();
    mutations_never_panic(&stats, 200, 2, readers);
    let bag = dir.join("mutated-bag");
    common::copy_dir(&common::repo().join("tests/fixtures/rosbag2/split"), &bag);
    mutations_never_panic(&bag.join("metadata.yaml"), 400, 3, || {
        let _ = ingest::mcap::rosbag2::files(&bag);
    });
    let crafted = dir.join("mutated-run");
    common::copy_dir(run, &crafted);
    mutations_never_panic(&crafted.join("config.json"), 300, 4, || {
        let _ = train::run::load_run(&crafted, &candle_core::Device::Cpu);
    });
    let weights = dir.join("mutated-weights");
    std::fs::create_dir_all(&weights).unwrap();
    let config = weights.join("config.json");
    std::fs::write(
        &config,
        serde_json::to_vec(&latents::Config::vit_large()).unwrap(),
    )
    .unwrap();
    mutations_never_panic(&config, 400, 5, || {
        if let Ok(c) = latents::Config::from_json_file(&config) {
            let _ = (c.head_dim(), c.mlp_hidden(), c.rope_segment());
        }
    });
}

/// A trained run whose `config.json` is edited: sizes beyond the bounds, sizes within them that
/// the checkpoint cannot hold, a short normalisation list. `train --eval` refuses each, naming
/// config.json or the checkpoint, before any allocation the claim would size.
fn crafted_run_configs_are_refused_before_a_model_is_built(dir: &Path, run: &Path) {
    type Edit = fn(&mut Value);
    let cases: [(&str, Edit, &str); 5] = [
        (
            "huge-patches",
            |c| {
                c["model"]["patch"] = 4096.into();
                c["model"]["image_size"] = 4096.into();
                c["model"]["context_dim"] = 16384.into();
            },
            "parameters; at most",
        ),
        (
            "huge-dim",
            |c| c["model"]["dim"] = (1u64 << 40).into(),
            "dim is",
        ),
        (
            "huge-text",
            |c| c["model"]["text_len"] = (1u64 << 40).into(),
            "text_len is",
        ),
        (
            "big-for-its-checkpoint",
            |c| {
                c["model"]["dim"] = 4096.into();
                c["model"]["context_dim"] = 4096.into();
                c["model"]["heads"] = 16.into();
            },
            "do not belong together",
        ),
        (
            "short-normalisation",
            |c| {
                let n = c["normalization"]["datasets"].as_object_mut().unwrap();
                let first = n.values_mut().next().unwrap();
                first["low"].as_array_mut().unwrap().truncate(3);
            },
            "one of each per slot",
        ),
    ];
    for (name, edit, says) in cases {
        let crafted = dir.join(name);
        common::copy_dir(run, &crafted);
        let path = crafted.join("config.json");
        let mut c: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        edit(&mut c);
        std::fs::write(&path, serde_json::to_vec(&c).unwrap()).unwrap();
        let r = oxemix(&["train", "--eval", s(&crafted)]);
        assert_ne!(r.code, 0, "{name}: {}", r.stderr);
        assert!(r.stderr.contains(says), "{name}: {}", r.stderr);
    }
}

/// V-JEPA 2 `config.json`s that would divide by zero or size an allocation from a claim are
/// refused by `latents` before the weights are opened.
#[test]
fn crafted_encoder_configs_are_refused() {
    let t = tempfile::tempdir().unwrap();
    let weights = t.path().join("model.safetensors");
    std::fs::write(&weights, b"not read").unwrap();
    let base = serde_json::to_value(latents::Config::vit_large()).unwrap();
    for (field, value, says) in [
        ("patch_size", 0u64, "patch_size is 0"),
        ("crop_size", 1 << 40, "crop_size is"),
        ("hidden_size", 1 << 40, "hidden_size is"),
        ("num_attention_heads", 7, "not a multiple"),
        ("crop_size", 250, "whole number"),
    ] {
        let mut c = base.clone();
        c[field] = value.into();
        std::fs::write(t.path().join("config.json"), c.to_string()).unwrap();
        let r = oxemix(&[
            "latents",
            "--corpus",
            s(&small_corpus()),
            "--weights",
            s(&weights),
        ]);
        assert_ne!(r.code, 0, "{field} {value}: {}", r.stderr);
        assert!(r.stderr.contains(says), "{field} {value}: {}", r.stderr);
        assert!(r.stderr.contains("config.json"), "{}", r.stderr);
    }
}

/// A copy of the lerobot-written v3.0 fixture whose info.json has `edit` applied.
fn lerobot_with(dir: &Path, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let src = dir.join("src");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &src);
    let info = src.join("meta/info.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    src
}

#[test]
fn lerobot_path_templates_that_leave_the_dataset_are_refused() {
    let t = tempfile::tempdir().unwrap();
    // Another dataset beside it, which a climbing template would read.
    let other = t.path().join("other");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &other);
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "../other/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            Box::new(|v: &mut Value| {
                v["data_path"] = Value::String(
                    "../other/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet".into(),
                )
            }),
        ),
        (
            "absolute data_path",
            Box::new(|v: &mut Value| {
                let abs = format!(
                    "{}/other/data/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.parquet",
                    v["__dir"].as_str().unwrap_or("/tmp")
                );
                v["data_path"] = Value::String(abs)
            }),
        ),
        (
            "../ in video_path",
            Box::new(|v: &mut Value| {
                v["video_path"] = Value::String(
                    "../other/videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                        .into(),
                )
            }),
        ),
        (
            "a 70000-digit width",
            Box::new(|v: &mut Value| {
                v["data_path"] = Value::String(
                    "data/chunk-{chunk_index:070000d}/file-{file_index:03d}.parquet".into(),
                )
            }),
        ),
    ];
    for (i, (what, edit)) in cases.into_iter().enumerate() {
        let case = t.path().join(format!("case{i}"));
        let dir = t.path().display().to_string();
        let src = lerobot_with(&case, |v| {
            v["__dir"] = Value::String(dir);
            edit(v);
            v.as_object_mut().unwrap().remove("__dir");
        });
        let out = case.join("out");
        let r = oxemix(&["convert", s(&src), "--out", s(&out)]);
        assert_eq!(r.code, 2, "{what}: {}", r.stderr);
        assert!(r.stderr.contains("info.json"), "{what}: {}", r.stderr);
        assert!(!out.join("meta/info.json").exists(), "{what}: converted");
        let v = oxemix(&["validate", s(&src)]);
        assert_ne!(v.code, 0, "{what}: validate passed");
    }
}

/// A camera whose info.json shape is `[]` (seen in hand-written info.json files): lerobot
/// decodes its frames without the shape, and `convert` once panicked indexing it. Its size is
/// now taken from the frames, and the output validates.
#[test]
fn a_camera_declared_without_a_shape_is_sized_from_its_frames() {
    let t = tempfile::tempdir().unwrap();
    for key in ["observation.images.wrist", "observation.images.front"] {
        let case = t.path().join(key);
        let src = lerobot_with(&case, |v| {
            v["features"][key]["shape"] = Value::Array(vec![])
        });
        let out = case.join("out");
        let r = oxemix(&["convert", s(&src), "--out", s(&out)]);
        assert_eq!(r.code, 0, "{key}: {}", r.stderr);
        let v = oxemix(&["validate", s(&out)]);
        assert_eq!(v.code, 0, "{key}: {}", v.stderr);
    }
}

#[test]
fn a_second_writer_is_refused_while_the_first_holds_the_corpus() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("corpus");
    let lock = lerobot::files::WriterLock::acquire(
        &out.join(".oxemix").join(lerobot::files::LOCK_FILE),
        "a test",
    )
    .unwrap();
    let mixture = common::repo().join("manifests/sample.toml");
    let r = oxemix(&[
        "build",
        "--manifest",
        s(&mixture),
        "--mixture",
        "bridge_rt_1",
        "--out",
        s(&out),
        "--resume",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("another oxemix process"), "{}", r.stderr);
    lock.release().unwrap();

    // A finished corpus: verbalize is refused while someone holds it, and leaves no trace after.
    let corpus = t.path().join("finished");
    common::copy_dir(&small_corpus(), &corpus);
    let before = common::tree(&corpus);
    let lock = lerobot::files::WriterLock::acquire(
        &corpus.join(".oxemix").join(lerobot::files::LOCK_FILE),
        "a test",
    )
    .unwrap();
    let r = oxemix(&["verbalize", "--corpus", s(&corpus)]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("another oxemix process"), "{}", r.stderr);
    lock.release().unwrap();
    assert!(
        !corpus.join(".oxemix").exists(),
        "the lock's directory stayed"
    );
    assert_eq!(common::tree(&corpus), before);
    let r = oxemix(&["verbalize", "--corpus", s(&corpus)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(!corpus.join(".oxemix").exists(), "verbalize left its lock");
}

#[test]
fn two_builds_started_together_on_one_output_never_mix() {
    let t = tempfile::tempdir().unwrap();
    let mixture = common::repo().join("manifests/sample.toml");
    let reference = small_corpus();
    for trial in 0..2 {
        let out = t.path().join(format!("corpus{trial}"));
        let args = |resume: bool| {
            let mut a = vec![
                "build".to_string(),
                "--manifest".into(),
                s(&mixture).into(),
                "--mixture".into(),
                "bridge_rt_1".into(),
                "--out".into(),
                s(&out).into(),
                "--strict".into(),
            ];
            if resume {
                a.push("--resume".into());
            }
            a
        };
        let first = Command::new(env!("CARGO_BIN_EXE_oxemix"))
            .args(args(false))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(150));
        let second = Command::new(env!("CARGO_BIN_EXE_oxemix"))
            .args(args(true))
            .output()
            .unwrap();
        let first = first.wait_with_output().unwrap();
        let e2 = String::from_utf8_lossy(&second.stderr);
        assert!(first.status.success(), "the first build failed");
        assert!(
            second.status.success() || e2.contains("another oxemix process"),
            "the second build failed otherwise: {e2}"
        );
        // Whatever the interleaving, the corpus is the one a single build makes.
        let mut got = common::tree(&out);
        let mut want = common::tree(&reference);
        got.remove("oxemix.json");
        want.remove("oxemix.json");
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        assert_eq!(
            got, want,
            "trial {trial}: the corpus differs from one build's"
        );
    }
}

/// Runs `script` as root in a private mount namespace (so a tmpfs it mounts vanishes with it,
/// even if the test dies). Returns its standard output.
fn in_mount_namespace(script: &str) -> String {
    let out = Command::new("unshare")
        .args(["--mount", "--propagation", "private", "sh", "-ec", script])
        .output()
        .expect("unshare (util-linux)");
    assert!(
        out.status.success(),
        "the namespace script failed (full-disk tests need root and unshare -m): {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn tree_size(root: &Path) -> u64 {
    common::tree(root).values().map(|v| v.len() as u64).sum()
}

#[test]
fn a_full_disk_stops_the_build_and_resume_finishes_every_episode() {
    let reference = small_corpus();
    let full = tree_size(&reference);
    let t = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_oxemix");
    let mixture = common::repo().join("manifests/sample.toml");
    // Space for a tenth, half and nine tenths of the finished corpus: the disk fills in prepare
    // (the parts) and, with more room, in assemble (parts and datasets side by side).
    for (i, fraction) in [0.1f64, 0.5, 0.9].into_iter().enumerate() {
        let mnt = t.path().join(format!("disk{i}"));
        let keep = t.path().join(format!("kept{i}"));
        std::fs::create_dir_all(&mnt).unwrap();
        let small = ((full as f64 * fraction) as u64 / 4096 + 1) * 4096;
        let script = format!(
            r#"
mount -t tmpfs -o size={small} tmpfs {mnt}
set +e
{bin} build --manifest {mixture} --mixture bridge_rt_1 --out {mnt}/c 2>{mnt}/../err{i}.txt
echo "first=$?"
mount -o remount,size={big} {mnt}
{bin} build --manifest {mixture} --mixture bridge_rt_1 --out {mnt}/c --resume 2>&1 >/dev/null
echo "resume=$?"
set -e
cp -a {mnt}/c {keep}
"#,
            mnt = mnt.display(),
            keep = keep.display(),
            mixture = mixture.display(),
            big = full * 8 + (64 << 20),
        );
        let said = in_mount_namespace(&script);
        let err = std::fs::read_to_string(t.path().join(format!("err{i}.txt"))).unwrap();
        assert!(said.contains("first=2"), "{fraction}: {said} {err}");
        assert!(
            err.contains("No space left on device") && err.contains("--resume"),
            "{fraction}: the error says why and what to do: {err}"
        );
        // A tenth and half fill it while parts are written, nine tenths while datasets are.
        let in_prepare = err.contains(".oxemix/parts/");
        assert_eq!(in_prepare, fraction < 0.8, "{fraction}: {err}");
        assert!(
            !err.lines().any(|l| l.starts_with("quarantined ")),
            "{fraction}: a good episode was quarantined: {err}"
        );
        assert!(said.contains("resume=0"), "{fraction}: {said}");
        let mut got = common::tree(&keep);
        let mut want = common::tree(&reference);
        got.remove("oxemix.json");
        want.remove("oxemix.json");
        assert_eq!(
            got, want,
            "{fraction}: the resumed corpus differs from an uninterrupted build"
        );
    }
}

#[test]
fn the_environment_is_set_only_at_start_up() {
    // std::env::set_var races with getenv in FFmpeg's threads: one call, in video::init_process,
    // which main calls first.
    let mut found = Vec::new();
    for f in common::files(&common::repo().join("crates")) {
        if f.extension().is_some_and(|e| e == "rs")
            && !f.components().any(|c| c.as_os_str() == "tests")
        {
            let text = std::fs::read_to_string(&f).unwrap();
            for (n, line) in text.lines().enumerate() {
                if line.contains("set_var(") && !line.trim_start().starts_with("//") {
                    found.push(format!("{}:{}", f.display(), n + 1));
                }
            }
        }
    }
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("crates/video/src/lib.rs"), "{found:?}");
    let main = std::fs::read_to_string(common::repo().join("crates/oxemix/src/main.rs")).unwrap();
    let body = &main[main.find("fn main()").unwrap()..];
    let first_call = body.lines().nth(1).unwrap_or_default().to_string()
        + body.lines().nth(2).unwrap_or_default();
    assert!(first_call.contains("video::init_process()"), "{first_call}");
}

/// The bundled Bridge-shaped RLDS fixture (written by TFDS) copied to `dir`, with episode 1 of
/// its first shard rewritten by `edit` (a tf.train.Example, re-framed with valid CRCs, so only
/// what `edit` did is wrong with it).
fn bridge_with(dir: &Path, edit: impl FnOnce(&mut ingest::rlds::example::Example)) -> PathBuf {
    use ingest::rlds::tfrecord::{encode_record, TfRecordReader};
    use prost::Message;
    let src = dir.join("bridge_like");
    common::copy_dir(
        &common::repo().join("tests/fixtures/rlds/bridge_like"),
        &src,
    );
    let shard = src.join("bridge_like-train.tfrecord-00000-of-00003");
    let bytes = std::fs::read(&shard).unwrap();
    let mut out = Vec::new();
    let mut edit = Some(edit);
    for (i, rec) in TfRecordReader::new(&bytes[..]).enumerate() {
        let rec = rec.unwrap();
        let mut data = rec.data;
        if i == 1 {
            let mut ex = ingest::rlds::example::Example::decode(&data[..]).unwrap();
            (edit.take().unwrap())(&mut ex);
            data = ex.encode_to_vec();
        }
        out.extend(encode_record(&data));
    }
    std::fs::write(&shard, out).unwrap();
    src
}

/// The bytes list of `key` in an Example.
fn bytes_of<'a>(ex: &'a mut ingest::rlds::example::Example, key: &str) -> &'a mut Vec<Vec<u8>> {
    use ingest::rlds::example::Kind;
    let f = ex
        .features
        .as_mut()
        .unwrap()
        .feature
        .get_mut(key)
        .unwrap_or_else(|| panic!("no feature {key}"));
    match f.kind.as_mut() {
        Some(Kind::BytesList(b)) => &mut b.value,
        _ => panic!("{key} is not a bytes list"),
    }
}

/// Sets the frame size a baseline JPEG's SOF0 header claims (the pixels stay as they are).
fn claim_jpeg_size(jpeg: &mut [u8], height: u16, width: u16) {
    let sof = jpeg
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("a baseline JPEG");
    jpeg[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    jpeg[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
}

#[test]
fn one_hostile_rlds_episode_among_good_ones_is_the_only_one_quarantined() {
    type Edit = Box<dyn FnOnce(&mut ingest::rlds::example::Example)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "a JPEG whose header claims 16384 x 16384",
            Box::new(|ex| {
                claim_jpeg_size(
                    &mut bytes_of(ex, "steps/observation/image_0")[0],
                    16384,
                    16384,
                )
            }),
            "16384",
        ),
        (
            "a JPEG smaller than the declared shape",
            Box::new(|ex| {
                claim_jpeg_size(&mut bytes_of(ex, "steps/observation/image_1")[1], 32, 32)
            }),
            "32",
        ),
        (
            "an instruction that is not UTF-8",
            Box::new(|ex| {
                for t in bytes_of(ex, "steps/language_instruction").iter_mut() {
                    *t = b"pick \xff\xfe up".to_vec();
                }
            }),
            "not UTF-8",
        ),
        (
            "a truncated JPEG",
            Box::new(|ex| bytes_of(ex, "steps/observation/image_0")[2].truncate(40)),
            "image_0",
        ),
    ];
    for (i, (what, edit, reason)) in cases.into_iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let outside = dir.path().join("outside");
        let before = sentinel(&outside);
        let data = bridge_with(dir.path(), edit);
        let mixture = common::one_dataset_mixture(dir.path(), "bridge_orig.toml", &data);
        let out = dir.path().join("corpus");
        let r = oxemix(&["build", "--manifest", s(&mixture), "--out", s(&out)]);
        assert_eq!(r.code, 0, "{what}: {}", r.stderr);
        let q = std::fs::read_to_string(out.join("bridge_orig/meta/oxemix_quarantine.jsonl"))
            .unwrap_or_else(|_| panic!("{what}: nothing quarantined"));
        let lines: Vec<Value> = q
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 1, "{what}: {q}");
        assert_eq!(lines[0]["episode"], 1, "{what}: {q}");
        assert!(
            lines[0]["reason"].as_str().unwrap().contains(reason),
            "case {i}, {what}: {q}"
        );
        let info: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("bridge_orig/meta/info.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(info["total_episodes"], 5, "{what}");
        assert_eq!(oxemix(&["validate", s(&out.join("bridge_orig"))]).code, 0);
        assert_eq!(common::tree(&outside), before);
    }
}

/// A partly downloaded LeRobot dataset (one episode's video missing, another's cut short):
/// `convert --skip-bad` leaves out exactly those, each listed with its file and reason, and the
/// rest convert and validate. Without --skip-bad the first stops it, naming the file; with
/// every episode's video gone, --skip-bad is an error, not an empty dataset.
#[test]
fn convert_skip_bad_leaves_out_the_episodes_a_partial_download_lacks() {
    let t = tempfile::tempdir().unwrap();
    let src = t.path().join("src");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v21"), &src);
    let videos = src.join("videos/chunk-000/observation.images.front");
    std::fs::remove_file(videos.join("episode_000001.mp4")).unwrap();
    let cut = videos.join("episode_000002.mp4");
    let b = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &b[..b.len() / 3]).unwrap();
    let r = oxemix(&["convert", s(&src), "--out", s(&t.path().join("stopped"))]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("episode_000001.mp4"), "{}", r.stderr);
    let out = t.path().join("out");
    let r = oxemix(&["convert", s(&src), "--out", s(&out), "--skip-bad"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("skipped episode 1:") && r.stderr.contains("episode_000001.mp4"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("skipped episode 2:") && r.stderr.contains("episode_000002.mp4"),
        "{}",
        r.stderr
    );
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["total_episodes"], 1);
    let v = oxemix(&["validate", s(&out)]);
    assert_eq!(v.code, 0, "{}", v.stderr);
    // Every episode unreadable: an error, not an empty dataset.
    std::fs::remove_file(videos.join("episode_000000.mp4")).unwrap();
    let out2 = t.path().join("out2");
    let r = oxemix(&["convert", s(&src), "--out", s(&out2), "--skip-bad"]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("none of the 3 episodes"), "{}", r.stderr);
}

#[test]
fn a_shard_shorter_than_declared_is_one_quarantine_entry() {
    for (declared, missing) in [(3u64, 1u64), (3000, 2998)] {
        let dir = tempfile::tempdir().unwrap();
        let data = bridge_with(dir.path(), |_| {});
        let info = data.join("dataset_info.json");
        let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
        v["splits"][0]["shardLengths"][1] = Value::String(declared.to_string());
        std::fs::write(&info, v.to_string()).unwrap();
        let mixture = common::one_dataset_mixture(dir.path(), "bridge_orig.toml", &data);
        let out = dir.path().join("corpus");
        let r = oxemix(&["build", "--manifest", s(&mixture), "--out", s(&out)]);
        assert_eq!(r.code, 0, "{declared}: {}", r.stderr);
        let q =
            std::fs::read_to_string(out.join("bridge_orig/meta/oxemix_quarantine.jsonl")).unwrap();
        let lines: Vec<Value> = q
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 1, "{declared}: {q}");
        assert_eq!(
            (lines[0]["episode"].as_u64(), lines[0]["through"].as_u64()),
            (Some(4), Some(4 + missing)),
            "{q}"
        );
        assert!(
            lines[0]["reason"]
                .as_str()
                .unwrap()
                .contains(&format!("declared {declared}, found 2")),
            "{q}"
        );
        let corpus: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap())
                .unwrap();
        assert_eq!(corpus["datasets"][0]["quarantined"], missing);
        assert_eq!(corpus["datasets"][0]["episodes"], 6);
        // Far fewer entries on disk than episodes declared: one part for the run.
        let parts = out.join(".oxemix");
        assert!(!parts.exists(), "the work directory stayed");
    }
    // A count the file cannot hold is refused before anything is read.
    let dir = tempfile::tempdir().unwrap();
    let data = bridge_with(dir.path(), |_| {});
    let info = data.join("dataset_info.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["splits"][0]["shardLengths"][0] = Value::String("1000000000000".into());
    std::fs::write(&info, v.to_string()).unwrap();
    let mixture = common::one_dataset_mixture(dir.path(), "bridge_orig.toml", &data);
    let r = oxemix(&[
        "build",
        "--manifest",
        s(&mixture),
        "--out",
        s(&dir.path().join("corpus")),
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("dataset_info.json"), "{}", r.stderr);
}

/// Rewrites the first row of a LeRobot v3.0 episodes parquet file with `column` set to `value`.
fn set_episode_column(root: &Path, column: &str, value: f64) {
    use arrow_array::{Array, ArrayRef, Float64Array, RecordBatch};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let path = root.join("meta/episodes/chunk-000/file-000.parquet");
    let file = std::fs::File::open(&path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(&path).unwrap(),
        schema.clone(),
        None,
    )
    .unwrap();
    for (n, b) in batches.iter().enumerate() {
        let i = schema.index_of(column).unwrap();
        let old = b.column(i).as_any().downcast_ref::<Float64Array>().unwrap();
        let new: Float64Array = (0..old.len())
            .map(|r| {
                Some(if n == 0 && r == 0 {
                    value
                } else {
                    old.value(r)
                })
            })
            .collect();
        let mut cols: Vec<ArrayRef> = b.columns().to_vec();
        cols[i] = std::sync::Arc::new(new);
        w.write(&RecordBatch::try_new(schema.clone(), cols).unwrap())
            .unwrap();
    }
    w.close().unwrap();
}

#[test]
fn a_lerobot_episode_span_past_its_video_reads_as_lerobot_reads_it() {
    let t = tempfile::tempdir().unwrap();
    let src = t.path().join("src");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &src);
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("meta/info.json")).unwrap())
            .unwrap();
    let video = info["features"]
        .as_object()
        .unwrap()
        .iter()
        .find(|(_, f)| f["dtype"] == "video")
        .map(|(k, _)| k.clone())
        .unwrap();
    // lerobot decodes an episode's frames at from_timestamp + its timestamps and never reads
    // to_timestamp: one far past the video changes nothing, as in lerobot.
    set_episode_column(&src, &format!("videos/{video}/to_timestamp"), 1e18);
    let out = t.path().join("out");
    let r = oxemix(&["convert", s(&src), "--out", s(&out), "--skip-bad"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    // A from_timestamp far past it (and past its own to_timestamp): refused before decoding.
    let src2 = t.path().join("src2");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &src2);
    set_episode_column(&src2, &format!("videos/{video}/from_timestamp"), 1e18);
    let r = oxemix(&["convert", s(&src2), "--out", s(&t.path().join("out2"))]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("before its last frame"), "{}", r.stderr);
}

/// Sets the uncompressed size the first chunk of an MCAP file declares (the records stay).
fn declare_chunk_size(mcap: &mut [u8], size: u64) {
    let mut at = 8; // after the magic
    while at + 9 <= mcap.len() {
        let op = mcap[at];
        let len = u64::from_le_bytes(mcap[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            // Chunk: message start time, message end time, then the uncompressed size.
            let field = at + 9 + 16;
            mcap[field..field + 8].copy_from_slice(&size.to_le_bytes());
            return;
        }
        at += 9 + len;
    }
    panic!("no chunk");
}

#[test]
fn crafted_sources_of_every_kind_are_inspected_validated_and_built_without_a_crash() {
    let t = tempfile::tempdir().unwrap();
    let outside = t.path().join("outside");
    let before = sentinel(&outside);
    let mut sources: Vec<(String, PathBuf, Option<&str>)> = Vec::new();
    // MCAP: a chunk declaring 1 GiB and one declaring 2^63, and a recording cut in half.
    let fixture =
        std::fs::read(common::repo().join("tests/fixtures/mcap/robot_zstd.mcap")).unwrap();
    for (i, size) in [1u64 << 30, 1 << 63].into_iter().enumerate() {
        let dir = t.path().join(format!("mcap_size{i}"));
        std::fs::create_dir_all(&dir).unwrap();
        let mut b = fixture.clone();
        declare_chunk_size(&mut b, size);
        std::fs::write(dir.join("robot.mcap"), b).unwrap();
        sources.push((
            format!("mcap chunk of {size} bytes"),
            dir,
            Some("mcap_example.toml"),
        ));
    }
    let dir = t.path().join("mcap_cut");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("robot.mcap"), &fixture[..fixture.len() / 2]).unwrap();
    sources.push(("mcap cut in half".into(), dir, Some("mcap_example.toml")));
    // RLDS: a shard template leaving the dataset, shard lengths overflowing their sum.
    for (i, edit) in [
        r#"{"filepathTemplate": "../../../etc/{SHARD_X_OF_Y}"}"#,
        r#"{"shardLengths": ["18446744073709551615", "2", "2"]}"#,
    ]
    .into_iter()
    .enumerate()
    {
        let case = t.path().join(format!("rlds{i}"));
        let data = bridge_with(&case, |_| {});
        let info = data.join("dataset_info.json");
        let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
        let patch: Value = serde_json::from_str(edit).unwrap();
        for (k, x) in patch.as_object().unwrap() {
            v["splits"][0][k] = x.clone();
        }
        std::fs::write(&info, v.to_string()).unwrap();
        sources.push((format!("rlds {edit}"), data, Some("bridge_orig.toml")));
    }
    // LeRobot: a feature whose shape overflows, a negative episode length.
    let case = t.path().join("lerobot_shape");
    let src = lerobot_with(&case, |v| {
        v["features"]["observation.state"]["shape"] =
            serde_json::json!([4294967296u64, 4294967296u64]);
    });
    sources.push(("lerobot overflowing shape".into(), src, None));
    for (what, src, manifest) in &sources {
        for args in [vec!["inspect", s(src)], vec!["validate", s(src)]] {
            let r = oxemix(&args);
            assert!(
                r.code != 0 || args[0] == "inspect",
                "{what}: {args:?} passed"
            );
        }
        if let Some(m) = manifest {
            let mixture = common::one_dataset_mixture(src.parent().unwrap(), m, src);
            let out = src.parent().unwrap().join("corpus");
            let r = oxemix(&["build", "--manifest", s(&mixture), "--out", s(&out)]);
            // Refused whole (exit 2, naming the file) or built with the bad episodes quarantined.
            assert!(
                r.code == 2 || out.join("oxemix.json").is_file(),
                "{what}: {}",
                r.stderr
            );
        }
    }
    assert_eq!(common::tree(&outside), before);
}

/// An MCAP source whose first recording (by name) is cut in half: it is one quarantined
/// episode, as a later one would be, and the rest build. (The source was checked against its
/// first recording, so an unreadable first one failed the whole source.)
#[test]
fn an_unreadable_first_recording_is_one_quarantined_episode() {
    let t = tempfile::tempdir().unwrap();
    let fixture =
        std::fs::read(common::repo().join("tests/fixtures/mcap/robot_zstd.mcap")).unwrap();
    let data = t.path().join("recordings");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::write(data.join("a_cut.mcap"), &fixture[..fixture.len() / 2]).unwrap();
    std::fs::write(data.join("b_whole.mcap"), &fixture).unwrap();
    let mixture = common::one_dataset_mixture(t.path(), "mcap_example.toml", &data);
    let out = t.path().join("corpus");
    let r = oxemix(&["build", "--manifest", s(&mixture), "--out", s(&out)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    assert_eq!(m["datasets"][0]["quarantined"], 1, "{m}");
    assert_eq!(m["datasets"][0]["episodes"], 1, "{m}");
    let name = m["datasets"][0]["path"].as_str().unwrap();
    let q = std::fs::read_to_string(out.join(name).join("meta/oxemix_quarantine.jsonl")).unwrap();
    assert!(q.contains("a_cut.mcap"), "{q}");
}

#[test]
fn verbalize_refuses_to_rewrite_through_a_symlink_in_a_dataset() {
    let t = tempfile::tempdir().unwrap();
    let corpus = t.path().join("corpus");
    common::copy_dir(&small_corpus(), &corpus);
    // The data chunk lives elsewhere (as a hand-staged tree might), linked into the dataset.
    let elsewhere = t.path().join("elsewhere");
    std::fs::rename(corpus.join("bridge_orig/data/chunk-000"), &elsewhere).unwrap();
    std::os::unix::fs::symlink(&elsewhere, corpus.join("bridge_orig/data/chunk-000")).unwrap();
    let before = common::tree(&elsewhere);
    let r = oxemix(&["verbalize", "--corpus", s(&corpus)]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("symlink"), "{}", r.stderr);
    assert_eq!(
        common::tree(&elsewhere),
        before,
        "the linked files were rewritten"
    );
    assert!(!corpus.join(".oxemix").exists(), "the lock stayed");
}

#[test]
fn running_out_of_file_descriptors_stops_the_build_and_resume_finishes_it() {
    for (manifest, data) in [
        ("robocoin_cobot_magic.toml", "tests/fixtures/robocoin_like"),
        ("mcap_example.toml", "tests/fixtures/mcap"),
    ] {
        out_of_descriptors(manifest, &common::repo().join(data));
    }
}

/// A LeRobot or MCAP source built under every descriptor limit from too few to enough.
fn out_of_descriptors(manifest: &str, data: &Path) {
    let t = tempfile::tempdir().unwrap();
    let mixture = common::one_dataset_mixture(t.path(), manifest, data);
    // From too few descriptors to start at all up to enough for the whole build: every outcome
    // is a finished corpus with nothing quarantined, or a stop that blames the machine.
    let mut stopped = None;
    for n in 6..=24 {
        let out = t.path().join(format!("corpus{n}"));
        let run = Command::new("prlimit")
            .arg(format!("--nofile={n}"))
            .args([env!("CARGO_BIN_EXE_oxemix"), "build", "--jobs", "1"])
            .args(["--manifest", s(&mixture), "--out", s(&out)])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&run.stderr).into_owned();
        assert!(
            !err.lines().any(|l| l.starts_with("quarantined ")),
            "{n} descriptors: a good episode was quarantined: {err}"
        );
        match run.status.code() {
            Some(0) => {}
            Some(2) if err.contains("Too many open files") => {
                assert!(err.contains("--resume"), "{err}");
                stopped.get_or_insert(out);
            }
            // Too few to get going (reading the manifests): an error, said as such.
            Some(2) => assert!(err.starts_with("error: "), "{n}: {err}"),
            other => panic!("{n} descriptors: exit {other:?}: {err}"),
        }
    }
    let out = stopped.expect("no descriptor limit stopped the build part way");
    let r = oxemix(&[
        "build",
        "--manifest",
        s(&mixture),
        "--out",
        s(&out),
        "--resume",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let corpus: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    assert_eq!(corpus["datasets"][0]["quarantined"], 0, "{manifest}");
    assert_eq!(corpus["datasets"][0]["episodes"], 3, "{manifest}");
}

/// A corpus stamped by a newer oxemix (`oxemix-corpus/2`) or an older one: every command that
/// reads it refuses it, naming the file and saying which side to upgrade, and changes nothing.
#[test]
fn a_corpus_of_another_format_version_is_refused_by_every_reader() {
    let t = tempfile::tempdir().unwrap();
    for (stamp, says) in [
        ("oxemix-corpus/2", "newer oxemix"),
        ("oxemix-corpus/0", "older oxemix"),
    ] {
        let corpus = t.path().join(stamp.replace('/', "_"));
        common::copy_dir(&small_corpus(), &corpus);
        edit_manifest(&corpus, |v| v["format"] = Value::String(stamp.into()));
        let before = common::tree(&corpus);
        let runs = [
            vec!["report", s(&corpus)],
            vec!["verbalize", "--corpus", s(&corpus)],
            vec!["merge", s(&corpus), "--out", "/nonexistent/never-written"],
            vec![
                "train",
                "--corpus",
                s(&corpus),
                "--paradigm",
                "pi",
                "--steps",
                "1",
                "--out",
            ],
        ];
        let out = t.path().join(format!("run-{}", stamp.replace('/', "_")));
        for mut args in runs {
            if args.last() == Some(&"--out") {
                args.push(s(&out));
            }
            let r = oxemix(&args);
            assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
            assert!(
                r.stderr.contains(says) && r.stderr.contains("oxemix.json"),
                "{args:?}: {}",
                r.stderr
            );
        }
        assert_eq!(
            common::tree(&corpus),
            before,
            "{stamp}: the corpus is as it was"
        );
    }
}
