//! Small hostile files, crafted here, never make the RLDS or MCAP readers allocate or run
//! without bound: a zlib bomb, images whose headers lie about their size, shard lengths a shard
//! cannot hold, shard templates that leave the dataset, and MCAP chunks declaring gigabytes are
//! errors naming the file and the place. A test whose regression would allocate without bound
//! runs in a child of this binary with its address space capped.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use ingest::rlds::example::{BytesList, Example, Feature, Features, Int64List, Kind};
use ingest::rlds::tfrecord::{encode_record, max_records_in};
use ingest::rlds::{decode_image, image_dimensions, RldsDataset, MAX_IMAGE_SIDE};
use prost::Message;
use serde_json::{json, Value};

/// The address space a capped child may use: far above what the tests need (tens of MB), far
/// below what the regressions allocate (1 GiB and more).
const CAP_BYTES: u64 = 1_500_000_000;

/// Runs `body` in a child of this test binary under `prlimit --as`, so a regression that
/// allocates without bound fails this test instead of exhausting the machine.
fn capped(name: &str, body: impl FnOnce()) {
    if std::env::var("OXEMIX_CAPPED_TEST").as_deref() == Ok(name) {
        body();
        return;
    }
    let out = Command::new("prlimit")
        .arg(format!("--as={CAP_BYTES}"))
        .arg("--")
        .arg(std::env::current_exe().unwrap())
        .args([name, "--exact", "--nocapture", "--test-threads=1"])
        .env("OXEMIX_CAPPED_TEST", name)
        .env("MALLOC_ARENA_MAX", "2")
        .output()
        .expect("prlimit (util-linux) runs the test binary");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "{name} in a child capped at {CAP_BYTES} bytes: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

fn tensor(shape: &[i64], dtype: &str, encoding: &str) -> Value {
    let dims: Vec<String> = shape.iter().map(i64::to_string).collect();
    json!({"tensor": {"shape": {"dimensions": dims}, "dtype": dtype, "encoding": encoding}})
}

/// A TFDS directory with `steps/is_first`, the given per-step features, and one shard holding
/// `records`; `info` edits the split of `dataset_info.json`.
fn dataset(
    dir: &Path,
    steps: Value,
    records: &[Vec<u8>],
    split: impl FnOnce(&mut Value),
) -> PathBuf {
    let mut features = json!({"is_first": tensor(&[], "bool", "none")});
    features
        .as_object_mut()
        .unwrap()
        .extend(steps.as_object().unwrap().clone());
    let tree = json!({"featuresDict": {"features": {"steps": {"sequence": {
        "feature": {"featuresDict": {"features": features}}, "length": "-1"}}}}});
    std::fs::write(dir.join("features.json"), tree.to_string()).unwrap();
    let mut s = json!({"name": "train", "shardLengths": [records.len().to_string()]});
    split(&mut s);
    let info = json!({"name": "hostile", "version": "1.0.0", "splits": [s]});
    std::fs::write(dir.join("dataset_info.json"), info.to_string()).unwrap();
    let shard: Vec<u8> = records.iter().flat_map(|r| encode_record(r)).collect();
    let path = dir.join("hostile-train.tfrecord-00000-of-00001");
    std::fs::write(&path, shard).unwrap();
    path
}

/// One serialized Example: `steps/is_first` for `steps` steps, and bytes features.
fn example(steps: usize, bytes: &[(&str, Vec<Vec<u8>>)]) -> Vec<u8> {
    let mut feature = HashMap::new();
    let mut first = vec![0; steps];
    first[0] = 1;
    feature.insert(
        "steps/is_first".to_string(),
        Feature {
            kind: Some(Kind::Int64List(Int64List { value: first })),
        },
    );
    for (k, v) in bytes {
        feature.insert(
            k.to_string(),
            Feature {
                kind: Some(Kind::BytesList(BytesList { value: v.clone() })),
            },
        );
    }
    Example {
        features: Some(Features { feature }),
    }
    .encode_to_vec()
}

fn zlib(data: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

/// The zlib stream of `n` zero bytes, made without compressing them all: after a full flush a
/// deflate compressor's output for the same input repeats, so one flushed MiB is copied and the
/// Adler-32 of zeros (a = 1, b = n mod 65521) written by hand.
fn zlib_of_zeros(n: usize) -> Vec<u8> {
    const MIB: usize = 1 << 20;
    assert!(n.is_multiple_of(MIB) && n >= 3 * MIB);
    let zeros = vec![0u8; MIB];
    let mut c = flate2::Compress::new(flate2::Compression::best(), true);
    let mut flushed = |input: &[u8], flush| {
        let mut out = Vec::with_capacity(MIB);
        c.compress_vec(input, &mut out, flush).unwrap();
        out
    };
    let head = flushed(&zeros, flate2::FlushCompress::Full);
    let again = flushed(&zeros, flate2::FlushCompress::Full);
    let repeat = flushed(&zeros, flate2::FlushCompress::Full);
    assert_eq!(again, repeat, "a full flush makes the output repeat");
    let mut out = head;
    for _ in 1..n / MIB {
        out.extend_from_slice(&repeat);
    }
    let mut tail = flushed(&[], flate2::FlushCompress::Finish);
    let at = tail.len() - 4;
    let adler = ((n % 65521) as u32) << 16 | 1;
    tail[at..].copy_from_slice(&adler.to_be_bytes());
    out.extend_from_slice(&tail);
    out
}

#[test]
fn the_zlib_stream_of_zeros_inflates_to_exactly_its_size() {
    use std::io::Read;
    let z = zlib_of_zeros(4 << 20);
    let mut back = Vec::new();
    flate2::read::ZlibDecoder::new(&z[..])
        .read_to_end(&mut back)
        .unwrap();
    assert_eq!(back.len(), 4 << 20);
    assert!(back.iter().all(|&b| b == 0));
}

/// A zlib tensor declared float32[7] (28 bytes a step) whose one value inflates to 1 GiB, in a
/// feature no manifest reads: refused after 29 bytes of inflation, naming the feature.
#[test]
fn a_zlib_bomb_inflates_no_further_than_its_declared_shape() {
    capped(
        "a_zlib_bomb_inflates_no_further_than_its_declared_shape",
        || {
            let tmp = tempfile::tempdir().unwrap();
            let bomb = zlib_of_zeros(1 << 30);
            assert!(bomb.len() < 1_100_000, "{} bytes", bomb.len());
            let steps = json!({"observation": {"featuresDict": {"features": {
            "torques": tensor(&[7], "float32", "zlib")}}}});
            let rec = example(1, &[("steps/observation/torques", vec![bomb])]);
            let shard = dataset(tmp.path(), steps, &[rec], |_| {});
            let ds = RldsDataset::open(tmp.path()).unwrap();
            let got: Vec<_> = ds.read_shard(&shard).unwrap().collect();
            assert_eq!(got.len(), 1);
            let e = got[0].as_ref().unwrap_err();
            assert_eq!(
            e.to_string(),
            format!(
                "{}: byte 0 (episode 0 of the shard): feature 'steps/observation/torques': value 0: zlib: inflates past the 28 bytes its declared shape holds",
                shard.display()
            )
        );
            assert!(e.recoverable);
        },
    );
}

/// A zlib tensor of undeclared shape may inflate to the stated cap and no further; values that
/// fit it still decode to what was compressed.
#[test]
fn a_zlib_tensor_of_undeclared_shape_is_bounded_by_the_cap() {
    capped(
        "a_zlib_tensor_of_undeclared_shape_is_bounded_by_the_cap",
        || {
            let tmp = tempfile::tempdir().unwrap();
            let steps = json!({"depth": tensor(&[-1], "uint8", "zlib")});
            let fits = zlib(&[1, 2, 3]);
            let bomb = zlib_of_zeros(ingest::rlds::MAX_TENSOR_BYTES + (1 << 20));
            let recs = [
                example(1, &[("steps/depth", vec![fits])]),
                example(1, &[("steps/depth", vec![bomb])]),
            ];
            let shard = dataset(tmp.path(), steps, &recs, |_| {});
            let ds = RldsDataset::open(tmp.path()).unwrap();
            let got: Vec<_> = ds.read_shard(&shard).unwrap().collect();
            let ok = got[0].as_ref().unwrap();
            assert_eq!(ok.values["steps/depth"].shape, vec![1, 3]);
            assert_eq!(
                ok.values["steps/depth"].data,
                ingest::rlds::TfData::U8(vec![1, 2, 3])
            );
            let e = got[1].as_ref().unwrap_err().to_string();
            assert!(
            e.ends_with("feature 'steps/depth': value 0: zlib: inflates past the 268435456 bytes oxemix accepts for one tensor feature of an episode"),
            "{e}"
        );
        },
    );
}

/// A declared shape is a claim: uint8[2^30] (1 GiB, once inflated whole and widened to 8 GiB
/// of i64) is held to the same cap as an undeclared one, and uint8 stays one byte a value.
#[test]
fn a_declared_shape_past_the_cap_is_held_to_the_cap() {
    capped("a_declared_shape_past_the_cap_is_held_to_the_cap", || {
        let tmp = tempfile::tempdir().unwrap();
        let steps = json!({"depth": tensor(&[1 << 30], "uint8", "zlib")});
        let bomb = zlib_of_zeros(1 << 30);
        let rec = example(1, &[("steps/depth", vec![bomb])]);
        let shard = dataset(tmp.path(), steps, &[rec], |_| {});
        let ds = RldsDataset::open(tmp.path()).unwrap();
        let e = ds.read_shard(&shard).unwrap().next().unwrap().unwrap_err();
        assert!(
            e.to_string().ends_with("feature 'steps/depth': value 0: zlib: inflates past the 268435456 bytes oxemix accepts for one tensor feature of an episode, whatever its declared shape"),
            "{e}"
        );
    });
}

/// More bytes values than steps would multiply the per-value bound: refused before inflating.
#[test]
fn a_zlib_tensor_with_more_values_than_steps_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let steps = json!({"torques": tensor(&[7], "float32", "zlib")});
    let value = zlib(&[0u8; 28]);
    let rec = example(2, &[("steps/torques", vec![value; 1000])]);
    let shard = dataset(tmp.path(), steps, &[rec], |_| {});
    let ds = RldsDataset::open(tmp.path()).unwrap();
    let e = ds.read_shard(&shard).unwrap().next().unwrap().unwrap_err();
    assert!(
        e.to_string()
            .ends_with("feature 'steps/torques': holds 1000 values, expected 2"),
        "{e}"
    );
}

/// The decoder's key filter: a feature the caller does not keep is neither required nor
/// inflated, so the bomb in it costs nothing.
#[test]
fn features_left_out_of_the_key_filter_are_not_decoded() {
    let tmp = tempfile::tempdir().unwrap();
    let steps = json!({"torques": tensor(&[7], "float32", "zlib"), "action": tensor(&[2], "float32", "zlib")});
    let action: Vec<u8> = [0.5f32, -1.0]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let rec = example(
        1,
        &[
            ("steps/torques", vec![zlib(&[0u8; 4096])]),
            ("steps/action", vec![zlib(&action)]),
        ],
    );
    let shard = dataset(tmp.path(), steps, std::slice::from_ref(&rec), |_| {});
    let ds = RldsDataset::open(tmp.path()).unwrap();
    assert!(ds.decode_record(&shard, 0, 0, &rec).is_err());
    let ep = ds
        .decode_record_only(&shard, 0, 0, &rec, &|k| k != "steps/torques")
        .unwrap();
    assert_eq!(
        ep.values.keys().collect::<Vec<_>>(),
        ["steps/action", "steps/is_first"]
    );
    assert_eq!(
        ep.values["steps/action"].data,
        ingest::rlds::TfData::F32(vec![0.5, -1.0])
    );
}

fn jpeg(h: u32, w: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8 * 8, y as u8 * 8, 99]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

fn png(h: u32, w: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A JPEG whose frame header (SOF0) claims `h` x `w`.
fn lying_jpeg(h: u16, w: u16) -> Vec<u8> {
    let mut b = jpeg(16, 16);
    let sof = b.windows(2).position(|m| m == [0xff, 0xc0]).unwrap();
    b[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    b[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    b
}

/// A PNG whose IHDR claims `h` x `w`, its CRC made right.
fn lying_png(h: u32, w: u32) -> Vec<u8> {
    let mut b = png(16, 16);
    assert_eq!(&b[12..16], b"IHDR");
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

/// A small JPEG or PNG whose header claims 16384x16384 (800 MB of RGB) is refused from the header,
/// before any pixel is allocated; honest images still decode.
#[test]
fn an_image_whose_header_claims_16384_squared_is_refused_before_decoding() {
    capped(
        "an_image_whose_header_claims_16384_squared_is_refused_before_decoding",
        || {
            assert_eq!(MAX_IMAGE_SIDE, 8192);
            let (j, p) = (lying_jpeg(16384, 16384), lying_png(16384, 16384));
            assert!(j.len() < 1000 && p.len() < 1000, "{} {}", j.len(), p.len());
            for bytes in [&j, &p] {
                assert_eq!(image_dimensions(bytes).unwrap(), (16384, 16384));
                assert_eq!(
                    decode_image(bytes).unwrap_err(),
                    "undecodable image: its header says 16384x16384 (height x width), outside the 1..=8192 a side oxemix decodes"
                );
            }
            let (h, w, px) = decode_image(&jpeg(24, 32)).unwrap();
            assert_eq!((h, w, px.len()), (24, 32, 24 * 32 * 3));
            let (h, w, px) = decode_image(&png(24, 32)).unwrap();
            assert_eq!((h, w, px.len()), (24, 32, 24 * 32 * 3));
            assert_eq!(&px[..6], &[0, 0, 7, 1, 0, 7]);
        },
    );
}

/// An image feature declared 16x16x3 holding JPEGs and PNGs whose headers say otherwise fails
/// its episode at decoding, naming the feature, the step and both sizes.
#[test]
fn an_image_whose_header_differs_from_its_declared_shape_fails_the_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let steps = json!({"image": {"image": {"shape": {"dimensions": ["16", "16", "3"]},
        "dtype": "uint8", "encodingFormat": "jpeg"}}});
    let recs = [
        example(2, &[("steps/image", vec![jpeg(16, 16), png(16, 16)])]),
        example(
            2,
            &[("steps/image", vec![jpeg(16, 16), lying_jpeg(16384, 16384)])],
        ),
        example(2, &[("steps/image", vec![lying_png(16, 17), jpeg(16, 16)])]),
    ];
    let shard = dataset(tmp.path(), steps, &recs, |_| {});
    let ds = RldsDataset::open(tmp.path()).unwrap();
    let got: Vec<_> = ds.read_shard(&shard).unwrap().collect();
    assert_eq!(
        got[0].as_ref().unwrap().values["steps/image"].shape,
        vec![2]
    );
    let e = got[1].as_ref().unwrap_err().to_string();
    assert!(
        e.ends_with("feature 'steps/image': value 1: the image header says 16384x16384 (height x width), features.json declares [\"16\", \"16\", \"3\"]"),
        "{e}"
    );
    let e = got[2].as_ref().unwrap_err().to_string();
    assert!(
        e.ends_with("feature 'steps/image': value 0: the image header says 16x17 (height x width), features.json declares [\"16\", \"16\", \"3\"]"),
        "{e}"
    );
}

/// An image feature declared 8192x8192x3 whose 24 steps are small JPEGs claiming that size
/// (4.8 GB of RGB from a few KB; once decoded until the build aborted at 6.4 GB): the headers
/// are summed first, and the episode fails at the step that passes the 4 GiB budget, before
/// any pixel is allocated.
#[test]
fn images_whose_headers_sum_past_the_budget_fail_the_episode_before_decoding() {
    let tmp = tempfile::tempdir().unwrap();
    let steps = json!({"image": {"image": {"shape": {"dimensions": ["8192", "8192", "3"]},
        "dtype": "uint8", "encodingFormat": "jpeg"}}});
    let rec = example(24, &[("steps/image", vec![lying_jpeg(8192, 8192); 24])]);
    let shard = dataset(tmp.path(), steps, &[rec], |_| {});
    let ds = RldsDataset::open(tmp.path()).unwrap();
    let e = ds.read_shard(&shard).unwrap().next().unwrap().unwrap_err();
    assert_eq!(ingest::rlds::MAX_IMAGE_FEATURE_BYTES, 4 << 30);
    // 201,326,592 bytes a step: the 22nd passes 4 GiB.
    assert!(
        e.to_string().ends_with("feature 'steps/image': value 21: the feature's images up to here decode to 4429185024 bytes of RGB, more than the 4294967296 oxemix holds for one camera of an episode"),
        "{e}"
    );
    assert!(e.recoverable);
}

/// `shardLengths` of 10^12 for a shard of one record: the reader says how many records the file
/// can hold at most (16 bytes of framing each), and refuses the declared count.
#[test]
fn a_declared_shard_length_the_file_cannot_hold_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = example(1, &[]);
    let shard = dataset(tmp.path(), json!({}), std::slice::from_ref(&rec), |s| {
        s["shardLengths"] = json!(["1000000000000"]);
    });
    let bytes = (rec.len() + 16) as u64;
    assert_eq!(std::fs::metadata(&shard).unwrap().len(), bytes);
    assert_eq!(max_records_in(bytes), bytes / 16);
    let ds = RldsDataset::open(tmp.path()).unwrap();
    assert_eq!(ds.check_shard_length(&shard, 1).unwrap(), bytes);
    assert_eq!(ds.check_shard_length(&shard, bytes / 16).unwrap(), bytes);
    let e = ds
        .check_shard_length(&shard, 1_000_000_000_000)
        .unwrap_err();
    assert_eq!(
        e.to_string(),
        format!(
            "{}: dataset_info.json declares 1000000000000 episodes in this shard, but its {bytes} bytes hold at most {} records",
            shard.display(),
            bytes / 16
        )
    );
}

/// Shard lengths that overflow u64 when summed make the dataset fail to open, naming
/// dataset_info.json.
#[test]
fn shard_lengths_that_overflow_their_sum_fail_the_open() {
    let tmp = tempfile::tempdir().unwrap();
    dataset(tmp.path(), json!({}), &[example(1, &[])], |s| {
        s["shardLengths"] = json!(["18446744073709551615", "2"]);
    });
    let e = RldsDataset::open(tmp.path()).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!(
            "{}: split train: shardLengths sum past 18446744073709551615 episodes",
            tmp.path().join("dataset_info.json").display()
        )
    );
}

/// A `filepathTemplate` that is absolute, climbs out with `..`, or gets a `..` from the dataset
/// name is refused naming dataset_info.json and the template; the file is never opened.
#[test]
fn a_shard_template_leaving_the_dataset_directory_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    std::fs::create_dir(&root).unwrap();
    std::fs::write(tmp.path().join("outside-00000"), b"").unwrap();
    for (template, filled) in [
        ("/etc/passwd", "/etc/passwd"),
        ("../outside-{SHARD_INDEX}", "../outside-00000"),
        ("sub/../../outside-{SHARD_INDEX}", "sub/../../outside-00000"),
    ] {
        dataset(&root, json!({}), &[example(1, &[])], |s| {
            s["filepathTemplate"] = json!(template);
        });
        let ds = RldsDataset::open(&root).unwrap();
        let e = ds.shards("train").unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "{}: split 'train': filepathTemplate {template:?} gives the shard path {filled:?}, which leaves the dataset directory",
                root.join("dataset_info.json").display()
            )
        );
    }
    // A template inside the directory (a subfolder) still works.
    dataset(&root, json!({}), &[example(1, &[])], |s| {
        s["filepathTemplate"] = json!("{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}");
    });
    let ds = RldsDataset::open(&root).unwrap();
    assert_eq!(
        ds.shards("train").unwrap(),
        vec![root.join("hostile-train.tfrecord-00000-of-00001")]
    );
}

fn fixture_mcap(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../tests/fixtures/mcap")
        .join(name),
    )
    .unwrap()
}

/// The byte offsets of a file's top-level chunk records (opcode 0x06).
fn chunks(bytes: &[u8]) -> Vec<usize> {
    let mut at = 8;
    let mut out = Vec::new();
    while at + 9 <= bytes.len() && bytes[at] != 0x02 {
        if bytes[at] == 0x06 {
            out.push(at);
        }
        at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
    }
    out
}

fn set_uncompressed_size(bytes: &mut [u8], chunk: usize, size: u64) {
    bytes[chunk + 9 + 16..chunk + 9 + 24].copy_from_slice(&size.to_le_bytes());
}

/// A zstd chunk declaring just under 1 GiB (what the old 1 GiB cap let through) is refused from
/// its header, naming the chunk, before the `mcap` crate allocates it.
#[test]
fn an_mcap_chunk_declaring_a_gib_is_refused_before_decompressing() {
    capped(
        "an_mcap_chunk_declaring_a_gib_is_refused_before_decompressing",
        || {
            let mut bytes = fixture_mcap("robot_zstd.mcap");
            let at = chunks(&bytes);
            assert!(!at.is_empty());
            set_uncompressed_size(&mut bytes, at[0], (1 << 30) - 1);
            let tmp = tempfile::tempdir().unwrap();
            let path = tmp.path().join("gib.mcap");
            std::fs::write(&path, &bytes).unwrap();
            let e = ingest::mcap::read_messages(&path).unwrap_err().to_string();
            assert_eq!(
            e,
            format!(
                "{}: record {} (a chunk at byte {}): declares 1073741823 uncompressed bytes, over the 268435456 oxemix accepts: the chunk header is corrupt",
                path.display(),
                record_index(&bytes, at[0]),
                at[0]
            )
        );
        },
    );
}

/// Chunks each under the per-chunk cap but together far over what the file's size allows
/// (100 times it, or one 256 MiB chunk) are refused at the chunk that crosses the line.
#[test]
fn mcap_chunks_inflating_past_100_times_the_file_are_refused() {
    capped(
        "mcap_chunks_inflating_past_100_times_the_file_are_refused",
        || {
            let mut bytes = fixture_mcap("robot_zstd.mcap");
            let at = chunks(&bytes);
            assert!(at.len() >= 2, "{} chunks", at.len());
            let size = 200 << 20;
            for &c in &at {
                set_uncompressed_size(&mut bytes, c, size);
            }
            assert_eq!(
                ingest::mcap::max_inflated_bytes(bytes.len() as u64),
                256 << 20
            );
            let tmp = tempfile::tempdir().unwrap();
            let path = tmp.path().join("bomb.mcap");
            std::fs::write(&path, &bytes).unwrap();
            let e = ingest::mcap::read_messages(&path).unwrap_err().to_string();
            assert_eq!(
            e,
            format!(
                "{}: record {} (a chunk at byte {}): takes the file's compressed chunks to {} uncompressed bytes, over the 268435456 oxemix inflates from a file of {} bytes (100 times its size, or 268435456): a decompression bomb or corrupt chunk headers",
                path.display(),
                record_index(&bytes, at[1]),
                at[1],
                2 * size,
                bytes.len()
            )
        );
        },
    );
}

/// The index of the top-level record at byte `target` (the magic is not a record).
fn record_index(bytes: &[u8], target: usize) -> usize {
    let (mut at, mut i) = (8, 0);
    while at != target {
        at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        i += 1;
    }
    i
}

/// Reading only some topics skips the others before decoding: only /gripper's 20 messages come
/// back, in file order, from the zstd fixture.
#[test]
fn reading_some_topics_keeps_only_their_messages() {
    let path = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/mcap/robot_zstd.mcap");
    let all = ingest::mcap::read_messages(&path).unwrap();
    let some = ingest::mcap::read_messages_of(&path, &|t| t == "/gripper").unwrap();
    assert_eq!(some.len(), 20);
    let want: Vec<_> = all
        .iter()
        .filter(|m| m.topic == "/gripper")
        .cloned()
        .collect();
    assert_eq!(some, want);
}

/// A JSON timestamp whose nanoseconds overflow u64 is an error, not an overflow.
#[test]
fn a_json_stamp_past_u64_nanoseconds_is_an_error() {
    let msg = br#"{"timestamp": {"sec": 18446744073709551615, "nsec": 0}, "joint_positions": [1]}"#;
    let e = ingest::mcap::json::decode_json("droid.RobotState", msg)
        .unwrap()
        .unwrap_err();
    // The object's key order depends on serde_json's features: check around it.
    assert!(
        e.starts_with("timestamp {") && e.ends_with("} is past what u64 nanoseconds hold"),
        "{e}"
    );
}
