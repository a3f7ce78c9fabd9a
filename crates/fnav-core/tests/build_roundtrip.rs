//! End-to-end through the core alone: build a StreamVLN source, read every frame and record
//! back through the index, verify, check that the thread count does not change a byte, and that
//! a stop asked of a build, a merge or a feature cache's last pass lands where asked.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use fnav_core::build::{build, BuildOptions};
use fnav_core::progress::{NoProgress, Progress};
use fnav_core::readers::source::SourceSpec;
use fnav_core::store::dataset::Dataset;
use fnav_core::store::index::{FrameEntry, IndexRecord, HEADER_BYTES};
use fnav_core::{CorruptProblem, FnavError};

/// A structurally valid JPEG (SOI, SOF0, EOI) tagged with `id` so that files differ.
fn jpeg(id: u32) -> Vec<u8> {
    let mut v = vec![0xFF, 0xD8, 0xFF, 0xFE, 0x00, 0x06];
    v.extend(id.to_be_bytes());
    v.extend([0xFF, 0xC0, 0x00, 0x11, 0x08, 0x00, 0x18, 0x00, 0x20]);
    v.extend([0u8; 12]);
    v.extend([0xFF, 0xD9]);
    v
}

fn write_streamvln(root: &Path, videos: &[(u32, usize)]) {
    let mut annotations = Vec::new();
    let mut frame_id = 0;
    for &(id, n) in videos {
        let rgb = root.join(format!("images/v{id}/rgb"));
        std::fs::create_dir_all(&rgb).unwrap();
        for k in 0..n {
            std::fs::write(rgb.join(format!("{:03}.jpg", k + 1)), jpeg(frame_id)).unwrap();
            frame_id += 1;
        }
        let mut actions = vec![-1i64];
        actions.extend((1..n).map(|k| if k % 3 == 0 { 2 } else { 1 }));
        annotations.push(serde_json::json!({
            "id": id,
            "video": format!("images/v{id}"),
            "instructions": ["walk to the door", "stop by the door"],
            "actions": actions,
        }));
    }
    std::fs::write(root.join("annotations.json"), serde_json::to_vec(&annotations).unwrap()).unwrap();
}

fn build_with(src: &Path, out: &Path, workers: usize) -> fnav_core::store::manifest::Manifest {
    let spec = SourceSpec::parse(&format!("streamvln:{}", src.display())).unwrap();
    let mut opts = BuildOptions::new(vec![spec], out);
    opts.workers = workers;
    opts.shard_bytes = 100; // several shards
    build(&opts, &NoProgress).unwrap()
}

fn dataset_bytes(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for dir in ["shards", "index"] {
        let mut names: Vec<_> = std::fs::read_dir(root.join(dir)).unwrap().map(|e| e.unwrap().path()).collect();
        names.sort();
        for path in names {
            files.push((path.strip_prefix(root).unwrap().display().to_string(), std::fs::read(&path).unwrap()));
        }
    }
    files.push(("manifest.json".into(), std::fs::read(root.join("manifest.json")).unwrap()));
    files
}

#[test]
fn frames_and_records_resolve_through_the_index() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(7, 5), (8, 12)]);
    let manifest = build_with(&src, &tmp.path().join("ds"), 2);
    assert_eq!(manifest.counts.episodes, 4); // two instructions per video
    assert_eq!(manifest.counts.frames, 17); // frames stored once per video
    assert_eq!(manifest.counts.samples, 2 * 5 + 2 * 12);
    assert!(manifest.counts.shards >= 2);

    let ds = Dataset::open(tmp.path().join("ds")).unwrap();
    for id in 0..ds.num_frames() {
        assert_eq!(ds.frame(id).unwrap(), jpeg(id as u32).as_slice(), "frame {id}");
    }
    // Sample 16 is step 6 of video 8's first episode.
    let sample = ds.sample(16).unwrap();
    let e = sample.entry;
    assert_eq!((e.episode, e.step, e.prev_action, e.action), (2, 6, 2, 1));
    assert_eq!(sample.history, vec![5, 6, 7, 8, 9, 10, 11]);
    let record: serde_json::Value = serde_json::from_slice(ds.sample_json(16, &e).unwrap()).unwrap();
    assert_eq!(record["id"], "8_0/007.jpg");
    assert_eq!(record["images"][6], "images/v8/rgb/007.jpg");
    assert_eq!(record["conversations"][1]["value"], "MOVE_FORWARD");

    let report = fnav_core::audit::verify::verify(&tmp.path().join("ds"), &NoProgress).unwrap();
    assert!(report.problems.is_empty(), "{:?}", report.problems);
}

#[test]
fn output_is_byte_identical_at_any_worker_count() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 9), (2, 4), (3, 14), (4, 6)]);
    build_with(&src, &tmp.path().join("one"), 1);
    build_with(&src, &tmp.path().join("four"), 4);
    assert_eq!(dataset_bytes(&tmp.path().join("one")), dataset_bytes(&tmp.path().join("four")));
}

#[test]
fn a_flipped_byte_in_a_shard_is_reported() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 6)]);
    let out = tmp.path().join("ds");
    build_with(&src, &out, 1);
    let shard = out.join("shards/shard-00000.mcap");
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[200] ^= 0x40;
    std::fs::write(&shard, bytes).unwrap();
    let report = fnav_core::audit::verify::verify(&out, &NoProgress).unwrap();
    assert!(
        report.problems.iter().any(|p| p.contains("shard-00000.mcap") && p.contains("CRC")),
        "{:?}",
        report.problems
    );
}

fn flip(path: &Path, at: u64) {
    let mut bytes = std::fs::read(path).unwrap();
    bytes[at as usize] ^= 0x08;
    std::fs::write(path, bytes).unwrap();
}

fn corruption(err: FnavError) -> Box<fnav_core::Corruption> {
    match err {
        FnavError::Corrupt(c) => c,
        other => panic!("expected a corruption, got {other}"),
    }
}

#[test]
fn every_read_checks_what_it_returns() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 6), (2, 5)]);
    let out = tmp.path().join("ds");
    build_with(&src, &out, 1);
    let (frame, sample) = {
        let ds = Dataset::open(&out).unwrap();
        (ds.frame_entry(3).unwrap(), ds.sample(4).unwrap())
    };
    let shard = |s: u32| out.join(format!("shards/shard-{s:05}.mcap"));

    // A bit of a frame's bytes.
    flip(&shard(frame.shard), frame.offset + 5);
    let ds = Dataset::open(&out).unwrap();
    let c = corruption(ds.frame(3).unwrap_err());
    assert_eq!((c.problem, c.frame, c.offset), (CorruptProblem::Checksum, Some(3), Some(frame.offset)));
    assert_eq!(c.file, shard(frame.shard));
    // Through a sample that shows it, the sample is named too.
    let holder = (0..ds.num_samples()).map(|i| ds.sample(i).unwrap()).position(|s| s.history.contains(&3)).unwrap();
    let holder = holder as u64;
    let c = corruption(ds.sample_frames(holder, &ds.sample(holder).unwrap().history).unwrap_err());
    assert_eq!((c.sample, c.frame), (Some(holder), Some(3)));
    let report = fnav_core::audit::verify::verify(&out, &NoProgress).unwrap();
    assert!(report.problems.iter().any(|p| p.contains("frame 3") && p.contains("checksum")), "{:?}", report.problems);
    flip(&shard(frame.shard), frame.offset + 5);

    // A bit of a sample's JSON record.
    flip(&shard(sample.entry.shard), sample.entry.msg_offset + 2);
    let c = corruption(ds.sample_json(4, &sample.entry).unwrap_err());
    assert_eq!((c.problem, c.sample, c.offset), (CorruptProblem::Checksum, Some(4), Some(sample.entry.msg_offset)));
    flip(&shard(sample.entry.shard), sample.entry.msg_offset + 2);

    // A bit of the frame index, and of a history entry (covered by its sample's checksum).
    drop(ds);
    let frames = out.join("index/frames.bin");
    flip(&frames, (HEADER_BYTES + 3 * FrameEntry::SIZE + 9) as u64);
    let c = corruption(Dataset::open(&out).unwrap().frame(3).unwrap_err());
    assert_eq!((c.file.as_path(), c.frame), (frames.as_path(), Some(3)));
    flip(&frames, (HEADER_BYTES + 3 * FrameEntry::SIZE + 9) as u64);
    let history = out.join("index/history.bin");
    flip(&history, HEADER_BYTES as u64 + sample.entry.history_start * 4);
    let c = corruption(Dataset::open(&out).unwrap().sample(4).unwrap_err());
    assert_eq!((c.sample, c.file), (Some(4), out.join("index/samples.bin")));
    let report = fnav_core::audit::verify::verify(&out, &NoProgress).unwrap();
    assert!(report.problems.iter().any(|p| p.contains("history.bin")), "{:?}", report.problems);
}

fn build_part(src: &Path, out: &Path, part: Option<&str>) -> fnav_core::store::manifest::Manifest {
    let spec = SourceSpec::parse(&format!("streamvln:{}", src.display())).unwrap();
    let mut opts = BuildOptions::new(vec![spec], out);
    opts.shard_bytes = 1; // one shard per trajectory, so that shard boundaries coincide
    opts.part = part.map(|p| fnav_core::build::part::Part::parse(p).unwrap());
    build(&opts, &NoProgress).unwrap()
}

#[test]
fn merged_parts_are_the_one_build_byte_for_byte() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 4), (2, 9), (3, 3), (4, 7), (5, 6)]);
    let whole = build_part(&src, &tmp.path().join("whole"), None);
    for n in [1u32, 2, 3] {
        let parts: Vec<_> = (0..n)
            .rev() // any order
            .map(|i| {
                let dir = tmp.path().join(format!("n{n}/part{i}"));
                let m = build_part(&src, &dir, Some(&format!("{i}/{n}")));
                assert_eq!(m.part.as_ref().unwrap().index, i);
                dir
            })
            .collect();
        let out = tmp.path().join(format!("merged{n}"));
        let opts = fnav_core::build::merge::MergeOptions {
            parts,
            out: out.clone(),
            transfer: Default::default(),
            overwrite: false,
        };
        let merged = fnav_core::build::merge::merge(&opts, &NoProgress).unwrap();
        assert_eq!(merged, whole, "{n} parts");
        assert_eq!(dataset_bytes(&out), dataset_bytes(&tmp.path().join("whole")), "{n} parts");
    }
}

/// Asks to stop once `stage` begins, as the bindings do when a signal arrives.
struct StopAt {
    stage: &'static str,
    stop: AtomicBool,
}

impl StopAt {
    fn new(stage: &'static str) -> Self {
        StopAt { stage, stop: AtomicBool::new(false) }
    }
}

impl Progress for StopAt {
    fn stage(&self, name: &str, _: u64) {
        if name == self.stage {
            self.stop.store(true, Ordering::Relaxed);
        }
    }
    fn advance(&self, _: u64) {}
    fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

#[test]
fn a_build_asked_to_stop_at_any_stage_stops_there_and_leaves_no_output() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 4), (2, 9), (3, 3), (4, 7)]);
    let spec = SourceSpec::parse(&format!("streamvln:{}", src.display())).unwrap();
    for (stage, at) in [
        ("reading sources", "while reading source `R2R`; nothing was written"),
        ("checking frames", "while checking frames; nothing was written"),
        ("writing shards", "while writing shards (0 of 4 written; the output is removed)"),
        ("writing index", "while writing the index (the output is removed)"),
    ] {
        let out = tmp.path().join(stage.replace(' ', "-"));
        let mut opts = BuildOptions::new(vec![spec.clone()], &out);
        opts.shard_bytes = 1;
        let err = build(&opts, &StopAt::new(stage)).unwrap_err();
        assert!(matches!(&err, FnavError::Interrupted { at: a } if a == at), "{stage}: {err}");
        assert!(!out.exists(), "{stage}: a stopped build leaves nothing");
    }
}

#[test]
fn a_merge_asked_to_stop_stops_there_leaves_no_output_and_the_parts_as_they_were() {
    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 4), (2, 9), (3, 3)]);
    let parts: Vec<_> = (0..2)
        .map(|i| {
            let dir = tmp.path().join(format!("part{i}"));
            build_part(&src, &dir, Some(&format!("{i}/2")));
            dir
        })
        .collect();
    let before: Vec<_> = parts.iter().map(|p| dataset_bytes(p)).collect();
    for (stage, at) in [
        ("checking the parts' shards", "while checking the parts' shards; nothing was written"),
        ("linking shards", "while linking shards (0 of 3 done; the output is removed)"),
        ("writing index", "while writing the index (the output is removed)"),
    ] {
        let out = tmp.path().join(stage.replace(' ', "-"));
        let opts = fnav_core::build::merge::MergeOptions {
            parts: parts.clone(),
            out: out.clone(),
            transfer: Default::default(),
            overwrite: false,
        };
        let err = fnav_core::build::merge::merge(&opts, &StopAt::new(stage)).unwrap_err();
        assert!(matches!(&err, FnavError::Interrupted { at: a } if a == at), "{stage}: {err}");
        assert!(!out.exists(), "{stage}: a stopped merge leaves nothing");
        assert_eq!(parts.iter().map(|p| dataset_bytes(p)).collect::<Vec<_>>(), before, "{stage}");
    }
}

#[test]
fn finishing_a_feature_cache_asked_to_stop_leaves_it_incomplete_and_finishes_later() {
    use fnav_core::features::cache::{FeatureSpec, FeatureWriter};

    let tmp = fnav_core::readers::spill::ScratchDir::create().unwrap();
    let src = tmp.path().join("R2R");
    write_streamvln(&src, &[(1, 4), (2, 9)]);
    let out = tmp.path().join("ds");
    build_with(&src, &out, 1);
    let spec = FeatureSpec {
        encoder: "test".into(),
        layer: String::new(),
        input: serde_json::json!({}),
        pooling: "mean".into(),
        dim: 2,
    };
    let open = || FeatureWriter::open(&out, "f", spec.clone(), 8, 1, false).unwrap();
    let mut writer = open();
    for block in writer.pending_blocks() {
        let (start, end) = writer.block_range(block);
        writer.write_pooled(start, &vec![1.0; 2 * (end - start) as usize]).unwrap();
        writer.commit_block(block).unwrap();
    }
    let err = writer.finish(&StopAt::new("computing statistics")).unwrap_err();
    assert!(matches!(err, FnavError::Interrupted { .. }), "{err}");
    let writer = open();
    assert!(!writer.meta().complete && writer.pending_blocks().is_empty());
    assert!(writer.finish(&NoProgress).unwrap().complete);
}
