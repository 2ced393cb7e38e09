//! The repository's `Dockerfile` parses and would build: base images cannot be pulled here, so
//! this checks what can be checked without them. Every instruction is a Dockerfile instruction,
//! the stages are Debian 12 (bookworm) with the toolchain the workspace asks for, `COPY --from`
//! names an earlier stage, every file copied from the context exists and is not excluded by
//! `.dockerignore`, and the runtime stage installs the package of every FFmpeg library the built
//! binary needs (its ELF `NEEDED` entries).

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeSet;

use common::repo;

const INSTRUCTIONS: [&str; 17] = [
    "FROM",
    "RUN",
    "COPY",
    "ADD",
    "WORKDIR",
    "ENV",
    "ENTRYPOINT",
    "CMD",
    "ARG",
    "LABEL",
    "EXPOSE",
    "USER",
    "VOLUME",
    "SHELL",
    "HEALTHCHECK",
    "STOPSIGNAL",
    "ONBUILD",
];

/// The Dockerfile's instructions, continuation lines joined: (keyword, arguments).
fn instructions(text: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut current = String::new();
    for line in text.lines() {
        let t = line.trim();
        if current.is_empty() && (t.is_empty() || t.starts_with('#')) {
            continue;
        }
        match t.strip_suffix('\\') {
            Some(part) => {
                current.push_str(part);
                current.push(' ');
            }
            None => {
                current.push_str(t);
                let (kw, args) = current.split_once(' ').unwrap_or((&current, ""));
                out.push((kw.to_string(), args.trim().to_string()));
                current.clear();
            }
        }
    }
    assert!(
        current.is_empty(),
        "the Dockerfile ends inside a continued line"
    );
    out
}

#[test]
fn the_dockerfile_parses_and_copies_only_what_exists() {
    let text = std::fs::read_to_string(repo().join("Dockerfile")).unwrap();
    let ignore = std::fs::read_to_string(repo().join(".dockerignore")).unwrap();
    let ignored: Vec<&str> = ignore
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let steps = instructions(&text);
    assert_eq!(steps[0].0, "FROM", "the first instruction");
    let mut stages: Vec<String> = Vec::new();
    let mut runtime_packages = BTreeSet::new();
    for (kw, args) in &steps {
        assert!(
            INSTRUCTIONS.contains(&kw.as_str()),
            "unknown instruction {kw}"
        );
        match kw.as_str() {
            "FROM" => {
                let words: Vec<&str> = args.split_whitespace().collect();
                assert!(words[0].contains("bookworm"), "not Debian 12: {args}");
                if let [_, as_, name] = words[..] {
                    assert!(as_.eq_ignore_ascii_case("AS"), "{args}");
                    stages.push(name.to_string());
                } else {
                    stages.push(String::new());
                }
                runtime_packages.clear();
            }
            "COPY" => {
                let words: Vec<&str> = args.split_whitespace().collect();
                let (from, paths) = match words[0].strip_prefix("--from=") {
                    Some(stage) => (Some(stage), &words[1..]),
                    None => (None, &words[..]),
                };
                assert!(
                    paths.len() >= 2,
                    "COPY needs a source and a destination: {args}"
                );
                match from {
                    Some(stage) => assert!(
                        stages[..stages.len() - 1].iter().any(|s| s == stage),
                        "COPY --from={stage} names no earlier stage"
                    ),
                    None => {
                        for src in &paths[..paths.len() - 1] {
                            let p = repo().join(src);
                            assert!(p.exists(), "COPY {src}: not in the repository");
                            let top = src.trim_end_matches('/').split('/').next().unwrap();
                            assert!(
                                !ignored.contains(&top),
                                "COPY {src}: .dockerignore excludes it"
                            );
                        }
                    }
                }
            }
            "RUN" if args.contains("apt-get install") => {
                for w in args.split_whitespace() {
                    if !w.starts_with('-') && w != "&&" {
                        runtime_packages.insert(w.to_string());
                    }
                }
            }
            "ENTRYPOINT" | "CMD" => {
                let v: serde_json::Value = serde_json::from_str(args)
                    .unwrap_or_else(|e| panic!("{kw} is not a JSON array ({e}): {args}"));
                assert!(v.is_array(), "{kw} {args}");
            }
            _ => {}
        }
    }
    assert_eq!(stages.len(), 2, "a build stage and a runtime stage");

    // The toolchain is the one the workspace asks for.
    let cargo = std::fs::read_to_string(repo().join("Cargo.toml")).unwrap();
    let version = cargo
        .lines()
        .find_map(|l| l.strip_prefix("rust-version = "))
        .unwrap()
        .trim_matches('"');
    assert!(
        steps[0].1.starts_with(&format!("rust:{version}-bookworm")),
        "the build stage's toolchain: {} (rust-version {version})",
        steps[0].1
    );

    // Every FFmpeg library the binary links has its package in the runtime stage
    // (libavcodec.so.59 is Debian's libavcodec59; the libraries they need come with them).
    let elf = std::process::Command::new("readelf")
        .arg("-d")
        .arg(env!("CARGO_BIN_EXE_oxemix"))
        .output()
        .expect("readelf (binutils, which build-essential brings)");
    let linked = String::from_utf8_lossy(&elf.stdout);
    let mut ffmpeg = 0;
    for line in linked.lines().filter(|l| l.contains("(NEEDED)")) {
        let Some(so) = line.split('[').nth(1).and_then(|s| s.strip_suffix(']')) else {
            continue;
        };
        let Some((name, major)) = so.split_once(".so.") else {
            continue;
        };
        if name.starts_with("libav") || name.starts_with("libsw") {
            ffmpeg += 1;
            let package = format!("{name}{major}");
            assert!(
                runtime_packages.contains(&package),
                "the binary links {so}; the runtime stage installs {runtime_packages:?}"
            );
        }
    }
    assert!(ffmpeg >= 4, "readelf found no FFmpeg libraries:\n{linked}");
}
