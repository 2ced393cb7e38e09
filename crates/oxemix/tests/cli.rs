//! The command line's own behaviour: a closed pipe, the generated completions and man pages,
//! what `validate` says of a LeRobot v2 dataset, and what `--help` names.

#![allow(clippy::unwrap_used)]

mod common;

use std::process::{Command, Stdio};

fn oxemix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_oxemix"))
}

/// `oxemix inspect DIR --json | head -1`: the reader goes away before oxemix prints, and oxemix
/// ends without a panic (killed by SIGPIPE, as other Unix tools are), not with exit code 101.
#[test]
fn a_closed_pipe_ends_oxemix_quietly() {
    let dataset = common::repo().join("tests/fixtures/rlds/bridge_like");
    for args in [
        vec!["inspect", dataset.to_str().unwrap(), "--json"],
        vec!["completions", "bash"],
    ] {
        let mut child = oxemix()
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Closed at once: oxemix's first write finds no reader.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !stderr.contains("panicked") && out.status.code() != Some(101),
            "{args:?}: {:?}\n{stderr}",
            out.status
        );
        assert!(stderr.trim().is_empty(), "{args:?}: {stderr}");
    }
}

#[test]
fn completions_for_each_shell_name_every_subcommand() {
    for shell in ["bash", "zsh", "fish"] {
        let out = oxemix().args(["completions", shell]).output().unwrap();
        assert!(out.status.success(), "{shell}");
        let text = String::from_utf8(out.stdout).unwrap();
        for sub in [
            "build",
            "merge",
            "export",
            "fetch",
            "verbalize",
            "latents",
            "train",
            "report",
            "view",
        ] {
            assert!(text.contains(sub), "{shell} completion lacks {sub}");
        }
        assert!(text.contains("--data-root"), "{shell}: no flags");
        // The values of an enum flag complete too (--paradigm's, --normalization's), as each
        // shell lists them.
        let listed = |values: &[&str]| match shell {
            "bash" => text.contains(&values.join(" ")),
            "zsh" => text.contains(&format!("({})", values.join(" "))),
            // fish: one `VALUE\t''` line each.
            _ => values.iter().all(|v| text.contains(&format!("{v}\\t''"))),
        };
        assert!(
            listed(&["pi", "lpi", "wpi", "lwpi"]),
            "{shell}: --paradigm's values"
        );
        assert!(
            listed(&["dataset", "embodiment", "corpus"]),
            "{shell}: --normalization's values"
        );
    }
    // bash reads the script without a syntax error.
    let script = oxemix()
        .args(["completions", "bash"])
        .output()
        .unwrap()
        .stdout;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("oxemix.bash");
    std::fs::write(&path, script).unwrap();
    let ok = Command::new("bash").arg("-n").arg(&path).status().unwrap();
    assert!(ok.success());
}

#[test]
fn man_pages_are_written_for_oxemix_and_each_subcommand() {
    let dir = tempfile::tempdir().unwrap();
    let out = oxemix().arg("man").arg(dir.path()).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for page in [
        "oxemix.1",
        "oxemix-build.1",
        "oxemix-fetch.1",
        "oxemix-train.1",
    ] {
        let text = std::fs::read_to_string(dir.path().join(page)).unwrap();
        assert!(
            text.starts_with(".ie") || text.contains(".TH"),
            "{page}: {text:.200}"
        );
        assert!(text.contains(".SH"), "{page} has no sections");
    }
    let build = std::fs::read_to_string(dir.path().join("oxemix-build.1")).unwrap();
    assert!(
        build.contains("data\\-root"),
        "the build page names its flags"
    );
}

/// A v2.1 dataset is not a broken v3.0 one: one problem, saying what it is and what to run.
#[test]
fn validate_says_a_v2_dataset_is_v2_and_how_to_convert_it() {
    let v21 = common::repo().join("tests/fixtures/robocoin_like");
    let out = oxemix()
        .args(["validate", v21.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let problems = report
        .as_array()
        .map(|a| a[0]["problems"].clone())
        .unwrap_or_else(|| report["problems"].clone());
    let problems = problems.as_array().unwrap();
    assert_eq!(problems.len(), 1, "{problems:?}");
    let text = problems[0].to_string();
    assert!(
        text.contains("v2.1") && text.contains("oxemix convert"),
        "{text}"
    );
}

#[test]
fn inspect_help_names_every_source_kind() {
    let out = oxemix().args(["inspect", "--help"]).output().unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    for kind in ["TFDS", "LeRobot", ".mcap", "rosbag2"] {
        assert!(
            text.contains(kind),
            "inspect --help does not name {kind}:\n{text}"
        );
    }
}

/// `train --help` says which paradigms need latents (wpi, lwpi) and descriptions (lpi,
/// lwpi), not that every run needs latents; `oxemix --help` says the same in one line.
#[test]
fn train_help_says_which_paradigms_need_latents() {
    for args in [&["train", "--help"][..], &["--help"][..]] {
        let out = oxemix().args(args).output().unwrap();
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(!text.contains("on a corpus with latents"), "{text}");
        let line = text
            .lines()
            .find(|l| l.contains("flow-matching action expert"))
            .unwrap_or_else(|| panic!("{text}"));
        assert!(
            line.contains("wpi and lwpi need `oxemix latents`") || args.len() == 1,
            "{line}"
        );
    }
}

/// A file that is not what a flag asks for (`--weights` naming a text file) is one line naming
/// the file and the reason, exit 2, and no backtrace even with RUST_BACKTRACE=1 (anyhow
/// captures one then, and printing the error with `{:?}` once showed it to the user).
#[test]
fn a_wrong_file_is_one_line_without_a_backtrace() {
    let t = tempfile::tempdir().unwrap();
    let not_weights = t.path().join("weights.safetensors");
    std::fs::write(&not_weights, "not a safetensors file\n").unwrap();
    let corpus = t.path().join("corpus");
    let sample = common::repo().join("manifests/sample.toml");
    let c = corpus.to_str().unwrap();
    run(
        &[
            "build",
            "--manifest",
            sample.to_str().unwrap(),
            "--out",
            c,
            "-q",
        ],
        &[],
    );
    let out = oxemix()
        .args(["latents", "--corpus", c, "--weights"])
        .arg(&not_weights)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.starts_with("error: ") && err.contains(not_weights.to_str().unwrap()),
        "{err}"
    );
    assert!(!err.to_lowercase().contains("backtrace"), "{err}");
    assert!(err.lines().count() <= 2, "{err}");
}

/// `train` of the smallest model (`pi`, batch 2, width 32) on `corpus` into `out` for `steps`
/// steps, then `more`.
fn tiny_train<'a>(corpus: &'a str, out: &'a str, steps: &'a str, more: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "train",
        "--corpus",
        corpus,
        "--paradigm",
        "pi",
        "--out",
        out,
        "--steps",
        steps,
        "--batch",
        "2",
        "--dim",
        "32",
        "--context-dim",
        "16",
        "--depth",
        "1",
        "--heads",
        "2",
    ];
    args.extend_from_slice(more);
    args
}

fn run(args: &[&str], env: &[(&str, &str)]) -> (String, String) {
    let mut cmd = oxemix();
    cmd.args(args).env_remove("RUST_LOG");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "{args:?}:\n{stdout}\n{stderr}");
    (stdout, stderr)
}

/// Off a terminal: -v says what the build does, -q says nothing, RUST_LOG decides over both;
/// merge, verbalize and train print progress lines (text or JSON) when asked for them, the last
/// one at the end.
#[test]
fn logs_and_progress_lines_off_a_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = common::repo().join("manifests/sample.toml");
    let m = manifest.to_str().unwrap();
    let out = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let build = |name: &str, extra: &[&str], env: &[(&str, &str)]| {
        let o = out(name);
        let mut args = vec![
            "build",
            "--manifest",
            m,
            "--mixture",
            "bridge_rt_1",
            "--out",
            &o,
        ];
        args.extend_from_slice(extra);
        run(&args, env).1
    };
    let err = build("verbose", &["-v", "--progress", "off"], &[]);
    assert!(
        err.contains(" INFO ") && err.contains("bridge_orig: episodes 0 to 6 of"),
        "{err}"
    );
    assert!(!err.contains("DEBUG"), "{err}");
    let err = build("quiet", &["-q"], &[]);
    assert!(err.is_empty(), "-q: {err}");
    let err = build(
        "debug",
        &["--progress", "off"],
        &[("RUST_LOG", "oxemix=debug")],
    );
    assert!(
        err.contains("DEBUG") && err.contains("(the whole file)"),
        "{err}"
    );

    let merged = out("merged");
    let err = run(
        &[
            "merge",
            &out("verbose"),
            "--out",
            &merged,
            "--progress",
            "json",
            "--progress-interval",
            "0.001",
        ],
        &[],
    )
    .1;
    let lines: Vec<serde_json::Value> = err
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let last = lines.last().expect("progress lines");
    // The schema every command's progress lines share (docs/PROGRESS.md).
    for l in &lines {
        assert_eq!(l["schema"], "oxemix-progress/1", "{l}");
        assert_eq!(l["command"], "merge", "{l}");
    }
    assert_eq!(last["event"], "finish");
    assert_eq!(last["stage"], "merge");
    assert_eq!(last["unit"], "episodes");
    assert!(last["total"].as_u64().unwrap() > 0 && last["done"] == last["total"]);

    let err = run(
        &[
            "verbalize",
            "--corpus",
            &merged,
            "--progress",
            "plain",
            "--progress-interval",
            "0.001",
        ],
        &[],
    )
    .1;
    assert!(
        err.lines()
            .last()
            .is_some_and(|l| l.starts_with("oxemix verbalize: ") && l.contains("data files (100%)")),
        "{err}"
    );
    let err = run(
        &tiny_train(
            &merged,
            &out("run"),
            "3",
            &[
                "--eval-every",
                "3",
                "--save-every",
                "3",
                "--progress",
                "plain",
                "--progress-interval",
                "0.001",
            ],
        ),
        &[],
    )
    .1;
    assert!(
        err.lines()
            .any(|l| l.starts_with("oxemix train: 3/3 steps (100%)") && l.contains("loss")),
        "{err}"
    );
}

/// The mistakes of a user's second day get errors that lead somewhere: a misspelt mixture is
/// named with the nearest one (and no `file:0:`), and a build into an unrelated non-empty
/// directory is not told to `--resume` (which would only fail next).
#[test]
fn common_mistakes_are_answered_with_the_way_forward() {
    let t = tempfile::tempdir().unwrap();
    let data_root = t.path().to_str().unwrap();
    // `build --manifest manifests/MANIFEST ARGS`, refused (exit 2): its stderr.
    let refused = |manifest: &str, args: &[&str]| {
        let manifest = common::repo().join("manifests").join(manifest);
        let out = oxemix()
            .args(["build", "--manifest", manifest.to_str().unwrap()])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(2), "{err}");
        err
    };
    let err = refused(
        "oxemix.toml",
        &[
            "--mixture",
            "oxe_orignal",
            "--plan",
            "--data-root",
            data_root,
        ],
    );
    assert!(
        err.contains("no mixture 'oxe_orignal'") && err.contains("did you mean 'oxe_original'?"),
        "{err}"
    );
    assert!(!err.contains(".toml:0:"), "{err}");

    // A source manifest where a mixture belongs: said as such.
    let err = refused("bridge_orig.toml", &["--plan", "--data-root", data_root]);
    assert!(err.contains("this is a source manifest"), "{err}");

    let busy = t.path().join("photos");
    std::fs::create_dir_all(&busy).unwrap();
    std::fs::write(busy.join("holiday.jpg"), b"not a corpus").unwrap();
    let err = refused("sample.toml", &["--out", busy.to_str().unwrap()]);
    assert!(
        err.contains("holds no oxemix build") && !err.contains("--resume"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(busy.join("holiday.jpg")).unwrap(),
        b"not a corpus"
    );
    let left: Vec<_> = std::fs::read_dir(&busy)
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(left, ["holiday.jpg"], "nothing of oxemix's is left there");
}

/// `convert` of what it does not convert says so and what to do instead: a LeRobot source with
/// a `--manifest` (once silently ignored) and a directory of MCAP recordings (once
/// "meta/info.json: No such file or directory").
#[test]
fn convert_refuses_what_it_would_not_do_as_asked() {
    let t = tempfile::tempdir().unwrap();
    let run = |src: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "convert".to_string(),
            src.display().to_string(),
            "--out".into(),
            t.path().join("out").display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let out = oxemix().args(&args).output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let manifest = common::repo().join("manifests/robocoin_cobot_magic.toml");
    let err = run(
        &common::repo().join("tests/fixtures/lerobot_v30"),
        &["--manifest", manifest.to_str().unwrap()],
    );
    assert!(err.contains("--manifest maps an RLDS source"), "{err}");
    let err = run(&common::repo().join("tests/fixtures/mcap"), &[]);
    assert!(
        err.contains("MCAP recordings become a dataset through a mixture")
            && !err.contains("No such file"),
        "{err}"
    );
    assert!(!t.path().join("out").exists());
}

/// Summaries read as sentences: "1 episode", not "1 episodes"; an unsharded build says no
/// "shard 0/1".
#[test]
fn summaries_count_in_words() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("one");
    let run = |args: &[&str]| {
        let o = oxemix().args(args).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let src = common::repo().join("tests/fixtures/lerobot_v30");
    run(&[
        "convert",
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    let text = run(&["validate", out.to_str().unwrap()]);
    assert!(text.contains("ok (1 episode, "), "{text}");
    let corpus = t.path().join("corpus");
    let text = run(&[
        "build",
        "--manifest",
        common::repo()
            .join("manifests/sample.toml")
            .to_str()
            .unwrap(),
        "--mixture",
        "bridge_rt_1",
        "--out",
        corpus.to_str().unwrap(),
    ]);
    let first = text.lines().next().unwrap();
    assert!(first.contains("(mixture bridge_rt_1)"), "{first}");
    assert!(!first.contains("shard"), "{first}");
}

/// A command line oxemix cannot run exits 64 (EX_USAGE), apart from a command that ran and
/// failed (2); --help and --version exit 0.
#[test]
fn usage_errors_have_their_own_exit_code() {
    let code = |args: &[&str]| oxemix().args(args).output().unwrap().status.code();
    assert_eq!(code(&["build", "--no-such-flag"]), Some(64));
    assert_eq!(code(&["train", "--steps", "many"]), Some(64));
    assert_eq!(code(&["no-such-command"]), Some(64));
    assert_eq!(code(&["--help"]), Some(0));
    assert_eq!(code(&["--version"]), Some(0));
    assert_eq!(
        code(&["inspect", "/nonexistent/dataset"]),
        Some(2),
        "a command that ran and failed"
    );
}

/// Each subcommand's --help lists its own options first and the global ones apart, under
/// their own heading (they were mixed in).
#[test]
fn global_options_are_apart_in_each_help() {
    for cmd in ["build", "view", "train", "validate"] {
        let out = oxemix().args([cmd, "--help"]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let heading = text
            .find("Global options (every command):")
            .unwrap_or_else(|| panic!("{cmd}: {text}"));
        for global in ["--cache-dir", "--cache-size", "--verbose", "--quiet"] {
            let at = text.find(global).unwrap();
            assert!(at > heading, "{cmd}: {global} is under its own options");
        }
    }
}

/// `oxemix init` on each kind of source (RLDS, LeRobot v2.1 and v3.0, MCAP) writes a manifest
/// that builds as written, every episode kept; with its slots filled as the shipped manifests
/// fill them (Bridge's, the MCAP example's), it builds too. It never replaces a file.
#[test]
fn init_writes_a_manifest_that_builds_for_every_kind_of_source() {
    let dir = tempfile::tempdir().unwrap();
    let fixtures = common::repo().join("tests/fixtures");
    let shipped_arm = |manifest: &str| {
        let text =
            std::fs::read_to_string(common::repo().join("manifests").join(manifest)).unwrap();
        let at = text.find("[arm.right]").unwrap();
        text[at..].to_string()
    };
    let build = |name: &str, manifest: &std::path::Path, data: &std::path::Path| {
        let d = dir.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        let mixture = common::one_dataset_mixture(&d, manifest.to_str().unwrap(), data);
        let out = d.join("corpus");
        let (stdout, _) = run(
            &[
                "build",
                "--manifest",
                mixture.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--json",
            ],
            &[],
        );
        let s: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert!(
            s["episodes"].as_u64().unwrap() > 0 && s["quarantined"] == 0,
            "{name}: {s}"
        );
    };
    for (name, data, shipped) in [
        (
            "rlds",
            fixtures.join("rlds/bridge_like"),
            Some("bridge_orig.toml"),
        ),
        ("lerobot_v21", fixtures.join("lerobot_v21"), None),
        ("lerobot_v30", fixtures.join("lerobot_v30"), None),
        ("mcap", fixtures.join("mcap"), Some("mcap_example.toml")),
    ] {
        let manifest = dir.path().join(format!("{name}.toml"));
        let (_, err) = run(
            &[
                "init",
                data.to_str().unwrap(),
                "--out",
                manifest.to_str().unwrap(),
            ],
            &[],
        );
        assert!(err.contains("CHECK"), "{err}");
        let text = std::fs::read_to_string(&manifest).unwrap();
        assert!(
            text.contains("[arm.right]") && text.contains("# CHECK"),
            "{text}"
        );
        build(name, &manifest, &data);
        if let Some(shipped) = shipped {
            let at = text.find("[arm.right]").unwrap();
            let filled = dir.path().join(format!("{name}_filled.toml"));
            std::fs::write(&filled, format!("{}{}", &text[..at], shipped_arm(shipped))).unwrap();
            build(&format!("{name}_filled"), &filled, &data);
        }
        // An existing file is left as it is.
        let again = oxemix()
            .args([
                "init",
                data.to_str().unwrap(),
                "--out",
                manifest.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(!again.status.success());
        assert_eq!(std::fs::read_to_string(&manifest).unwrap(), text);
    }
}

/// Every long command's `--progress json` lines follow the one schema of docs/PROGRESS.md
/// (`oxemix-progress/1`): each object has its event's keys with their types, and each stage
/// ends with a `finish` object whose count is complete.
#[test]
fn every_long_command_prints_progress_in_the_one_json_schema() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let json = [
        "--progress",
        "json",
        "--progress-interval",
        "0.001",
        "--json",
    ];
    let with = |args: &[&str]| -> Vec<String> {
        args.iter()
            .chain(json.iter())
            .map(|s| s.to_string())
            .collect()
    };
    let sample = common::repo().join("manifests/sample.toml");
    let fixtures = common::repo().join("tests/fixtures");
    let latents = fixtures.join("latents/two_tubelets/model.safetensors");
    let (corpus, run_dir, converted) = (p("corpus"), p("run"), p("converted"));
    let commands: Vec<(&str, Vec<String>)> = vec![
        (
            "build",
            with(&[
                "build",
                "--manifest",
                sample.to_str().unwrap(),
                "--out",
                &corpus,
            ]),
        ),
        ("verbalize", with(&["verbalize", "--corpus", &corpus])),
        (
            "latents",
            with(&[
                "latents",
                "--corpus",
                &corpus,
                "--weights",
                latents.to_str().unwrap(),
                "--offset",
                "2",
                "--dtype",
                "f32",
            ]),
        ),
        (
            "train",
            with(&tiny_train(
                &corpus,
                &run_dir,
                "2",
                &["--eval-every", "2", "--save-every", "2"],
            )),
        ),
        (
            "convert",
            with(&[
                "convert",
                fixtures.join("lerobot_v21").to_str().unwrap(),
                "--out",
                &converted,
            ]),
        ),
    ];
    for (command, args) in commands {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let (out, err) = run(&refs, &[]);
        // The summary on stdout is the command's documented one (docs/JSON.md), and every
        // progress line the documented progress schema.
        common::servers::assert_schema(command, &out);
        let objects: Vec<serde_json::Value> = err
            .lines()
            .filter(|l| l.starts_with('{'))
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{command}: {e}: {l}")))
            .collect();
        let lines: Vec<String> = objects.iter().map(|o| o.to_string()).collect();
        common::servers::assert_schema("progress", &lines.join("\n"));
        assert!(
            !objects.is_empty(),
            "{command}: no progress objects:\n{err}"
        );
        let mut finished = 0;
        for o in &objects {
            assert_eq!(o["schema"], "oxemix-progress/1", "{command}: {o}");
            match o["event"].as_str() {
                Some("progress" | "finish") => {
                    assert_eq!(o["command"], command, "{o}");
                    for key in ["stage", "unit"] {
                        assert!(o[key].is_string(), "{command}: {key} in {o}");
                    }
                    for key in ["done", "total", "frames", "quarantined", "elapsed_s"] {
                        assert!(o[key].is_u64(), "{command}: {key} in {o}");
                    }
                    for key in ["per_second", "frames_per_second"] {
                        assert!(o[key].is_number(), "{command}: {key} in {o}");
                    }
                    assert!(
                        o["eta_s"].is_u64() || o["eta_s"].is_null(),
                        "{command}: {o}"
                    );
                    if o["event"] == "finish" {
                        finished += 1;
                        assert_eq!(
                            o["done"], o["total"],
                            "{command}: an unfinished finish: {o}"
                        );
                    }
                }
                Some("quarantined") => {
                    assert!(o["origin"].is_string() && o["reason"].is_string(), "{o}")
                }
                Some("notice") => assert!(o["text"].is_string(), "{o}"),
                other => panic!("{command}: event {other:?} in {o}"),
            }
        }
        // A build has two stages; every other command one.
        assert_eq!(
            finished,
            if command == "build" { 2 } else { 1 },
            "{command}:\n{err}"
        );
    }
}

/// Every other command's `--json` output is its documented schema (docs/JSON.md,
/// `docs/schemas/`): the plan (counted, and with `--estimate`), merge, report, both exports,
/// `train --eval`, view, validate over a whole and a broken dataset, an RLDS convert, and inspect of
/// every kind of source. (fetch's and push's are checked in remote.rs and push.rs, where their
/// servers run; the long commands' in the test above.) The directory holds exactly the schemas
/// docs/JSON.md lists.
#[test]
fn every_json_summary_is_its_documented_schema() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let repo = common::repo();
    let fixtures = repo.join("tests/fixtures");
    let f = |rel: &str| fixtures.join(rel).to_str().unwrap().to_string();
    let sample = repo.join("manifests/sample.toml");
    let sample = sample.to_str().unwrap();
    let bridge = repo.join("manifests/bridge_orig.toml");
    let (corpus, scratch) = (p("corpus"), p("scratch"));
    std::fs::create_dir(&scratch).unwrap();
    run(
        &[
            "build",
            "--manifest",
            sample,
            "--out",
            &corpus,
            "--progress",
            "off",
        ],
        &[],
    );
    let run_dir = p("run");
    run(
        &tiny_train(&corpus, &run_dir, "1", &["--progress", "off"]),
        &[],
    );
    // A dataset with a video file gone: validate's problems are in the same schema.
    let broken = dir.path().join("broken");
    common::copy_dir(&dir.path().join("corpus/droid"), &broken);
    let video = common::files(&broken.join("videos"))
        .into_iter()
        .next()
        .unwrap();
    std::fs::remove_file(video).unwrap();
    let checks: Vec<(&str, Vec<String>)> = vec![
        (
            "build-plan",
            vec!["build", "--manifest", sample, "--plan", "--count"],
        ),
        (
            "build-plan",
            vec![
                "build",
                "--manifest",
                sample,
                "--plan",
                "--estimate",
                &scratch,
            ],
        ),
        ("merge", vec!["merge", &corpus, "--out", &p("merged")]),
        ("report", vec!["report", &corpus, "--out", &p("report")]),
        (
            "export",
            vec![
                "export",
                &corpus,
                "--to",
                "lerobot-v2.1",
                "--out",
                &p("v21"),
            ],
        ),
        (
            "export",
            vec![
                "export",
                &corpus,
                "--to",
                "openpi-stats",
                "--out",
                &p("openpi"),
            ],
        ),
        ("train-eval", vec!["train", "--eval", &run_dir]),
        (
            "convert",
            vec![
                "convert",
                &f("rlds/bridge_like"),
                "--manifest",
                bridge.to_str().unwrap(),
                "--out",
                &p("converted"),
            ],
        ),
        (
            "view",
            vec!["view", &format!("{corpus}/droid"), "--out", &p("view.mp4")],
        ),
        ("inspect", vec!["inspect", &f("rlds/bridge_like")]),
        ("inspect", vec!["inspect", &f("lerobot_v30")]),
        ("inspect", vec!["inspect", &f("mcap/robot_lz4.mcap")]),
        ("inspect", vec!["inspect", &f("mcap")]),
        ("inspect", vec!["inspect", &f("rosbag2/split")]),
    ]
    .into_iter()
    .map(|(s, a)| (s, a.into_iter().map(String::from).collect()))
    .collect();
    for (schema, mut args) in checks {
        args.extend(["--json".to_string(), "-q".to_string()]);
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let (out, _) = run(&refs, &[]);
        common::servers::assert_schema(schema, &out);
    }
    // validate exits 1 over the broken dataset, a line for each dataset named.
    let out = oxemix()
        .args(["validate", "--json", &format!("{corpus}/bridge_orig")])
        .arg(&broken)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().count(), 2, "{text}");
    assert!(text.contains("\"problems\":[{"), "{text}");
    common::servers::assert_schema("validate", &text);

    let listed: std::collections::BTreeSet<String> = std::fs::read_dir(repo.join("docs/schemas"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let doc = std::fs::read_to_string(repo.join("docs/JSON.md")).unwrap();
    for name in &listed {
        assert!(
            doc.contains(&format!("schemas/{name}")),
            "docs/JSON.md does not list {name}"
        );
    }
    // ... and every schema it links to is there.
    for link in doc.split("](schemas/").skip(1) {
        let name = link.split(')').next().unwrap();
        assert!(
            listed.contains(name),
            "docs/JSON.md links to a missing {name}"
        );
    }
}
