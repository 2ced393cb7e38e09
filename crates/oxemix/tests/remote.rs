//! Sources read where they live: the bundled sample built from real S3 (moto), GCS
//! (gcp-storage-emulator) and a Hub stand-in that the real `huggingface_hub` client accepts, each
//! started here on 127.0.0.1 behind a proxy that counts bytes and injects faults
//! (`tests/python/object_servers.py`, installed by `scripts/setup-servers`).

#![allow(clippy::unwrap_used)]

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The interpreter with moto, gcp-storage-emulator and huggingface_hub (`OXEMIX_SERVERS_PYTHON`,
/// which `scripts/test` sets up); unset, the test fails rather than pass unchecked, unless
/// `OXEMIX_SKIP_SERVERS=1` says to skip these tests on purpose.
fn servers_python() -> Option<String> {
    if std::env::var("OXEMIX_SKIP_SERVERS").as_deref() == Ok("1") {
        eprintln!("OXEMIX_SKIP_SERVERS=1: the object-store tests are skipped");
        return None;
    }
    Some(std::env::var("OXEMIX_SERVERS_PYTHON").unwrap_or_else(|_| {
        panic!(
            "OXEMIX_SERVERS_PYTHON is not set: run scripts/test (which installs the servers with \
             scripts/setup-servers), or set OXEMIX_SKIP_SERVERS=1 to skip these tests on purpose"
        )
    }))
}

struct Server {
    child: Child,
    endpoint: String,
    log: PathBuf,
    kind: &'static str,
}

impl Server {
    /// Starts a `kind` server holding `uploads` (`(local dir, key prefix)`), with `faults`.
    fn start(
        py: &str,
        kind: &'static str,
        uploads: &[(&Path, &str)],
        faults: &[&str],
        dir: &Path,
    ) -> Server {
        let log = dir.join(format!("{kind}-{}.log", faults.len()));
        let _ = std::fs::remove_file(&log);
        let mut cmd = Command::new(py);
        cmd.arg(common::repo().join("tests/python/object_servers.py"))
            .arg(kind)
            .arg("--log")
            .arg(&log);
        for (local, prefix) in uploads {
            cmd.arg("--upload")
                .arg(format!("{}={prefix}", local.display()));
        }
        for f in faults {
            cmd.arg("--fault").arg(f);
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("{kind} server did not start ({e}): {line:?}"));
        Server {
            child,
            endpoint: v["endpoint"].as_str().unwrap().to_string(),
            log,
            kind,
        }
    }

    /// The root URL of what was uploaded and the environment that points a client at it.
    fn root(&self) -> (&'static str, Vec<(&'static str, String)>) {
        match self.kind {
            "s3" => (
                "s3://oxemix",
                vec![
                    ("AWS_ENDPOINT_URL", self.endpoint.clone()),
                    ("AWS_ACCESS_KEY_ID", "test".into()),
                    ("AWS_SECRET_ACCESS_KEY", "test".into()),
                ],
            ),
            "gcs" => (
                "gs://oxemix",
                vec![("STORAGE_EMULATOR_HOST", self.endpoint.clone())],
            ),
            "hf" => (
                "hf://datasets/oxemix/sample",
                vec![("HF_ENDPOINT", self.endpoint.clone())],
            ),
            _ => unreachable!(),
        }
    }

    /// Every request the server answered: (method, path, status, body bytes).
    fn requests(&self) -> Vec<(String, String, u64, u64)> {
        let Ok(text) = std::fs::read_to_string(&self.log) else {
            return Vec::new();
        };
        text.lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (
                    v["method"].as_str().unwrap().to_string(),
                    v["path"].as_str().unwrap().to_string(),
                    v["status"].as_u64().unwrap(),
                    v["bytes"].as_u64().unwrap(),
                )
            })
            .collect()
    }

    /// The decoded paths of the files downloaded (GETs with a body, listings left out).
    fn fetched(&self) -> Vec<String> {
        self.requests()
            .into_iter()
            .filter(|(m, p, s, _)| {
                m == "GET"
                    && (*s == 200 || *s == 206)
                    && !p.contains("list-type")
                    && !p.contains("/api/")
                    && !p.contains("?prefix")
            })
            .map(|(_, p, _, _)| {
                p.replace("%2F", "/")
                    .replace("%5F", "_")
                    .replace("%2E", ".")
            })
            .collect()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `manifests/sample.toml` with its data under `{data_root}` (the repository locally, the
/// bucket remotely) and its manifests by absolute path; extra `[mixture]` lines appended there.
fn sample_mixture(dir: &Path, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(common::repo().join("manifests/sample.toml")).unwrap();
    let manifests = common::repo().join("manifests").canonicalize().unwrap();
    let mut out = String::new();
    for line in text.lines() {
        if let Some(m) = line.strip_prefix("manifest = \"") {
            out.push_str(&format!("manifest = \"{}/{m}\n", manifests.display()));
        } else if let Some(d) = line.strip_prefix("data = \"../") {
            out.push_str(&format!("data = \"{{data_root}}/{d}\n"));
        } else {
            out.push_str(line);
            out.push('\n');
            if line == "[mixture]" {
                out.push_str(extra);
            }
        }
    }
    let path = dir.join(format!("sample-{}.toml", extra.len()));
    std::fs::write(&path, out).unwrap();
    path
}

fn oxemix(args: &[&str], env: &[(&str, String)]) -> std::process::Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_oxemix"));
    cmd.args(args);
    for k in [
        "AWS_ENDPOINT_URL",
        "AWS_ACCESS_KEY_ID",
        "AWS_SECRET_ACCESS_KEY",
        "STORAGE_EMULATOR_HOST",
        "HF_ENDPOINT",
        "HF_TOKEN",
        "GOOGLE_APPLICATION_CREDENTIALS",
    ] {
        cmd.env_remove(k);
    }
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().unwrap()
}

fn build(
    mixture: &Path,
    root: &str,
    out: &Path,
    cache: &Path,
    env: &[(&str, String)],
    more: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "build",
        "--manifest",
        mixture.to_str().unwrap(),
        "--data-root",
        root,
        "--out",
        out.to_str().unwrap(),
        "--progress",
        "off",
        "--cache-dir",
        cache.to_str().unwrap(),
    ];
    args.extend_from_slice(more);
    oxemix(&args, env)
}

fn output_tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut t = common::tree(dir);
    t.retain(|k, _| !k.starts_with(".oxemix"));
    t
}

fn fixtures() -> PathBuf {
    common::repo()
        .join("tests/fixtures")
        .canonicalize()
        .unwrap()
}

#[test]
fn the_sample_builds_byte_for_byte_from_s3_gcs_and_the_hub() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let mixture = sample_mixture(tmp.path(), "");
    let repo = common::repo().canonicalize().unwrap();
    let local = tmp.path().join("local");
    common::ok(build(
        &mixture,
        repo.to_str().unwrap(),
        &local,
        &tmp.path().join("c0"),
        &[],
        &[],
    ));
    let want = output_tree(&local);
    let fx = fixtures();
    for kind in ["s3", "gcs", "hf"] {
        let server = Server::start(&py, kind, &[(&fx, "tests/fixtures")], &[], tmp.path());
        let (root, env) = server.root();
        let out = tmp.path().join(kind);
        let cache = tmp.path().join(format!("cache-{kind}"));
        common::ok(build(&mixture, root, &out, &cache, &env, &[]));
        let got = output_tree(&out);
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{kind}: the files differ"
        );
        for (k, v) in &want {
            assert!(got[k] == *v, "{kind}: {k} differs from the local build");
        }
        // Built again from the same cache, nothing is downloaded again: only listings.
        let before = server.fetched().len();
        std::fs::remove_dir_all(&out).unwrap();
        common::ok(build(&mixture, root, &out, &cache, &env, &[]));
        assert_eq!(
            server.fetched().len(),
            before,
            "{kind}: a cached object was fetched again"
        );
        if kind == "gcs" {
            // Anonymous: no credentials were set, and none were sent.
            assert!(!env.iter().any(|(k, _)| k.starts_with("GOOGLE")));
        }
        if kind == "hf" {
            // The stand-in answers the real huggingface_hub client the way the Hub does.
            let check = r#"
import os, sys
from huggingface_hub import hf_hub_download, HfApi
p = hf_hub_download("oxemix/sample", "tests/fixtures/rlds/bridge_like/features.json", repo_type="dataset", cache_dir=sys.argv[1])
assert open(p, "rb").read() == open(sys.argv[2], "rb").read()
p = hf_hub_download("oxemix/sample", "tests/fixtures/rlds/bridge_like/bridge_like-train.tfrecord-00000-of-00003", repo_type="dataset", cache_dir=sys.argv[1])
assert open(p, "rb").read() == open(sys.argv[3], "rb").read()
files = [f.path for f in HfApi().list_repo_tree("oxemix/sample", path_in_repo="tests/fixtures/rlds/bridge_like", repo_type="dataset", recursive=True)]
assert "tests/fixtures/rlds/bridge_like/dataset_info.json" in files, files
print("ok")
"#;
            let out = Command::new(&py)
                .arg("-c")
                .arg(check)
                .arg(tmp.path().join("hf-client"))
                .arg(fx.join("rlds/bridge_like/features.json"))
                .arg(fx.join("rlds/bridge_like/bridge_like-train.tfrecord-00000-of-00003"))
                .env("HF_ENDPOINT", &server.endpoint)
                .env_remove("HF_HUB_OFFLINE")
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "huggingface_hub refuses the stand-in: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

#[test]
fn a_shard_fetches_its_own_tfrecords_and_a_filtered_episode_no_video() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    let server = Server::start(&py, "s3", &[(&fx, "tests/fixtures")], &[], tmp.path());
    let (root, env) = server.root();
    // Bridge-like has 6 episodes in 3 files of 2: shard 0 of 3 is the first file's episodes.
    let mixture = sample_mixture(tmp.path(), "");
    let out = tmp.path().join("shard0");
    common::ok(build(
        &mixture,
        root,
        &out,
        &tmp.path().join("c"),
        &env,
        &["--shard", "0/3"],
    ));
    let fetched = server.fetched();
    let bridge: Vec<&String> = fetched
        .iter()
        .filter(|p| p.contains("bridge_like-train.tfrecord"))
        .collect();
    assert_eq!(bridge.len(), 1, "{bridge:?}");
    assert!(bridge[0].ends_with("00000-of-00003"), "{bridge:?}");
    // RoboCOIN-like episode 2 is 8 frames long: `min_length = 9` leaves it out on its data
    // alone, and none of its camera files is downloaded.
    let server = Server::start(&py, "s3", &[(&fx, "tests/fixtures")], &[], tmp.path());
    let (root, env) = server.root();
    let mixture = sample_mixture(tmp.path(), "min_length = 9\n");
    let out = tmp.path().join("filtered");
    common::ok(build(
        &mixture,
        root,
        &out,
        &tmp.path().join("c2"),
        &env,
        &[],
    ));
    let fetched = server.fetched();
    let videos = |ep: &str| {
        fetched
            .iter()
            .filter(|p| p.contains("robocoin_like/videos") && p.ends_with(ep))
            .count()
    };
    assert_eq!(videos("episode_000000.mp4"), 3, "{fetched:?}");
    assert_eq!(videos("episode_000002.mp4"), 0, "{fetched:?}");
    let filtered =
        std::fs::read_to_string(out.join("robocoin_cobot_magic/meta/oxemix_filtered.jsonl"))
            .unwrap();
    assert!(
        filtered.contains("tests/fixtures/robocoin_like episode 2")
            && filtered.contains("too_short"),
        "{filtered}"
    );
}

/// One fault, and what the build says and keeps.
fn faulted_build(py: &str, fault: &str, dir: &Path) -> (std::process::Output, PathBuf, usize) {
    let fx = fixtures();
    let server = Server::start(py, "s3", &[(&fx, "tests/fixtures")], &[fault], dir);
    let (output, out) = faulted_build_on(&server, fault, dir);
    // How many times the faulty file was asked for.
    let target = fault.split(':').nth(1).unwrap();
    let asked = server
        .requests()
        .into_iter()
        .filter(|(m, p, _, _)| m == "GET" && p.contains(target))
        .count();
    (output, out, asked)
}

fn faulted_build_on(server: &Server, fault: &str, dir: &Path) -> (std::process::Output, PathBuf) {
    let (root, env) = server.root();
    let mixture = sample_mixture(dir, "");
    let out = dir.join(fault.replace(':', "_"));
    let output = build(
        &mixture,
        root,
        &out,
        &dir.join(format!("cache-{}", fault.replace(':', "_"))),
        &env,
        &[],
    );
    (output, out)
}

#[test]
fn transient_faults_are_retried_and_the_build_comes_through() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for fault in [
        "status:fractal_like-train.tfrecord-00000:503:2",
        "status:fractal_like-train.tfrecord-00000:429:1",
        "reset:fractal_like-train.tfrecord-00000:1000:1",
        "corrupt:fractal_like-train.tfrecord-00000:1",
    ] {
        let (out, dir, asked) = faulted_build(&py, fault, tmp.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{fault}: {stderr}");
        assert!(asked >= 2, "{fault}: asked for {asked} times");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("oxemix.json")).unwrap())
                .unwrap();
        for d in v["datasets"].as_array().unwrap() {
            assert_eq!(d["quarantined"], 0, "{fault}: {d}");
        }
        if fault.starts_with("corrupt") {
            assert!(stderr.contains("checksum mismatch"), "{fault}: {stderr}");
            assert!(stderr.contains("trying again"), "{fault}: {stderr}");
        }
    }
}

#[test]
fn lasting_faults_name_the_url_and_the_rest_comes_through() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for (fault, says) in [
        (
            "status:fractal_like-train.tfrecord-00000:404:1000",
            "not found (404)",
        ),
        (
            "status:fractal_like-train.tfrecord-00000:403:1000",
            "permission denied (403)",
        ),
        (
            "corrupt:fractal_like-train.tfrecord-00000:0",
            "checksum mismatch",
        ),
        (
            "status:fractal_like-train.tfrecord-00000:503:1000",
            "503 Service Unavailable",
        ),
    ] {
        let (out, dir, asked) = faulted_build(&py, fault, tmp.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{fault}: {stderr}");
        // A 404 or 403 is not asked again; a bad body or a 5xx is, a bounded number of times.
        if fault.contains(":40") {
            assert_eq!(asked, 1, "{fault}");
        } else {
            assert!(
                (2..=12).contains(&asked),
                "{fault}: asked for {asked} times"
            );
        }
        let quarantine =
            std::fs::read_to_string(dir.join("fractal20220817_data/meta/oxemix_quarantine.jsonl"))
                .unwrap_or_else(|e| panic!("{fault}: no quarantine list ({e}): {stderr}"));
        assert!(
            quarantine.contains(
                "s3://oxemix/tests/fixtures/rlds/fractal_like/fractal_like-train.tfrecord-00000"
            ),
            "{fault}: {quarantine}"
        );
        assert!(quarantine.contains(says), "{fault}: {quarantine}");
        // The other datasets are whole.
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("oxemix.json")).unwrap())
                .unwrap();
        let bridge = v["datasets"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["name"] == "bridge_orig")
            .unwrap();
        assert_eq!(bridge["episodes"], 6, "{fault}");
    }
}

#[test]
fn the_cache_stays_in_its_bound_and_two_workers_share_it() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    let server = Server::start(&py, "s3", &[(&fx, "tests/fixtures")], &[], tmp.path());
    let (root, env) = server.root();
    let mixture = sample_mixture(tmp.path(), "");
    let cache = tmp.path().join("shared");
    // Two builds at once over one cache: both whole, the same bytes.
    let spawn = |out: &Path| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_oxemix"));
        cmd.args([
            "build",
            "--manifest",
            mixture.to_str().unwrap(),
            "--data-root",
            root,
            "--out",
        ])
        .arg(out)
        .args(["--progress", "off", "--cache-dir"])
        .arg(&cache)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        for (k, v) in &env {
            cmd.env(k, v);
        }
        cmd.spawn().unwrap()
    };
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let (ca, cb) = (spawn(&a), spawn(&b));
    for c in [ca, cb] {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(output_tree(&a), output_tree(&b));
    let objects = |dir: &Path| -> u64 {
        std::fs::read_dir(dir.join("objects"))
            .unwrap()
            .map(|e| e.unwrap().metadata().unwrap().len())
            .sum()
    };
    let all = objects(&cache);
    assert!(
        std::fs::read_dir(cache.join("tmp"))
            .unwrap()
            .next()
            .is_none(),
        "a download was left in tmp/"
    );
    // A later build bounded to a third of that evicts what it does not use.
    let bound = all / 3;
    let out = tmp.path().join("bounded");
    let mixture_bridge = common::one_dataset_mixture(
        tmp.path(),
        "bridge_orig.toml",
        Path::new("{data_root}/tests/fixtures/rlds/bridge_like"),
    );
    let text = std::fs::read_to_string(&mixture_bridge).unwrap();
    let bridge_bytes: u64 = ["00000", "00001", "00002"]
        .iter()
        .map(|i| {
            std::fs::metadata(fx.join(format!(
                "rlds/bridge_like/bridge_like-train.tfrecord-{i}-of-00003"
            )))
            .unwrap()
            .len()
        })
        .sum();
    assert!(
        bridge_bytes < bound,
        "the test's bound must hold one dataset"
    );
    assert!(text.contains("{data_root}"), "{text}");
    common::ok(build(
        &mixture_bridge,
        root,
        &out,
        &cache,
        &env,
        &["--cache-size", &bound.to_string()],
    ));
    let left = objects(&cache);
    assert!(left <= bound, "{left} bytes cached, bound {bound}");
    // What is left is what the bounded build used: a rebuild fetches nothing.
    let before = server.fetched().len();
    std::fs::remove_dir_all(&out).unwrap();
    common::ok(build(
        &mixture_bridge,
        root,
        &out,
        &cache,
        &env,
        &["--cache-size", &bound.to_string()],
    ));
    assert_eq!(server.fetched().len(), before);
}

#[test]
fn a_pinned_hub_revision_is_the_one_read() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    // `main` and `v1` hold different datasets at the same path.
    let server = Server::start(
        &py,
        "hf",
        &[
            (&fx.join("rlds/bridge_like"), "data/ds"),
            (&fx.join("rlds/fractal_like"), "data/ds@v1"),
        ],
        &[],
        tmp.path(),
    );
    let (_, env) = server.root();
    let cache = tmp.path().join("c");
    let inspect = |url: &str| {
        common::ok(oxemix(
            &["inspect", url, "--cache-dir", cache.to_str().unwrap()],
            &env,
        ))
    };
    let main = inspect("hf://datasets/oxemix/sample/data/ds");
    let v1 = inspect("hf://datasets/oxemix/sample@v1/data/ds");
    assert!(main.contains("TFDS bridge_like"), "{main}");
    assert!(v1.contains("TFDS fractal_like"), "{v1}");
    // And an unknown revision is an error naming the URL.
    let out = oxemix(
        &[
            "inspect",
            "hf://datasets/oxemix/sample@nope/data/ds",
            "--cache-dir",
            cache.to_str().unwrap(),
        ],
        &env,
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("oxemix/sample/tree/nope/data/ds") && err.contains("404"),
        "{err}"
    );
    let _ = std::io::stdout().flush();
}

#[test]
fn plain_http_serves_an_rlds_directory_by_name() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    let server = Server::start(
        &py,
        "http",
        &[(&fx.join("rlds/bridge_like"), "bridge")],
        &[],
        tmp.path(),
    );
    let cache = tmp.path().join("c");
    let url = format!("{}/bridge", server.endpoint);
    let out = common::ok(oxemix(
        &["inspect", &url, "--cache-dir", cache.to_str().unwrap()],
        &[],
    ));
    assert!(
        out.contains("TFDS bridge_like") && out.contains("6 episodes in 3 shards"),
        "{out}"
    );
    // No listing over HTTP: the metadata and the first shard, by name.
    let fetched = server.fetched();
    assert_eq!(fetched.len(), 3, "{fetched:?}");
}
