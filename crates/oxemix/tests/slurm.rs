//! The Slurm example of `docs/PIPELINE.md`, run for real: a single-node Slurm cluster
//! (Debian's slurm-wlm with munge, `tests/slurm/cluster.sh`, in a temporary directory) runs the
//! documented array job, one `--shard i/n` per task, reading the sample's sources from the S3
//! test server and writing shards to a shared directory, then the documented merge as a job
//! that depends on it; the merged corpus equals a one-machine build byte for byte.
//!
//! It needs root and the Slurm and munge commands (`scripts/setup-test-system` installs them); without
//! them it fails, unless `OXEMIX_SKIP_SLURM=1` says to skip it on purpose.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::servers::{
    build_from_repo, fixtures, output_tree, sample_mixture, servers_python, Server,
};

/// The two shell blocks under "### Slurm array job" in `docs/PIPELINE.md`: the array job and
/// the merge.
fn documented_scripts() -> (String, String) {
    let doc = std::fs::read_to_string(common::repo().join("docs/PIPELINE.md")).unwrap();
    let section = &doc[doc.find("### Slurm array job").expect("the Slurm section")..];
    let blocks: Vec<&str> = section
        .split("```sh\n")
        .skip(1)
        .take(2)
        .map(|b| &b[..b.find("```").unwrap()])
        .collect();
    (blocks[0].to_string(), blocks[1].to_string())
}

struct Cluster {
    dir: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let out = Command::new(common::repo().join("tests/slurm/cluster.sh"))
            .arg("start")
            .arg(dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "the Slurm cluster did not start: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Cluster {
            dir: dir.to_path_buf(),
        }
    }

    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }

    fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf());
        c
    }

    /// Waits until no job is queued or running (at most `limit`).
    fn wait_idle(&self, limit: Duration) {
        let start = Instant::now();
        loop {
            let out = self
                .command("squeue")
                .args(["-h", "-o", "%i %T"])
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
            if out.status.success() && text.is_empty() {
                return;
            }
            assert!(
                start.elapsed() < limit,
                "the jobs did not finish in {limit:?}: {text}"
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// The state and exit code of every job and array task Slurm still remembers.
    fn states(&self) -> String {
        let out = self
            .command("scontrol")
            .args(["show", "job", "-o"])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| {
                let field = |k: &str| {
                    l.split_whitespace()
                        .find_map(|w| w.strip_prefix(k))
                        .unwrap_or("?")
                        .to_string()
                };
                // An array task is known by its array's id.
                let id = match field("ArrayJobId=") {
                    a if a != "?" => a,
                    _ => field("JobId="),
                };
                format!("{id} {} {}", field("JobState="), field("ExitCode="))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(common::repo().join("tests/slurm/cluster.sh"))
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

#[test]
fn the_documented_slurm_array_job_builds_shards_from_s3_that_merge_into_a_one_machine_build() {
    if std::env::var("OXEMIX_SKIP_SLURM").as_deref() == Ok("1") {
        eprintln!("OXEMIX_SKIP_SLURM=1: the Slurm test is skipped");
        return;
    }
    let Some(py) = servers_python() else { return };
    for tool in [
        "sbatch",
        "squeue",
        "scontrol",
        "slurmctld",
        "slurmd",
        "munged",
    ] {
        let found = Command::new("sh")
            .arg("-c")
            .arg(format!("command -v {tool}"))
            .output()
            .unwrap()
            .status
            .success();
        assert!(
            found,
            "{tool} is not installed: scripts/setup-test-system installs slurm-wlm and munge \
             (or set OXEMIX_SKIP_SLURM=1 to skip this test on purpose)"
        );
    }
    let tmp = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&tmp.path().join("slurm"));
    let fx = fixtures();
    let server = Server::start(&py, "s3", &[(&fx, "tests/fixtures")], &[], tmp.path());
    let (root, env) = server.root();
    let mixture = sample_mixture(tmp.path(), "");
    let shared = tmp.path().join("shared");
    std::fs::create_dir_all(&shared).unwrap();
    let corpus = tmp.path().join("corpus");
    let cache = tmp.path().join("cache");

    // The documented scripts, with this test's paths, four tasks and the node's size. Four
    // shards split Bridge-like's three files of two episodes, so three tasks read a TFRecord
    // file in part (streamed, as far as their range).
    let (array, merge) = documented_scripts();
    let bin = Path::new(env!("CARGO_BIN_EXE_oxemix"));
    let array = array
        .replace("--array=0-31", "--array=0-3")
        .replace("--cpus-per-task=32", "--cpus-per-task=1")
        .replace("--mem=64G", "--mem=1G")
        .replace("manifests/oxemix.toml", mixture.to_str().unwrap())
        .replace("/data/tfds", root)
        .replace("/scratch/oxemix", shared.to_str().unwrap());
    let merge = merge
        .replace("/scratch/oxemix", shared.to_str().unwrap())
        .replace("/data/oxemix-corpus", corpus.to_str().unwrap());
    for (what, script) in [("array", &array), ("merge", &merge)] {
        assert!(
            !script.contains("/data/") && !script.contains("/scratch/"),
            "docs/PIPELINE.md's {what} script changed: {script}"
        );
    }
    let job = tmp.path().join("array.sh");
    std::fs::write(&job, &array).unwrap();
    // Every task finds `oxemix` on PATH, the store in its environment and the cache.
    let path = format!(
        "{}:{}",
        bin.parent().unwrap().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut exports = vec![
        ("PATH".to_string(), path),
        (
            "OXEMIX_CACHE_DIR".to_string(),
            cache.to_str().unwrap().to_string(),
        ),
    ];
    exports.extend(env.iter().map(|(k, v)| (k.to_string(), v.clone())));
    let submit = |args: &[&str]| -> String {
        let mut c = cluster.command("sbatch");
        c.args(["--parsable", "--chdir"])
            .arg(tmp.path())
            .arg("--output")
            .arg(tmp.path().join("slurm-%A_%a.out"))
            .args(args);
        c.env("SBATCH_EXPORT", "ALL");
        for (k, v) in &exports {
            c.env(k, v);
        }
        let out = c.output().unwrap();
        assert!(
            out.status.success(),
            "sbatch {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap()
            .to_string()
    };
    let array_id = submit(&[job.to_str().unwrap()]);
    let after = format!("--dependency=afterok:{array_id}");
    let merge_id = submit(&[after.as_str(), "--wrap", merge.trim()]);
    cluster.wait_idle(Duration::from_secs(600));
    let states = cluster.states();
    let logs: String = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("slurm-"))
        .map(|e| {
            format!(
                "== {}\n{}",
                e.file_name().to_string_lossy(),
                std::fs::read_to_string(e.path()).unwrap_or_default()
            )
        })
        .collect();
    for (id, tasks) in [(&array_id, 4), (&merge_id, 1)] {
        let mine: Vec<&str> = states
            .lines()
            .filter(|l| l.split(' ').next() == Some(id.as_str()))
            .collect();
        assert!(
            mine.len() == tasks && mine.iter().all(|l| l.ends_with("COMPLETED 0:0")),
            "job {id}:\n{states}\n{logs}"
        );
    }
    let shards: Vec<String> = std::fs::read_dir(&shared)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(shards.len(), 4, "{shards:?}\n{logs}");
    // The merged corpus is the one-machine build of the same sources.
    let local = tmp.path().join("local");
    build_from_repo(&mixture, &local, &tmp.path().join("local-cache"), &[]);
    let (want, got) = (output_tree(&local), output_tree(&corpus));
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>(),
        "{logs}"
    );
    for (k, v) in &want {
        assert!(got[k] == *v, "{k} differs from the one-machine build");
    }
}
