//! `oxemix push` to the object stores of the remote tests (moto's S3, gcp-storage-emulator, the
//! Hub stand-in), started on 127.0.0.1 behind the fault-injecting proxy of
//! `tests/python/object_servers.py`:
//! with refused and dropped requests, a file large enough for multipart and resumable uploads,
//! and a push killed in the middle, the pushed corpus read back by the stores' own clients
//! equals the local one byte for byte, and what was there verified is not sent again.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::Stdio;

use common::servers::{command, oxemix, servers_python, Server};
use serde_json::Value;

/// The sample corpus, built, plus an 11 MiB file (more than two S3 parts of 5 MiB).
fn corpus_with_a_large_file(dir: &Path) -> std::path::PathBuf {
    let corpus = dir.join("corpus");
    common::build(
        &common::repo().join("manifests/sample.toml"),
        None,
        &corpus,
        false,
    );
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    let big: Vec<u8> = (0..11 << 20)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    std::fs::create_dir_all(corpus.join("extra")).unwrap();
    std::fs::write(corpus.join("extra/large.bin"), big).unwrap();
    corpus
}

/// A push's `--json` summary, checked against its documented schema (docs/JSON.md).
fn json(out: std::process::Output) -> Value {
    let text = common::ok(out);
    common::servers::assert_schema("push", &text);
    serde_json::from_str(&text).unwrap()
}

/// What the store holds under `prefix`, downloaded by its own client.
fn read_back(
    py: &str,
    server: &Server,
    kind: &str,
    prefix: &str,
    dir: &Path,
) -> Vec<(String, Vec<u8>)> {
    let out = dir.join(format!("read-back-{kind}"));
    let status = std::process::Command::new(py)
        .arg(common::repo().join("tests/python/read_back.py"))
        .args([kind, &server.endpoint, prefix])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "{kind}: read_back.py failed");
    common::tree(&out).into_iter().collect()
}

fn local_tree(corpus: &Path) -> Vec<(String, Vec<u8>)> {
    common::servers::output_tree(corpus).into_iter().collect()
}

#[test]
fn a_push_through_faults_leaves_each_store_holding_the_corpus_byte_for_byte() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let corpus = corpus_with_a_large_file(tmp.path());
    let c = corpus.to_str().unwrap();
    for (kind, faults) in [
        (
            "s3",
            vec![
                "status:bridge_orig/meta/info.json:503:2",
                "status:modality.json:429:1",
                "drop:data/chunk-000/file-000.parquet:1",
                "status:partNumber=2:500:1",
            ],
        ),
        (
            "gcs",
            vec![
                "status:bridge_orig%2Fmeta%2Finfo.json:503:2",
                "status:modality.json:429:1",
                "drop:data%2Fchunk-000%2Ffile-000.parquet:1",
                "status:upload_id:503:1",
            ],
        ),
    ] {
        let server = Server::start(&py, kind, &[], &faults, tmp.path());
        let (root, env) = server.root();
        let dest = format!("{root}/pushed");
        let summary = json(oxemix(
            &[
                "push",
                c,
                &dest,
                "--part-size",
                "5M",
                "--json",
                "--progress",
                "off",
            ],
            &env,
        ));
        assert_eq!(summary["already_there"], 0, "{kind}: {summary}");
        assert_eq!(summary["sent"], summary["files"], "{kind}: {summary}");
        let log = server.log();
        let faulted: Vec<&str> = log.iter().filter_map(|l| l["fault"].as_str()).collect();
        for want in ["status", "drop"] {
            assert!(
                faulted.contains(&want),
                "{kind}: no {want} fault was met: {faulted:?}"
            );
        }
        // Parts: the large file went in more than one request.
        let large = log
            .iter()
            .filter(|l| {
                let p = l["path"].as_str().unwrap();
                p.contains("large.bin") || p.contains("upload_id")
            })
            .count();
        assert!(large >= 3, "{kind}: the large file in {large} requests");
        assert_eq!(
            read_back(&py, &server, kind, "pushed", tmp.path()),
            local_tree(&corpus),
            "{kind}: the store does not hold the corpus"
        );
        // Pushed again: everything is there and verified, nothing is sent.
        let before = server.requests().len();
        let again = json(oxemix(
            &["push", c, &dest, "--json", "--part-size", "5M"],
            &env,
        ));
        assert_eq!(again["sent"], 0, "{kind}: {again}");
        assert_eq!(again["already_there"], summary["files"]);
        let puts = server.requests()[before..]
            .iter()
            .filter(|(m, ..)| m == "PUT" || m == "POST")
            .count();
        assert_eq!(puts, 0, "{kind}: a second push sent {puts} requests");
        // Read through oxemix's own remote reader, a pushed dataset validates.
        let out = oxemix(
            &[
                "validate",
                &format!("{dest}/bridge_orig"),
                "--cache-dir",
                tmp.path().join(format!("cache-{kind}")).to_str().unwrap(),
            ],
            &env,
        );
        common::ok(out);
    }
}

/// What a request to a `kind` store under `pushed/` did: `("upload", rel)` for a request that
/// sends a file's bytes (S3: a PUT of the object or a part; GCS: a media upload or a resumable
/// chunk), `("delete", rel)` for a delete (S3's bulk delete names no key: `"*"`), else `None`.
fn upload_or_delete(kind: &str, method: &str, path: &str) -> Option<(&'static str, String)> {
    let decoded = path
        .replace("%2F", "/")
        .replace("%2E", ".")
        .replace("%5F", "_");
    let rel = |after: &str| {
        decoded
            .split(after)
            .nth(1)
            .map(|r| r.split(['?', '&']).next().unwrap_or(r).to_string())
    };
    match (kind, method) {
        ("s3", "PUT") => Some(("upload", rel("/pushed/")?)),
        ("s3", "POST") if path.contains("?delete") => Some(("delete", "*".into())),
        ("gcs", "POST") if path.contains("uploadType=media") => {
            Some(("upload", rel("name=pushed/")?))
        }
        ("gcs", "PUT") if path.contains("upload_id") => Some(("upload", rel("name=pushed/")?)),
        ("gcs", "DELETE") => Some(("delete", rel("/o/pushed/")?)),
        _ => None,
    }
}

fn a_killed_push_goes_on_without_sending_what_is_there_again(kind: &'static str) {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let corpus = corpus_with_a_large_file(tmp.path());
    let c = corpus.to_str().unwrap();
    // Every upload waits 150 ms: one at a time, the push is still sending when it is killed.
    let server = Server::start(&py, kind, &[], &["delay:pushed:150"], tmp.path());
    let (root, env) = server.root();
    let dest = format!("{root}/pushed");
    let mut child = command(
        &["push", c, &dest, "--jobs", "1", "--progress", "off"],
        &env,
    )
    .stdout(Stdio::null())
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    // What each request since `from` uploaded or deleted, in order.
    let actions = |server: &Server, from: usize| -> Vec<(&'static str, String)> {
        server.requests()[from..]
            .iter()
            .filter(|(_, _, status, _)| (200..300).contains(status) || *status == 308)
            .filter_map(|(m, p, ..)| upload_or_delete(kind, m, p))
            .collect()
    };
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while actions(&server, 0).len() < 6 {
        assert!(
            std::time::Instant::now() < deadline,
            "{kind}: the push sent nothing"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "{kind}: the push ended before it was killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // The remote corpus is not whole: oxemix.json goes last.
    assert!(!actions(&server, 0)
        .iter()
        .any(|(_, rel)| rel == "oxemix.json"));
    // A dry run says what is left and sends nothing.
    let n = server.requests().len();
    let plan = json(oxemix(&["push", c, &dest, "--dry-run", "--json"], &env));
    assert!(server.requests()[n..]
        .iter()
        .all(|(m, ..)| m == "GET" || m == "HEAD"));
    let files = plan["files"].as_u64().unwrap();
    let there = plan["already_there"].as_u64().unwrap();
    assert!(there >= 5 && there < files, "{kind}: {plan}");
    let to_send: Vec<String> = plan["to_send"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    assert_eq!(to_send.len() as u64, files - there);
    // Run again: it sends exactly what was left, and the store holds the corpus.
    let n = server.requests().len();
    let summary = json(oxemix(
        &["push", c, &dest, "--json", "--progress", "off"],
        &env,
    ));
    assert_eq!(
        summary["sent"].as_u64().unwrap(),
        files - there,
        "{summary}"
    );
    let sent = actions(&server, n);
    for (_, rel) in &sent {
        assert!(
            to_send.contains(rel),
            "{kind}: {rel} was there verified and sent again"
        );
    }
    assert_eq!(
        sent.last().map(|(_, rel)| rel.as_str()),
        Some("oxemix.json"),
        "{kind}: oxemix.json not last"
    );
    assert_eq!(
        read_back(&py, &server, kind, "pushed", tmp.path()),
        local_tree(&corpus)
    );
    // A changed corpus pushed over the old one: the old manifest leaves before anything else is
    // sent, and comes back last.
    std::fs::write(
        corpus.join("extra/new.txt"),
        b"a file the first push did not have",
    )
    .unwrap();
    let n = server.requests().len();
    let summary = json(oxemix(
        &["push", c, &dest, "--json", "--progress", "off"],
        &env,
    ));
    assert_eq!(summary["sent"], 2, "{summary}");
    let order = actions(&server, n);
    let at = |what: &str, rel: &str| {
        order
            .iter()
            .position(|(w, r)| *w == what && (r == rel || r == "*"))
            .unwrap_or_else(|| panic!("{kind}: no {what} {rel} in {order:?}"))
    };
    assert!(
        at("delete", "oxemix.json") < at("upload", "extra/new.txt"),
        "{order:?}"
    );
    assert!(
        at("upload", "extra/new.txt") < at("upload", "oxemix.json"),
        "{order:?}"
    );
    assert_eq!(
        read_back(&py, &server, kind, "pushed", tmp.path()),
        local_tree(&corpus)
    );
}

#[test]
fn a_killed_push_to_s3_goes_on_without_sending_what_is_there_again() {
    a_killed_push_goes_on_without_sending_what_is_there_again("s3");
}

#[test]
fn a_killed_push_to_gcs_goes_on_without_sending_what_is_there_again() {
    a_killed_push_goes_on_without_sending_what_is_there_again("gcs");
}

#[test]
fn a_push_names_what_it_cannot_do() {
    let tmp = tempfile::tempdir().unwrap();
    let out = oxemix(
        &["push", tmp.path().to_str().unwrap(), "s3://bucket/x"],
        &[],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is neither a corpus"), "{err}");
    let dataset = common::repo().join("tests/fixtures/lerobot_v30");
    let out = oxemix(
        &["push", dataset.to_str().unwrap(), "https://example.com/x"],
        &[],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("read-only"), "{err}");
}

/// The stand-in's tree entries under `prefix` (path below it, size, git oid, LFS oid).
fn hub_tree(py: &str, endpoint: &str, prefix: &str) -> Vec<(String, u64, String, String)> {
    let script = r#"
import json, sys, requests
ep, prefix = sys.argv[1], sys.argv[2]
items = requests.get(f"{ep}/api/datasets/oxemix/sample/tree/main/{prefix}", params={"recursive": "true"}).json()
print(json.dumps([[i["path"][len(prefix) + 1:], i["size"], i["oid"], (i.get("lfs") or {}).get("oid", "")]
                  for i in items if i["type"] == "file"]))
"#;
    let out = std::process::Command::new(py)
        .args(["-c", script, endpoint, prefix])
        .output()
        .unwrap();
    let mut v: Vec<(String, u64, String, String)> = serde_json::from_str(&common::ok(out)).unwrap();
    v.sort();
    v
}

#[test]
fn a_push_to_the_hub_commits_what_huggingface_hub_commits() {
    let Some(py) = servers_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let corpus = corpus_with_a_large_file(tmp.path());
    let c = corpus.to_str().unwrap();
    let server = Server::start(
        &py,
        "hf",
        &[],
        &[
            "status:preupload:503:1",
            "status:objects/batch:429:1",
            "drop:/lfs-upload/:1",
            "status:/commit/main:503:1",
        ],
        tmp.path(),
    );
    let (root, env) = server.root();
    let dest = format!("{root}/pushed");
    let summary = json(oxemix(
        &["push", c, &dest, "--json", "--progress", "off"],
        &env,
    ));
    let files = summary["files"].as_u64().unwrap();
    assert_eq!(summary["sent"].as_u64(), Some(files), "{summary}");
    let log = server.log();
    for want in ["status", "drop"] {
        assert!(
            log.iter().any(|l| l["fault"] == want),
            "no {want} fault was met"
        );
    }
    // Commits of at most 96 files, oxemix.json in a commit of its own after them.
    let commits = log
        .iter()
        .filter(|l| {
            l["method"] == "POST"
                && l["path"].as_str().unwrap().contains("/commit/main")
                && l["status"] == 200
        })
        .count() as u64;
    assert_eq!(commits, (files - 1).div_ceil(96) + 1);
    // The large file (11 MiB, over the stand-in's 5 MiB part size) went in parts.
    assert!(log
        .iter()
        .any(|l| l["path"].as_str().unwrap().contains("/part/")));
    assert_eq!(
        read_back(&py, &server, "hf", "pushed", tmp.path()),
        local_tree(&corpus)
    );
    // The real huggingface_hub client, uploading the same folder to a fresh stand-in (so that
    // it uploads every LFS object itself, as the push did), makes the same files: the stand-in
    // answers both alike.
    let fresh_dir = tmp.path().join("fresh");
    std::fs::create_dir_all(&fresh_dir).unwrap();
    let fresh = Server::start(&py, "hf", &[], &[], &fresh_dir);
    let status = std::process::Command::new(&py)
        .arg(common::repo().join("tests/python/hub_upload.py"))
        .args([&fresh.endpoint, c, "pushed"])
        .status()
        .unwrap();
    assert!(status.success(), "huggingface_hub's upload_folder failed");
    assert!(
        fresh
            .log()
            .iter()
            .any(|l| l["path"].as_str().unwrap().contains("/part/")),
        "huggingface_hub sent the large file in one piece"
    );
    let ours = hub_tree(&py, &server.endpoint, "pushed");
    assert_eq!(ours.len() as u64, files);
    assert_eq!(ours, hub_tree(&py, &fresh.endpoint, "pushed"));
    // Pushed again: nothing is sent, no commit made.
    let before = server.requests().len();
    let again = json(oxemix(&["push", c, &dest, "--json"], &env));
    assert_eq!(again["sent"], 0, "{again}");
    assert!(server.requests()[before..]
        .iter()
        .all(|(m, ..)| m == "GET" || m == "HEAD"));
    // Read through oxemix's own remote reader, a pushed dataset validates.
    let cache = tmp.path().join("cache-hf");
    let out = oxemix(
        &[
            "validate",
            &format!("{dest}/bridge_orig"),
            "--cache-dir",
            cache.to_str().unwrap(),
        ],
        &env,
    );
    common::ok(out);
}
