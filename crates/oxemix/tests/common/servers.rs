//! Object-store servers started by a test on 127.0.0.1 (`tests/python/object_servers.py`), and
//! the oxemix runs that read from them.

use std::io::BufRead;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The interpreter with moto, gcp-storage-emulator and huggingface_hub (`OXEMIX_SERVERS_PYTHON`,
/// which `scripts/test` sets up); unset, the test fails rather than pass unchecked, unless
/// `OXEMIX_SKIP_SERVERS=1` says to skip these tests on purpose.
pub fn servers_python() -> Option<String> {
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

pub struct Server {
    child: Child,
    pub endpoint: String,
    log: PathBuf,
    kind: &'static str,
}

impl Server {
    /// Starts a `kind` server holding `uploads` (`(local dir, key prefix)`), with `faults`.
    pub fn start(
        py: &str,
        kind: &'static str,
        uploads: &[(&Path, &str)],
        faults: &[&str],
        dir: &Path,
    ) -> Server {
        let log = dir.join(format!("{kind}-{}.log", faults.len()));
        let _ = std::fs::remove_file(&log);
        let mut cmd = Command::new(py);
        cmd.arg(super::repo().join("tests/python/object_servers.py"))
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
    pub fn root(&self) -> (&'static str, Vec<(&'static str, String)>) {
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
    pub fn requests(&self) -> Vec<(String, String, u64, u64)> {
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

    /// Every line of the server's request log as it is (method, path, status, bytes, fault, and
    /// whether the request carried an Authorization header and to which Host it was sent).
    pub fn log(&self) -> Vec<serde_json::Value> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    /// The decoded paths of the files downloaded (GETs with a body, listings left out).
    pub fn fetched(&self) -> Vec<String> {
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
pub fn sample_mixture(dir: &Path, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(super::repo().join("manifests/sample.toml")).unwrap();
    let manifests = super::repo().join("manifests").canonicalize().unwrap();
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

pub fn oxemix(args: &[&str], env: &[(&str, String)]) -> std::process::Output {
    command(args, env).output().unwrap()
}

/// The oxemix command with `args`, its environment cleared of store settings and given `env`.
pub fn command(args: &[&str], env: &[(&str, String)]) -> Command {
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
    cmd
}

pub fn build(
    mixture: &Path,
    root: &str,
    out: &Path,
    cache: &Path,
    env: &[(&str, String)],
    more: &[&str],
) -> std::process::Output {
    build_command(mixture, root, out, cache, env, more)
        .output()
        .unwrap()
}

pub fn build_command(
    mixture: &Path,
    root: &str,
    out: &Path,
    cache: &Path,
    env: &[(&str, String)],
    more: &[&str],
) -> Command {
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
    command(&args, env)
}

/// `mixture` built into `out` from the repository's own files (the data root every remote
/// build is compared with); the build must succeed.
pub fn build_from_repo(mixture: &Path, out: &Path, cache: &Path, more: &[&str]) {
    let repo = super::repo().canonicalize().unwrap();
    super::ok(build(
        mixture,
        repo.to_str().unwrap(),
        out,
        cache,
        &[],
        more,
    ));
}

pub fn output_tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut t = super::tree(dir);
    t.retain(|k, _| !k.starts_with(".oxemix"));
    t
}

pub fn fixtures() -> PathBuf {
    super::repo().join("tests/fixtures").canonicalize().unwrap()
}

/// `text` (one JSON document, or JSON Lines) validates against `docs/schemas/NAME.schema.json`
/// under the `jsonschema` package's Draft 2020-12 validator (`tests/python/check_schema.py`,
/// run with the servers' interpreter, which has it); skipped only with the servers.
pub fn assert_schema(name: &str, text: &str) {
    let Some(py) = servers_python() else {
        return;
    };
    let schema = super::repo().join(format!("docs/schemas/{name}.schema.json"));
    let mut child = Command::new(&py)
        .arg(super::repo().join("tests/python/check_schema.py"))
        .arg(&schema)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e}"));
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "not the documented {name} schema ({}):\n{}\n{text}",
        schema.display(),
        String::from_utf8_lossy(&out.stderr)
    );
}
