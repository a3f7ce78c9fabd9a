//! The build's scratch space, outside the output directory (which a build leaves untouched until
//! it writes shards): a private directory under the system temporary directory (`TMPDIR`),
//! removed when the build ends. Readers' trajectories are spilled there as they are read, and the
//! build keeps only a small summary of each, so its memory does not grow with the frame count;
//! later stages load one trajectory at a time from the mapped file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::episode::{ChatStep, Episode, Extra, FrameFile, Skipped, Trajectory};
use crate::error::{FnavError, IoContext, Result};

/// A private directory in the system temporary directory, removed with everything in it on drop.
pub struct ScratchDir {
    path: PathBuf,
}

const SCRATCH_PREFIX: &str = "fnav-build-";

impl ScratchDir {
    pub fn create() -> Result<Self> {
        let base = std::env::temp_dir();
        remove_abandoned(&base);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        for attempt in 0..100u32 {
            let path = base.join(format!("{SCRATCH_PREFIX}{}-{nanos:x}-{attempt}", std::process::id()));
            match std::fs::create_dir(&path) {
                Ok(()) => return Ok(ScratchDir { path }),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(FnavError::io(&path, e)),
            }
        }
        Err(FnavError::io(&base, std::io::Error::other("cannot make a scratch directory for the build")))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Removes the scratch directories of builds that were killed (their process is gone), so that
/// killed builds do not fill the temporary directory.
fn remove_abandoned(base: &Path) {
    let Ok(entries) = std::fs::read_dir(base) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let pid = name.to_str().and_then(|n| n.strip_prefix(SCRATCH_PREFIX)).and_then(|rest| rest.split('-').next());
        let Some(pid) = pid.and_then(|p| p.parse::<u32>().ok()) else { continue };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// Where one spilled trajectory sits in the spill file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpillRef {
    offset: u64,
    len: u64,
}

/// What a build keeps of a trajectory once it is spilled: where it is, and its frame count.
#[derive(Debug, Clone, Copy)]
pub struct TrajectorySummary {
    pub at: SpillRef,
    pub frames: u32,
    /// Index of its first episode among the source's; its episodes follow in spill order.
    pub first_episode: u32,
    /// The frame names' bytes in all (records name frames; shards are sized with them).
    pub name_bytes: u64,
}

/// What a build keeps of an episode while its trajectory is spilled.
#[derive(Debug, Clone)]
pub struct EpisodeSummary {
    /// Unique across the dataset (the prefix is applied).
    pub id: Box<str>,
    /// Index of its trajectory among the source's.
    pub trajectory: u32,
    pub samples: u32,
    /// For chat episodes, their steps' history frames in all; others follow the sample rule (`build::samples`).
    pub chat_history: Option<u64>,
    /// The bytes of text every sample record repeats (instruction or chat prompt, and id), on
    /// average: shards are sized with records as well as frames.
    pub text_per_sample: u32,
}

impl EpisodeSummary {
    pub fn of(episode: &Episode, trajectory: u32) -> Self {
        EpisodeSummary {
            id: episode.id.as_str().into(),
            trajectory,
            samples: episode.actions.len() as u32,
            chat_history: episode.chat.as_ref().map(|steps| steps.iter().map(|s| s.history.len() as u64).sum()),
            text_per_sample: match &episode.chat {
                Some(steps) if !steps.is_empty() => {
                    (steps.iter().map(|s| s.prompt.len() + s.id.len()).sum::<usize>() / steps.len()) as u32
                }
                _ => (episode.instruction.len() + 2 * episode.id.len()) as u32,
            },
        }
    }
}

/// A source as a build holds it: trajectory and episode summaries (the trajectories themselves
/// are spilled), what was skipped, and what an option filtered out.
#[derive(Debug, Default)]
pub struct SourceSummary {
    pub trajectories: Vec<TrajectorySummary>,
    pub episodes: Vec<EpisodeSummary>,
    pub skipped: Vec<Skipped>,
    /// Episodes left out on purpose, not by error: by an option (RxR's language filter) or a
    /// reader's rule (LeRobot look-down episodes).
    pub filtered: usize,
}

/// Trajectories and their episodes, appended as readers make them.
pub struct SpillWriter {
    path: PathBuf,
    out: BufWriter<File>,
    len: u64,
    buf: Vec<u8>,
}

impl SpillWriter {
    pub fn create(dir: &ScratchDir) -> Result<Self> {
        let path = dir.path().join("trajectories.spill");
        // Read back through the same handle: it is written, then read with positioned reads.
        let file = std::fs::OpenOptions::new().read(true).write(true).create_new(true).open(&path).at(&path)?;
        Ok(SpillWriter { path, out: BufWriter::with_capacity(1 << 20, file), len: 0, buf: Vec::new() })
    }

    pub fn push(&mut self, trajectory: &Trajectory, episodes: &[Episode]) -> Result<SpillRef> {
        self.buf.clear();
        encode(&mut self.buf, trajectory, episodes);
        self.out.write_all(&self.buf).at(&self.path)?;
        let at = SpillRef { offset: self.len, len: self.buf.len() as u64 };
        self.len += self.buf.len() as u64;
        Ok(at)
    }

    /// Flushes the file and opens it for reading.
    pub fn finish(self) -> Result<Spilled> {
        let file = self.out.into_inner().map_err(|e| FnavError::io(&self.path, e.into_error()))?;
        Ok(Spilled { file, path: self.path })
    }
}

/// The finished spill. Read with positioned reads rather than mapped, so that what was read does
/// not stay resident in the build's memory.
pub struct Spilled {
    file: File,
    path: PathBuf,
}

impl Spilled {
    /// The trajectory and its episodes as a reader made them (episodes' `trajectory` is 0).
    pub fn load(&self, at: SpillRef) -> Result<(Trajectory, Vec<Episode>)> {
        let bytes = self.read(at)?;
        let mut d = Decoder { bytes: &bytes };
        let trajectory = decode_trajectory(&mut d);
        Ok((trajectory, decode_episodes(&mut d)))
    }

    /// The trajectory alone (its frames), without decoding its episodes.
    pub fn load_trajectory(&self, at: SpillRef) -> Result<Trajectory> {
        Ok(decode_trajectory(&mut Decoder { bytes: &self.read(at)? }))
    }

    fn read(&self, at: SpillRef) -> Result<Vec<u8>> {
        use std::os::unix::fs::FileExt;
        let mut bytes = vec![0u8; at.len as usize];
        self.file.read_exact_at(&mut bytes, at.offset).at(&self.path)?;
        Ok(bytes)
    }
}

// A length-prefixed little-endian encoding of exactly what the build uses. The file is written
// and read by one process, so it needs no version or checksum.

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend(v.to_le_bytes());
}

fn put_bytes(out: &mut Vec<u8>, bytes: &[u8]) {
    out.extend((bytes.len() as u64).to_le_bytes());
    out.extend(bytes);
}

fn put_opt(out: &mut Vec<u8>, s: Option<&str>) {
    match s {
        Some(s) => {
            out.push(1);
            put_bytes(out, s.as_bytes());
        }
        None => out.push(0),
    }
}

fn encode(out: &mut Vec<u8>, trajectory: &Trajectory, episodes: &[Episode]) {
    put_bytes(out, trajectory.root.as_os_str().as_bytes());
    put_u32(out, trajectory.frames.len() as u32);
    for frame in &trajectory.frames {
        put_bytes(out, frame.name.as_bytes());
        match &frame.bytes {
            Some(bytes) => {
                out.push(1);
                put_bytes(out, bytes);
            }
            None => out.push(0),
        }
    }
    put_u32(out, episodes.len() as u32);
    for e in episodes {
        put_bytes(out, e.id.as_bytes());
        put_bytes(out, e.instruction.as_bytes());
        put_bytes(out, &e.actions);
        match &e.taken {
            Some(taken) => {
                out.push(1);
                put_bytes(out, taken);
            }
            None => out.push(0),
        }
        put_opt(out, e.scene_id.as_deref());
        put_opt(out, e.trajectory_id.as_deref());
        put_u32(out, e.extra.len() as u32);
        for (key, value) in &e.extra {
            put_bytes(out, key.as_bytes());
            put_bytes(out, value.get().as_bytes());
        }
        match &e.chat {
            Some(steps) => {
                out.push(1);
                put_u32(out, steps.len() as u32);
                for s in steps {
                    put_bytes(out, s.prompt.as_bytes());
                    put_u32(out, s.history.len() as u32);
                    s.history.iter().for_each(|&k| put_u32(out, k));
                    put_u32(out, s.images.len() as u32);
                    s.images.iter().for_each(|i| put_bytes(out, i.as_bytes()));
                    put_bytes(out, s.id.as_bytes());
                }
            }
            None => out.push(0),
        }
    }
}

struct Decoder<'a> {
    bytes: &'a [u8],
}

impl<'a> Decoder<'a> {
    fn take(&mut self, n: usize) -> &'a [u8] {
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        head
    }

    fn u8(&mut self) -> u8 {
        self.take(1)[0]
    }

    #[allow(clippy::unwrap_used)] // take(4) gives 4 bytes of the spill this build wrote
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take(4).try_into().unwrap())
    }

    #[allow(clippy::unwrap_used)] // take(8) gives 8 bytes of the spill this build wrote
    fn bytes(&mut self) -> &'a [u8] {
        let n = u64::from_le_bytes(self.take(8).try_into().unwrap()) as usize;
        self.take(n)
    }

    #[allow(clippy::expect_used)] // the spill holds strings this build wrote from Rust Strings
    fn string(&mut self) -> String {
        String::from_utf8(self.bytes().to_vec()).expect("the spill holds the UTF-8 it was given")
    }

    fn opt(&mut self) -> Option<String> {
        (self.u8() == 1).then(|| self.string())
    }
}

fn decode_trajectory(d: &mut Decoder) -> Trajectory {
    let root: Arc<Path> = Path::new(std::ffi::OsStr::from_bytes(d.bytes())).into();
    let frames = (0..d.u32())
        .map(|_| {
            let name = d.string();
            match d.u8() {
                1 => FrameFile::in_memory(name, d.bytes().into()),
                _ => FrameFile::on_disk(name),
            }
        })
        .collect();
    Trajectory { root, frames }
}

fn decode_episodes(d: &mut Decoder) -> Vec<Episode> {
    (0..d.u32())
        .map(|_| {
            let id = d.string();
            let instruction = d.string();
            let actions = d.bytes().to_vec();
            let taken = (d.u8() == 1).then(|| d.bytes().to_vec());
            let scene_id = d.opt();
            let trajectory_id = d.opt();
            let extra: Extra = (0..d.u32())
                .map(|_| {
                    let key = d.string();
                    #[allow(clippy::expect_used)] // written from RawValues by this build
                    let raw = serde_json::value::RawValue::from_string(d.string()).expect("kept fields are JSON");
                    (key, raw)
                })
                .collect();
            let chat = (d.u8() == 1).then(|| {
                (0..d.u32())
                    .map(|_| ChatStep {
                        prompt: d.string(),
                        history: (0..d.u32()).map(|_| d.u32()).collect(),
                        images: (0..d.u32()).map(|_| d.string()).collect(),
                        id: d.string(),
                    })
                    .collect()
            });
            Episode { id, trajectory: 0, instruction, actions, taken, scene_id, trajectory_id, extra, chat }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectories_come_back_as_they_went_in_and_the_scratch_goes() {
        let dir = ScratchDir::create().unwrap();
        let path = dir.path().to_path_buf();
        let mut spill = SpillWriter::create(&dir).unwrap();
        let trajectory = Trajectory {
            root: Path::new("/data/ScaleVLN").into(),
            frames: vec![
                FrameFile::on_disk("images/v/rgb/000.jpg".into()),
                FrameFile::in_memory("b/1".into(), vec![1, 2, 3].into()),
            ],
        };
        let episode = Episode {
            id: "scalevln/7_0".into(),
            trajectory: 0,
            instruction: "walk past the sofa".into(),
            actions: vec![1, 2, 0],
            taken: Some(vec![1, 1, 0]),
            scene_id: Some("mp3d/x/x.glb".into()),
            trajectory_id: None,
            extra: Extra::from([(
                "video".into(),
                serde_json::value::RawValue::from_string("\"images/v\"".into()).unwrap(),
            )]),
            chat: Some(vec![ChatStep {
                prompt: "p".into(),
                history: vec![0, 1],
                images: vec!["a.jpg".into()],
                id: "7/001.jpg".into(),
            }]),
        };
        let plain = Episode { chat: None, taken: None, scene_id: None, extra: Extra::new(), ..episode.clone() };
        let a = spill.push(&trajectory, &[episode.clone(), plain.clone()]).unwrap();
        let b = spill.push(&Trajectory { root: Path::new("/r").into(), frames: vec![] }, &[]).unwrap();
        let spilled = spill.finish().unwrap();
        let (t, e) = spilled.load(a).unwrap();
        assert_eq!(t, trajectory);
        assert_eq!(format!("{e:?}"), format!("{:?}", [episode, plain]));
        assert_eq!(spilled.load(b).unwrap().0.frames.len(), 0);
        assert_eq!(spilled.load_trajectory(a).unwrap(), trajectory);
        drop(spilled);
        drop(dir);
        assert!(!path.exists());
    }

    #[test]
    fn a_killed_build_s_scratch_is_removed_by_the_next_build() {
        // No process has pid u32::MAX - 1; a live one (this) is left alone.
        let base = std::env::temp_dir();
        let abandoned = base.join(format!("{SCRATCH_PREFIX}{}-0-0", u32::MAX - 1));
        let live = base.join(format!("{SCRATCH_PREFIX}{}-1-0", std::process::id()));
        for dir in [&abandoned, &live] {
            std::fs::create_dir_all(dir.join("index-00000")).unwrap();
        }
        let scratch = ScratchDir::create().unwrap();
        assert!(!abandoned.exists() && live.exists() && scratch.path().exists());
        std::fs::remove_dir_all(&live).unwrap();
    }
}
