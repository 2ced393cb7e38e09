//! The layering rules of `docs/ARCHITECTURE.md`, checked rather than hoped for: each crate
//! depends only on the crates its row of the document's crate table allows (so no dependency
//! runs upward or sideways), no module folder of any crate has modules importing each other in a
//! circle, a stage folder of `oxemix` imports only the manifests and the corpus model, never
//! another stage, the corpus contract (`crates/corpus`) has one owner, and a source kind is named
//! only by its table and its registry line, and only the binaries print.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::{BTreeMap, BTreeSet};

/// The project crates each crate may depend on (normal and build dependencies), read from the
/// crate table of `docs/ARCHITECTURE.md` (its last column: backticked crate names, or `none`).
fn allowed() -> Vec<(String, Vec<String>)> {
    let path = common::repo().join("docs/ARCHITECTURE.md");
    let text = std::fs::read_to_string(&path).unwrap();
    let ticked = |cell: &str| -> Vec<String> {
        cell.split('`')
            .skip(1)
            .step_by(2)
            .map(|s| s.to_string())
            .collect()
    };
    let rows: Vec<(String, Vec<String>)> = text
        .lines()
        .filter(|l| l.starts_with("| `crates/"))
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split(" | ").collect();
            let krate = cells[0]
                .trim()
                .trim_matches('`')
                .trim_start_matches("crates/");
            let deps = cells.last().unwrap().trim();
            let deps = if deps == "none" {
                Vec::new()
            } else {
                ticked(deps)
            };
            (krate.to_string(), deps)
        })
        .collect();
    assert!(!rows.is_empty(), "no crate table in {}", path.display());
    rows
}

/// The project crates a crate's Cargo.toml names outside its dev-dependencies.
fn project_dependencies(krate: &str) -> BTreeSet<String> {
    let path = common::repo().join("crates").join(krate).join("Cargo.toml");
    let manifest: toml::Table = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let table = allowed();
    let projects: BTreeSet<&str> = table.iter().map(|(c, _)| c.as_str()).collect();
    let mut out = BTreeSet::new();
    let mut tables: Vec<&toml::Table> = Vec::new();
    for key in ["dependencies", "build-dependencies"] {
        if let Some(t) = manifest.get(key).and_then(|v| v.as_table()) {
            tables.push(t);
        }
    }
    for t in tables {
        for name in t.keys() {
            if projects.contains(name.as_str()) {
                out.insert(name.clone());
            }
        }
    }
    out
}

#[test]
fn crate_dependencies_only_run_down_the_stack() {
    let on_disk: BTreeSet<String> = std::fs::read_dir(common::repo().join("crates"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("Cargo.toml").is_file())
        .map(|e| e.file_name().into_string().unwrap())
        .collect();
    let table = allowed();
    let listed: BTreeSet<String> = table.iter().map(|(c, _)| c.clone()).collect();
    assert_eq!(
        on_disk, listed,
        "a crate is missing from the layering table"
    );
    let mut wrong = Vec::new();
    for (krate, allowed) in &table {
        for dep in project_dependencies(krate) {
            if !allowed.contains(&dep) {
                wrong.push(format!("{krate} depends on {dep}"));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "upward or sideways dependencies: {wrong:?}"
    );
    // The format crate stands alone: nothing of robots, sources or corpora, only video and
    // where a file's bytes come from (`store`, which fetches a remote dataset's files).
    assert_eq!(
        project_dependencies("lerobot"),
        BTreeSet::from(["store".to_string(), "video".to_string()])
    );
}

/// Architecture invariant: the GPU bench travels to machines without FFmpeg, so it takes the
/// trainer without its corpus readers and the video crate only behind its own `decode` feature.
#[test]
fn the_gpu_bench_takes_no_ffmpeg_unless_asked() {
    let path = common::repo().join("crates/gpu-bench/Cargo.toml");
    let manifest: toml::Table = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let deps = manifest["dependencies"].as_table().unwrap();
    assert_eq!(
        deps["train"]
            .get("default-features")
            .and_then(|v| v.as_bool()),
        Some(false),
        "gpu-bench must take train without its default `corpus` feature"
    );
    assert_eq!(
        deps["video"].get("optional").and_then(|v| v.as_bool()),
        Some(true),
        "gpu-bench's video dependency must be optional"
    );
    let features = manifest["features"].as_table().unwrap();
    let cuda: Vec<&str> = features["cuda"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert!(
        cuda.iter()
            .all(|f| !f.starts_with("video") && *f != "decode"),
        "the cuda feature must not bring FFmpeg back: {cuda:?}"
    );
}

/// Architecture invariant: the corpus contract has one owner. Outside `crates/corpus` no source
/// spells the format stamps or the action space's constants (or names another constant as one
/// of them), and nothing outside the trainer's own commands imports `train` for a corpus
/// concept.
#[test]
fn the_corpus_contract_has_one_owner() {
    let crates = common::repo().join("crates");
    let owned = [
        "\"oxemix-corpus/",
        "\"oxemix-latents/",
        "\"action@valid\"",
        "\"annotation.action_text\"",
        "\"annotation.action_int\"",
        "GRIPPER_SLOTS: [usize",
        "const ACTION_DIM",
        "const CHUNK",
    ];
    let corpus_concepts = [
        "train::NormMode",
        "train::Normalization",
        "train::data::NormMode",
        "train::data::Normalization",
        "train::data::each_valid_action",
        "train::data::PRIMARY_CAMERA",
        "train::data::TEXT_KEY",
    ];
    let mut wrong = Vec::new();
    for entry in std::fs::read_dir(&crates).unwrap() {
        let dir = entry.unwrap().path();
        if dir.ends_with("corpus") {
            continue;
        }
        for file in common::files(&dir.join("src")) {
            let text = std::fs::read_to_string(&file).unwrap();
            for needle in owned {
                if text.contains(needle) {
                    wrong.push(format!("{} spells {needle}", file.display()));
                }
            }
            // The trainer's own commands use the trainer's re-exports.
            let trainers = [
                "oxemix/src/cli/train.rs",
                "oxemix/src/cli/bench.rs",
                "oxemix/src/bench",
            ];
            if file.starts_with(crates.join("oxemix/src"))
                && !trainers.iter().any(|t| file.starts_with(crates.join(t)))
            {
                for needle in corpus_concepts {
                    if text.contains(needle) {
                        wrong.push(format!("{} imports {needle}", file.display()));
                    }
                }
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "the corpus contract redefined: {wrong:#?}"
    );
}

/// A source kind is named in two places: its facts (`crates/manifest/src/kind.rs`) and the registry line
/// that opens it (`corpus/sources/mod.rs`); everything else works through `EpisodeSource` and
/// `SourceKind`'s methods, so a new kind is one module and those two lines.
#[test]
fn only_the_kind_table_and_the_source_registry_name_a_source_kind() {
    let src = common::repo().join("crates/oxemix/src");
    let allowed = [
        src.join("manifest/kind.rs"),
        src.join("corpus/sources/mod.rs"),
    ];
    let mut wrong = Vec::new();
    for file in common::files(&src) {
        if allowed.contains(&file) {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or_default();
            // A variant (`SourceKind::Mcap`), not an associated item (`ALL`, `from_name`).
            let names_a_variant = code.match_indices("SourceKind::").any(|(at, m)| {
                let rest = &code[at + m.len()..];
                rest.starts_with(|c: char| c.is_ascii_uppercase()) && !rest.starts_with("ALL")
            });
            if names_a_variant {
                wrong.push(format!("{}:{}: {}", file.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "a source kind matched on outside its table and registry: {wrong:#?}"
    );
}

/// Libraries report, binaries print: outside the binaries' own code (`oxemix`'s `cli/`,
/// `main.rs` and `bench/`, the GPU bench), nothing writes to stdout or stderr or draws a bar; a
/// long stage sends its events to the observer its caller passed (`corpus::progress`).
#[test]
fn libraries_report_and_only_binaries_print() {
    let crates = common::repo().join("crates");
    let binaries = [
        crates.join("oxemix/src/cli"),
        crates.join("oxemix/src/main.rs"),
        crates.join("oxemix/src/bench"),
        crates.join("gpu-bench"),
    ];
    let mut wrong = Vec::new();
    let sources = std::fs::read_dir(&crates)
        .unwrap()
        .map(|e| e.unwrap().path().join("src"))
        .filter(|src| src.is_dir());
    for file in sources.flat_map(|src| common::files(&src)) {
        if binaries.iter().any(|b| file.starts_with(b))
            || file.extension().is_none_or(|e| e != "rs")
        {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or_default();
            if [
                "println!",
                "eprintln!",
                "print!(",
                "eprint!(",
                "indicatif::",
            ]
            .iter()
            .any(|p| code.contains(p))
            {
                wrong.push(format!("{}:{}: {}", file.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(wrong.is_empty(), "a library printing: {wrong:#?}");
}

/// The sibling modules of `dir` (a module's folder): `X.rs` and `X/`, not `mod.rs`, `lib.rs` or
/// `main.rs`; each with the files that make it up.
fn sibling_modules(dir: &std::path::Path) -> BTreeMap<String, Vec<std::path::PathBuf>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_stem().unwrap().to_string_lossy().into_owned();
        if p.is_dir() {
            out.insert(name, common::files(&p));
        } else if p.extension().is_some_and(|x| x == "rs")
            && !["mod", "lib", "main"].contains(&name.as_str())
        {
            out.insert(name, vec![p]);
        }
    }
    out
}

/// `dir`'s module path from its crate's `src` (`crate::corpus` for `src/corpus`).
fn module_path(src: &std::path::Path, dir: &std::path::Path) -> String {
    let rel = dir.strip_prefix(src).unwrap();
    std::iter::once("crate".to_string())
        .chain(
            rel.components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned()),
        )
        .collect::<Vec<_>>()
        .join("::")
}

/// Architecture invariant: in every module folder of every crate, the sibling modules'
/// imports (`super::Y` from a file directly in the folder, `crate::path::Y` from anywhere in
/// it) form no cycle, so each folder reads from its leaves up.
#[test]
fn no_module_imports_another_in_a_circle() {
    let mut cycles = Vec::new();
    for krate in std::fs::read_dir(common::repo().join("crates")).unwrap() {
        let src = krate.unwrap().path().join("src");
        if !src.is_dir() {
            continue;
        }
        let mut dirs = vec![src.clone()];
        dirs.extend(
            common::files(&src)
                .into_iter()
                .filter_map(|f| f.parent().map(|p| p.to_path_buf()))
                .collect::<BTreeSet<_>>(),
        );
        for dir in dirs.into_iter().collect::<BTreeSet<_>>() {
            let modules = sibling_modules(&dir);
            let path = module_path(&src, &dir);
            let mut edges: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
            for (name, files) in &modules {
                for file in files {
                    let text = std::fs::read_to_string(file).unwrap();
                    let direct = file.parent() == Some(dir.as_path());
                    for line in text.lines() {
                        let code = line.split("//").next().unwrap_or_default();
                        for other in modules.keys().filter(|o| *o != name) {
                            let sup = format!("super::{other}");
                            let abs = format!("{path}::{other}");
                            let names = |pat: &str| {
                                code.match_indices(pat).any(|(i, _)| {
                                    !code[i + pat.len()..]
                                        .starts_with(|c: char| c.is_alphanumeric() || c == '_')
                                })
                            };
                            if (direct && names(&sup)) || names(&abs) {
                                edges.entry(name).or_default().insert(other);
                            }
                        }
                    }
                }
            }
            // Depth-first search for a back edge.
            fn visit<'a>(
                n: &'a str,
                edges: &BTreeMap<&'a str, BTreeSet<&'a str>>,
                stack: &mut Vec<&'a str>,
                done: &mut BTreeSet<&'a str>,
                found: &mut Vec<String>,
            ) {
                if let Some(at) = stack.iter().position(|s| *s == n) {
                    found.push(stack[at..].join(" -> ") + " -> " + n);
                    return;
                }
                if !done.insert(n) {
                    return;
                }
                stack.push(n);
                for m in edges.get(n).into_iter().flatten() {
                    visit(m, edges, stack, done, found);
                }
                stack.pop();
            }
            let mut done = BTreeSet::new();
            for n in modules.keys() {
                let mut found = Vec::new();
                visit(n, &edges, &mut Vec::new(), &mut done, &mut found);
                cycles.extend(found.into_iter().map(|c| format!("{path}: {c}")));
            }
        }
    }
    assert!(
        cycles.is_empty(),
        "modules importing each other in a circle: {cycles:#?}"
    );
}

/// The stage folders of `crates/oxemix/src` and the `crate::` modules each may use.
fn allowed_imports() -> BTreeMap<&'static str, Vec<&'static str>> {
    BTreeMap::from([
        ("corpus", vec!["manifest", "corpus"]),
        ("annotate", vec!["manifest", "corpus", "annotate"]),
    ])
}

/// The corpus's stages proper: what another stage folder may not reach into (the model in
/// `corpus/mod.rs` is shared).
const CORPUS_STAGES: [&str; 6] = ["build", "prepare", "assemble", "merge", "convert", "report"];

#[test]
fn stage_folders_import_the_manifests_and_the_corpus_model_but_no_other_stage() {
    let src = common::repo().join("crates/oxemix/src");
    let mut wrong = Vec::new();
    for (stage, allowed) in allowed_imports() {
        for file in common::files(&src.join(stage)) {
            let text = std::fs::read_to_string(&file).unwrap();
            for (n, line) in text.lines().enumerate() {
                let code = line.split("//").next().unwrap_or_default();
                let mut rest = code;
                while let Some(at) = rest.find("crate::") {
                    let after = &rest[at + "crate::".len()..];
                    let module: String = after
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_')
                        .collect();
                    let place = format!("{}:{}: crate::{module}", file.display(), n + 1);
                    // `super::` and `self::` stay inside a folder; a `crate::` path names its top.
                    if !module.is_empty() && !allowed.contains(&module.as_str()) {
                        wrong.push(place.clone());
                    }
                    if module == "corpus" && stage != "corpus" {
                        let sub: String = after["corpus".len()..]
                            .trim_start_matches("::")
                            .chars()
                            .take_while(|c| c.is_alphanumeric() || *c == '_')
                            .collect();
                        if CORPUS_STAGES.contains(&sub.as_str()) {
                            wrong.push(format!("{place}::{sub} (a corpus stage, not its model)"));
                        }
                    }
                    rest = after;
                }
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "stage folders importing other stages: {wrong:#?}"
    );
}

#[test]
fn every_stage_folder_opens_with_what_it_does() {
    let src = common::repo().join("crates/oxemix/src");
    for stage in ["corpus", "annotate", "cli", "bench"] {
        let text = std::fs::read_to_string(src.join(stage).join("mod.rs")).unwrap();
        assert!(
            text.starts_with("//! "),
            "{stage}/mod.rs does not open with a doc comment"
        );
    }
}
