//! Helpers shared by the integration tests.

#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

pub mod servers;

/// Copies a directory tree.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

/// Every file under a directory, sorted.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(files(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// The repository's root.
pub fn repo() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../..")
}

/// Every file of a directory tree by relative path, with its bytes.
pub fn tree(root: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    files(root)
        .into_iter()
        .map(|f| {
            (
                f.strip_prefix(root).unwrap().display().to_string(),
                std::fs::read(&f).unwrap(),
            )
        })
        .collect()
}

/// Writes a one-dataset mixture manifest in `dir` naming `manifest` (under manifests/) and `data`.
pub fn one_dataset_mixture(dir: &Path, manifest: &str, data: &Path) -> PathBuf {
    let path = dir.join("mixture.toml");
    std::fs::write(
        &path,
        format!(
            "[mixture]\nname = \"test\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\n",
            repo().join("manifests").join(manifest).display(),
            data.display()
        ),
    )
    .unwrap();
    path
}

/// Builds `mixture` (optionally one named sub-mixture of it) into `out` in-process, with
/// lerobot's writer settings and no progress bars.
pub fn build(
    mixture: &Path,
    select: Option<&str>,
    out: &Path,
    strict: bool,
) -> oxemix::corpus::build::BuildSummary {
    oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
        select: select.map(String::from),
        strict,
        ..build_options(mixture, out)
    })
    .unwrap()
}

/// The options of a whole, fresh, quarantining build of `mixture` into `out`, with lerobot's
/// writer settings and no progress bars; change fields with struct update syntax.
pub fn build_options(mixture: &Path, out: &Path) -> oxemix::corpus::build::BuildOptions {
    oxemix::corpus::build::BuildOptions {
        mixture: mixture.to_path_buf(),
        select: None,
        data_root: None,
        out: out.to_path_buf(),
        shard: oxemix::corpus::Shard::WHOLE,
        resume: false,
        strict: false,
        writer: lerobot::writer::WriterOptions::default(),
        alpha: None,
        global_quantiles: oxemix::corpus::GlobalQuantiles::Merged,
        rotation: None,
        openvla_padding: false,
        reencode: false,
        report: Default::default(),
    }
}

/// The bundled sample corpus (manifests/sample.toml) built into `out` and verbalized, as
/// `scripts/sample` then `oxemix verbalize` make it.
pub fn verbalized_sample(out: &Path) -> oxemix::corpus::build::BuildSummary {
    let summary = build(&repo().join("manifests/sample.toml"), None, out, true);
    oxemix::annotate::verbalize_corpus::verbalize_corpus(
        out,
        &oxemix::annotate::verbalize::Options::default(),
        &Default::default(),
    )
    .unwrap();
    summary
}

/// Writes 4-token, 48-wide V-JEPA 2 latents (offset 2) of the primary camera beside every
/// dataset of `corpus`, with the small encoder committed as a fixture.
pub fn small_latents(corpus: &Path) {
    let fixture = repo().join("tests/fixtures/latents/two_tubelets");
    let config =
        serde_json::from_str(&std::fs::read_to_string(fixture.join("config.json")).unwrap())
            .unwrap();
    oxemix::annotate::latents::latents_corpus(&oxemix::annotate::latents::LatentsOptions {
        corpus: corpus.to_path_buf(),
        weights: fixture.join("model.safetensors"),
        config,
        offset: 2,
        view: "primary".into(),
        stride: 1,
        pool: oxemix::annotate::latents::Pool::None,
        dtype: candle_core::DType::F32,
        batch: 8,
        device: candle_core::Device::Cpu,
        pipeline: latents::preprocess::Pipeline::Robot,
        shard_rows: 4096,
        report: Default::default(),
    })
    .unwrap();
}

/// Runs the `oxemix` binary with `args`.
pub fn run_oxemix(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
        .args(args)
        .output()
        .unwrap()
}

/// The standard output of a command that must succeed.
pub fn ok(out: std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The interpreter with lerobot 0.6.1 (`OXEMIX_PYTHON`, which `scripts/test` sets up), or `None`
/// when `OXEMIX_SKIP_PYTHON=1` says to skip the lerobot checks on purpose; unset, it panics
/// rather than let a check pass without running.
pub fn python() -> Option<String> {
    if std::env::var("OXEMIX_SKIP_PYTHON").as_deref() == Ok("1") {
        return None;
    }
    Some(std::env::var("OXEMIX_PYTHON").unwrap_or_else(|_| {
        panic!(
            "OXEMIX_PYTHON is not set: run scripts/test (which installs lerobot in a virtualenv), \
             or set OXEMIX_SKIP_PYTHON=1 to skip the lerobot check on purpose"
        )
    }))
}

/// lerobot 0.6.1 loads every dataset of `roots`, every item (`tests/python/check_lerobot_load.py`,
/// its Hugging Face cache under `dir`); skipped only under `OXEMIX_SKIP_PYTHON=1`.
pub fn assert_lerobot_loads(dir: &Path, roots: &[PathBuf]) {
    let Some(py) = python() else {
        eprintln!("OXEMIX_SKIP_PYTHON=1: lerobot check skipped");
        return;
    };
    let out = std::process::Command::new(&py)
        .arg(repo().join("tests/python/check_lerobot_load.py"))
        .args(roots)
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_HOME", dir.join("hf"))
        .output()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "lerobot check failed:\n{text}");
    assert_eq!(text.matches("ok ").count(), roots.len(), "{text}");
}

/// The interpreters' long-lived `SCRIPT --serve` processes (`tests/python/lerobot_frames.py`,
/// `lerobot_misreads.py`), one per interpreter and script, shared by a test binary's tests (the
/// process is held, not waited for: it ends when the binary's exit closes its stdin).
type Served = (
    std::process::Child,
    std::process::ChildStdin,
    std::io::BufReader<std::process::ChildStdout>,
);
static SERVED: std::sync::OnceLock<
    std::sync::Mutex<std::collections::BTreeMap<(String, String), Served>>,
> = std::sync::OnceLock::new();

/// One request to `py tests/python/SCRIPT --serve` (a JSON line; the reply is one JSON line):
/// a test binary imports torch and lerobot (seven seconds) once per interpreter instead of once
/// per check. The process reads its requests until the binary exits; its stderr is the test's.
pub fn served(py: &str, script: &str, request: &serde_json::Value) -> serde_json::Value {
    use std::io::{BufRead, Write};
    let all = SERVED.get_or_init(Default::default);
    let mut all = all.lock().unwrap_or_else(|e| e.into_inner());
    let (_, stdin, stdout) = all
        .entry((py.to_string(), script.to_string()))
        .or_insert_with(|| {
            let mut child = std::process::Command::new(py)
                .arg(repo().join("tests/python").join(script))
                .arg("--serve")
                .env("HF_HUB_OFFLINE", "1")
                .stdin(std::process::Stdio::piped())
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap_or_else(|e| panic!("cannot run {py}: {e}"));
            let stdin = child.stdin.take().unwrap();
            let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
            (child, stdin, stdout)
        });
    writeln!(stdin, "{request}").unwrap_or_else(|e| panic!("{script} ({py}): {e}"));
    stdin.flush().unwrap();
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    assert!(
        !line.is_empty(),
        "{script} ({py}) ended before answering {request} (its stderr is above)"
    );
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("{script}: {e}: {line}"))
}
