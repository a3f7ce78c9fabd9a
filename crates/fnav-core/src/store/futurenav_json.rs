//! `export --format futurenav-json`: the per-step JSON list that the released
//! FutureNav/JanusVLN loader reads (`id`, `images`, `conversations`), in sample order.

use std::io::{BufWriter, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{CorruptProblem, Corruption, FnavError, IoContext, Result};
use crate::progress::Progress;
use crate::store::atomic::TempFile;
use crate::store::dataset::Dataset;

#[derive(Serialize, Deserialize)]
struct ReleasedRecord<'a> {
    #[serde(borrow)]
    id: std::borrow::Cow<'a, str>,
    #[serde(borrow)]
    images: Vec<std::borrow::Cow<'a, str>>,
    conversations: Vec<Turn>,
}

#[derive(Serialize, Deserialize)]
struct Turn {
    from: String,
    value: String,
}

/// Writes every sample to `out` through a temporary file; returns the record count.
pub fn export_futurenav_json(root: &Path, out: &Path, progress: &dyn Progress) -> Result<u64> {
    let dataset = Dataset::open(root)?;
    let temp = TempFile::for_path(out);
    let tmp = temp.tmp().to_path_buf();
    let mut writer = BufWriter::with_capacity(1 << 20, temp.create()?);
    let n = dataset.num_samples();
    progress.stage("exporting", n);
    writer.write_all(b"[").at(&tmp)?;
    for i in 0..n {
        let sample = dataset.sample(i)?;
        let json = dataset.sample_json(i, &sample.entry)?;
        let record: ReleasedRecord = serde_json::from_slice(json).map_err(|e| {
            let path = dataset.shard_path(sample.entry.shard);
            let c = Corruption::new(CorruptProblem::Format, path, format!("the sample record is not valid: {e}"));
            FnavError::from(c.offset(sample.entry.msg_offset).sample(i))
        })?;
        writer.write_all(if i == 0 { b"\n" } else { b",\n" }).at(&tmp)?;
        serde_json::to_writer(&mut writer, &record).map_err(|e| FnavError::io(&tmp, e.into()))?;
        progress.advance(1);
    }
    writer.write_all(b"\n]\n").at(&tmp)?;
    let file = writer.into_inner().map_err(|e| FnavError::io(&tmp, e.into_error()))?;
    file.sync_all().at(&tmp)?;
    drop(file);
    temp.commit()?;
    Ok(n)
}
