//! Sources read where they live: the bundled sample built from real S3 (moto), GCS
//! (gcp-storage-emulator) and a Hub stand-in that the real `huggingface_hub` client accepts, each
//! started here on 127.0.0.1 behind a proxy that counts bytes and injects faults
//! (`tests/python/object_servers.py`, installed by `scripts/setup-servers`).

#![allow(clippy::unwrap_used)]

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::servers::{
    build, build_from_repo, fixtures, output_tree, oxemix, sample_mixture, servers_python, Server,
};

#[test]
fn the_sample_builds_byte_for_byte_from_s3_gcs_and_the_hub() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let mixture = sample_mixture(tmp.path(), "");
    let local = tmp.path().join("local");
    build_from_repo(&mixture, &local, &tmp.path().join("c0"), &[]);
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
    // Shard 0 of 4 is episode 0 alone, the first of file 00000's two: the file is streamed and
    // read no further than that episode (sent slowly, so the bytes the server sent before the
    // client hung up are what it read, give or take a few chunks), and not cached.
    let first = "bridge_like-train.tfrecord-00000-of-00003";
    let size = std::fs::metadata(fx.join("rlds/bridge_like").join(first))
        .unwrap()
        .len();
    let server = Server::start(
        &py,
        "s3",
        &[(&fx, "tests/fixtures")],
        &[&format!("slow:{first}:8192")],
        tmp.path(),
    );
    let (root, env) = server.root();
    let cache = tmp.path().join("c-partial");
    common::ok(build(
        &mixture,
        root,
        &tmp.path().join("shard0of4"),
        &cache,
        &env,
        &["--shard", "0/4"],
    ));
    // The server logs a request once it has stopped sending: after the client hung up.
    let sent = || -> Vec<u64> {
        server
            .requests()
            .into_iter()
            .filter(|(m, p, _, _)| m == "GET" && p.contains(first))
            .map(|(_, _, _, bytes)| bytes)
            .collect()
    };
    wait_for("the server to log the streamed file", || !sent().is_empty());
    let got = sent();
    assert_eq!(got.len(), 1, "{got:?}");
    assert!(
        got[0] < size * 9 / 10,
        "{} of {size} bytes sent for one of two episodes",
        got[0]
    );
    for e in std::fs::read_dir(cache.join("ids")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let record = std::fs::read_to_string(&p).unwrap();
            assert!(!record.contains(first), "a part read is cached: {record}");
        }
    }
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

/// Stores that lie in their listings: a Hub `Link` header pointing to the same page, a GCS
/// `nextPageToken` that never runs out, a listing body that never ends. Each is refused with the
/// URL and the reason, in bounded time and memory. And a Hub page whose `Link` names another
/// origin gets no HF_TOKEN there.
#[test]
fn listings_that_loop_never_end_or_point_elsewhere_are_refused() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bridge = fixtures().join("rlds/bridge_like");
    for (i, (kind, fault, says)) in [
        ("hf", "link:/api/datasets:self", "one it has given before"),
        ("gcs", "pagetoken:/o?prefix", "one it has given before"),
        ("hf", "endless:/api/datasets", "over 67108864 bytes"),
        ("hf", "link:/api/datasets:other", "one it has given before"),
        (
            "hf",
            "nulkey:/api/datasets",
            "holds a NUL byte ('data/ds/bad\\0name')",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let dir = tmp.path().join(format!("case{i}"));
        std::fs::create_dir_all(&dir).unwrap();
        let server = Server::start(&py, kind, &[(&bridge, "data/ds")], &[fault], &dir);
        let (root, mut env) = server.root();
        env.push(("HF_TOKEN", "hf_secret".into()));
        let cache = dir.join("cache");
        let out = oxemix(
            &[
                "inspect",
                &format!("{root}/data/ds"),
                "--cache-dir",
                cache.to_str().unwrap(),
            ],
            &env,
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{fault}: {err}");
        assert!(err.contains(says), "{fault}: {err}");
        assert!(
            err.contains("http://") || err.contains("hf://"),
            "{fault}: names the URL: {err}"
        );
        if fault.ends_with(":other") {
            let log = server.log();
            let sent = |host: &str| {
                log.iter()
                    .filter(|l| l["host"].as_str().unwrap().starts_with(host))
                    .map(|l| l["auth"].as_bool().unwrap())
                    .collect::<Vec<_>>()
            };
            assert!(sent("127.0.0.1").contains(&true), "{log:?}");
            let elsewhere = sent("localhost");
            assert!(
                !elsewhere.is_empty() && !elsewhere.contains(&true),
                "{log:?}"
            );
        }
    }
}

/// A store that lists its objects as 10 TB: refused before a byte is fetched, naming the
/// cache's bound (a 10 TB download once filled the disk before the bound was applied). And a
/// cached object tampered with in place, at the same size, is hashed again on its next use,
/// found out and fetched again, so its tampered bytes are never read.
#[test]
fn declared_sizes_are_checked_before_download_and_tampered_hits_are_fetched_again() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bridge = fixtures().join("rlds/bridge_like");
    let url = "hf://datasets/oxemix/sample/data/ds";

    let dir = tmp.path().join("big");
    std::fs::create_dir_all(&dir).unwrap();
    let server = Server::start(&py, "hf", &[(&bridge, "data/ds")], &["bigsize:/api/"], &dir);
    let (_, env) = server.root();
    let cache = dir.join("cache");
    let c = cache.to_str().unwrap();
    let out = oxemix(
        &["inspect", url, "--cache-dir", c, "--cache-size", "10M"],
        &env,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("10000000000000 bytes") && err.contains("cache's bound"),
        "{err}"
    );
    assert_eq!(server.fetched(), Vec::<String>::new());
    assert!(files_in(&cache.join("tmp")).is_empty());

    let dir = tmp.path().join("tamper");
    std::fs::create_dir_all(&dir).unwrap();
    let server = Server::start(&py, "hf", &[(&bridge, "data/ds")], &[], &dir);
    let (_, env) = server.root();
    let cache = dir.join("cache");
    let c = cache.to_str().unwrap();
    let first = common::ok(oxemix(&["inspect", url, "--cache-dir", c], &env));
    let fetched = server.fetched().len();
    assert!(fetched > 0);
    // Used again untouched: nothing is fetched.
    assert_eq!(
        common::ok(oxemix(&["inspect", url, "--cache-dir", c], &env)),
        first
    );
    assert_eq!(server.fetched().len(), fetched);
    let objects = files_in(&cache.join("objects"));
    assert!(!objects.is_empty());
    for f in &objects {
        let mut b = std::fs::read(f).unwrap();
        let i = b.len() / 2;
        b[i] ^= 0x20;
        std::fs::write(f, b).unwrap();
    }
    let again = oxemix(&["inspect", url, "--cache-dir", c], &env);
    let err = String::from_utf8_lossy(&again.stderr).into_owned();
    assert_eq!(common::ok(again), first, "the tampered copies were read");
    assert!(err.contains("no longer hashes to its name"), "{err}");
    assert_eq!(server.fetched().len(), fetched + objects.len());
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

    // A server failing on the metadata: the cause, not "neither a TFDS dataset nor ..." (a
    // failure other than 404 was once dropped).
    std::fs::create_dir_all(tmp.path().join("failing")).unwrap();
    let failing = Server::start(
        &py,
        "http",
        &[(&fx.join("rlds/bridge_like"), "bridge")],
        &["status:features.json:503:1000"],
        &tmp.path().join("failing"),
    );
    let url = format!("{}/bridge", failing.endpoint);
    let out = oxemix(
        &["inspect", &url, "--cache-dir", cache.to_str().unwrap()],
        &[],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("features.json") && err.contains("503") && !err.contains("neither"),
        "{err}"
    );
}

#[test]
fn fetch_stages_the_sources_verified_resumes_and_builds_the_same_corpus() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    let server = Server::start(&py, "s3", &[(&fx, "tests/fixtures")], &[], tmp.path());
    let (root, env) = server.root();
    let mixture = sample_mixture(tmp.path(), "");
    let staged = tmp.path().join("staged");
    let cache = tmp.path().join("cache");
    let args = fetch_args(&mixture, root, &staged, &cache, &[]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let fetch = || -> serde_json::Value {
        let out = common::ok(oxemix(&args, &env));
        common::servers::assert_schema("fetch", &out);
        serde_json::from_str(out.trim()).unwrap()
    };
    let first = fetch();
    assert!(first["bytes"].as_u64().unwrap() > 0);
    assert_eq!(first["downloaded_bytes"], first["bytes"], "{first}");
    assert!(!staged.join(".oxemix-fetch").exists());
    // As if killed: one file gone, one cut short, one with a byte flipped (its size unchanged).
    // The next fetch downloads exactly those three again.
    let rel = |p: &str| staged.join("tests/fixtures").join(p);
    let gone = rel("rlds/bridge_like/bridge_like-train.tfrecord-00001-of-00003");
    let short = rel("rlds/fractal_like/features.json");
    let flipped = rel("mcap/robot_zstd.mcap");
    let sizes: u64 = [&gone, &short, &flipped]
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().len())
        .sum();
    std::fs::remove_file(&gone).unwrap();
    let text = std::fs::read(&short).unwrap();
    std::fs::write(&short, &text[..text.len() / 2]).unwrap();
    let mut bytes = std::fs::read(&flipped).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&flipped, &bytes).unwrap();
    // While another fetch holds --out, a second is refused and changes nothing.
    let held = lerobot::files::WriterLock::acquire(
        &staged.join(".oxemix-fetch").join(lerobot::files::LOCK_FILE),
        "a fetch",
    )
    .unwrap();
    let refused = oxemix(&args, &env);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(err.contains("fetch"), "{err}");
    assert!(!gone.exists());
    drop(held);
    let second = fetch();
    assert_eq!(second["downloaded_bytes"], sizes, "{second}");
    assert_eq!(fetch()["downloaded_bytes"], 0);
    assert!(!staged.join(".oxemix-fetch").exists());
    // Built from the staged copy, the corpus is the one built from the repository.
    let (a, b) = (tmp.path().join("from-staged"), tmp.path().join("from-repo"));
    common::ok(build(
        &mixture,
        staged.to_str().unwrap(),
        &a,
        &cache,
        &[],
        &[],
    ));
    build_from_repo(&mixture, &b, &cache, &[]);
    assert_eq!(output_tree(&a), output_tree(&b));
}

/// `oxemix fetch` of `mixture`'s sources under `root` into `staged`, its JSON summary on stdout.
fn fetch_args(
    mixture: &Path,
    root: &str,
    staged: &Path,
    cache: &Path,
    more: &[&str],
) -> Vec<String> {
    let mut args: Vec<String> = [
        "fetch",
        "--manifest",
        mixture.to_str().unwrap(),
        "--data-root",
        root,
        "--out",
        staged.to_str().unwrap(),
        "--cache-dir",
        cache.to_str().unwrap(),
        "--json",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    args.extend(more.iter().map(|a| a.to_string()));
    args
}

/// Waits (up to two minutes) until `done` holds, polling.
fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let start = std::time::Instant::now();
    while !done() {
        assert!(
            start.elapsed() < std::time::Duration::from_secs(120),
            "timed out waiting for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The files directly in `dir`.
fn files_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter(|e| e.metadata().is_ok_and(|m| m.is_file()))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

/// Sets a file's modification time an hour back: a killed process's partial download, long idle.
fn age(path: &Path) {
    let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(path)
        .unwrap()
        .set_modified(hour_ago)
        .unwrap();
}

/// A fetch and a build killed (SIGKILL) in the middle of a download leave nothing that looks
/// whole: every staged file and every cached object is complete and verified, the partial
/// download lies in a temporary directory nothing reads (cleared once it is stale), and the next
/// run downloads only what was not yet there, its corpus the one built from the repository.
#[test]
fn a_killed_fetch_or_build_resumes_without_downloading_again() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    // TFRecords (60 KiB each) come at 48 KiB/s, so a kill lands in the middle of one.
    let server = Server::start(
        &py,
        "s3",
        &[(&fx, "tests/fixtures")],
        &["slow:.tfrecord:49152"],
        tmp.path(),
    );
    let (root, env) = server.root();
    let mixture = sample_mixture(tmp.path(), "");

    // fetch: killed once a TFRecord is in place and the next one is on its way.
    let staged = tmp.path().join("staged");
    let partial_dir = staged.join(".oxemix-fetch");
    let fetch_cache = tmp.path().join("fetch-cache");
    let args = fetch_args(&mixture, root, &staged, &fetch_cache, &["--jobs", "1"]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = common::servers::command(&args, &env)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let tfrecords = |dir: &Path| {
        if !dir.is_dir() {
            return 0;
        }
        common::files(dir)
            .into_iter()
            .filter(|f| f.to_string_lossy().contains(".tfrecord") && !f.starts_with(&partial_dir))
            .count()
    };
    // Downloads in progress there (the fetch's lock file beside them is not one).
    let downloads = || -> Vec<PathBuf> {
        files_in(&partial_dir)
            .into_iter()
            .filter(|f| {
                f.file_name()
                    .is_some_and(|n| n != lerobot::files::LOCK_FILE)
            })
            .collect()
    };
    wait_for("a staged TFRecord and a partial one", || {
        tfrecords(&staged) >= 1 && !downloads().is_empty()
    });
    child.kill().unwrap();
    child.wait().unwrap();
    // At most the download the kill cut short (none if it fell between two files).
    let partial = downloads();
    assert!(partial.len() <= 1, "{partial:?}");
    let mut present = 0;
    for (rel, bytes) in output_tree(&staged) {
        let original = fx.join(rel.strip_prefix("tests/fixtures/").unwrap());
        assert_eq!(
            bytes,
            std::fs::read(&original).unwrap(),
            "{rel} is not whole"
        );
        present += bytes.len() as u64;
    }
    assert!(present > 0);
    let out = common::ok(oxemix(&args, &env));
    let second: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        second["downloaded_bytes"].as_u64().unwrap(),
        second["bytes"].as_u64().unwrap() - present,
        "{second}"
    );
    assert!(!partial_dir.exists());

    // build: killed once a TFRecord is cached and another is on its way.
    let cache = tmp.path().join("cache");
    let out = tmp.path().join("from-s3");
    let mut child =
        common::servers::build_command(&mixture, root, &out, &cache, &env, &["--jobs", "1"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
    let cached_urls = || -> Vec<String> {
        std::fs::read_dir(cache.join("ids"))
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                    .filter_map(|e| std::fs::read_to_string(e.path()).ok())
                    .filter_map(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                    .filter_map(|v| v["url"].as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    };
    wait_for("a cached TFRecord and a partial one", || {
        cached_urls().iter().any(|u| u.contains(".tfrecord"))
            && !files_in(&cache.join("tmp")).is_empty()
    });
    child.kill().unwrap();
    child.wait().unwrap();
    let before = cached_urls();
    let requests_before = server.fetched().len();
    // Every object is its bytes' SHA-256: nothing half-written is under objects/.
    for f in files_in(&cache.join("objects")) {
        use sha2::Digest;
        let sha = sha2::Sha256::digest(std::fs::read(&f).unwrap());
        let name = f.file_name().unwrap().to_str().unwrap().to_string();
        let hex: String = sha.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(name, hex, "{} is not whole", f.display());
    }
    let partial = files_in(&cache.join("tmp"));
    assert!(partial.len() <= 1, "{partial:?}");
    partial.iter().for_each(|p| age(p));
    common::ok(build(
        &mixture,
        root,
        &out,
        &cache,
        &env,
        &["--jobs", "1", "--resume"],
    ));
    assert!(
        partial.iter().all(|p| !p.exists()),
        "the stale partial download is cleared"
    );
    let again: Vec<String> = server.fetched()[requests_before..].to_vec();
    for url in &before {
        let key = url.strip_prefix("s3://oxemix").unwrap();
        assert!(
            !again.iter().any(|p| p.ends_with(key)),
            "{url} was cached whole and downloaded again: {again:?}"
        );
    }
    assert!(again.iter().any(|p| p.contains(".tfrecord")), "{again:?}");
    let local = tmp.path().join("from-repo");
    build_from_repo(&mixture, &local, &cache, &["--jobs", "1"]);
    assert_eq!(output_tree(&out), output_tree(&local));
}

/// A mixture pattern over a remote directory is matched against one delimited listing of it
/// (the names directly below), never a listing of every object below: over a bucket like
/// gs://gresearch/robotics that is one page instead of millions of keys.
#[test]
fn patterns_expand_over_one_delimited_listing_on_each_store() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixtures();
    let mixture = tmp.path().join("pattern.toml");
    std::fs::write(
        &mixture,
        format!(
            "[mixture]\nname = \"pattern\"\n\n[[dataset]]\nid = \"rlds\"\nmanifest = \"{}\"\n\
             data = \"{{data_root}}/tests/fixtures/rlds/*_like\"\n\
             exclude = [\"austin_*\", \"droid_*\", \"fractal_*\", \"taco_*\"]\n",
            common::repo()
                .join("manifests/bridge_orig.toml")
                .canonicalize()
                .unwrap()
                .display()
        ),
    )
    .unwrap();
    for kind in ["s3", "gcs", "hf"] {
        let server = Server::start(&py, kind, &[(&fx, "tests/fixtures")], &[], tmp.path());
        let (root, env) = server.root();
        let out = common::ok(oxemix(
            &[
                "build",
                "--plan",
                "--json",
                "--manifest",
                mixture.to_str().unwrap(),
                "--data-root",
                root,
                "--cache-dir",
                tmp.path().join(format!("cache-{kind}")).to_str().unwrap(),
            ],
            &env,
        ));
        let plan: serde_json::Value = serde_json::from_str(&out).unwrap();
        let names: Vec<&str> = plan["datasets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["bridge_like"], "{kind}");
        // The listings of the pattern's parent (not those of the dataset it matched).
        let parent: Vec<String> = server
            .requests()
            .into_iter()
            .map(|(_, p, _, _)| p.replace("%2F", "/").replace("%2f", "/"))
            .filter(|p| {
                (p.contains("list-type") || p.contains("/o?") || p.contains("/api/"))
                    && p.contains("rlds")
                    && !p.contains("bridge_like")
            })
            .collect();
        assert!(!parent.is_empty(), "{kind}: {:?}", server.requests());
        for p in &parent {
            let delimited = match kind {
                "hf" => !p.contains("recursive=true"),
                _ => p.contains("delimiter=/"),
            };
            assert!(delimited, "{kind}: {p} lists every object below");
        }
    }
}
