//! Every shipped manifest loads (source manifests and mixtures), and every source manifest whose dataset is only known by its recorded
//! schema (manifests/schemas/<name>.txt, TFDS's printed feature structure) fits that schema:
//! keys exist, cameras are images, widths add up (3 + 3 + 1 per arm, names = state width).

#![allow(clippy::unwrap_used)]

use std::path::Path;

use ingest::rlds::tfds::parse_feature_repr;
use oxemix::manifest::SourceManifest;

#[test]
fn manifests_with_recorded_schemas_fit_them() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../manifests");
    let mut checked = 0;
    let mut mixtures = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&p).unwrap();
        if text.lines().any(|l| l.trim() == "[mixture]") {
            // A mixture manifest: it and every source manifest it names load.
            let mix = oxemix::mixture::Mixture::load(&p, None, Some(Path::new("/data")))
                .unwrap_or_else(|e| panic!("{e}"));
            assert!(!mix.datasets.is_empty());
            mixtures += 1;
            continue;
        }
        let m = SourceManifest::load(&p).unwrap_or_else(|e| panic!("{e}"));
        let schema = dir.join("schemas").join(format!("{}.txt", m.name));
        if !schema.exists() {
            continue; // checked against a TFDS-written fixture in rlds_mapping.rs
        }
        let tree = parse_feature_repr(&std::fs::read_to_string(&schema).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", schema.display()));
        m.check_against(&tree.leaves())
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(!m.cameras.is_empty(), "{}: no camera", p.display());
        checked += 1;
    }
    assert!(
        mixtures >= 2,
        "manifests/sample.toml and manifests/oxemix.toml"
    );
    assert!(
        checked >= 3,
        "only {checked} manifests were checked against a recorded schema"
    );
}
