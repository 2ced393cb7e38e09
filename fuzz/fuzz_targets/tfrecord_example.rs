//! TFRecord framing (lengths, both masked CRC32Cs) and tf.train.Example decoding of whatever
//! the records hold, and the same bytes as a JPEG or PNG (headers first, then pixels).
//! Seeds: the records of the TFDS-written fixtures (fuzz/seed.sh).
#![no_main]

use ingest::rlds::tfrecord::{encode_record, TfRecordReader};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The bytes as a shard...
    for record in TfRecordReader::new(data).take(64) {
        match record {
            Ok(r) => {
                let _ = ingest::rlds::example::decode(&r.data);
            }
            Err(_) => break,
        }
    }
    // ... and as one record's payload behind valid framing, so the decoder sees it all.
    let framed = encode_record(data);
    for record in TfRecordReader::new(&framed[..]) {
        let r = record.expect("a record framed by encode_record reads back");
        assert_eq!(r.data, data);
        let _ = ingest::rlds::example::decode(&r.data);
    }
    // ... and as image bytes: a header is read before any pixel is allocated.
    if let Ok((h, w)) = ingest::rlds::image_dimensions(data) {
        if let Ok((dh, dw, px)) = ingest::rlds::decode_image(data) {
            assert_eq!((dh, dw, px.len()), (h, w, h as usize * w as usize * 3));
        }
    }
});
