//! A dataset's V-JEPA latents as the loader reads them: the safetensors shards memory-mapped,
//! and `latents/index.parquet`, which places each frame's latent (and its future's) in them.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::Array;
use memmap2::Mmap;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::err;

/// One latents shard, memory-mapped: rows of (tokens, width) in f32, f16 or bf16.
pub(crate) struct Shard {
    map: Mmap,
    start: usize,
    pub(crate) rows: usize,
    dtype: safetensors::Dtype,
}

impl Shard {
    pub(crate) fn open(path: &Path, tokens: usize, width: usize) -> Result<Shard, String> {
        let file = File::open(path).map_err(|e| err(path, e))?;
        // SAFETY: the file is only read; oxemix writes shards under latents.partial/ and renames
        // the directory when complete, so a finished shard is not modified while mapped.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| err(path, e))?;
        let (header, meta) = safetensors::SafeTensors::read_metadata(&map)
            .map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
        let info = meta
            .info("latents")
            .ok_or_else(|| err(path, "no tensor 'latents'"))?;
        if info.shape.len() != 3 || info.shape[1] != tokens || info.shape[2] != width {
            return Err(err(
                path,
                format!(
                    "'latents' is {:?}, meta.json says (rows, {tokens}, {width})",
                    info.shape
                ),
            ));
        }
        if !matches!(
            info.dtype,
            safetensors::Dtype::F32 | safetensors::Dtype::F16 | safetensors::Dtype::BF16
        ) {
            return Err(err(
                path,
                format!("'latents' is {:?}; expected F32, F16 or BF16", info.dtype),
            ));
        }
        let size = info.dtype.bitsize() / 8;
        let (from, to) = info.data_offsets;
        if to - from != info.shape[0] * tokens * width * size || 8 + header + to > map.len() {
            return Err(err(
                path,
                format!(
                    "'latents' holds {} bytes for {:?} {:?}",
                    to - from,
                    info.shape,
                    info.dtype
                ),
            ));
        }
        Ok(Shard {
            start: 8 + header + from,
            rows: info.shape[0],
            dtype: info.dtype,
            map,
        })
    }

    /// Row `r`'s `n` values as f32 (bf16 and f16 widened exactly).
    pub(crate) fn row(&self, r: usize, n: usize) -> Vec<f32> {
        let size = self.dtype.bitsize() / 8;
        let at = self.start + r * n * size;
        let bytes = &self.map[at..at + n * size];
        match self.dtype {
            safetensors::Dtype::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            safetensors::Dtype::F16 => bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            _ => bytes
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
        }
    }
}

/// `latents/index.parquet`: (episode, frame) -> ((shard, row), future (shard, row)).
pub(crate) type LatentIndex = BTreeMap<(i64, i64), ((usize, usize), Option<(usize, usize)>)>;

pub(crate) fn read_index(path: &Path) -> Result<LatentIndex, String> {
    let file = File::open(path).map_err(|e| err(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
    let mut out = BTreeMap::new();
    for batch in reader {
        let batch = batch.map_err(|e| err(path, format!("corrupt parquet data: {e}")))?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .and_then(|c| c.as_primitive_opt::<Int64Type>().cloned())
                .ok_or_else(|| err(path, format!("no int64 column '{name}'")))
        };
        let (ep, fr, sh, row) = (
            col("episode_index")?,
            col("frame_index")?,
            col("shard")?,
            col("row")?,
        );
        let (fsh, frow) = (col("future_shard")?, col("future_row")?);
        for i in 0..batch.num_rows() {
            let future = if fsh.is_null(i) || frow.is_null(i) {
                None
            } else {
                Some((fsh.value(i) as usize, frow.value(i) as usize))
            };
            out.insert(
                (ep.value(i), fr.value(i)),
                ((sh.value(i) as usize, row.value(i) as usize), future),
            );
        }
    }
    Ok(out)
}

/// Averages every `k` consecutive tokens of one frame's (tokens, width) latent, in token order:
/// VLAFlow's AvgPool-k4 (`LatentCompressor`) for `k = 4`, as `oxemix latents --pool avg4` does.
pub fn pool_tokens(z: &[f32], tokens: usize, width: usize, k: usize) -> Vec<f32> {
    if k <= 1 {
        return z.to_vec();
    }
    let mut out = vec![0f32; tokens / k * width];
    for (o, group) in out.chunks_exact_mut(width).zip(z.chunks_exact(k * width)) {
        for tok in group.chunks_exact(width) {
            for (a, &v) in o.iter_mut().zip(tok) {
                *a += v;
            }
        }
        for a in o.iter_mut() {
            *a /= k as f32;
        }
    }
    out
}
